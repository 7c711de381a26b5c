"""Case files (the patient model and the key-frame initialisation) and cue ray casting.

Convention: everything returned is in metres, whatever the file's ``units``; meshes are in
the model frame; ``keyframe_T_cam_model`` is the manual alignment of the key frame.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
import yaml

from .errors import CaseError, OverlayError
from .geometry import CameraModel, check_rigid, invert_pose, polyline_arc

__all__ = ['Structure', 'Cue', 'Case', 'load_case', 'write_case', 'cast_cue_points',
           'cast_rays', 'cue_ribbon', 'load_mesh', 'MIN_PNP_POINTS']

MIN_PNP_POINTS = 4
MAX_CASE_BYTES = 1 << 20        # a case file is a short YAML document
MAX_MESH_BYTES = 256 << 20      # a mesh larger than this is refused before parsing
_UNITS = {'m': 1.0, 'mm': 1e-3}


@dataclass(frozen=True)
class Structure:
    """One anatomical structure of the patient model."""

    name: str
    mesh: trimesh.Trimesh            # model frame, metres
    color: tuple[float, float, float]  # RGB 0..1
    registration_target: bool = False
    mesh_file: str = ''


@dataclass(frozen=True)
class Cue:
    """A visual cue drawn on the key frame: its key points in pixels."""

    name: str
    points_px: np.ndarray  # (N, 2)
    closed: bool = False
    width_px: float = 10.0


@dataclass(frozen=True)
class Case:
    """One surgery: the model and the key-frame initialisation."""

    path: Path
    structures: tuple[Structure, ...]
    keyframe_index: int
    keyframe_T_cam_model: np.ndarray  # (4, 4), metres
    cues: tuple[Cue, ...]
    extra: dict = field(default_factory=dict)
    # The key frame itself, when it was frozen from a live stream (``keyframe.image``):
    # tracking starts from it instead of from the keyframe.index-th image received.
    keyframe_image: Path | None = None

    @property
    def targets(self) -> tuple[Structure, ...]:
        """Structures that cues are drawn on."""
        return tuple(s for s in self.structures if s.registration_target)

    def target_mesh(self) -> trimesh.Trimesh:
        """All registration targets as one mesh."""
        return trimesh.util.concatenate([s.mesh for s in self.targets])

    @functools.cached_property
    def target_intersector(self) -> trimesh.ray.ray_triangle.RayMeshIntersector:
        """Ray caster on the targets, its search tree built once."""
        intersector = trimesh.ray.ray_triangle.RayMeshIntersector(self.target_mesh())
        intersector.mesh.triangles_tree  # noqa: B018 (builds the tree now)
        return intersector

    @property
    def num_points(self) -> int:
        return sum(len(c.points_px) for c in self.cues)


def _require(mapping, key, where):
    if not isinstance(mapping, dict) or key not in mapping:
        raise CaseError(f'{where}: missing "{key}"')
    return mapping[key]


def load_mesh(path: Path, *, scale: float = 1.0, where: str = 'mesh',
              process: bool = True) -> trimesh.Trimesh:
    """A triangle mesh from PLY/STL/OBJ, checked (exists, readable, has finite triangles)
    and scaled; ``CaseError`` names the problem, prefixed by ``where``."""
    path = Path(path)
    if not path.is_file():
        raise CaseError(f'{where}: mesh file {path} does not exist')
    if path.stat().st_size > MAX_MESH_BYTES:
        raise CaseError(f'{where}: mesh {path} is larger than {MAX_MESH_BYTES >> 20} MiB')
    try:
        # Processed only once checked: processing drops the faces of non-finite vertices
        # without a word, leaving holes in the model.
        mesh = trimesh.load_mesh(path, process=False)
    except Exception as exc:  # trimesh raises many kinds on malformed files
        raise CaseError(f'{where}: mesh {path} cannot be read ({exc})') from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise CaseError(f'{where}: mesh {path} has no triangles')
    if not np.all(np.isfinite(mesh.vertices)):
        raise CaseError(f'{where}: mesh {path} has non-finite vertices')
    if process:
        mesh.process()
    _, per_edge = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
    if np.any(per_edge > 2):
        raise CaseError(f'{where}: mesh {path} is not manifold ({int(np.sum(per_edge > 2))} '
                        'edges shared by more than two faces)')
    mesh.apply_scale(scale)
    return mesh


def _flag(mapping: dict, key: str, default: bool, where: str) -> bool:
    """``mapping[key]`` as a YAML boolean (``true``/``false``): a quoted "false" is not
    taken for true."""
    value = mapping.get(key, default)
    if not isinstance(value, bool):
        raise CaseError(f'{where}.{key} must be true or false, got {value!r}')
    return value


def _color(entry: dict, where: str) -> tuple[float, float, float]:
    color = entry.get('color', [0.9, 0.6, 0.3])
    try:
        rgb = tuple(float(c) for c in color) if isinstance(color, (list, tuple)) else ()
    except (TypeError, ValueError):
        rgb = ()
    if len(rgb) != 3 or not all(0 <= c <= 1 for c in rgb):
        raise CaseError(f'{where}.color must be three numbers in 0..1, got {color!r}')
    return rgb


def _name(entry: dict, default: str, where: str, seen: set) -> str:
    """``entry['name']`` (``default`` when absent): a non-empty text, not one of ``seen``
    (the names before it, which it joins): the overlay's legend and every message tell
    structures and cues apart by it."""
    name = entry.get('name', default)
    if not isinstance(name, str) or not name.strip():
        raise CaseError(f'{where}.name must be a non-empty text, got {name!r}')
    if name in seen:
        raise CaseError(f'{where}.name {name!r} is given twice')
    seen.add(name)
    return name


def _parse_cue(raw, i: int, seen: set) -> Cue:
    where = f'cues[{i}]'
    try:
        pts = np.asarray(_require(raw, 'points_px', where), dtype=np.float64)
    except (TypeError, ValueError):
        raise CaseError(f'{where}.points_px must be a list of [u, v] numbers') from None
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
        raise CaseError(f'{where}.points_px must be a non-empty list of [u, v] pairs')
    if not np.all(np.isfinite(pts)):
        raise CaseError(f'{where}.points_px holds NaN or inf')
    width = raw.get('width_px', 10)
    if isinstance(width, bool) or not isinstance(width, (int, float)) or \
            not np.isfinite(width) or width <= 0:
        raise CaseError(f'{where}.width_px must be a positive number, got {width!r}')
    return Cue(_name(raw, f'cue{i}', where, seen), pts, _flag(raw, 'closed', False, where),
               float(width))


def load_case(path, *, allow_outside: bool = False) -> Case:
    """Load and validate a case file (``case_format: 1``).

    Parsing executes nothing (YAML safe loading, meshes through trimesh's readers), sizes
    are bounded, and mesh paths must stay inside the case's folder.

    Args:
        path: the YAML file; mesh paths in it are relative to its folder.
        allow_outside: accept mesh paths that leave the case's folder.

    Returns:
        The case, in metres.

    Raises:
        CaseError: naming the first problem found.
    """
    path = Path(path)
    if not path.is_file():
        raise CaseError(f'case file {path} does not exist')
    if path.stat().st_size > MAX_CASE_BYTES:
        raise CaseError(f'case file {path} is larger than {MAX_CASE_BYTES >> 10} KiB')
    try:
        raw = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise CaseError(f'case file {path} is not valid YAML ({exc})') from None
    except RecursionError:
        raise CaseError(f'case file {path} nests too deeply to be a case') from None
    if not isinstance(raw, dict):
        raise CaseError(f'case file {path} is not a YAML mapping')
    if type(raw.get('case_format')) is not int or raw.get('case_format') != 1:
        raise CaseError(f'case file {path}: case_format must be 1, got {raw.get("case_format")!r}')
    units = raw.get('units', 'm')
    if not isinstance(units, str) or units not in _UNITS:
        raise CaseError(f'case file {path}: units must be "m" or "mm", got {units!r}')
    scale = _UNITS[units]

    model = _require(raw, 'model', str(path))
    if not isinstance(model, list) or not model:
        raise CaseError(f'case file {path}: model must be a non-empty list of structures')
    structures, names = [], set()
    for i, entry in enumerate(model):
        where = f'{path.name}: model[{i}]'
        if not isinstance(entry, dict):
            raise CaseError(f'{where} must be a mapping (name, mesh, color, ...)')
        name = _name(entry, f'structure{i}', where, names)
        mesh_file = str(_require(entry, 'mesh', where))
        if '\0' in mesh_file:
            raise CaseError(f'{where}: mesh {mesh_file!r} is not a file name')
        folder = path.parent.resolve()
        if not allow_outside and not (folder / mesh_file).resolve().is_relative_to(folder):
            raise CaseError(f'{where}: mesh {mesh_file} lies outside the case folder '
                            f'{path.parent}')
        color = _color(entry, where)
        target = _flag(entry, 'registration_target', False, where)
        structures.append(Structure(
            name=name,
            mesh=load_mesh(path.parent / mesh_file, scale=scale, where=where),
            color=color, registration_target=target, mesh_file=mesh_file))
    if not any(s.registration_target for s in structures):
        raise CaseError(f'case file {path}: no structure has registration_target: true')

    keyframe = _require(raw, 'keyframe', str(path))
    index = _require(keyframe, 'index', 'keyframe')
    if isinstance(index, bool) or not isinstance(index, int) or index < 0:
        raise CaseError(f'keyframe.index must be a non-negative integer, got {index!r}')
    try:
        T = check_rigid(_require(keyframe, 'T_cam_model', 'keyframe'), 'keyframe.T_cam_model')
    except OverlayError as exc:
        raise CaseError(str(exc)) from None
    T = T.copy()
    T[:3, 3] *= scale
    image = keyframe.get('image')
    image_path = None
    if image is not None:
        if '\0' in str(image):
            raise CaseError(f'keyframe.image {str(image)!r} is not a file name')
        image_path = path.parent / str(image)
        folder = path.parent.resolve()
        if not allow_outside and not image_path.resolve().is_relative_to(folder):
            raise CaseError(f'keyframe.image {image} lies outside the case folder {path.parent}')
        if not image_path.is_file():
            raise CaseError(f'keyframe.image {image_path} does not exist')

    cues_raw = _require(raw, 'cues', str(path))
    if not isinstance(cues_raw, list) or not cues_raw:
        raise CaseError(f'case file {path}: cues must be a non-empty list')
    cue_names: set = set()
    cues = tuple(_parse_cue(c, i, cue_names) for i, c in enumerate(cues_raw))
    known = {'case_format', 'units', 'model', 'keyframe', 'cues'}
    return Case(path, tuple(structures), index, T, cues,
                {k: v for k, v in raw.items() if k not in known}, image_path)


def write_case(path, *, structures: list[dict], keyframe_index: int, T_cam_model: np.ndarray,
               cues: list[Cue], extra: dict | None = None) -> None:
    """Write a case file in metres; ``structures`` entries are the YAML model entries."""
    doc = {
        'case_format': 1,
        'units': 'm',
        'model': structures,
        'keyframe': {'index': int(keyframe_index),
                     'T_cam_model': np.asarray(T_cam_model, dtype=float).round(9).tolist()},
        'cues': [{'name': c.name, 'points_px': np.round(c.points_px, 3).tolist(),
                  'closed': c.closed, 'width_px': c.width_px} for c in cues],
    }
    doc.update(extra or {})
    Path(path).write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))


def cast_cue_points(case: Case, camera: CameraModel) -> list[np.ndarray]:
    """3D key points of every cue: nearest hits of the pixel rays on the targets.

    Args:
        case: the case; rays leave the camera at ``keyframe_T_cam_model``.
        camera: intrinsics of the key frame.

    Returns:
        One (N_i, 3) array per cue, model frame, metres.

    Raises:
        CaseError: when a ray misses every registration target (names the point).
    """
    result = []
    for cue in case.cues:
        points = cast_rays(case.target_intersector, case.keyframe_T_cam_model, camera,
                           cue.points_px)
        missed = np.flatnonzero(~np.all(np.isfinite(points), axis=1))
        if missed.size:
            j = int(missed[0])
            u, v = cue.points_px[j]
            raise CaseError(f'cue "{cue.name}" point {j} at ({u:.1f}, {v:.1f}) px: its ray '
                            'misses every registration target at the key-frame pose')
        result.append(points)
    return result


def cast_rays(intersector, T_cam_model: np.ndarray, camera: CameraModel,
              pixels: np.ndarray) -> np.ndarray:
    """Nearest hits (N, 3), model frame, of the rays through ``pixels`` from a camera at
    ``T_cam_model`` on the intersector's mesh (``Case.target_intersector``); NaN on a miss."""
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    if not len(pixels):
        return np.zeros((0, 3))
    T_model_cam = invert_pose(T_cam_model)
    dirs = camera.pixel_rays(pixels) @ T_model_cam[:3, :3].T
    origins = np.repeat(T_model_cam[None, :3, 3], len(dirs), axis=0)
    locations, ray_ids, _ = intersector.intersects_location(origins, dirs,
                                                            multiple_hits=True)
    points = np.full((len(dirs), 3), np.nan)
    if not len(ray_ids):
        return points
    best = np.full(len(dirs), np.inf)
    dist = np.einsum('ij,ij->i', locations - origins[ray_ids], dirs[ray_ids])
    for loc, rid, d in zip(locations, ray_ids, dist):
        if 0 < d < best[rid]:
            best[rid], points[rid] = d, loc
    return points


def cue_ribbon(case: Case, camera: CameraModel, *, spacing_px: float = 8.0
               ) -> tuple[np.ndarray, np.ndarray]:
    """The drawn cues as a 3D ribbon on the model: the stroke's two edges cast onto the
    targets at the key frame, joined by triangles (the mesh a silhouette method renders).

    Args:
        case: the case; rays leave the camera at ``keyframe_T_cam_model``.
        camera: intrinsics of the key frame.
        spacing_px: distance between samples along each stroke.

    Returns:
        ``(vertices (V, 3), faces (F, 3))`` in the model frame, metres.

    Raises:
        CaseError: when a stroke's edge leaves the targets (names the cue).
    """
    verts, faces = [], []
    for cue in case.cues:
        pts = np.asarray(cue.points_px, dtype=np.float64)
        path, arc = polyline_arc(pts, cue.closed)
        if arc[-1] < 1:
            raise CaseError(f'cue "{cue.name}" is too short for a ribbon')
        s = np.linspace(0, arc[-1], max(2, int(np.ceil(arc[-1] / spacing_px)) + 1))
        if cue.closed:
            s = s[:-1]
        centre = np.column_stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])])
        tangent = np.gradient(centre, axis=0) if len(centre) > 2 else np.diff(path, axis=0)
        if cue.closed:
            tangent = np.roll(centre, -1, 0) - np.roll(centre, 1, 0)
        normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
        half = cue.width_px / 2
        edges = cast_rays(case.target_intersector, case.keyframe_T_cam_model, camera,
                          np.vstack([centre - half * normal, centre + half * normal]))
        if not np.all(np.isfinite(edges)):
            raise CaseError(f'cue "{cue.name}": its stroke leaves the registration targets '
                            'at the key-frame pose')
        n, base = len(centre), sum(len(v) for v in verts)
        i = np.arange(n if cue.closed else n - 1)
        j = (i + 1) % n
        faces.append(base + np.vstack([np.column_stack([i, j, n + i]),
                                       np.column_stack([j, n + j, n + i])]))
        verts.append(edges)
    return np.vstack(verts), np.vstack(faces)
