"""Lens distortion: camera_info's models, the raw/ideal pixel maps and drawing through them.

The reference is OpenCV's own projection (``cv2.projectPoints`` with ``K`` and ``d``), never
this package's: the outlines of a distorted camera are measured against it.
"""
import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from overlay_nodes.errors import OverlayError
from overlay_nodes.geometry import CameraModel, make_pose
from overlay_nodes.render.lens import lens_map, rasterize_raw
from overlay_nodes.render.overlay import OverlayModel, OverlayStyle, render_overlay

W, H = 1280, 720
K = np.array([[0.82 * W, 0, (W - 1) / 2], [0, 0.82 * W, (H - 1) / 2], [0, 0, 1]])
# A strong barrel lens as endoscopes have; k2 keeps the polynomial monotonic to the corners.
BARREL = np.array([-0.35, 0.12, 0.0, 0.0, 0.0])
CAMERA = CameraModel(K, BARREL, W, H)
# rational_polynomial (k1 k2 p1 p2 k3 k4 k5 k6): a barrel with a denominator and a
# decentred lens's tangential terms.
RATIONAL = np.array([-0.25, 0.05, 0.001, -0.0005, 0.0, 0.1, 0.01, 0.0])
LENSES = {'plumb_bob': BARREL, 'rational_polynomial': RATIONAL}


class Info:
    """A camera_info's fields, as rclpy and rosbags messages both have them."""

    def __init__(self, d, model='plumb_bob', p=None):
        self.k, self.d, self.width, self.height = K.ravel(), np.asarray(d, float), W, H
        self.distortion_model = model
        self.p = np.column_stack([K, np.zeros(3)]).ravel() if p is None else p


def _projected(points, dist=BARREL):
    uv, _ = cv2.projectPoints(np.asarray(points, float), np.zeros(3), np.zeros(3), K, dist)
    return uv.reshape(-1, 2)


def test_camera_info_models_are_read_or_refused_by_name():
    assert CameraModel.from_info(Info(BARREL)).distorted
    rational = CameraModel.from_info(Info([-0.3, 0.1, 0, 0, 0, 0.01, 0, 0],
                                          'rational_polynomial'))
    assert len(rational.dist) == 8
    with pytest.raises(OverlayError, match="'equidistant' is not supported"):
        CameraModel.from_info(Info([0.1, 0.01, 0, 0], 'equidistant'))
    with pytest.raises(OverlayError, match='rational_polynomial needs 8'):
        CameraModel.from_info(Info(BARREL, 'rational_polynomial'))


@pytest.mark.parametrize('d, why', [
    ([-0.35, 0, 0, 0, 0], r'turns back at 4\d\.\d deg'),   # a barrel without its k2
    ([-2.0, 0, 0, 0, 0], r'turns back at 2\d\.\d deg'),
    ([1e30, 0, 0, 0, 0], r'at 0\.00\d+ deg from the axis, K alone at 42\.5 deg'),
    ([1e300, 1e300, 0, 0, 0], 'to no finite pixel')])
def test_coefficients_that_fold_the_image_are_refused_by_the_pixel(d, why):
    """A lens model that turns back before the image's border (no ray gives the pixels
    beyond the fold, or several do), or that puts the border's rays at a small fraction
    of K's angle, is named with the border pixel, not drawn through."""
    f = 800.0
    info = Info(d)
    info.k = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]]).ravel()
    with pytest.raises(OverlayError, match=r'is not a lens over the 1280x720 image: .*'
                                           r'border pixel \(0, 0\) .*' + why):
        CameraModel.from_info(info)


def test_a_steep_lens_that_maps_the_image_one_to_one_is_taken():
    """A wide barrel whose radius flattens out before the corner but still reaches it
    (OpenCV's iterative undistortion converges slowly there) and a strong pincushion are
    lenses: taken."""
    K_wide = np.array([[769.0, 0, (W - 1) / 2], [0, 769.0, (H - 1) / 2], [0, 0, 1]])
    for k, d in [(K_wide, [-0.594, 0.2229, 0, 0, -0.006]), (K, [5.0, 3.0, 0, 0, 0])]:
        info = Info(d)
        info.k = k.ravel()
        assert CameraModel.from_info(info).distorted


def test_a_rectified_image_uses_p_and_no_distortion():
    P = np.column_stack([K * [[0.9], [0.9], [1]], np.zeros(3)])
    rect = CameraModel.from_info(Info(BARREL, p=P.ravel()), rectified=True)
    assert not rect.distorted and np.allclose(rect.K, P[:, :3])
    # Equidistant raw images are fine once rectified: their d is not used.
    assert not CameraModel.from_info(Info([0.1, 0, 0, 0], 'equidistant'),
                                     rectified=True).distorted


def test_the_map_takes_raw_pixels_to_where_opencv_projects_them_from():
    lens = lens_map(CAMERA)
    rng = np.random.default_rng(0)
    raw = rng.uniform([0, 0], [W - 1, H - 1], (2000, 2))
    ij = np.round(raw).astype(int)
    ideal = np.column_stack([lens.ideal_x[ij[:, 1], ij[:, 0]], lens.ideal_y[ij[:, 1], ij[:, 0]]])
    rays = np.column_stack([(ideal - K[:2, 2]) / np.diag(K)[:2], np.ones(len(ideal))])
    assert np.abs(_projected(rays) - ij).max() < 0.02
    back, ok = lens.distort(ideal)
    assert ok.all() and np.abs(back - ij).max() < 0.02


def _limb(centre, radius, n=4000):
    """3D points of a sphere's silhouette circle seen from the camera's centre."""
    d = np.linalg.norm(centre)
    c = centre * (1 - radius ** 2 / d ** 2)
    r = radius * np.sqrt(1 - radius ** 2 / d ** 2)
    a = np.cross(centre / d, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(centre / d, a)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)[:, None]
    return c + r * (np.cos(t) * a + np.sin(t) * b)


def _line_centre_error(intensity, truth, reach_px=2.0):
    """For each true point: how far the intensity-weighted centre of the drawn pixels
    within ``reach_px`` lies from it (inf where nothing is drawn there)."""
    ys, xs = np.nonzero(intensity)
    pixels, weight = np.column_stack([xs, ys]).astype(float), intensity[ys, xs].astype(float)
    tree, errors = cKDTree(pixels), []
    for q in truth:
        near = tree.query_ball_point(q, reach_px)
        centre = (pixels[near] * weight[near, None]).sum(0) / weight[near].sum() \
            if near else np.full(2, np.inf)
        errors.append(np.linalg.norm(centre - q))
    return np.array(errors)


@pytest.mark.parametrize('lens', sorted(LENSES))
@pytest.mark.parametrize('corner', [(-1, -1), (1, 1), (1, -1)])
def test_outlines_near_the_corners_follow_opencvs_projection_within_a_pixel(corner, lens):
    camera = CameraModel.from_info(Info(LENSES[lens], lens))
    centre = np.array([0.048 * corner[0], 0.027 * corner[1], 0.1])
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.006)
    model = OverlayModel.from_structures(
        [type('S', (), {'name': 'organ', 'mesh': sphere, 'color': (0.0, 0.0, 1.0)})],
        max_faces=0)
    style = OverlayStyle(render_scale=1.0, fill_alpha_visible=0, fill_alpha_hidden=0,
                         outline_px=1)
    truth = _projected(_limb(centre, 0.006), LENSES[lens])
    T = make_pose(np.eye(3), centre)
    out = render_overlay(np.zeros((H, W, 3), np.uint8), camera, model, T, style)
    ys, xs = np.nonzero(out[..., 2] > 160)            # the line's core, not its AA fringe
    drawn = np.column_stack([xs, ys])
    off, _ = cKDTree(truth).query(drawn)               # every drawn pixel near the truth
    gap, _ = cKDTree(drawn).query(truth)               # and the truth drawn all round
    assert np.median(off) < 0.6 and np.percentile(off, 95) <= 1.0 and off.max() < 1.1
    assert gap.max() <= 1.0
    # Where the line is, to a fraction of a pixel: its anti-aliased intensity's centre
    # near every true point lies within a pixel of it.
    assert _line_centre_error(out[..., 2], truth[::10]).max() <= 1.0
    # Drawn through K alone, the same outline is tens of pixels away: what the test guards.
    pinhole = render_overlay(np.zeros((H, W, 3), np.uint8), camera.pinhole(), model, T, style)
    ys, xs = np.nonzero(pinhole[..., 2] > 160)
    assert np.median(cKDTree(truth).query(np.column_stack([xs, ys]))[0]) > 20
    # At the default (reduced) resolution the outline stays within its raster's reach.
    coarse = render_overlay(np.zeros((H, W, 3), np.uint8), camera, model, T,
                            OverlayStyle(fill_alpha_visible=0, fill_alpha_hidden=0,
                                         outline_px=1))
    ys, xs = np.nonzero(coarse[..., 2] > 160)
    assert np.percentile(cKDTree(truth).query(np.column_stack([xs, ys]))[0], 95) < 2.5


def test_the_fill_lands_where_the_lens_puts_the_model():
    centre = np.array([-0.045, 0.025, 0.1])
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.006)
    model = OverlayModel.from_structures(
        [type('S', (), {'name': 'organ', 'mesh': sphere, 'color': (0.0, 0.0, 1.0)})])
    out = render_overlay(np.zeros((H, W, 3), np.uint8), CAMERA, model,
                         make_pose(np.eye(3), centre),
                         OverlayStyle(fill_alpha_visible=1.0, fill_alpha_hidden=1.0,
                                      outline_px=1))
    inside = cv2.fillPoly(np.zeros((H, W), np.uint8),
                          [np.round(_projected(_limb(centre, 0.006))).astype(np.int32)], 1)
    filled = out[..., 2] > 128
    iou = (filled & (inside > 0)).sum() / (filled | (inside > 0)).sum()
    assert iou > 0.95


@pytest.mark.parametrize('exact', [True, False])
def test_raw_fragments_hold_the_depth_seen_at_each_raw_pixel(exact):
    plane = trimesh.Trimesh([[-1, -1, 0.2], [1, -1, 0.2], [1, 1, 0.2], [-1, 1, 0.2]],
                            [[0, 2, 1], [0, 3, 2]], process=False)
    if exact:      # two triangles: only the exact path bends their edges with the lens
        frags = rasterize_raw(CAMERA, plane.vertices, plane.faces, cull_backfaces=False)
        assert np.isfinite(frags.depth[0]).all()           # the plane fills the raw image
        assert np.allclose(frags.depth[0], 0.2, atol=1e-6)
    # A disc that the lens moves: raw pixels see it where OpenCV projects its rim.
    disc = trimesh.creation.cylinder(radius=0.004, height=1e-4, sections=256)
    disc.apply_translation([0.04, 0.022, 0.1])
    frags = rasterize_raw(CAMERA, disc.vertices, disc.faces, cull_backfaces=False,
                          exact=exact)
    rim = _projected(disc.vertices[np.abs(disc.vertices[:, 2] - 0.1 + 5e-5) < 1e-9])
    inside = cv2.fillPoly(np.zeros((H, W), np.uint8), [np.round(rim).astype(np.int32)], 1)
    seen = frags.face_index[0] >= 0
    assert (seen & (inside > 0)).sum() / (seen | (inside > 0)).sum() > 0.95


def test_pnp_poses_through_a_rational_polynomial_lens():
    """Key points near a corner, projected by OpenCV through the 8-coefficient lens:
    PnP on the camera read from camera_info finds the pose; through ``K`` alone it would
    not."""
    from overlay_nodes.geometry import pose_from_rvec_tvec, rotation_angle_deg
    from overlay_nodes.registration import solve_pnp
    camera = CameraModel.from_info(Info(RATIONAL, 'rational_polynomial'))
    a = np.linspace(0, 2 * np.pi, 10, endpoint=False)
    pts = 0.012 * np.column_stack([np.cos(a), np.sin(a), 0.3 * np.sin(2 * a)])
    T = pose_from_rvec_tvec([0.2, -0.3, 0.1], [-0.045, -0.024, 0.1])
    uv, _ = cv2.projectPoints(pts, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, RATIONAL)
    uv = uv.reshape(-1, 2)
    res = solve_pnp(pts, uv, camera)
    assert np.linalg.norm(res.T_cam_model[:3, 3] - T[:3, 3]) < 1e-4
    assert rotation_angle_deg(res.T_cam_model[:3, :3], T[:3, :3]) < 0.1 and res.rms_px < 0.05
    pinhole = solve_pnp(pts, uv, camera.pinhole())
    assert np.linalg.norm(pinhole.T_cam_model[:3, 3] - T[:3, 3]) > 2e-3
