"""The console display in a real headless Chromium while the graph replays a bag."""
import base64
import contextlib
import json
import os
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest

from overlay_nodes.evaluation.runs import read_run

pytestmark = pytest.mark.graph


def test_console_shows_live_frames_state_and_latency(small_surgery, tmp_path, browser,
                                                     free_port, wait_for):
    bag, case, spec = small_surgery
    driver = browser
    with _console_beside_replay(tmp_path, free_port, wait_for, [], [
            '--bag', str(bag), '--case', str(case), '--record', str(tmp_path / 'rec')]) as url:
        assert _status(url)['frames'] == 0
        driver.get(url)

        def shown():
            return int(driver.find_element('id', 'shown').text or 0)
        # Frames, statuses and the camera_info that the latency is measured from come from
        # three publishers, each matched by discovery in its own time (later on a busy
        # machine): wait for all three before sampling.
        wait_for(lambda: shown() >= 5 and
                 driver.find_element('id', 'state').text != 'NO DATA' and
                 driver.find_element('id', 'latency').text not in ('', '-'), 90,
                 'frames, a registration state and a latency in the page')
        view = driver.find_element('id', 'view')
        shots, indices, states, latencies = [], [], [], []
        for _ in range(3):
            shots.append(cv2.imdecode(np.frombuffer(view.screenshot_as_png, np.uint8), 1))
            indices.append(int(view.get_attribute('data-index')))
            states.append(driver.find_element('id', 'state').text)
            latencies.append(driver.find_element('id', 'latency').text)
            time.sleep(0.7)
        if os.environ.get('OVERLAY_SCREENSHOTS'):
            driver.save_screenshot(str(Path(os.environ['OVERLAY_SCREENSHOTS']) / 'console.png'))

    # Frames arrived and changed: newer indices, different pictures, not blank.
    assert indices[0] < indices[1] < indices[2]
    assert all(s.std() > 5 for s in shots)
    assert np.abs(shots[0].astype(int) - shots[2].astype(int)).mean() > 0.5
    # The state shown is what the registration published for that run.
    recorded = {f.status.state for f in read_run(tmp_path / 'rec').frames
                if f.status is not None}
    names = {0: 'INITIALISING', 1: 'REGISTERED', 2: 'DEGRADED', 3: 'LOST'}
    assert set(states) <= {names[s] for s in recorded}, (states, recorded)
    assert 'REGISTERED' in states
    # Latency from the image stamps: a number of milliseconds, well under a second.
    assert all(0 < float(x) < 1000 for x in latencies), latencies


def test_console_lays_the_layer_over_the_camera_frames_as_the_compositor_draws(
        small_surgery, tmp_path, browser, free_port, wait_for):
    """``overlay-console --layer`` draws each camera frame with its layer on a canvas:
    below the status line, the picture the compositor recorded for the same stamp."""
    bag, case, _ = small_surgery
    driver = browser
    canvases = {}
    with _console_beside_replay(tmp_path, free_port, wait_for, ['--layer'], [
            '--bag', str(bag), '--case', str(case), '--record', str(tmp_path / 'rec')]) as url:
        driver.get(url)

        def sample():
            stamp, png = driver.execute_script(
                "const v = document.getElementById('view');"
                "return [v.dataset.stamp || '', v.toDataURL('image/png')];")
            if stamp and (_status(url) or {}).get('state') == 'REGISTERED':
                canvases[int(stamp)] = png
            return len(canvases) >= 5
        wait_for(sample, 90, 'five registered frames drawn on the canvas')

    recorded = _recorded_jpegs(tmp_path / 'rec')
    # The live status is the newest frame's; the canvas may show an older one, drawn
    # doubtful (faded, another status line): compared are the frames recorded REGISTERED.
    registered = _registered_stamps(tmp_path / 'rec')
    compared = 0
    for stamp, png in canvases.items():
        overlay, camera = recorded['overlay'].get(stamp), recorded['camera'].get(stamp)
        if overlay is None or camera is None or stamp not in registered:
            continue
        drawn = cv2.imdecode(np.frombuffer(base64.b64decode(png.split(',', 1)[1]), np.uint8),
                             cv2.IMREAD_COLOR)
        assert drawn.shape == overlay.shape
        below = slice(max(22, drawn.shape[0] // 24) + 2, None)     # under the status line
        model = np.abs(overlay[below].astype(int) - camera[below]).max(axis=2) > 12
        assert model.mean() > 0.01                                  # the model is there
        # Smoothed, so that the overlay's own JPEG noise and the two rasterizers'
        # anti-aliasing do not count: a shift by a pixel, a wrong alpha or colour would.
        diff = np.abs(_smooth(drawn[below]) - _smooth(overlay[below])).max(axis=2)
        assert diff[model].mean() < 4.5 and diff.mean() < 2.0, (diff[model].mean(), diff.mean())
        compared += 1
    assert compared >= 2, (len(canvases), compared)


def _smooth(bgr):
    return cv2.GaussianBlur(bgr.astype(np.float32), (0, 0), 2.0)


def _status(url):
    try:
        return json.load(urllib.request.urlopen(url + 'status.json', timeout=1))
    except OSError:
        return None


def _registered_stamps(run) -> set[int]:
    """The stamps (ns) of the frames a recorded run shows REGISTERED."""
    from overlay_nodes import graph
    from overlay_nodes.io import bagio
    from overlay_nodes.registration import RegistrationState
    out = set()
    for _, msgtype, _, raw in bagio.iter_messages(run, [graph.STATUS.path]):
        msg = bagio.deserialize(raw, msgtype)
        if msg.state == RegistrationState.REGISTERED and msg.pose_valid:
            out.add(bagio.stamp_ns(msg.header.stamp))
    return out


def _recorded_jpegs(run):
    """{'overlay' | 'camera': {stamp ns: BGR image}} of a recorded run."""
    from overlay_nodes import graph
    from overlay_nodes.io import bagio
    topics = {graph.OVERLAY_COMPRESSED.path: 'overlay', graph.COMPRESSED.path: 'camera'}
    out = {'overlay': {}, 'camera': {}}
    for topic, msgtype, _, raw in bagio.iter_messages(run, list(topics)):
        msg = bagio.deserialize(raw, msgtype)
        out[topics[topic]][bagio.stamp_ns(msg.header.stamp)] = cv2.imdecode(
            np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
    return out


def test_console_shows_a_stereo_scopes_two_eyes_side_by_side(tmp_path, browser, free_port,
                                                             wait_for):
    """``overlay-console --stereo NS`` beside ``overlay-launch --stereo NS``: both eyes'
    overlays arrive, side by side, and differ (the second eye is drawn from its own
    viewpoint); the second eye's fps is shown."""
    from overlay_nodes.synthetic.surgery import RIGHT_EYE_NS, SurgerySpec, make_surgery
    spec = SurgerySpec(width=640, height=360, seconds=2.0, fps=30.0, seed=2,
                       instrument=False, stereo_baseline_mm=5.0)
    bag, case = make_surgery(tmp_path / 'surgery', spec)
    driver = browser
    with _console_beside_replay(tmp_path, free_port, wait_for, ['--stereo', RIGHT_EYE_NS], [
            '--bag', str(bag), '--case', str(case), '--stereo', RIGHT_EYE_NS]) as url:
        driver.get(url)

        def both():
            return all(int(driver.find_element('id', v).get_attribute('data-index') or 0) >= 3
                       for v in ('view', 'view_right'))
        wait_for(both, 90, 'both eyes shown')
        left, right = (driver.find_element('id', v) for v in ('view', 'view_right'))
        # Both boxes in one call: the page may change between two.
        a, b = driver.execute_script(
            'return [arguments[0], arguments[1]].map(e => e.getBoundingClientRect())'
            '.map(r => [r.left, r.top, r.width]);', left, right)
        assert a[1] == b[1] and b[0] >= a[0] + a[2], (a, b)                # side by side
        shots = [cv2.imdecode(np.frombuffer(v.screenshot_as_png, np.uint8), 1)
                 for v in (left, right)]
        assert shots[0].shape == shots[1].shape and all(s.std() > 5 for s in shots)
        assert np.abs(shots[0].astype(int) - shots[1].astype(int)).mean() > 2
        wait_for(lambda: driver.find_element('id', 'fps_right').text not in ('', '-'), 30,
                 "the second eye's fps")


@contextlib.contextmanager
def _console_beside_replay(tmp_path, port, wait_for, console_args, launch_args):
    """``overlay-console CONSOLE_ARGS`` serving on ``port``, then ``overlay-launch
    LAUNCH_ARGS`` at half speed; yields the page's URL while the replay runs, then waits
    for the replay to end (exit 0) and stops the console (exit 0 or SIGTERM's)."""
    url = f'http://127.0.0.1:{port}/'
    log = open(tmp_path / 'console.log', 'w')
    console = subprocess.Popen([sys.executable, '-m', 'overlay_nodes.nodes.console',
                                *console_args, '--port', str(port)], stdout=log,
                               stderr=subprocess.STDOUT)
    replay = None
    try:
        wait_for(lambda: _status(url), 30, 'the console to serve')
        replay = subprocess.Popen([sys.executable, '-m', 'overlay_nodes.launcher.cli',
                                   *launch_args, '--rate', '0.5',
                                   '--log-dir', str(tmp_path / 'logs')],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        yield url
        _, err = replay.communicate(timeout=120)
        assert replay.returncode == 0, err
    finally:
        if replay is not None and replay.poll() is None:
            replay.kill()
        console.terminate()
        console.wait(timeout=20)
        log.close()
    assert console.returncode in (0, -15)
