"""The z-buffer rasterizer and the overlay compositing."""
import dataclasses
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import trimesh

from overlay_nodes.errors import ImageError
from overlay_nodes.geometry import CameraModel, make_pose, project_points
from overlay_nodes.render.layer import fill_rgba, layer_fields, layer_from_fields, layer_json
from overlay_nodes.render.overlay import (OverlayModel, OverlayStyle, apply_layer, model_layer,
                                          render_overlay)
from overlay_nodes.render.raster import rasterize

CAM = CameraModel(np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]]), np.zeros(5),
                  320, 240)


def test_sphere_covers_its_analytic_disc_and_depth_is_front_surface():
    R, d = 0.01, 0.1
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=R)
    frags = rasterize(CAM, mesh.vertices + [0, 0, d], mesh.faces)
    area = (frags.face_index[0] >= 0).sum()
    r_px = 500 * R / np.sqrt(d * d - R * R)
    assert abs(area - np.pi * r_px ** 2) / (np.pi * r_px ** 2) < 0.02
    assert np.isclose(frags.depth[0, 120, 160], d - R, atol=2e-4)


def test_conservative_coverage_adds_only_the_pixels_the_silhouette_touches():
    R, d = 0.01, 0.1
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=R)
    centre, touched = (rasterize(CAM, mesh.vertices + [0, 0, d], mesh.faces,
                                 conservative=c).face_index[0] >= 0 for c in (False, True))
    assert np.all(touched[centre])                      # a superset of the centre rule
    r_px = 500 * R / np.sqrt(d * d - R * R)
    ys, xs = np.nonzero(touched & ~centre)
    dist = np.hypot(xs - 159.5, ys - 119.5)
    assert len(dist) > 2 * np.pi * r_px * 0.5            # a ring all round
    assert dist.min() > r_px - 1.5 and dist.max() < r_px + np.sqrt(0.5) + 0.05


def test_nearer_triangle_wins_and_layers_keep_their_own_depth():
    tri = np.array([[-0.05, -0.05, 0], [0.05, -0.05, 0], [0, 0.05, 0]])
    verts = np.concatenate([tri + [0, 0, 0.2], tri * 0.5 + [0, 0, 0.1]])
    faces = np.array([[0, 2, 1], [3, 5, 4]])        # facing the camera
    single = rasterize(CAM, verts, faces)
    assert single.face_index[0, 120, 160] == 1      # the nearer one
    layered = rasterize(CAM, verts, faces, layers=np.array([0, 1]), num_layers=2)
    assert layered.face_index[0, 120, 160] == 0 and layered.face_index[1, 120, 160] == 1
    assert np.isclose(layered.depth[0, 120, 160], 0.2, atol=1e-5)


def test_overlay_tints_only_where_the_model_projects():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.01)
    s = type('S', (), {'name': 'organ', 'mesh': mesh, 'color': (1.0, 0.0, 0.0)})
    model = OverlayModel.from_structures([s])
    frame = np.full((240, 320, 3), 100, np.uint8)
    T = make_pose(np.eye(3), [0.01, 0, 0.1])
    out = render_overlay(frame, CAM, model, T)
    (u, v), = project_points(CAM, T, np.zeros((1, 3)))[0]
    centre = out[int(round(v)), int(round(u))]
    assert centre[0] > 130 and centre[1] < 80          # red, translucent
    assert np.array_equal(out[:, :40], frame[:, :40])  # far from the organ: untouched
    assert np.array_equal(frame, np.full_like(frame, 100))   # input not modified


def _structure(name, mesh, color):
    return type('S', (), {'name': name, 'mesh': mesh, 'color': color})


def test_a_structure_inside_another_shows_through_at_the_hidden_strength():
    """Fills compose near to far: the organ's surface is in front (visible alpha), the
    tumour inside it behind (hidden alpha), each tinting what lies behind it."""
    organ = trimesh.creation.icosphere(subdivisions=3, radius=0.02)
    tumour = trimesh.creation.icosphere(subdivisions=3, radius=0.006)
    tumour.apply_translation([0, 0, 0.004])        # inside, a little further from the camera
    model = OverlayModel.from_structures([_structure('organ', organ, (1.0, 0.0, 0.0)),
                                          _structure('tumour', tumour, (0.0, 1.0, 0.0))])
    frame = np.full((240, 320, 3), 100, np.uint8)
    style = OverlayStyle(fill_alpha_visible=0.4, fill_alpha_hidden=0.22)
    T = make_pose(np.eye(3), [0, 0, 0.15])
    out = render_overlay(frame, CAM, model, T, style).astype(float)
    # Centre: organ a = 0.4 over tumour a = 0.22 x 0.6 left; frame 0.6 x 0.78 = 0.468.
    assert np.allclose(out[120, 160], [46.8 + 102, 46.8 + 0.132 * 255, 46.8], atol=3)
    # On the organ beside the tumour (30 px off centre; the tumour spans about 20 px).
    assert np.allclose(out[120, 190], [60 + 102, 60, 60], atol=3)
    dimmed = render_overlay(frame, CAM, model, T,
                            dataclasses.replace(style, dim_alpha=0.5)).astype(float)
    assert np.allclose(dimmed[120, 190], [80 + 51, 80, 80], atol=3)


def test_outlines_are_drawn_at_the_silhouette_in_the_structure_colour():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.01)
    model = OverlayModel.from_structures([_structure('organ', mesh, (0.0, 0.0, 1.0))])
    frame = np.zeros((240, 320, 3), np.uint8)
    d = 0.1
    out = render_overlay(frame, CAM, model, make_pose(np.eye(3), [0, 0, d]),
                         OverlayStyle(fill_alpha_visible=0.0, fill_alpha_hidden=0.0))
    r_px = 500 * 0.01 / np.sqrt(d * d - 0.01 ** 2)      # about 50 px
    row = out[120, :, 2].astype(int)
    edges = np.flatnonzero(row > 128)
    assert abs(edges.min() - (159.5 - r_px)) < 3 and abs(edges.max() - (159.5 + r_px)) < 3
    assert abs((edges.min() + edges.max()) / 2 - 159.5) < 1      # centred, not shifted
    assert row[160] == 0 and out[120, :, :2].max() == 0   # no fill; blue only


def test_the_fill_is_centred_on_the_projection_at_reduced_resolution():
    """Filling at a fraction of the image must not shift the fill (pixel-centre
    convention): a sphere's tint is centred where its centre projects."""
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.01)
    model = OverlayModel.from_structures([_structure('organ', mesh, (0.0, 0.0, 1.0))])
    for scale in (0.35, 1.0):
        out = render_overlay(np.zeros((240, 320, 3), np.uint8), CAM, model,
                             make_pose(np.eye(3), [0, 0, 0.1]),
                             OverlayStyle(render_scale=scale, fill_alpha_visible=1.0,
                                          fill_alpha_hidden=1.0, outline_px=1))
        w = out[..., 2].astype(float)
        ys, xs = np.mgrid[:240, :320]
        centroid = np.array([(xs * w).sum(), (ys * w).sum()]) / w.sum()
        assert np.allclose(centroid, [159.5, 119.5], atol=0.35), (scale, centroid)


def test_a_layer_laid_over_by_a_canvas_is_the_composited_overlay():
    """A browser's canvas premultiplies the layer's straight-alpha fill, stretches it
    bilinearly and lays it ``source-over`` the frame: the composited fill's pixels."""
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.01)
    inner = mesh.copy().apply_scale(0.5).apply_translation([0, 0, 0.003])
    model = OverlayModel.from_structures([_structure('organ', mesh, (0.9, 0.4, 0.2)),
                                          _structure('tumour', inner, (0.2, 0.8, 0.3))])
    frame = np.random.default_rng(2).integers(30, 220, (240, 320, 3), dtype=np.uint8)
    T = make_pose(np.eye(3), [0.002, -0.001, 0.08])
    layer = layer_from_fields(_as_message(layer_fields(
        model_layer(CAM, model, T), width=320, height=240, text='', ok=True,
        doubtful=False)))
    expected = frame.copy()
    apply_layer(expected, dataclasses.replace(layer, outlines=()))
    x0, y0, x1, y1 = layer.box
    rgba = fill_rgba(layer).astype(np.float64) / 255
    size = (x1 - x0, y1 - y0)
    premultiplied = cv2.resize(rgba[..., :3] * rgba[..., 3:], size,
                               interpolation=cv2.INTER_LINEAR)
    alpha = cv2.resize(rgba[..., 3], size, interpolation=cv2.INTER_LINEAR)[..., None]
    canvas = frame.astype(np.float64)
    canvas[y0:y1, x0:x1] = 255 * premultiplied + canvas[y0:y1, x0:x1] * (1 - alpha)
    assert np.abs(expected[y0:y1, x0:x1] - frame[y0:y1, x0:x1]).mean() > 5   # drawn
    assert np.abs(canvas - expected).max() <= 2.5


def _as_message(fields):
    """The fields as a message's attributes (colours as ``(r, g, b, a)``)."""
    return SimpleNamespace(**fields)


def test_a_layer_whose_fill_is_not_unpadded_rgba8_is_refused():
    fields = layer_fields(None, width=4, height=4, text='', ok=True, doubtful=False)
    fields.update(drawn=True, fill=SimpleNamespace(width=2, height=1, encoding='rgb8',
                                                   step=6, data=b'\0' * 6))
    for read in (layer_from_fields, layer_json):
        with pytest.raises(ImageError, match='not an unpadded rgba8 image'):
            read(SimpleNamespace(**fields))
