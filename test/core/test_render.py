"""The z-buffer rasterizer and the overlay compositing."""
import numpy as np
import trimesh

from overlay_nodes.geometry import CameraModel, make_pose, project_points
from overlay_nodes.overlay import OverlayModel, render_overlay
from overlay_nodes.raster import rasterize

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
