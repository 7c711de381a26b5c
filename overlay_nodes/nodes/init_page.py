"""``overlay-init``: the key-frame initialisation page for a bag (or a live camera) and a
case. The page itself is pure (:mod:`overlay_nodes.init_tool`); this shell adds the live
camera's frame (:mod:`.capture`), which needs rclpy."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from aiohttp import web

from ..errors import OverlayError
from ..init_tool.session import InitSession, load_keyframe
from ..init_tool.web import make_app


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog='overlay-init', description='Align the model on a key '
                                'frame by hand, draw cues, and save the case.')
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument('--bag')
    source.add_argument('--live', action='store_true',
                        help="freeze the next frame of a camera driver's topics (see "
                             '--camera-ns); it is saved beside the case as its key frame')
    p.add_argument('--camera-ns', default='', help='with --live: the camera\'s namespace')
    p.add_argument('--frame', type=int, default=0, help='index of the key frame (default 0)')
    p.add_argument('--image-rect', action='store_true',
                   help="the images are already rectified: use camera_info's P and do not "
                        'apply its distortion d again (as overlay-launch --image-rect)')
    p.add_argument('--case', required=True, help='the case to update, or to create with '
                   '--model')
    p.add_argument('--model', help='create CASE with the model of this case file')
    p.add_argument('--host', default='127.0.0.1')
    p.add_argument('--port', type=int, default=8081)
    a = p.parse_args(argv)
    try:
        if a.model is None and not Path(a.case).is_file():
            raise OverlayError(f'case file {a.case} does not exist; to create it, give '
                               '--model CASE_WITH_THE_MODEL')
        if a.live:
            from .capture import capture_frame, check_camera_ns   # rclpy: a live camera
            ns = check_camera_ns(a.camera_ns)
            print(f'overlay-init: waiting for a frame of the camera {ns or "/"}',
                  file=sys.stderr)
            rgb, camera = capture_frame(ns, rectified=a.image_rect)
        else:
            rgb, camera = load_keyframe(a.bag, a.frame, rectified=a.image_rect)
        session = InitSession(rgb, camera, 0 if a.live else a.frame, a.case,
                              model_from=a.model, save_image=a.live)
    except OverlayError as exc:
        print(f'overlay-init: {exc}', file=sys.stderr)
        return 2

    async def app():
        return make_app(session, host=a.host)
    try:
        web.run_app(app(), host=a.host, port=a.port,
                    print=lambda *_: print(f'overlay-init: http://{a.host}:{a.port}/',
                                           file=sys.stderr, flush=True))
    except OSError as exc:
        print(f'overlay-init: cannot serve on {a.host}:{a.port} ({exc.strerror})',
              file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
