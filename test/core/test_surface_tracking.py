"""Tracking that uses the model: surface features carry the pose while the whole cue is
hidden, the cue is found again when it reappears, and the organ is found again after a
cut in the video. The tracking and registration cores run on a rendered surgery."""
from pathlib import Path

import numpy as np
import pytest

from overlay_nodes.case import cast_cue_points, load_case
from overlay_nodes.evaluation.load import read_stream
from overlay_nodes.evaluation.metrics import target_points, tre_mm
from overlay_nodes.evaluation.replay import open_replay
from overlay_nodes.geometry import CameraModel, pose_from_msg, project_points
from overlay_nodes.imaging import frame_to_gray
from overlay_nodes.io import bagio
from overlay_nodes.registration import PnPRegistrar, RegistrationState
from overlay_nodes.registration.pnp import PnPSettings
from overlay_nodes.registration.session import RegistrationSession
from overlay_nodes.settings import RegistrationSettings, SilhouetteSettings
from overlay_nodes.tracking.session import TrackingSession, TrackingState
from overlay_nodes.tracking.surface import SurfaceSettings, SurfaceTracker, predict_pose
from overlay_nodes.tracking.tracker import TrackerSettings
from overlay_nodes.tracking.views import ModelSurface

COVER_S = (1.0, 2.0)
CUT = (75, 83)          # frames left out: a cut in the video


@pytest.fixture(scope='module')
def covered_surgery(tmp_path_factory):
    from overlay_nodes.synthetic.surgery import SurgerySpec, make_surgery
    # At this size the cue pins its pose down and places the features until it is
    # covered (docs/design.md, "drift through a long hide").
    spec = SurgerySpec(width=640, height=360, seconds=3.2, fps=30.0, seed=5,
                       instrument=False, motion=1.4, cover_cue_s=COVER_S, drop_frames=CUT)
    bag, case = make_surgery(tmp_path_factory.mktemp('covered'), spec)
    return bag, case


def _replay(bag, case_path, surface: SurfaceSettings,
            tracking: TrackerSettings = TrackerSettings(), method: str = 'pnp',
            registrars: list | None = None, pnp: PnPSettings = PnPSettings(),
            every: int = 1):
    """Per frame (every ``every``-th only, as by a tracker behind its stream): (seconds,
    tracking state, visible cue points, TRE mm or None, registration result); the
    registrar used is appended to ``registrars``."""
    replay = open_replay(bag, case_path, surface=surface, tracking=tracking, method=method,
                         pnp=pnp)
    if registrars is not None:
        registrars.append(replay.registrar)
    targets = target_points(replay.case.targets[0].mesh, 300)
    out = []
    for stamp, o, r in replay.run(every):
        tre = None if r.T_cam_model is None else tre_mm(r.T_cam_model, replay.truth[stamp],
                                                        targets)
        out.append(((stamp - replay.stamps[0]) / 1e9, o.state, int(o.result.visible.sum()),
                    tre, r))
    return out


def _doubted_or_confirmed(row, because: str = '') -> bool:
    """A frame posed while the cue is hidden: DEGRADED (saying ``because``), or REGISTERED
    with at least ``confirm_cue_points`` cue points seen where the features' pose puts
    them (the cue's few points found again, as a frame's rounding may have it)."""
    _, _, seen, _, result = row
    if result.state == RegistrationState.REGISTERED:
        return seen >= PnPSettings().confirm_cue_points and \
            'cue points seen where the pose' in result.message
    return result.state == RegistrationState.DEGRADED and because in result.message


def test_the_surface_carries_the_pose_while_the_cue_is_hidden(covered_surgery):
    rows = _replay(*covered_surgery, SurfaceSettings(features=160))
    hidden = [r for r in rows if COVER_S[0] + 0.1 <= r[0] < COVER_S[1]]
    assert hidden and max(r[2] for r in hidden) < 4          # the cue is really gone
    posed = [r for r in hidden if r[3] is not None]
    assert len(posed) >= 0.95 * len(hidden)
    assert np.median([r[3] for r in posed]) < 1.0 and max(r[3] for r in posed) < 3.0
    assert all(r[1] == TrackingState.TRACKING for r in hidden)
    # A pose from the features alone is shown doubted, and says why, unless the seen part
    # of the cue confirms it.
    assert all(_doubted_or_confirmed(r, 'cue hidden') for r in posed), \
        [(r[2], r[4].message) for r in posed]
    # The cue is back, REGISTERED, within three frames of the occluder leaving.
    after = [r for r in rows if r[0] >= COVER_S[1]]
    assert any(r[2] >= 6 and r[4].state == RegistrationState.REGISTERED
               for r in after[:3]), [(r[2], r[4].state) for r in after[:5]]
    # Every frame after the cut has a pose, and it is right.
    cut = [r for r in rows if r[0] > (CUT[0] - 0.5) / 30.0]
    assert all(r[3] is not None and r[3] < 3.0 for r in cut), [r[3] for r in cut[:5]]



def test_features_tracked_beside_a_well_tracked_cue_are_registered_with_it(covered_surgery):
    """``beside_every`` and ``seen_cue_weight``: where the cue leads (tracked well, before
    the cover; by default its pose places the features and the registration sees none),
    the features are tracked on every second frame too and solved with it; the frames
    between show the cue's pose moved by their carried difference."""
    runs = {every: [r for r in _replay(*covered_surgery, SurfaceSettings(
        features=160, beside_every=every), pnp=PnPSettings(seen_cue_weight=10 if every else 0))
        if r[0] < COVER_S[0] - 0.1] for every in (0, 2)}
    lead = [i for i, r in enumerate(runs[0]) if r[4].num_feature_inliers == 0][1:]
    assert len(lead) >= 10
    joined = [runs[2][i][4].num_feature_inliers for i in lead]
    beside = [n > 0 for n in joined]
    assert all(a != b for a, b in zip(beside, beside[1:])), joined    # every second frame
    assert min(n for n in joined if n) >= 20, joined
    for every, rows in runs.items():
        assert all(rows[i][4].state == RegistrationState.REGISTERED for i in lead), every
        assert np.median([rows[i][3] for i in lead]) < 1.0, every
    # Carried: the frames between differ from the cue's own pose.
    moved = [tre_mm(runs[0][i][4].T_cam_model, runs[2][i][4].T_cam_model, np.zeros((1, 3)))
             for i, f in zip(lead, beside) if not f]
    assert np.median(moved) > 0.01, moved

def test_the_asynchronous_refinement_keeps_pnps_accuracy_through_a_cover(covered_surgery):
    """``async_hybrid`` (its refinement waited for after each frame) against ``pnp``: the
    mask is drawn from the tracked points, so the refinement can add nothing they do not
    hold; it must not take away either, with the cue in view or hidden."""
    registrars = []
    runs = {m: _replay(*covered_surgery, SurfaceSettings(features=160), method=m,
                       registrars=registrars)
            for m in ('pnp', 'async_hybrid')}
    assert registrars[1].refined > 0       # it refined, and still kept PnP's accuracy

    def tre(rows, hidden: bool):
        return [r[3] for r in rows if r[3] is not None and
                (COVER_S[0] + 0.1 <= r[0] < COVER_S[1]) == hidden]

    for hidden in (False, True):
        pnp, hybrid = (tre(runs[m], hidden) for m in ('pnp', 'async_hybrid'))
        assert len(hybrid) >= len(pnp) - 1
        assert np.median(hybrid) <= 1.05 * np.median(pnp) + 0.01, (hidden, np.median(pnp))


def test_without_surface_features_the_hidden_cue_loses_the_pose(covered_surgery):
    """The same recording with the features off: what the features are for."""
    rows = _replay(*covered_surgery, SurfaceSettings(features=0))
    hidden = [r for r in rows if COVER_S[0] + 0.1 <= r[0] < COVER_S[1]]
    assert sum(r[3] is not None for r in hidden) < 0.2 * len(hidden)


def test_frames_twice_the_working_height_are_posed_as_at_the_working_height(
        covered_surgery):
    """The same surgery filmed at twice the pixels (its frames, camera and cue scaled up)
    is tracked at the working height of the original: the cue and the features leave the
    session in the large frames' pixels, the camera, the features' views and the cue's
    hints are mapped alike, and the registration at the large size poses the frames
    under the cover and after it as the original size is posed."""
    import cv2
    import dataclasses
    bag, case_path = covered_surgery

    def replay(scale: float):
        base = open_replay(bag, case_path)
        camera = base.camera.scaled(scale)
        case = dataclasses.replace(base.case, cues=[
            dataclasses.replace(c, points_px=(c.points_px + 0.5) * scale - 0.5)
            for c in base.case.cues])
        session = TrackingSession(case, TrackerSettings(work_height_px=360),
                                  keyframe_stamp_ns=base.stamps[0],
                                  surface=SurfaceSettings(features=160))
        session.set_camera(camera)
        registration = RegistrationSession(case, RegistrationSettings(), PnPSettings(),
                                           SilhouetteSettings())
        registration.set_camera(camera)
        scaled = dataclasses.replace(base, case=case, camera=camera, session=session,
                                     registration=registration)
        targets = target_points(case.targets[0].mesh, 300)
        rows = []
        for stamp, gray in scaled.frames():
            if scale != 1:
                gray = cv2.resize(gray, (camera.width, camera.height),
                                  interpolation=cv2.INTER_CUBIC)
            o = session.process(gray, stamp)
            session.settle()
            r = scaled.register(stamp, o)
            tre = None if r.T_cam_model is None else tre_mm(r.T_cam_model, base.truth[stamp],
                                                            targets)
            rows.append(((stamp - base.stamps[0]) / 1e9, int(o.result.visible.sum()), tre))
        return rows

    for rows in (replay(1.0), replay(2.0)):
        hidden = [r for r in rows if COVER_S[0] + 0.1 <= r[0] < COVER_S[1]]
        assert hidden and max(r[1] for r in hidden) < 4       # the cue is really gone
        posed = [r[2] for r in hidden if r[2] is not None]
        assert len(posed) >= 0.95 * len(hidden) and np.median(posed) < 1.0
        seen = [r[2] for r in rows if r[0] < COVER_S[0] or r[0] >= COVER_S[1] + 0.1]
        assert all(t is not None for t in seen) and np.median(seen) < 1.0, seen


def test_the_organ_is_found_again_beside_the_frames(covered_surgery):
    """After a black frame the flow has nothing to follow: the next frame is lost too,
    the organ is found again on it in the helper thread, and its pose is carried into the
    frame after. A re-detection that a newer pose (the cue's) has overtaken is not used."""
    bag, case_path = covered_surgery
    case = load_case(case_path)
    images, info, truth_msgs = read_stream(bag)
    camera = CameraModel.from_info(info)
    stamps = [bagio.stamp_ns(m.header.stamp) for m in images]
    grays = [frame_to_gray(m) for m in images]
    targets = target_points(case.targets[0].mesh, 300)
    later = len(images) - 2
    truth = pose_from_msg(truth_msgs[stamps[later + 1]].pose)

    def lost_after_a_black_frame(overtaken: bool):
        tracker = SurfaceTracker(ModelSurface.from_structures(case.structures), camera,
                                 SurfaceSettings(features=160))
        assert tracker.start(grays[0], stamps[0], case.keyframe_T_cam_model)
        assert tracker.track(np.zeros_like(grays[0]), stamps[1]).T_cam_model is None
        tracker.wait()                  # nothing is found on a black frame
        lost = tracker.track(grays[later], stamps[later])
        assert lost.T_cam_model is None and not lost.redetected
        if overtaken:
            tracker.follow(grays[later], stamps[later] + 1, truth)
        tracker.wait()
        return tracker.track(grays[later + 1], stamps[later + 1])

    found = lost_after_a_black_frame(overtaken=False)
    assert found.redetected and len(found.pixels) >= 30
    assert tre_mm(found.T_cam_model, truth, targets) < 2.0
    after = lost_after_a_black_frame(overtaken=True)
    assert after.T_cam_model is not None and not after.redetected


def test_few_descriptor_matches_count_once_the_bank_corners_agree(covered_surgery):
    """On smooth tissue a right re-detection often has few descriptor matches. Below
    ``redetect_inliers`` a candidate counts only when the bank's corners, matched from
    where it puts them, agree on the pose: with every candidate sent there the organ is
    found again at the right pose, with none accepted otherwise it is not, and a pose
    far off is not confirmed by the corners."""
    bag, case_path = covered_surgery
    case = load_case(case_path)
    images, info, truth_msgs = read_stream(bag)
    camera = CameraModel.from_info(info)
    stamps = [bagio.stamp_ns(m.header.stamp) for m in images]
    targets = target_points(case.targets[0].mesh, 300)
    later = len(images) - 2
    truth = pose_from_msg(truth_msgs[stamps[later]].pose)
    raw = frame_to_gray(images[later])

    def redetect(**settings):
        tracker = SurfaceTracker(ModelSurface.from_structures(case.structures), camera,
                                 SurfaceSettings(features=160, **settings))
        assert tracker.start(frame_to_gray(images[0]), stamps[0], case.keyframe_T_cam_model)
        return tracker, tracker._redetect(raw, tracker._prepare(raw), tuple(tracker.bank))

    tracker, found = redetect(redetect_inliers=10_000, redetect_verify_inliers=8)
    assert found is not None and tre_mm(found, truth, targets) < 2.0
    assert redetect(redetect_inliers=10_000, redetect_verify_inliers=10_000)[1] is None
    off = found.copy()
    off[:3, 3] += [0.012, 0.0, 0.0]
    assert tracker._bank_pose(tuple(tracker.bank), tracker._prepare(raw), raw, off) is None


def _started(covered_surgery, settings: SurfaceSettings = SurfaceSettings(features=160)):
    """``(case, images, camera, stamps, true poses, tracker)`` by frame: a surface
    tracker started on the recording's key frame at the case's pose."""
    bag, case_path = covered_surgery
    case = load_case(case_path)
    images, info, truth_msgs = read_stream(bag)
    camera = CameraModel.from_info(info)
    stamps = [bagio.stamp_ns(m.header.stamp) for m in images]
    truth = [pose_from_msg(truth_msgs[stamp].pose) for stamp in stamps]
    tracker = SurfaceTracker(ModelSurface.from_structures(case.structures), camera, settings)
    assert tracker.start(frame_to_gray(images[0]), stamps[0], case.keyframe_T_cam_model)
    return case, images, camera, stamps, truth, tracker


def test_a_view_joins_the_bank_at_the_pose_the_bank_gives_its_frame(covered_surgery):
    """A reference view's model points take the error of the pose they are cast with. A
    view offered at a pose 2 mm off (a cue fitted on breathing tissue) is cast at the pose
    that the bank's own features give its frame, so no later pose from it carries the
    2 mm; a frame the bank does not find (black) gives no view."""
    from overlay_nodes.geometry import invert_pose, pose_distance
    case, images, camera, stamps, truth, tracker = _started(covered_surgery)
    k = 20
    # The pose in the key frame's own frame (its hand alignment's error included).
    T_bank = truth[k] @ invert_pose(truth[0]) @ case.keyframe_T_cam_model
    T_off = T_bank.copy()
    T_off[:3, 3] += [0.0015, -0.0012, 0.0005]
    raw = frame_to_gray(images[k])
    view = tracker._view(tuple(tracker.bank), tracker._prepare(raw), raw, T_off)
    assert pose_distance(T_off, T_bank, radius=0.03) > 1.9e-3
    assert pose_distance(view.T_cam_model, T_bank, radius=0.03) < 0.5e-3
    black = np.zeros_like(raw)
    assert tracker._view(tuple(tracker.bank), black, black, T_off) is None


def test_constant_velocity_prediction():
    from overlay_nodes.geometry import make_pose
    import cv2
    R, _ = cv2.Rodrigues(np.array([0.0, 0.02, 0.0]))
    T0 = make_pose(np.eye(3), [0, 0, 0.1])
    T1 = make_pose(R, [0.001, 0, 0.1])
    step = T1 @ np.linalg.inv(T0)
    assert np.allclose(predict_pose([(0, T0), (10, T1)], 20), step @ T1)
    assert np.allclose(predict_pose([(0, T0), (10, T1)], 10), T1)     # no time, no motion
    assert np.allclose(predict_pose([(10, T1)], 30), T1)
    assert predict_pose([], 5) is None


def test_tracking_starts_from_a_key_frame_image_the_stream_never_shows(covered_surgery,
                                                                      tmp_path):
    """A key frame frozen from a live stream (``keyframe.image``): the stream starts 20
    frames later and the key frame never arrives; tracking starts from the image."""
    import shutil

    import cv2
    import yaml

    from overlay_nodes.imaging import frame_to_rgb
    bag, case_path = covered_surgery
    folder = Path(shutil.copytree(case_path.parent, tmp_path / 'case'))
    images, info, truth_msgs = read_stream(bag)
    cv2.imwrite(str(folder / 'keyframe.png'), cv2.cvtColor(frame_to_rgb(images[0]),
                                                            cv2.COLOR_RGB2BGR))
    doc = yaml.safe_load((folder / case_path.name).read_text())
    doc['keyframe']['image'] = 'keyframe.png'
    (folder / case_path.name).write_text(yaml.safe_dump(doc, sort_keys=False))
    case = load_case(folder / case_path.name)
    assert case.keyframe_image == folder / 'keyframe.png'
    camera = CameraModel.from_info(info)
    session = TrackingSession(case, TrackerSettings(), surface=SurfaceSettings(features=160))
    session.set_camera(camera)
    registrar = PnPRegistrar(np.concatenate(cast_cue_points(case, camera)),
                             case.keyframe_T_cam_model)
    targets = target_points(case.targets[0].mesh, 300)
    errors = []
    live = [m for m in images[20:] if not COVER_S[0] * 1e9 <=
            bagio.stamp_ns(m.header.stamp) - bagio.stamp_ns(images[0].header.stamp)
            < COVER_S[1] * 1e9 + 3e8]
    for msg in live:
        stamp = bagio.stamp_ns(msg.header.stamp)
        o = session.process(frame_to_gray(msg), stamp)
        session.settle()
        if o.result is None:
            continue
        features = None if o.surface is None else (o.surface.pixels, o.surface.points)
        r = registrar.register(o.result.points, o.result.visible, camera, features)
        if r.T_cam_model is not None:
            errors.append(tre_mm(r.T_cam_model, pose_from_msg(truth_msgs[stamp].pose),
                                 targets))
    assert len(errors) >= 0.9 * len(live), (len(errors), len(live))
    assert np.median(errors) < 1.0


def test_the_surroundings_are_triangulated_onto_the_tissue_around_the_organ(
        covered_surgery):
    """A view that joins the bank brings corners beside the model, triangulated against
    the view it was posed from: they must lie on the tissue bed the organ rests in (the
    generator's own surface, which the case does not hold), and be followed with the
    model's corners."""
    import trimesh
    from overlay_nodes.geometry import invert_pose
    from overlay_nodes.synthetic.anatomy import make_anatomy
    settings = SurfaceSettings(features=160)
    case, images, camera, stamps, truth, tracker = _started(covered_surgery, settings)
    k = 20
    T_bank = truth[k] @ invert_pose(truth[0]) @ case.keyframe_T_cam_model
    raw = frame_to_gray(images[k])
    view = tracker._view(tuple(tracker.bank), tracker._prepare(raw), raw, T_bank)
    around = view.surroundings
    assert around is not None and around.beside_model
    assert settings.min_inliers <= len(around.corners) <= settings.surroundings
    # In the true model frame (the key frame's hand alignment undone).
    points = (invert_pose(truth[0]) @ case.keyframe_T_cam_model @ np.column_stack(
        [around.corner_points, np.ones(len(around.corner_points))]).T).T[:, :3]
    bed = make_anatomy(5).bed
    _, distance, _ = trimesh.proximity.closest_point(bed, points)
    assert np.median(distance) < 2e-3 and np.percentile(distance, 90) < 4e-3, distance
    # None of them on the model: they lie farther than its own corners.
    depth_model = np.median((T_bank @ np.column_stack(
        [view.corner_points, np.ones(len(view.corner_points))]).T)[2])
    assert np.median((T_bank @ np.column_stack(
        [around.corner_points, np.ones(len(around.corner_points))]).T)[2]) > depth_model
    tracker._join(view, T_bank)
    assert sum(o is around for o in tracker._owners) == len(around.corners)
    # Off: the view comes without them.
    alone = _started(covered_surgery, SurfaceSettings(features=160, surroundings=0))[-1]
    view = alone._view(tuple(alone.bank), alone._prepare(raw), raw, T_bank)
    assert view is not None and view.surroundings is None


@pytest.fixture(scope='module')
def half_hidden_organ(tmp_path_factory):
    """A tuning recording of the suite, shortened: a small organ far from the camera,
    whose occluder hides the cue and half of what is seen of the organ, on breathing
    tissue, with the key frame off by a millimetre and a degree."""
    import dataclasses
    from overlay_nodes.evaluation.suite import suite_spec
    from overlay_nodes.synthetic.surgery import make_surgery
    spec = dataclasses.replace(suite_spec(4), seconds=3.0, cover_cue_s=HALF_COVER_S,
                               drop_frames=(), haze=(), pan=())
    return make_surgery(tmp_path_factory.mktemp('half_hidden'), spec)


HALF_COVER_S = (1.2, 2.4)


def test_the_surroundings_carry_the_pose_where_the_organ_is_half_hidden(half_hidden_organ):
    """Too few features are left on the model beside the occluder to hold the pose; the
    tissue around the organ, triangulated at the bank's views, holds it through the
    cover, doubted (the cue is hidden) and never far off. Without it the pose is lost
    for most of the cover."""
    runs = {n: _replay(*half_hidden_organ, SurfaceSettings(surroundings=n)) for n in (60, 0)}
    hidden = {n: [r for r in rows if HALF_COVER_S[0] + 0.1 <= r[0] < HALF_COVER_S[1]]
              for n, rows in runs.items()}
    assert max(r[2] for r in hidden[60]) < 3                  # the cue is really gone
    posed = [r[3] for r in hidden[60] if r[3] is not None]
    assert len(posed) >= 0.95 * len(hidden[60]), len(posed)
    assert np.median(posed) < 5.0 and max(posed) < 10.0, posed
    assert all(_doubted_or_confirmed(r) for r in hidden[60]), \
        [(r[2], r[4].state.name, r[4].message) for r in hidden[60]]
    assert not [r[3] for r in runs[60] if r[4].state == RegistrationState.REGISTERED
                and r[3] > 5.0]
    assert sum(r[3] is not None for r in hidden[0]) < len(hidden[0]) / 3


@pytest.fixture(scope='module')
def covered_before_turning(tmp_path_factory):
    """A tuning recording of the suite, shortened: a loop of 5 on low-contrast tissue, the
    camera pulling back and turning slowly, and an occluder over the cue and most of the
    organ before the camera has turned as far as a view needs to join the bank."""
    import dataclasses
    from overlay_nodes.evaluation.suite import suite_spec
    from overlay_nodes.synthetic.surgery import make_surgery
    spec = dataclasses.replace(suite_spec(16), seconds=3.4, cover_cue_s=EARLY_COVER_S,
                               drop_frames=(), haze=(), pan=())
    return make_surgery(tmp_path_factory.mktemp('early_cover'), spec)


EARLY_COVER_S = (1.6, 3.4)


def test_the_key_frame_gets_surroundings_before_the_camera_turns_far(
        covered_before_turning):
    """The key frame has no surroundings of its own: a view's are triangulated against the
    view it was posed from. They are triangulated for it against the first frame turned
    ``surroundings_turn_deg`` from it, before the occluder comes, and the tissue around
    the organ holds the pose through the cover; at the bank's own turn (no view has joined
    by then) the pose is lost under the cover."""
    runs = {name: _replay(*covered_before_turning, SurfaceSettings(surroundings_turn_deg=turn))
            for name, turn in (('early', SurfaceSettings.surroundings_turn_deg),
                               ('late', SurfaceSettings.bank_turn_deg))}
    hidden = {name: [r for r in rows if EARLY_COVER_S[0] + 0.1 <= r[0]]
              for name, rows in runs.items()}
    assert max(r[2] for r in hidden['early']) < 3             # the cue is really gone
    posed = [r[3] for r in hidden['early'] if r[3] is not None]
    assert len(posed) >= 0.95 * len(hidden['early']), len(posed)
    assert np.median(posed) < 5.0 and max(posed) < 10.0, posed
    assert all(_doubted_or_confirmed(r) for r in hidden['early'])
    assert sum(r[3] is not None for r in hidden['late']) < len(hidden['late']) / 2


def test_a_pose_the_surroundings_carry_is_moved_onto_the_banks(covered_surgery):
    """The surroundings drift with the tissue around the organ, and a pose they carry is
    never lost, so never found again: a re-detection checks it beside the frames. Where
    the bank's pose of the checked frame differs, the last pose moves by the difference
    and the features are placed again by it; a check that agrees changes nothing."""
    from overlay_nodes.geometry import invert_pose, pose_distance
    case, images, camera, stamps, truth, tracker = _started(covered_surgery)
    k = 12
    T_bank = [truth[i] @ invert_pose(truth[0]) @ case.keyframe_T_cam_model for i in (k, k + 1)]
    drift = np.eye(4)
    drift[:3, 3] = [0.002, -0.001, 0.0]             # 2.2 mm, in the model frame
    checked, last = T_bank[0] @ drift, T_bank[1] @ drift
    tracker.poses = [(stamps[k], checked), (stamps[k + 1], last)]
    assert tracker._take_check(checked, T_bank[0])
    (stamp, moved), = tracker.poses
    assert stamp == stamps[k + 1] and pose_distance(moved, T_bank[1], radius=0.03) < 1e-6
    assert tracker._placed and len(tracker._points) > 0
    uv, _ = project_points(camera, moved, tracker._points)
    assert np.allclose(uv, tracker._pixels)
    slightly = T_bank[0].copy()
    slightly[:3, 3] += [0.0003, 0.0, 0.0]
    tracker.poses = [(stamps[k + 1], T_bank[1])]
    assert not tracker._take_check(slightly, T_bank[0])
    assert tracker.poses[0][1] is T_bank[1]


def test_a_tracker_that_skips_frames_starts_the_cue_where_the_poses_motion_takes_it(
        monkeypatch):
    # As by a tracker far behind its stream: between two processed frames the cue moves
    # beyond where Lucas-Kanade converges from its last positions, and a point lost costs
    # the frame a search and the surface features.
    bundled = Path(__file__).resolve().parents[2] / 'bags' / 'default'
    bag, case_path = bundled / 'bag', bundled / 'case' / 'case.yaml'
    n = sum(len(cue.points_px) for cue in load_case(case_path).cues)
    with_motion = _replay(bag, case_path, SurfaceSettings(), every=8)
    # The control: Lucas-Kanade from the last positions.
    monkeypatch.setattr(TrackingSession, '_motion', lambda self, stamp_ns: None)
    without = _replay(bag, case_path, SurfaceSettings(), every=8)
    runs = (with_motion, without)
    seen = [sum(visible == n for _, _, visible, _, _ in run) for run in runs]
    registered = [sum(r.state == RegistrationState.REGISTERED for *_, r in run)
                  for run in runs]
    assert len(with_motion) == 38
    assert registered[0] >= 32 and registered[0] >= registered[1] + 5, registered
    assert seen[0] >= seen[1] + 5, seen


@pytest.fixture(scope='module')
def turned_under_cover(tmp_path_factory):
    """A recording of the tuning split: a loop of 14 points hidden for 1.5 s while the
    camera turns round a curved organ, on breathing tissue."""
    from overlay_nodes.evaluation.suite import SPLITS, suite_spec
    from overlay_nodes.synthetic.surgery import make_surgery
    assert 17 in SPLITS['A']
    spec = suite_spec(17)
    return make_surgery(tmp_path_factory.mktemp('turned'), spec), spec.cover_cue_s


def _back(rows, cover_end_s: float) -> int:
    """Frames from the cover's end to the first REGISTERED pose within 5 mm."""
    after = [r for r in rows if r[0] >= cover_end_s]
    return next((k for k, (_, _, _, tre, r) in enumerate(after)
                 if r.state == RegistrationState.REGISTERED and tre is not None and tre <= 5),
                len(after))


def test_the_cue_is_found_again_through_its_tangent_planes(turned_under_cover, monkeypatch):
    """When the cover leaves, the view has turned: the key frame warped by one homography
    of the whole cue no longer looks like the organ around most of its points, and fewer
    than half are found again while the features' pose is right (the pose is doubted).
    Each point warped through the model's tangent plane at it is found again: the cue
    leads within 3 frames of the cover's end (the control, one homography only: more than
    twice as long: 10 frames or more on the machines it was written on, 9 on another CPU
    with the same packages), and the pose stays accurate."""
    (bag, case_path), cover = turned_under_cover
    rows = _replay(bag, case_path, SurfaceSettings())
    # The control: the cue's one homography only.
    monkeypatch.setattr(TrackingSession, '_local_warps', lambda self, T: None)
    control = _replay(bag, case_path, SurfaceSettings())
    backs = [_back(run, cover[1]) for run in (rows, control)]
    assert backs[0] <= 3 and backs[1] > 2 * 3, backs
    posed = [r[3] for r in rows if r[3] is not None]
    assert len(posed) >= 0.98 * len(rows) and np.median(posed) < 2.0
    assert not [r for r in rows if r[4].state == RegistrationState.REGISTERED and r[3] > 5]
