"""A second single-frame case generator that differs from the paper-style one in every
factor it can: the test of whether a silhouette method generalises.

The paper-style generator (:mod:`.cases`) draws one organ family (a bumpy ellipsoid of one
tessellation), cues grown at random to 18-70 faces, cameras 5-12 cm away within about 25
degrees of the cue's normal, and keeps only cues that are fully visible and inside the
image. Here each scene and view draws instead:

- organ family: bumpy ellipsoid, superellipsoid (boxy or pointed), bent (kidney-like) or
  lumpy; size 15-45 mm; tessellation from 320 to 5120 faces, sometimes stored with
  unshared vertices (as STL-like exporters write it);
- cue shape and size: a geodesic disc, a strip, or random growth, covering 2-30 % of the
  organ's surface;
- camera: 40-120 mm from the cue, 0-80 degrees from its normal, any roll, focal length
  600-1600 px, principal point off centre, 1280x720, 1920x1080 or 1024x768;
- visibility: the organ hides part of the cue at steep views, an instrument shaft may
  cross it, the image border may cut it; a view is kept while at least half of the cue's
  silhouette is seen.

Every case carries its factors in ``ground_truth.jsonl`` so that results can be broken
down by them (``overlay-evaluate-cases --by``). The key points are exact (repeat 0) or
noisy with outliers (repeat 1 and on).
"""
from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from ..errors import OverlayError
from ..evaluation.metrics import target_points
from ..geometry import (CameraModel, invert_pose, make_pose, project_points,
                        transform_points)
from ..render.raster import rasterize
from .anatomy import make_blob, make_instrument
from .cases import _boundary_loop, _look_at, _perturbed, _sample_keypoints

__all__ = ['VariedSplit', 'VARIED_SPLITS', 'make_varied_cases']

FAMILIES = ('ellipsoid', 'superellipsoid', 'bent', 'lumpy')
CUE_SHAPES = ('disc', 'strip', 'random')
IMAGES = ((1280, 720), (1920, 1080), (1024, 768))


@dataclass(frozen=True)
class VariedSplit:
    """How many scenes and repeats, and the ranges each factor is drawn from."""

    scenes: int
    repeats: int
    seed: int
    views: int = 12                          # camera poses tried per scene
    distance_mm: tuple[float, float] = (40.0, 120.0)
    max_angle_deg: float = 80.0
    min_visible: float = 0.5                 # share of the cue's silhouette seen
    min_mask_px: int = 400
    instrument_rate: float = 0.3
    noise_px: float = 1.5                    # key point noise of repeats 1 and on
    outlier_rate: float = 0.1
    init_mm: float = 5.0
    init_deg: float = 5.0


VARIED_SPLITS = {
    'param': VariedSplit(scenes=150, repeats=2, seed=3001),
    'test': VariedSplit(scenes=80, repeats=2, seed=4004),
}


def _organ(rng: np.random.Generator) -> tuple[trimesh.Trimesh, str]:
    family = FAMILIES[int(rng.integers(len(FAMILIES)))]
    size = rng.uniform(0.0075, 0.0225)
    radii = size * rng.uniform(0.6, 1.4, 3)
    subdivisions = int(rng.integers(2, 5))
    if family == 'lumpy':
        mesh = make_blob([0, 0, 0], radii, rng, subdivisions=subdivisions, bumpiness=0.22,
                         wavelength=size * 0.9)
    else:
        mesh = make_blob([0, 0, 0], radii, rng, subdivisions=subdivisions,
                         bumpiness=rng.uniform(0.0, 0.1), wavelength=size * 2)
    v = mesh.vertices / radii
    if family == 'superellipsoid':
        e = rng.uniform(0.4, 1.6)
        r = np.linalg.norm(v, axis=1, keepdims=True)
        v = np.sign(v) * np.abs(v / r) ** e * r
    elif family == 'bent':
        # Bend the long axis around an arc: a kidney or seminal-vesicle shape.
        k = rng.uniform(0.5, 1.2)
        ang = v[:, 0] * k
        v = np.column_stack([np.sin(ang) * (1 / k + v[:, 1]), np.cos(ang) * (1 / k + v[:, 1])
                             - 1 / k, v[:, 2]])
    mesh = trimesh.Trimesh(v * radii, mesh.faces, process=False)
    if mesh.volume < 0:
        mesh.invert()
    mesh.apply_transform(make_pose(Rotation.random(random_state=rng).as_matrix(), np.zeros(3)))
    return mesh, family


def _cue_faces(organ: trimesh.Trimesh, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """A connected patch of faces covering 2-30 % of the organ's surface."""
    shape = CUE_SHAPES[int(rng.integers(len(CUE_SHAPES)))]
    share = np.exp(rng.uniform(np.log(0.02), np.log(0.3)))
    areas = organ.area_faces
    centres = organ.triangles_center
    seed = int(rng.integers(len(organ.faces)))
    d = centres - centres[seed]
    if shape == 'strip':
        axis = np.cross(organ.face_normals[seed], rng.normal(size=3))
        axis /= np.linalg.norm(axis)
        along = d @ axis
        d = np.column_stack([along * 0.3, np.linalg.norm(d - along[:, None] * axis, axis=1)])
    if shape == 'random':
        d = d + rng.normal(scale=0.3 * np.sqrt(share * organ.area), size=d.shape)
    order = np.argsort(np.linalg.norm(d, axis=1))
    chosen = order[:max(8, int(np.searchsorted(np.cumsum(areas[order]), share * organ.area)))]
    # Keep the connected part around the seed.
    keep = np.zeros(len(organ.faces), bool)
    keep[chosen] = True
    adjacency = organ.face_adjacency
    adjacency = adjacency[keep[adjacency[:, 0]] & keep[adjacency[:, 1]]]
    graph = trimesh.graph.connected_components(adjacency, nodes=chosen)
    part = next((c for c in graph if seed in c), chosen)
    return np.sort(np.asarray(part)), shape


def _instrument(eye, centre, size, rng) -> trimesh.Trimesh:
    """A shaft across the line of sight, between the camera and the cue."""
    view = centre - eye
    dist = np.linalg.norm(view)
    view /= dist
    across = np.cross(view, rng.normal(size=3))
    across /= np.linalg.norm(across)
    side = np.cross(view, across)
    mid = eye + view * dist * rng.uniform(0.4, 0.8) + side * rng.uniform(-1, 1) * size
    shaft = make_instrument(0.2, rng.uniform(0.002, 0.005))
    shaft.apply_translation([-0.1, 0, 0])
    R = np.column_stack([across, side, np.cross(across, side)])
    shaft.apply_transform(make_pose(R, mid))
    return shaft


def _visible_mask(organ, cue_idx, shaft, T, camera):
    """The cue's whole silhouette area (on a canvas wider than the image, so that the
    border's cut counts as hidden), its visible mask in the image, the front depth."""
    cue = organ.submesh([cue_idx], append=True)
    pad = camera.width
    K = camera.K.copy()
    K[:2, 2] += pad
    wide = CameraModel(K, camera.dist, camera.width + 2 * pad, camera.height + 2 * pad)
    area = int((rasterize(wide, transform_points(T, cue.vertices), cue.faces,
                          cull_backfaces=False).face_index[0] >= 0).sum())
    verts, faces = organ.vertices, organ.faces
    if shaft is not None:
        verts = np.vstack([verts, shaft.vertices])
        faces = np.vstack([faces, shaft.faces + len(organ.vertices)])
    frags = rasterize(camera, transform_points(T, verts), faces, cull_backfaces=False)
    front = frags.face_index[0]
    is_cue = np.zeros(len(faces), bool)
    is_cue[cue_idx] = True
    return area, (front >= 0) & is_cue[np.maximum(front, 0)], frags.depth[0]


def _export(mesh: trimesh.Trimesh, path: Path, unshared: bool) -> None:
    if unshared:
        v = mesh.vertices[mesh.faces].reshape(-1, 3)
        mesh = trimesh.Trimesh(v, np.arange(len(v)).reshape(-1, 3), process=False)
    mesh.export(path)


def make_varied_cases(out, split: VariedSplit, *,
                      progress: Callable[[int, int], None] | None = None) -> Path:
    """Write ``split`` as ``out/cases.jsonl`` (+ meshes/, masks/, the ground truth with each
    case's factors).

    Returns:
        The path of ``cases.jsonl``.
    """
    out = Path(out)
    if (out / 'cases.jsonl').exists():
        raise OverlayError(f'{out / "cases.jsonl"} exists already; choose an empty folder')
    (out / 'meshes').mkdir(parents=True, exist_ok=True)
    (out / 'masks').mkdir(exist_ok=True)
    targets = {}
    with open(out / 'cases.jsonl', 'w') as cases, open(out / 'ground_truth.jsonl', 'w') as gt:
        for s in range(split.scenes):
            rng = np.random.default_rng([split.seed, s])
            name = f'v{s:04d}'
            organ, family = _organ(rng)
            cue_idx, shape = _cue_faces(organ, rng)
            cue = organ.submesh([cue_idx], append=True)
            boundary = _boundary_loop(cue)
            if boundary is None:
                continue
            unshared = bool(rng.random() < 0.3)
            _export(organ, out / 'meshes' / f'{name}_organ.ply', False)
            _export(cue, out / 'meshes' / f'{name}_cue.ply', unshared)
            targets[name] = np.round(target_points(organ, 100, seed=s), 7).tolist()
            scene = {'family': family, 'organ_faces': int(len(organ.faces)),
                     'cue_shape': shape, 'cue_faces': int(len(cue_idx)),
                     'cue_share': round(float(cue.area / organ.area), 4),
                     'unshared_vertices': unshared}
            _views(organ, cue_idx, cue, boundary, name, scene, split, rng, out, cases, gt)
            if progress:
                progress(s + 1, split.scenes)
    (out / 'targets.json').write_text(json.dumps(targets))
    return out / 'cases.jsonl'


def _views(organ, cue_idx, cue, boundary, name, scene, split, rng, out, cases, gt) -> None:
    normal = (cue.face_normals * cue.area_faces[:, None]).sum(0)
    normal /= np.linalg.norm(normal)
    centre = cue.vertices.mean(0)
    size = float(np.linalg.norm(np.ptp(cue.vertices, axis=0)))
    for c in range(split.views):
        width, height = IMAGES[int(rng.integers(len(IMAGES)))]
        f = rng.uniform(600, 1600) * width / 1280
        K = np.array([[f, 0, width / 2 + rng.uniform(-0.03, 0.03) * width - 0.5],
                      [0, f, height / 2 + rng.uniform(-0.03, 0.03) * height - 0.5], [0, 0, 1]])
        camera = CameraModel(K, np.zeros(5), width, height)
        angle = rng.uniform(0, split.max_angle_deg)
        tilt = np.cross(normal, rng.normal(size=3))
        tilt /= np.linalg.norm(tilt)
        d = Rotation.from_rotvec(tilt * np.radians(angle)).apply(normal)
        distance = rng.uniform(*split.distance_mm) * 1e-3
        eye = centre + d * distance
        if organ.contains(eye[None])[0]:
            continue
        T_world_cam = _look_at(eye, centre + rng.uniform(-0.2, 0.2, 3) * size, rng)
        T = invert_pose(T_world_cam)
        shaft = _instrument(eye, centre, size, rng) if rng.random() < split.instrument_rate \
            else None
        area, mask, depth = _visible_mask(organ, cue_idx, shaft, T, camera)
        seen_px = int(mask.sum())
        if area == 0 or seen_px < split.min_mask_px or seen_px < split.min_visible * area:
            continue
        uv_all, _ = project_points(camera, T, cue.vertices)
        inside = (uv_all[:, 0] >= 0) & (uv_all[:, 0] <= width - 1) & (uv_all[:, 1] >= 0) & \
            (uv_all[:, 1] <= height - 1)
        factors = dict(scene, angle_deg=round(float(angle), 1),
                       distance_mm=round(distance * 1e3, 1), visible=round(seen_px / area, 3),
                       instrument=shaft is not None, border_cut=not bool(inside.all()),
                       focal_px=round(float(f), 1), image=f'{width}x{height}')
        keypoints_3d = _sample_keypoints(boundary, int(rng.integers(8, 17)))
        uv, z = project_points(camera, T, keypoints_3d)
        px = np.round(uv).astype(int)
        ok = (px[:, 0] >= 0) & (px[:, 0] < width) & (px[:, 1] >= 0) & (px[:, 1] < height)
        seen = ok.copy()
        seen[ok] = np.abs(depth[px[ok, 1], px[ok, 0]] - z[ok]) < 1e-3
        mask_file = f'masks/{name}_c{c:02d}.png'
        cv2.imwrite(str(out / mask_file), mask.astype(np.uint8) * 255)
        for n in range(split.repeats):
            k2 = uv[seen].copy()
            if n > 0:
                k2 += rng.normal(scale=split.noise_px, size=k2.shape)
                bad = rng.random(len(k2)) < split.outlier_rate
                k2[bad] += rng.uniform(10, 40, (int(bad.sum()), 2)) * rng.choice(
                    [-1, 1], (int(bad.sum()), 2))
            cid = f'{name}_c{c:02d}_n{n}'
            case = {'id': cid, 'width': width, 'height': height, 'K': K.tolist(),
                    'organ_mesh': f'meshes/{name}_organ.ply',
                    'cue_mesh': f'meshes/{name}_cue.ply', 'mask': mask_file,
                    'keypoints_3d': np.round(keypoints_3d[seen], 7).tolist(),
                    'keypoints_2d': np.round(k2, 3).tolist(),
                    'T_init': np.round(_perturbed(T_world_cam, split, rng), 9).tolist()}
            cases.write(json.dumps(case) + '\n')
            gt.write(json.dumps({'id': cid, 'scene': name, 'T_cam_model':
                                 np.round(T, 12).tolist(),
                                 'factors': dict(factors, noisy_keypoints=n > 0)}) + '\n')
