"""The soft silhouette renderer and the silhouette registrations, against ground truth."""
import cv2
import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from overlay_nodes.case import Cue, load_case
from overlay_nodes.errors import RegistrationError
from overlay_nodes.evaluation.metrics import target_points, tre_mm
from overlay_nodes.geometry import (CameraModel, invert_pose, make_pose, pose_distance,
                                    project_points, transform_points)
from overlay_nodes.render.raster import rasterize
from overlay_nodes.registration import PnPRegistrar, RegistrationState, SilhouetteRegistrar
from overlay_nodes.registration.async_hybrid import AsyncHybridRegistrar
from overlay_nodes.registration.pnp import PnPSettings
from overlay_nodes.registration.session import RegistrationSession
from overlay_nodes.settings import RegistrationSettings, SilhouetteSettings
from overlay_nodes.synthetic.surgery import camera_path
from overlay_nodes.registration.silhouette import (AdamSettings, SilhouetteProblem, fit_adam,
                                                   fit_lm)
from overlay_nodes.registration.single import FrameInput, register_frame
from overlay_nodes.registration.soft_render import (Grid, SoftSilhouetteRenderer,
                                                    grid_intrinsics, matrix_to_rotation_6d,
                                                    project, rotation_6d_to_matrix)
from overlay_nodes.synthetic.cases import SPLITS, _perturbed, make_scene

K = np.array([[1000.0, 0, 639.5], [0, 1000.0, 359.5], [0, 0, 1]])
CAMERA = CameraModel(K, np.zeros(5), 1280, 720)


def _pose(seed, depth=0.08):
    rng = np.random.default_rng(seed)
    return make_pose(Rotation.random(random_state=rng).as_matrix(),
                     np.r_[rng.uniform(-0.01, 0.01, 2), depth])


def test_gradients_match_finite_differences_in_float64():
    verts = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0.01, 0.012, 0.002]])
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    renderer = SoftSilhouetteRenderer(verts, faces, dtype=torch.float64)
    grid = Grid.around((600, 330, 760, 480), 14)
    Kg = torch.tensor(grid_intrinsics(K, grid), dtype=torch.float64)
    T = make_pose(Rotation.from_euler('xyz', [5, -8, 12], degrees=True).as_matrix(),
                  [-0.004, -0.004, 0.07])
    t = torch.tensor(T[:3, 3], dtype=torch.float64, requires_grad=True)
    r6 = matrix_to_rotation_6d(torch.tensor(T[:3, :3])).clone().requires_grad_(True)

    def render(t, r6):
        return renderer(rotation_6d_to_matrix(r6), t, Kg, grid.width, grid.height, 3.0)

    assert render(t, r6).sum() > 5       # the triangles are on the grid
    assert torch.autograd.gradcheck(render, (t, r6), eps=1e-7, atol=1e-5)


def test_projection_agrees_with_opencv_and_the_grid_maps_back():
    pts = np.random.default_rng(0).uniform(-0.02, 0.02, (50, 3))
    T = _pose(3)
    uv, _ = project(torch.tensor(pts), torch.tensor(T[:3, :3]), torch.tensor(T[:3, 3]),
                    torch.tensor(K))
    ref, _ = cv2.projectPoints(pts, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, None)
    np.testing.assert_allclose(uv.numpy(), ref.reshape(-1, 2), atol=1e-9)
    grid = Grid.around((500, 300, 700, 420), 64)
    g, _ = project(torch.tensor(pts), torch.tensor(T[:3, :3]), torch.tensor(T[:3, 3]),
                   torch.tensor(grid_intrinsics(K, grid)))
    np.testing.assert_allclose(grid.to_image(g.numpy()), ref.reshape(-1, 2), atol=1e-9)
    np.testing.assert_allclose(grid.from_image(ref.reshape(-1, 2)), g.numpy(), atol=1e-9)


def test_soft_render_covers_what_the_rasterizer_covers():
    scene = make_scene(np.random.default_rng(5))
    T = invert_pose(_look_from(scene, 0.07))
    hard = rasterize(CAMERA, transform_points(T, scene.cue.vertices), scene.cue.faces,
                     cull_backfaces=False).face_index[0] >= 0
    problem = SilhouetteProblem(scene.cue.vertices, scene.cue.faces, K, hard)
    grid = problem.grid(T, 128, 0.3)
    soft = problem.renderer(torch.tensor(T[:3, :3], dtype=torch.float32),
                            torch.tensor(T[:3, 3], dtype=torch.float32),
                            torch.tensor(grid_intrinsics(K, grid), dtype=torch.float32),
                            grid.width, grid.height, 0.3)
    target = problem.target(grid)
    assert abs(float(soft.sum()) / float(target.sum()) - 1) < 0.03
    # The plain SoftRas renderer shows the shared edges as seams: less coverage inside.
    seams = SoftSilhouetteRenderer(scene.cue.vertices, scene.cue.faces, seamless=False)
    plain = seams(torch.tensor(T[:3, :3], dtype=torch.float32),
                  torch.tensor(T[:3, 3], dtype=torch.float32),
                  torch.tensor(grid_intrinsics(K, grid), dtype=torch.float32),
                  grid.width, grid.height, 0.3)
    assert float(plain.sum()) < float(soft.sum()) - 10


def _remeshed(mesh, how):
    """The same surface, meshed otherwise: finer, with unshared vertices, or with the
    winding of some faces reversed."""
    if how == 'finer':
        return mesh.subdivide().subdivide()
    if how == 'unshared':
        v = mesh.vertices[mesh.faces].reshape(-1, 3)
        return trimesh.Trimesh(v, np.arange(len(v)).reshape(-1, 3), process=False)
    faces = mesh.faces.copy()
    faces[::3] = faces[::3, ::-1]
    return trimesh.Trimesh(mesh.vertices, faces, process=False)


@pytest.mark.parametrize('how', ['finer', 'unshared', 'reversed'])
def test_the_silhouette_does_not_depend_on_how_the_cue_is_meshed(how):
    scene = make_scene(np.random.default_rng(5))
    T = invert_pose(_look_from(scene, 0.07))
    problem = SilhouetteProblem(scene.cue.vertices, scene.cue.faces, K,
                                np.ones((720, 1280), bool))
    grid = problem.grid(T, 96, 0.3)
    other = SilhouetteProblem(*(lambda m: (m.vertices, m.faces))(_remeshed(scene.cue, how)),
                              K, np.ones((720, 1280), bool))
    for sigma in (2.0, 0.5):
        a, b = problem.render_at(T, grid, sigma), other.render_at(T, grid, sigma)
        assert float((a - b).abs().max()) < 0.02, sigma


def test_lm_recovers_the_pose_of_a_finely_meshed_cue_stored_without_shared_vertices():
    rng = np.random.default_rng(21)
    scene = make_scene(rng)
    while scene is None:
        scene = make_scene(rng)
    cue = _remeshed(_remeshed(scene.cue, 'finer'), 'unshared')
    T_world_cam = _look_from(scene, 0.08)
    T_true = invert_pose(T_world_cam)
    mask = rasterize(CAMERA, transform_points(T_true, cue.vertices), cue.faces,
                     cull_backfaces=False).face_index[0] >= 0
    T_init = _perturbed(T_world_cam, SPLITS['test'], rng)
    pts = target_points(scene.organ, 100, seed=21)
    fit = fit_lm(SilhouetteProblem(cue.vertices, cue.faces, K, mask), T_init)
    assert tre_mm(fit.T_cam_model, T_true, pts) < min(0.5, tre_mm(T_init, T_true, pts) / 5)


def _look_from(scene, distance):
    """T_world_cam looking at the cue along its mean normal."""
    n = scene.cue.face_normals.mean(0)
    n /= np.linalg.norm(n)
    centre = scene.cue.vertices.mean(0)
    eye = centre + n * distance
    z = -n
    x = np.cross([0.3, 1.0, 0.2], z)
    x /= np.linalg.norm(x)
    return make_pose(np.column_stack([x, np.cross(z, x), z]), eye)


@pytest.mark.parametrize('seed', [11, 12, 13])
def test_round_trip_recovers_the_pose(seed):
    rng = np.random.default_rng(seed)
    scene = make_scene(rng)
    while scene is None:
        scene = make_scene(rng)
    T_world_cam = _look_from(scene, rng.uniform(0.06, 0.09))
    T_true = invert_pose(T_world_cam)
    mask = rasterize(CAMERA, transform_points(T_true, scene.cue.vertices), scene.cue.faces,
                     cull_backfaces=False).face_index[0] >= 0
    T_init = _perturbed(T_world_cam, SPLITS['test'], rng)
    pts = target_points(scene.organ, 100, seed=seed)
    problem = SilhouetteProblem(scene.cue.vertices, scene.cue.faces, K, mask)
    start = tre_mm(T_init, T_true, pts)
    lm = fit_lm(problem, T_init)
    assert tre_mm(lm.T_cam_model, T_true, pts) < min(1.0, start / 3)
    assert lm.iou > 0.9
    # With the key points (exact here) the hybrid stays close to the exact PnP pose: the
    # sharp soft silhouette still differs from the box-filtered mask at the patch's many
    # corners, by a few tenths of a millimetre here (noisy key points: the benchmark).
    k3 = np.ascontiguousarray(scene.boundary[::3], dtype=np.float64)
    k2 = cv2.projectPoints(k3, cv2.Rodrigues(T_true[:3, :3])[0], T_true[:3, 3], K, None)[0]
    frame = FrameInput(CAMERA, scene.cue.vertices, scene.cue.faces, mask, k3,
                       k2.reshape(-1, 2), T_init)
    assert tre_mm(register_frame('hybrid', frame).T_cam_model, T_true, pts) < 1.0
    # The paper's Adam loop lowers its loss from the start pose (its accuracy is measured
    # by the benchmark, not asserted here).
    adam = fit_adam(problem, T_init, AdamSettings(grid_px=96, steps=30))
    assert adam.loss < adam.history[0]


def test_the_hybrid_falls_back_on_the_silhouette_where_pnp_has_too_few_points():
    rng = np.random.default_rng(14)
    scene = make_scene(rng)
    while scene is None:
        scene = make_scene(rng)
    T_world_cam = _look_from(scene, 0.08)
    T_true = invert_pose(T_world_cam)
    mask = rasterize(CAMERA, transform_points(T_true, scene.cue.vertices), scene.cue.faces,
                     cull_backfaces=False).face_index[0] >= 0
    T_init = _perturbed(T_world_cam, SPLITS['test'], rng)
    pts = target_points(scene.organ, 100, seed=14)
    # Three key points, one of them 30 px off: PnP needs four.
    k3 = np.ascontiguousarray(scene.boundary[:3], dtype=np.float64)
    k2 = project_points(CAMERA, T_true, k3)[0] + [[30.0, 0.0], [0, 0], [0, 0]]
    frame = FrameInput(CAMERA, scene.cue.vertices, scene.cue.faces, mask, k3, k2, T_init)
    start = tre_mm(T_init, T_true, pts)
    assert start > 2.0
    fit = register_frame('hybrid', frame)
    assert tre_mm(fit.T_cam_model, T_true, pts) < min(0.5, start / 5)
    assert fit.iou > 0.9


def _registrar(scene, method='hybrid'):
    """A ``method`` registrar whose key frame is ``scene`` seen from 7 cm; (registrar, pose,
    the key frame's drawing (N, 2)). Its mask is the drawn ring, its mesh the whole patch:
    they overlap little by construction, so no pose is rejected for its IoU."""
    T = invert_pose(_look_from(scene, 0.07))
    k3 = np.ascontiguousarray(scene.boundary[::3], dtype=np.float64)
    k2 = cv2.projectPoints(k3, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, None)[0]
    cue = Cue('c', k2.reshape(-1, 2), True, 8.0)
    return SilhouetteRegistrar(method, (scene.cue.vertices, scene.cue.faces), k3, [cue],
                               T, reject_iou=0.0), T, k2


def test_an_empty_mask_and_nan_key_points_are_named_not_fatal():
    scene = make_scene(np.random.default_rng(5))
    with pytest.raises(RegistrationError, match='no pixels'):
        SilhouetteProblem(scene.cue.vertices, scene.cue.faces, K, np.zeros((720, 1280)))
    reg, _, k2 = _registrar(scene)
    bad = k2.reshape(-1, 2).copy()
    bad[0] = np.nan
    result = reg.register(bad, np.ones(len(bad), bool), CAMERA)
    assert result.state == RegistrationState.LOST and 'NaN' in result.message
    good = reg.register(k2.reshape(-1, 2), np.ones(len(bad), bool), CAMERA)
    assert good.T_cam_model is not None             # the bad frame did not break the next


def test_the_warm_up_leaves_no_trace_on_the_next_frame():
    """A warmed-up registrar registers the next frame as a fresh one would."""
    scene = make_scene(np.random.default_rng(5))
    warmed, T, k2 = _registrar(scene)
    warmed.warm_up(CAMERA)
    assert np.array_equal(warmed.continuity.previous, T)
    fresh, _, _ = _registrar(scene)
    frame = (k2.reshape(-1, 2) + [1.5, -1.0], np.ones(len(k2), bool), CAMERA)
    a, b = warmed.register(*frame), fresh.register(*frame)
    assert a.state == b.state
    # Equal but for float32 rendering noise (measured 4e-6 m); a kept warm-up pose would
    # show as the start pose differing (asserted exactly above).
    assert pose_distance(a.T_cam_model, b.T_cam_model, radius=0.03) < 1e-5


def _rss_mb() -> float:
    for line in open('/proc/self/status'):
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024
    raise AssertionError('no VmRSS in /proc/self/status')


@pytest.mark.parametrize('method', ['silhouette', 'lm'])
def test_memory_stays_flat_frame_after_frame(method):
    """The registration's memory is counted in frames, not seconds: after the first frames
    (torch's buffers and thread pool), 16 more cost no memory that a leak would."""
    scene = make_scene(np.random.default_rng(5))
    reg, _, k2 = _registrar(scene, method)
    rng = np.random.default_rng(1)
    frames = [k2.reshape(-1, 2) + rng.normal(0, 1.0, 2) for _ in range(21)]
    visible = np.ones(len(frames[0]), bool)
    for points in frames[:5]:
        reg.register(points, visible, CAMERA)
    before = _rss_mb()
    for points in frames[5:]:
        assert reg.register(points, visible, CAMERA).T_cam_model is not None
    # A leak of one 720p mask a frame would be 14 MB here.
    assert _rss_mb() - before < 8


def _scene_view(seed, distance=0.08):
    rng = np.random.default_rng(seed)
    scene = make_scene(rng)
    while scene is None:
        scene = make_scene(rng)
    T_world_cam = _look_from(scene, distance)
    return rng, scene, T_world_cam, invert_pose(T_world_cam)


def test_lm_fits_the_visible_part_when_the_occluder_is_known():
    rng, scene, T_world_cam, T_true = _scene_view(31)
    cue = scene.cue
    # A ball between the camera and one side of the cue hides part of it.
    centre = cue.vertices.mean(0)
    side = cue.vertices[np.argmax(cue.vertices @ T_world_cam[:3, 0])]
    ball = trimesh.creation.icosphere(3, radius=0.35 * np.ptp(cue.vertices, 0).max())
    toward = T_world_cam[:3, 3] - centre
    ball.apply_translation(side + 0.02 * toward / np.linalg.norm(toward))
    whole = rasterize(CAMERA, transform_points(T_true, cue.vertices), cue.faces,
                      cull_backfaces=False)
    front = rasterize(CAMERA, transform_points(T_true, ball.vertices), ball.faces).depth[0]
    mask = (whole.face_index[0] >= 0) & ~(front < whole.depth[0])
    hidden = 1 - mask.sum() / (whole.face_index[0] >= 0).sum()
    assert 0.15 < hidden < 0.5
    T_init = _perturbed(T_world_cam, SPLITS['test'], rng)
    pts = target_points(scene.organ, 100, seed=31)
    known = fit_lm(SilhouetteProblem(cue.vertices, cue.faces, K, mask,
                                     occluder=(ball.vertices, ball.faces)), T_init)
    assert tre_mm(known.T_cam_model, T_true, pts) < 0.5
    assert known.iou > 0.9       # over the pixels it could trust


def _strip(length=0.025, width=0.003, n=40):
    """A thin curved strip (an open ribbon mesh), centred on the origin, facing +z."""
    x = np.linspace(-length / 2, length / 2, n)
    y = np.array([-width / 2, 0.0, width / 2])
    X, Y = np.meshgrid(x, y, indexing='ij')
    V = np.column_stack([X.ravel(), Y.ravel(), 0.004 * np.cos(X.ravel() / 0.01) - 0.004])
    idx = np.arange(n * 3).reshape(n, 3)
    F = [f for i in range(n - 1) for j in range(2)
         for f in ((idx[i, j], idx[i + 1, j], idx[i + 1, j + 1]),
                   (idx[i, j], idx[i + 1, j + 1], idx[i, j + 1]))]
    return V, np.array(F)


def test_lm_takes_an_instruments_gap_across_a_thin_strip_for_an_occluder():
    # An instrument across a strip a few pixels wide leaves a gap that is never far from
    # the strip's outline: fitting the strip into the gap's shape would move it.
    V, F = _strip()
    rng = np.random.default_rng(41)
    T_true = make_pose(Rotation.from_euler('xyz', [200, 15, 30], degrees=True).as_matrix(),
                       [0.004, -0.002, 0.08])
    mask = rasterize(CAMERA, transform_points(T_true, V), F,
                     cull_backfaces=False).face_index[0] >= 0
    centre = project_points(CAMERA, T_true, V[[len(V) // 2]])[0][0]
    u, v = np.meshgrid(np.arange(1280), np.arange(720))
    # A shaft 25 px wide across the strip, a third of the way along it.
    along = project_points(CAMERA, T_true, V[[1, -2]])[0]
    d = (along[1] - along[0]) / np.linalg.norm(along[1] - along[0])
    p = np.stack([u - centre[0], v - centre[1]], -1) @ d - 0.15 * np.linalg.norm(
        along[1] - along[0])
    gapped = mask & (np.abs(p) > 12.5)
    assert 0.05 < 1 - gapped.sum() / mask.sum() < 0.3
    pts = np.vstack([V, V + [0, 0, 0.01]])
    T_init = T_true @ make_pose(Rotation.from_rotvec(rng.normal(size=3) * 0.02).as_matrix(),
                                rng.uniform(-0.002, 0.002, 3))
    start = tre_mm(T_init, T_true, pts)
    fit = fit_lm(SilhouetteProblem(V, F, K, gapped), T_init)
    assert tre_mm(fit.T_cam_model, T_true, pts) < min(0.5, start / 4)


def test_lm_leaves_out_what_lies_beyond_the_image_border():
    rng, scene, T_world_cam, T_true = _scene_view(32, 0.06)
    cue = scene.cue
    uv = project_points(CAMERA, T_true, cue.vertices)[0]
    # Move the principal point so that the image border cuts about a third of the cue.
    shift = uv[:, 0].min() + 0.35 * np.ptp(uv[:, 0])
    Kc = K.copy()
    Kc[0, 2] -= shift
    camera = CameraModel(Kc, np.zeros(5), 1280, 720)
    mask = rasterize(camera, transform_points(T_true, cue.vertices), cue.faces,
                     cull_backfaces=False).face_index[0] >= 0
    assert mask[:, 0].any()
    T_init = _perturbed(T_world_cam, SPLITS['test'], rng)
    pts = target_points(scene.organ, 100, seed=32)
    fit = fit_lm(SilhouetteProblem(cue.vertices, cue.faces, Kc, mask), T_init)
    assert tre_mm(fit.T_cam_model, T_true, pts) < 0.5


def test_the_async_hybrid_poses_every_frame_and_carries_the_refinement_forward(
        small_surgery):
    _, case_path, spec = small_surgery
    camera = spec.camera()

    def session():
        s = RegistrationSession(load_case(case_path),
                                RegistrationSettings(method='async_hybrid'), PnPSettings(),
                                SilhouetteSettings())
        s.set_camera(camera)
        return s

    reg = session()
    assert isinstance(reg.registrar, AsyncHybridRegistrar)
    points_3d = reg.registrar.points_3d
    rng = np.random.default_rng(3)
    frames = []
    for t in (0.3, 0.35, 0.4):
        uv = project_points(camera, camera_path(spec, t), points_3d)[0]
        frames.append(uv + rng.normal(scale=0.8, size=uv.shape))
    visible = np.ones(len(points_3d), bool)
    first = reg.register(frames[0], visible)
    # The first frame is PnP's own: no refinement has finished yet.
    pnp_alone = session().registrar.pnp
    np.testing.assert_allclose(first.T_cam_model, pnp_alone.register(
        frames[0], visible, camera).T_cam_model, atol=1e-9)
    assert reg.registrar.wait_idle(60) and reg.registrar.refined == 1
    # The same refinement, done again from the pose shown, gives the correction.
    again = session().registrar.refiner
    D = invert_pose(first.T_cam_model) @ again.register(
        frames[0], visible, camera, start=first.T_cam_model).T_cam_model
    assert pose_distance(np.eye(4), D, radius=0.03) > 1e-6      # it corrected something
    np.testing.assert_allclose(reg.registrar.correction, D, atol=1e-5)
    # The next frames: PnP at once, corrected by the newest refinement.
    for uv in frames[1:]:
        D = reg.registrar.correction
        pnp = pnp_alone.register(uv, visible, camera).T_cam_model
        shown = reg.register(uv, visible)
        assert shown.state == RegistrationState.REGISTERED
        np.testing.assert_allclose(shown.T_cam_model, pnp @ D, atol=1e-5)
        assert reg.registrar.wait_idle(60)
    assert reg.registrar.refined == 3


def test_the_async_hybrid_refines_at_most_once_a_period_of_stream_time():
    scene = make_scene(np.random.default_rng(5))
    refiner, T, k2 = _registrar(scene)
    async_reg = AsyncHybridRegistrar(PnPRegistrar(refiner.points_3d, T), refiner,
                                     period_s=0.5)
    frame = (k2.reshape(-1, 2), np.ones(len(refiner.points_3d), bool), CAMERA)
    # One a period, counted from the frame refined last; an earlier stamp (a restarted
    # stream) is due at once.
    stamps = (10.0, 10.1, 10.4, 10.5, 10.6, 11.2, 3.0)
    due = (10.0, 10.5, 11.2, 3.0)
    for stamp_s in stamps:
        assert async_reg.register(*frame, stamp_s=stamp_s).T_cam_model is not None
        assert async_reg.wait_idle(60)
    assert async_reg.refined + async_reg.dropped == len(due)


def test_the_async_hybrid_refines_no_frame_whose_cue_is_not_all_tracked_inliers():
    """A frame with a cue point predicted (not visible) or one PnP takes for an outlier is
    posed by PnP with the correction from before, and not handed to the refinement: a
    mask drawn through such points is no evidence."""
    scene = make_scene(np.random.default_rng(5))
    refiner, T, k2 = _registrar(scene)
    pnp = PnPRegistrar(refiner.points_3d, T)
    async_reg = AsyncHybridRegistrar(PnPRegistrar(refiner.points_3d, T), refiner)
    n = len(refiner.points_3d)
    uv = k2.reshape(-1, 2)
    assert async_reg.register(uv, np.ones(n, bool), CAMERA).T_cam_model is not None
    assert async_reg.wait_idle(60) and async_reg.refined + async_reg.dropped == 1
    D = async_reg.correction
    hidden = np.ones(n, bool)
    hidden[0] = False
    outlier = uv.copy()
    outlier[1] += [25.0, -20.0]
    for points, visible in ((uv, hidden), (outlier, np.ones(n, bool))):
        res = async_reg.register(points, visible, CAMERA)
        assert async_reg.wait_idle(60)
        assert async_reg.refined + async_reg.dropped == 1     # not refined
        np.testing.assert_allclose(res.T_cam_model, pnp.register(points, visible, CAMERA)
                                   .T_cam_model @ D, atol=1e-9)
    assert res.num_inliers < res.num_points                   # PnP took it for an outlier


def test_the_async_hybrid_drops_a_correction_larger_than_its_bound():
    scene = make_scene(np.random.default_rng(5))
    refiner, T, k2 = _registrar(scene)
    async_reg = AsyncHybridRegistrar(PnPRegistrar(refiner.points_3d, T), refiner,
                                     max_correction_m=0.0)
    frame = (k2.reshape(-1, 2) + 0.5, np.ones(len(refiner.points_3d), bool), CAMERA)
    for _ in range(3):
        pose = async_reg.register(*frame).T_cam_model
        assert async_reg.wait_idle(60)
    assert async_reg.refined == 0 and async_reg.dropped == 3
    np.testing.assert_allclose(async_reg.correction, np.eye(4))
    np.testing.assert_allclose(pose, PnPRegistrar(refiner.points_3d, T).register(
        *frame).T_cam_model, atol=1e-9)


def _perturbed_pose(T, shift_m, turn_deg):
    """``T`` moved by ``shift_m`` along one axis and turned by ``turn_deg`` about another,
    about the model's origin."""
    return make_pose(Rotation.from_euler('y', turn_deg, degrees=True).as_matrix() @ T[:3, :3],
                     T[:3, 3] + [shift_m, 0.0, 0.0])


@pytest.mark.parametrize('method', ['lm', 'hybrid'])
def test_the_graphs_silhouette_methods_register_through_a_distorted_lens(small_surgery,
                                                                          method):
    """The cue off the image's centre, its key points where OpenCV's projection through a
    strong barrel lens puts them: the graph's silhouette methods (which register in ideal
    pixels) come as near the true pose as on the same points seen without a lens; taken
    for pinhole pixels the same points give a pose millimetres off, or none."""
    _, case_path, spec = small_surgery
    case = load_case(case_path)
    pinhole = spec.camera()
    lens = CameraModel(pinhole.K, np.array([-0.35, 0.12, 0.0, 0.0, 0.0]), pinhole.width,
                       pinhole.height)
    T_true = camera_path(spec, 0.3).copy()
    T_true[:3, 3] += [0.03, 0.016, 0.0]            # towards a corner, where the lens bends
    targets = target_points(case.targets[0].mesh, 500)
    start = _perturbed_pose(T_true, 1.5e-3, 1.5)   # lm refines from the previous pose

    def registered(seen_by, given):
        session = RegistrationSession(case, RegistrationSettings(method=method),
                                      PnPSettings(), SilhouetteSettings())
        session.set_camera(given)
        points_3d = session.registrar.points_3d
        rvec, _ = cv2.Rodrigues(T_true[:3, :3])
        uv, _ = cv2.projectPoints(points_3d, rvec, T_true[:3, 3], seen_by.K, seen_by.dist)
        session.registrar.continuity.previous = start
        res = session.register(uv.reshape(-1, 2), np.ones(len(points_3d), bool))
        return np.inf if res.T_cam_model is None else tre_mm(res.T_cam_model, T_true, targets)

    through_lens, without_lens = registered(lens, lens), registered(pinhole, pinhole)
    assert through_lens < tre_mm(start, T_true, targets)
    assert through_lens <= without_lens + 0.15, (through_lens, without_lens)
    # Misread, the pose is not shown at all (lm) or far off.
    assert registered(lens, pinhole) > through_lens + 1.0
