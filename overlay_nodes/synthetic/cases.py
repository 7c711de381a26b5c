"""The paper's synthetic experiment: random organs, cues and cameras as single-frame cases.

Built like Bender et al.'s dataset: a random organ-like closed shape (mean size about
26 mm) inside a larger hollow shape (the inflated abdomen, which can occlude), a cue that
is a connected patch of the organ's faces, 15 random camera poses per scene, and filters
that discard a view whose cue is too small, too large, cut by the image border or
occluded. Each kept view gives one case per noise repeat: the key points get pixel noise
and occasional outliers, and the initial pose is the true camera pose moved by U(-5, 5) mm
on each position coordinate and U(-5, 5) deg on each Euler angle.

Convention: the model frame is the scene's frame, metres; the cases follow the contract's
``cases.jsonl``; the truth (``T_cam_model`` per case, target points per scene) is kept in
``ground_truth.jsonl`` and ``targets.json`` beside it.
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
from ..geometry import (CameraModel, invert_pose, make_pose, polyline_arc, project_points,
                        transform_points)
from ..render.raster import rasterize
from .anatomy import make_blob

__all__ = ['CaseSplit', 'SPLITS', 'Scene', 'make_scene', 'make_cases']


@dataclass(frozen=True)
class CaseSplit:
    """How many scenes and noise repeats, and the seed that makes them."""

    scenes: int
    repeats: int
    seed: int
    views: int = 15                   # camera poses tried per scene
    width: int = 1280
    height: int = 720
    keypoints: int = 12               # key points around the cue's boundary
    noise_px: float = 1.0             # key point noise (standard deviation)
    outlier_rate: float = 0.05        # chance a key point is replaced by an outlier
    init_mm: float = 5.0              # initial pose: U(-init_mm, init_mm) per coordinate
    init_deg: float = 5.0             # ... and U(-init_deg, init_deg) per Euler angle
    min_cue_fraction: float = 0.002   # the cue's silhouette covers at least this of the image
    max_cue_fraction: float = 0.08    # ... and at most this
    min_visible: float = 0.97         # a cue less visible than this is occluded: discarded


SPLITS = {
    'param': CaseSplit(scenes=4, repeats=3, seed=1001),
    'test': CaseSplit(scenes=500, repeats=5, seed=2002),
}


@dataclass(frozen=True)
class Scene:
    """An organ with a cue patch inside a hollow abdomen."""

    organ: trimesh.Trimesh
    cue_faces: np.ndarray             # indices into organ.faces
    cue: trimesh.Trimesh              # the patch as its own open mesh
    boundary: np.ndarray              # (M, 3) the patch's boundary loop, in order
    abdomen: trimesh.Trimesh          # wound inwards (its inside faces the camera)
    focal_px: float


def _patch(organ: trimesh.Trimesh, rng: np.random.Generator, faces: int) -> np.ndarray:
    """A connected patch of about ``faces`` faces grown at random from a seed face."""
    neighbours = [[] for _ in range(len(organ.faces))]
    for a, b in organ.face_adjacency:
        neighbours[a].append(b)
        neighbours[b].append(a)
    seed = int(rng.integers(len(organ.faces)))
    chosen, frontier = {seed}, list(neighbours[seed])
    while len(chosen) < faces and frontier:
        f = frontier.pop(int(rng.integers(len(frontier))))
        if f in chosen:
            continue
        chosen.add(f)
        frontier += [n for n in neighbours[f] if n not in chosen]
    return np.array(sorted(chosen))


def _boundary_loop(cue: trimesh.Trimesh) -> np.ndarray | None:
    """The vertices of the patch's longest boundary loop, in order."""
    edges = cue.edges_sorted
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    border = unique[counts == 1]
    if len(border) < 3:
        return None
    nxt: dict[int, list[int]] = {}
    for a, b in border:
        nxt.setdefault(int(a), []).append(int(b))
        nxt.setdefault(int(b), []).append(int(a))
    best: list[int] = []
    seen: set[int] = set()
    for start in nxt:
        if start in seen:
            continue
        loop, prev, cur = [start], None, start
        seen.add(start)
        while True:
            options = [n for n in nxt[cur] if n != prev and n not in seen]
            if not options:
                break
            prev, cur = cur, options[0]
            seen.add(cur)
            loop.append(cur)
        if len(loop) > len(best):
            best = loop
    return cue.vertices[best] if len(best) >= 6 else None


def make_scene(rng: np.random.Generator) -> Scene | None:
    """One random scene; None if its cue came out degenerate (the caller draws again)."""
    radii = 0.013 * rng.uniform(0.75, 1.25, 3)
    organ = make_blob([0, 0, 0], radii, rng, subdivisions=3, bumpiness=0.12,
                      wavelength=0.025)
    organ.apply_transform(make_pose(Rotation.random(random_state=rng).as_matrix(), np.zeros(3)))
    cue_faces = _patch(organ, rng, int(rng.integers(18, 70)))
    cue = organ.submesh([cue_faces], append=True)
    boundary = _boundary_loop(cue)
    if boundary is None:
        return None
    abdomen = make_blob(rng.uniform(-0.03, 0.03, 3), 0.11 * rng.uniform(0.85, 1.15, 3), rng,
                        subdivisions=3, bumpiness=0.18, wavelength=0.07)
    abdomen.invert()
    return Scene(organ, cue_faces, cue, boundary, abdomen, float(rng.uniform(850, 1150)))


def _look_at(eye: np.ndarray, target: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """T_world_cam of a camera at ``eye`` whose optical axis points at ``target``."""
    z = target - eye
    z /= np.linalg.norm(z)
    up = rng.normal(size=3)
    x = np.cross(up - up @ z * z, z)
    x /= np.linalg.norm(x)
    return make_pose(np.column_stack([x, np.cross(z, x), z]), eye)


def _sample_keypoints(boundary: np.ndarray, count: int) -> np.ndarray:
    """``count`` boundary vertices evenly spread by arc length, in order."""
    _, arc = polyline_arc(boundary, closed=True)
    want = np.linspace(0, arc[-1], count, endpoint=False)
    idx = np.unique(np.searchsorted(arc, want).clip(0, len(boundary) - 1))
    return boundary[idx]


def _view(scene: Scene, T_world_cam: np.ndarray, camera: CameraModel, split: CaseSplit):
    """The cue's visible mask at a view, or None if a filter rejects the view."""
    T = invert_pose(T_world_cam)
    uv, depth = project_points(camera, T, scene.cue.vertices)
    if np.any(depth <= 0.01) or np.any(uv < 2) or np.any(uv[:, 0] > camera.width - 3) \
            or np.any(uv[:, 1] > camera.height - 3):
        return None
    full = rasterize(camera, transform_points(T, scene.cue.vertices), scene.cue.faces,
                     cull_backfaces=False).face_index[0] >= 0
    area = int(full.sum())
    if not split.min_cue_fraction <= area / full.size <= split.max_cue_fraction:
        return None
    verts = np.vstack([scene.organ.vertices, scene.abdomen.vertices])
    faces = np.vstack([scene.organ.faces, scene.abdomen.faces + len(scene.organ.vertices)])
    frags = rasterize(camera, transform_points(T, verts), faces)
    front = frags.face_index[0]
    is_cue = np.zeros(len(faces), bool)
    is_cue[scene.cue_faces] = True
    visible = full & (front >= 0) & is_cue[np.maximum(front, 0)]
    if visible.sum() < split.min_visible * area:   # hidden by a fold or the abdomen
        return None
    return T, visible, frags.depth[0]


def _perturbed(T_world_cam: np.ndarray, split: CaseSplit, rng: np.random.Generator):
    """The initial guess: the camera pose moved by U(+-init_mm) and U(+-init_deg)."""
    R = T_world_cam[:3, :3] @ Rotation.from_euler(
        'xyz', rng.uniform(-split.init_deg, split.init_deg, 3), degrees=True).as_matrix()
    c = T_world_cam[:3, 3] + rng.uniform(-split.init_mm, split.init_mm, 3) * 1e-3
    return invert_pose(make_pose(R, c))


def make_cases(out, split: CaseSplit, *, progress: Callable[[int, int], None] | None = None,
               first_scene: int = 0) -> Path:
    """Write ``split`` as ``out/cases.jsonl`` (+ meshes/, masks/, the ground truth).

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
        for s in range(first_scene, first_scene + split.scenes):
            rng = np.random.default_rng([split.seed, s])
            scene = None
            while scene is None:
                scene = make_scene(rng)
            name = f's{s:04d}'
            scene.organ.export(out / 'meshes' / f'{name}_organ.ply')
            scene.cue.export(out / 'meshes' / f'{name}_cue.ply')
            targets[name] = np.round(target_points(scene.organ, 100, seed=s), 7).tolist()
            _write_views(scene, name, split, rng, out, cases, gt)
            if progress:
                progress(s - first_scene + 1, split.scenes)
    (out / 'targets.json').write_text(json.dumps(targets))
    return out / 'cases.jsonl'


def _write_views(scene, name, split, rng, out, cases, gt) -> None:
    K = np.array([[scene.focal_px, 0, (split.width - 1) / 2],
                  [0, scene.focal_px, (split.height - 1) / 2], [0, 0, 1]])
    camera = CameraModel(K, np.zeros(5), split.width, split.height)
    normal = scene.cue.face_normals.mean(0)
    normal /= np.linalg.norm(normal)
    centre = scene.cue.vertices.mean(0)
    inside = trimesh.Trimesh(scene.abdomen.vertices, scene.abdomen.faces[:, ::-1])
    keypoints_3d = _sample_keypoints(scene.boundary, split.keypoints)
    for c in range(split.views):
        d = normal + rng.normal(scale=0.45, size=3)
        eye = centre + d / np.linalg.norm(d) * rng.uniform(0.05, 0.12)
        if not inside.contains(eye[None])[0] or scene.organ.contains(eye[None])[0]:
            continue
        T_world_cam = _look_at(eye, centre + rng.uniform(-0.006, 0.006, 3), rng)
        view = _view(scene, T_world_cam, camera, split)
        if view is None:
            continue
        T, mask, depth = view
        uv, z = project_points(camera, T, keypoints_3d)
        px = np.round(uv).astype(int)
        seen = np.abs(depth[px[:, 1], px[:, 0]] - z) < 1e-3
        mask_file = f'masks/{name}_c{c:02d}.png'
        cv2.imwrite(str(out / mask_file), mask.astype(np.uint8) * 255)
        for n in range(split.repeats):
            k2 = uv[seen] + rng.normal(scale=split.noise_px, size=(int(seen.sum()), 2))
            bad = rng.random(len(k2)) < split.outlier_rate
            k2[bad] += rng.uniform(10, 40, (int(bad.sum()), 2)) * rng.choice([-1, 1], (
                int(bad.sum()), 2))
            cid = f'{name}_c{c:02d}_n{n}'
            case = {'id': cid, 'width': split.width, 'height': split.height,
                    'K': K.tolist(), 'organ_mesh': f'meshes/{name}_organ.ply',
                    'cue_mesh': f'meshes/{name}_cue.ply', 'mask': mask_file,
                    'keypoints_3d': np.round(keypoints_3d[seen], 7).tolist(),
                    'keypoints_2d': np.round(k2, 3).tolist(),
                    'T_init': np.round(_perturbed(T_world_cam, split, rng), 9).tolist()}
            cases.write(json.dumps(case) + '\n')
            gt.write(json.dumps({'id': cid, 'scene': name,
                                 'T_cam_model': np.round(T, 12).tolist()}) + '\n')
