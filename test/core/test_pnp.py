"""PnP on synthetic correspondences: accuracy, outliers, and the planar ambiguity."""
import cv2
import numpy as np
import pytest

from overlay_nodes.errors import RegistrationError
from overlay_nodes.geometry import (CameraModel, make_pose, pose_from_rvec_tvec, pose_spread_m,
                                    project_points, rotation_angle_deg, transform_points)
from overlay_nodes.registration import PnPRegistrar, RegistrationState, solve_pnp

CAM = CameraModel(np.array([[1050.0, 0, 639.5], [0, 1050.0, 359.5], [0, 0, 1]]), np.zeros(5),
                  1280, 720)


def _cue(n=8, radius=0.012, bulge=0.0, seed=0):
    rng = np.random.default_rng(seed)
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = radius * rng.uniform(0.7, 1.2, n)
    xy = np.column_stack([r * np.cos(a), r * np.sin(a)])
    z = bulge * (xy ** 2).sum(1) / radius ** 2        # a curved organ surface
    return np.column_stack([xy, z])


def test_recovers_pose_with_noise_and_outliers():
    rng = np.random.default_rng(3)
    pts = _cue(10, bulge=0.004)
    T = pose_from_rvec_tvec([0.3, -0.2, 0.1], [0.005, -0.003, 0.095])
    uv, _ = project_points(CAM, T, pts)
    uv += rng.normal(0, 0.3, uv.shape)
    uv[[2, 7]] += [[40, -25], [-30, 35]]             # two gross outliers
    res = solve_pnp(pts, uv, CAM)
    assert sorted(set(range(10)) - set(res.inliers.tolist())) == [2, 7]
    assert rotation_angle_deg(res.T_cam_model[:3, :3], T[:3, :3]) < 1.0
    assert np.linalg.norm(res.T_cam_model[:3, 3] - T[:3, 3]) < 1.5e-3
    assert res.rms_px < 0.6


def test_too_few_points_is_an_error():
    pts = _cue(3)
    uv, _ = project_points(CAM, pose_from_rvec_tvec([0, 0, 0], [0, 0, 0.1]), pts)
    with pytest.raises(RegistrationError, match='PnP needs 4'):
        solve_pnp(pts, uv, CAM)
    with pytest.raises(RegistrationError, match='usable'):
        solve_pnp(_cue(5), np.full((5, 2), np.nan), CAM)


def _sequence(n=60):
    """A planar cue seen nearly face-on from a slowly tilting camera (weak perspective)."""
    for i in range(n):
        tilt = np.radians(8) * np.sin(i / 7)
        yield pose_from_rvec_tvec([tilt, 0.5 * tilt, 0.02], [0.002, 0.001, 0.11])


def test_planar_ambiguity_does_not_flip():
    """The lowest-error IPPE solution flips between the two planar poses under noise;
    keeping both and choosing by continuity stays on the true one."""
    rng = np.random.default_rng(7)
    pts = _cue(8, radius=0.012)
    registrar = PnPRegistrar(pts, next(_sequence()))
    flips_lowest, errors = 0, []
    for T in _sequence():
        uv, _ = project_points(CAM, T, pts)
        uv += rng.normal(0, 0.4, uv.shape)
        _, rvecs, tvecs, _ = cv2.solvePnPGeneric(pts, uv, CAM.K, CAM.dist,
                                                 flags=cv2.SOLVEPNP_IPPE)
        lowest = pose_from_rvec_tvec(rvecs[0], tvecs[0])
        flips_lowest += rotation_angle_deg(lowest[:3, :3], T[:3, :3]) > 5
        r = registrar.register(uv, np.ones(len(pts), bool), CAM)
        errors.append(rotation_angle_deg(r.T_cam_model[:3, :3], T[:3, :3]))
    assert flips_lowest >= 3, 'the test sequence must be ambiguous to mean anything'
    assert max(errors) < 4.0


def test_three_points_refine_the_previous_pose():
    """With fewer than four visible points, the previous pose is refined on three."""
    pts = _cue(8, bulge=0.004)
    T_prev = pose_from_rvec_tvec([0.2, -0.1, 0.05], [0.004, -0.002, 0.1])
    T = pose_from_rvec_tvec([0.21, -0.1, 0.05], [0.0045, -0.002, 0.1])
    uv, _ = project_points(CAM, T, pts)
    res = solve_pnp(pts[:3], uv[:3], CAM, previous=T_prev)
    assert np.linalg.norm(res.T_cam_model[:3, 3] - T[:3, 3]) < 1e-3
    assert res.rms_px < 0.05 and len(res.inliers) == 3
    with pytest.raises(RegistrationError, match='PnP needs 4'):
        solve_pnp(pts[:3], uv[:3], CAM)                      # no prior: refused


def test_a_long_loss_of_tracking_does_not_degrade_the_frames_after():
    """Fifty frames without usable points (instrument over the cue) are LOST; the next
    frame with points is registered as accurately as if nothing had happened."""
    pts = _cue(8, bulge=0.003)
    T0 = pose_from_rvec_tvec([0.2, -0.1, 0.05], [0.004, -0.002, 0.1])
    registrar = PnPRegistrar(pts, T0)
    for _ in range(50):
        lost = registrar.register(np.full((8, 2), np.nan), np.zeros(8, bool), CAM)
        assert lost.state == RegistrationState.LOST and lost.T_cam_model is None
    T = pose_from_rvec_tvec([0.25, -0.05, 0.08], [0.006, -0.001, 0.098])   # it moved
    uv, _ = project_points(CAM, T, pts)
    back = registrar.register(uv, np.ones(8, bool), CAM)
    assert back.state == RegistrationState.REGISTERED
    assert rotation_angle_deg(back.T_cam_model[:3, :3], T[:3, :3]) < 0.05
    assert np.linalg.norm(back.T_cam_model[:3, 3] - T[:3, 3]) < 1e-5


def test_three_points_are_refined_only_from_a_recent_pose():
    """After frames without a pose the camera has moved on: three points refined from
    the last pose converge near it, not to where the camera is, and frame after frame
    the same way (so a jump would be confirmed). They are refused then; a frame or two
    after a shown pose they are refined as before."""
    pts = _cue(8, bulge=0.004)
    T0 = pose_from_rvec_tvec([0.2, -0.1, 0.05], [0.004, -0.002, 0.1])
    T = pose_from_rvec_tvec([0.21, -0.1, 0.05], [0.0045, -0.002, 0.1])
    three = np.zeros(8, bool)
    three[:3] = True
    for gap, shown in ((2, True), (10, False)):
        registrar = PnPRegistrar(pts, T0)
        uv0, _ = project_points(CAM, T0, pts)
        assert registrar.register(uv0, np.ones(8, bool), CAM).T_cam_model is not None
        for _ in range(gap):
            registrar.register(np.full((8, 2), np.nan), np.zeros(8, bool), CAM)
        uv, _ = project_points(CAM, T, pts)
        res = registrar.register(uv, three, CAM)
        assert (res.T_cam_model is not None) == shown, (gap, res.message)
        if not shown:
            assert res.state == RegistrationState.LOST and 'PnP needs' in res.message


def test_a_jump_or_a_close_planar_call_lowers_the_confidence():
    """A pose that moved 2 cm in one frame is DEGRADED and says so; when the two planar
    solutions fit almost equally (continuity chose), the confidence is halved."""
    pts = _cue(8, bulge=0.003)
    T0 = pose_from_rvec_tvec([0.2, -0.1, 0.05], [0.004, -0.002, 0.1])
    registrar = PnPRegistrar(pts, T0)
    uv, _ = project_points(CAM, T0, pts)
    steady = registrar.register(uv, np.ones(8, bool), CAM)
    assert steady.state == RegistrationState.REGISTERED and steady.confidence > 0.9
    T1 = pose_from_rvec_tvec([0.2, -0.1, 0.05], [0.024, -0.002, 0.1])     # 2 cm sideways
    uv, _ = project_points(CAM, T1, pts)
    jumped = registrar.register(uv, np.ones(8, bool), CAM)
    assert jumped.state == RegistrationState.DEGRADED and 'jumped 20.0 mm' in jumped.message
    assert jumped.confidence <= 0.5 * steady.confidence + 1e-6
    again = registrar.register(uv, np.ones(8, bool), CAM)                 # it stays there
    assert again.state == RegistrationState.REGISTERED

    rng = np.random.default_rng(7)
    flat = _cue(8, radius=0.008)                      # small, flat and noisy: a close call
    registrar = PnPRegistrar(flat, next(_sequence()))
    close = [r for r in (registrar.register(project_points(CAM, T, flat)[0]
                                            + rng.normal(0, 0.8, (8, 2)), np.ones(8, bool), CAM)
                         for T in _sequence())
             if r.num_solutions > 1 and r.solution_margin < 2.0]
    assert close and all(r.confidence <= 0.5 and 'planar solutions' in r.message
                         for r in close)


def test_a_far_off_pose_is_not_shown_until_a_second_frame_confirms_it():
    rng = np.random.default_rng(7)
    pts = rng.uniform(-0.01, 0.01, (8, 3))
    T0 = make_pose(np.eye(3), [0, 0, 0.08])
    camera = CameraModel(np.array([[900.0, 0, 639.5], [0, 900, 359.5], [0, 0, 1]]),
                         np.zeros(5), 1280, 720)
    reg = PnPRegistrar(pts, T0)

    def frame(T):
        uv = project_points(camera, T, pts)[0]
        return reg.register(uv, np.ones(len(pts), bool), camera)

    assert frame(T0).state == RegistrationState.REGISTERED
    far = make_pose(np.eye(3), [0.04, 0, 0.09])            # 41 mm away in one frame
    first = frame(far)
    assert first.state == RegistrationState.LOST and first.T_cam_model is None
    assert 'not shown' in first.message
    # The next frame agrees with it: the view really moved; shown, doubted.
    second = frame(far)
    assert second.state == RegistrationState.DEGRADED and 'confirmed' in second.message
    np.testing.assert_allclose(second.T_cam_model, far, atol=1e-6)
    # A lone outlier between good frames is dropped and the track goes on from before it.
    assert frame(far).state == RegistrationState.REGISTERED
    assert frame(T0).state == RegistrationState.LOST
    assert frame(far).state == RegistrationState.REGISTERED


def test_the_spread_of_a_pose_is_what_pixel_noise_does_to_it():
    """pose_spread_m against Monte Carlo: the same cue, its pixels off by 1 px, solved
    again and again; the RMS displacement of points 3 cm around it is the spread."""
    pts = _cue(8, radius=0.006, bulge=0.002)
    T = pose_from_rvec_tvec([0.3, -0.2, 0.1], [0.002, -0.001, 0.09])
    uv, _ = project_points(CAM, T, pts)
    probes = pts.mean(0) + 0.03 * np.vstack([np.eye(3), -np.eye(3)])
    rng = np.random.default_rng(2)
    moved = []
    for _ in range(300):
        rvec, tvec = cv2.Rodrigues(T[:3, :3])[0], T[:3, 3].copy()
        _, rvec, tvec = cv2.solvePnP(pts, uv + rng.normal(0, 1.0, uv.shape), CAM.K, CAM.dist,
                                     rvec, tvec, useExtrinsicGuess=True,
                                     flags=cv2.SOLVEPNP_ITERATIVE)
        T_noisy = pose_from_rvec_tvec(rvec, tvec)
        moved.append(np.sum((transform_points(T_noisy, probes)
                             - transform_points(T, probes)) ** 2, axis=1))
    monte_carlo = float(np.sqrt(np.mean(moved)))
    spread = pose_spread_m(CAM, T, pts)
    assert spread == pytest.approx(monte_carlo, rel=0.2)
    # Twice as wide pins it down better; points on a line do not pin it down at all.
    assert pose_spread_m(CAM, T, 2 * pts) < 0.6 * spread
    line = np.column_stack([np.linspace(-0.01, 0.01, 8), np.zeros(8), np.zeros(8)])
    assert pose_spread_m(CAM, T, line) > 100 * spread


def test_a_cue_that_does_not_pin_the_pose_down_is_doubted_or_joined_by_features():
    """A short open stroke fits many poses: alone it is doubted and says why; with
    surface features spread over the organ beside it, it is solved with them and shown."""
    stroke = np.column_stack([np.linspace(-0.003, 0.003, 5), 0.0008 * np.sin(
        np.linspace(0, 3, 5)), np.zeros(5)])
    T = pose_from_rvec_tvec([0.2, -0.1, 0.05], [0.004, -0.002, 0.1])
    uv, _ = project_points(CAM, T, stroke)
    alone = PnPRegistrar(stroke, T).register(uv, np.ones(5, bool), CAM)
    assert alone.state == RegistrationState.DEGRADED
    assert 'poorly constrained' in alone.message
    surface = np.random.default_rng(4).uniform(-0.015, 0.015, (60, 3)) * [1, 1, 0.3]
    feature_px, _ = project_points(CAM, T, surface)
    joined = PnPRegistrar(stroke, T).register(uv, np.ones(5, bool), CAM,
                                              (feature_px, surface))
    assert joined.state == RegistrationState.REGISTERED, joined.message
    assert joined.num_feature_inliers == 60
    np.testing.assert_allclose(joined.T_cam_model, T, atol=1e-6)


def test_a_cue_solved_with_features_that_disagree_with_it_is_doubted():
    """A stroke that does not pin the pose down is solved with the features; where the
    organ away from the cue has moved 2 mm from where the model puts it (a hand alignment
    that is off, tissue that moved), the cue and the features beside it outvote the rest,
    and the features alone give another pose: the joint one is doubted and says why."""
    stroke = np.column_stack([np.linspace(-0.003, 0.003, 5), 0.0008 * np.sin(
        np.linspace(0, 3, 5)), np.zeros(5)])
    T = pose_from_rvec_tvec([0.2, -0.1, 0.05], [0.004, -0.002, 0.1])
    rng = np.random.default_rng(4)
    near = rng.uniform(-0.006, 0.006, (25, 3)) * [1, 1, 0.3]
    angle = rng.uniform(0, 2 * np.pi, 30)
    far = np.column_stack([0.018 * np.cos(angle), 0.018 * np.sin(angle), np.zeros(30)])
    moved = make_pose(np.eye(3), [0.002, 0.0, 0.0])        # the far tissue, in the model
    uv = project_points(CAM, T, stroke)[0]

    def register(far_pose):
        pixels = np.vstack([project_points(CAM, T, near)[0],
                            project_points(CAM, T @ far_pose, far)[0]])
        return PnPRegistrar(stroke, T).register(uv, np.ones(5, bool), CAM,
                                                (pixels, np.vstack([near, far])))

    agreeing, apart = register(np.eye(4)), register(moved)
    assert agreeing.state == RegistrationState.REGISTERED, agreeing.message
    assert apart.state == RegistrationState.DEGRADED, apart.message
    assert 'the cue and 55 surface features disagree' in apart.message
    assert apart.num_inliers == 5 and apart.num_feature_inliers == 25
    np.testing.assert_allclose(apart.T_cam_model, T, atol=1e-6)


def test_features_beside_a_seen_cue_join_it_and_their_offset_is_carried():
    """A small cue, well seen and tracked a pixel or so off, fits a pose that is off by
    about half a millimetre across the organ; with surface features beside it the two
    are solved together (``seen_cue_weight``), nearer the truth. Their difference from the
    cue's own pose is carried onto the next frames of the cue alone, ``carry_frames`` of
    them. Off (the default), the features beside a seen cue are not used."""
    from overlay_nodes.registration.pnp import PnPSettings
    cue = _cue(6, radius=0.005, bulge=0.001)
    T = pose_from_rvec_tvec([0.3, -0.2, 0.05], [0.003, -0.002, 0.09])
    surface = np.random.default_rng(4).uniform(-0.02, 0.02, (80, 3)) * [1, 1, 0.3]
    rng = np.random.default_rng(1)
    uv = project_points(CAM, T, cue)[0] + rng.normal(0, 0.7, (6, 2))
    feature_px = project_points(CAM, T, surface)[0] + rng.normal(0, 0.7, (80, 2))

    def off_mm(result):      # across the organ
        moved = transform_points(result.T_cam_model, surface) - transform_points(T, surface)
        return 1e3 * float(np.sqrt(np.mean(np.sum(moved ** 2, axis=1))))

    seen = np.ones(6, bool)
    alone = PnPRegistrar(cue, T).register(uv, seen, CAM)
    registrar = PnPRegistrar(cue, T, settings=PnPSettings(seen_cue_weight=10, carry_frames=2))
    joined = registrar.register(uv, seen, CAM, (feature_px, surface))
    assert alone.state == joined.state == RegistrationState.REGISTERED
    assert off_mm(alone) > 0.3 and off_mm(joined) < 0.2 * off_mm(alone)
    ignored = PnPRegistrar(cue, T).register(uv, seen, CAM, (feature_px, surface))
    assert ignored.num_feature_inliers == 0
    np.testing.assert_allclose(ignored.T_cam_model, alone.T_cam_model, atol=1e-9)
    assert joined.num_feature_inliers == 80 and joined.num_inliers == 6
    carried = [registrar.register(uv, seen, CAM) for _ in range(3)]
    np.testing.assert_allclose(carried[1].T_cam_model, joined.T_cam_model, atol=1e-9)
    np.testing.assert_allclose(carried[2].T_cam_model, alone.T_cam_model, atol=1e-9)


@pytest.mark.parametrize('dist', [np.zeros(5), np.array([-0.35, 0.15, 0.0, 0.0, 0.0])],
                         ids=['pinhole', 'lens'])
def test_a_features_pose_is_registered_where_the_seen_part_of_the_cue_confirms_it(dist):
    """With less than half the cue seen, the surface features give the pose; it is shown
    REGISTERED when two or more of the cue's points are seen, each within ``confirm_cue_mm``
    (1.5 mm, sideways at its depth) of where it puts them, and doubted ("cue hidden") with
    one, or with one of them further off. Off the image's centre, behind a lens too."""
    camera = CameraModel(CAM.K, dist, CAM.width, CAM.height)
    cue = _cue(8, radius=0.01, bulge=0.001)
    T = pose_from_rvec_tvec([0.25, -0.15, 0.05], [0.035, 0.02, 0.1])
    surface = np.random.default_rng(4).uniform(-0.02, 0.02, (60, 3)) * [1, 1, 0.3]
    feature_px = project_points(camera, T, surface)[0]
    two = np.zeros(8, bool)
    two[[0, 3]] = True

    def register(seen, shifted_mm=0.0):
        moved = transform_points(T, cue)
        moved[np.flatnonzero(seen)[0], 0] += shifted_mm * 1e-3     # sideways, in the camera
        points = project_points(camera, np.eye(4), moved)[0]
        return PnPRegistrar(cue, T).register(points, seen, camera, (feature_px, surface))

    confirmed = register(two)
    assert confirmed.state == RegistrationState.REGISTERED, confirmed.message
    assert '2 cue points seen where the pose of 60 surface features puts them' in \
        confirmed.message
    assert confirmed.num_feature_inliers == 60
    np.testing.assert_allclose(confirmed.T_cam_model, T, atol=1e-6)
    assert register(two, shifted_mm=1.4).state == RegistrationState.REGISTERED
    for result in (register(two, shifted_mm=1.6), register(np.eye(8, dtype=bool)[0])):
        assert result.state == RegistrationState.DEGRADED, result.message
        assert 'cue hidden: pose from 60 surface features' in result.message
        np.testing.assert_allclose(result.T_cam_model, T, atol=1e-6)
