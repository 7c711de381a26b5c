"""Procedural pelvic anatomy for synthetic surgeries (metres, model frame).

Model frame: origin at the prostate centre, x to the patient's left-right, y from base
(superior, negative) to apex, z posterior (away from an anterior endoscope).
"""
from __future__ import annotations

import numpy as np
import trimesh

__all__ = ['Anatomy', 'make_anatomy', 'make_blob', 'make_tube', 'make_instrument']


class Anatomy:
    """The structures of one synthetic patient plus the tissue bed they rest in."""

    def __init__(self, structures: dict[str, trimesh.Trimesh], bed: trimesh.Trimesh):
        self.structures = structures
        self.bed = bed


def _outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Flip a closed mesh whose faces are wound inwards (negative volume)."""
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _smooth_noise(points: np.ndarray, rng: np.random.Generator, n_waves: int,
                  wavelength: float) -> np.ndarray:
    """Sum of random plane waves: a smooth scalar field with unit-ish amplitude."""
    dirs = rng.normal(size=(n_waves, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    freq = 2 * np.pi / (wavelength * rng.uniform(0.7, 1.3, n_waves))
    phase = rng.uniform(0, 2 * np.pi, n_waves)
    return np.sin(points @ (dirs * freq[:, None]).T + phase).sum(1) / np.sqrt(n_waves)


def make_blob(center, radii, rng, *, subdivisions=3, bumpiness=0.08, wavelength=0.02):
    """A closed, outward-wound ellipsoid with smooth random bumps (an organ-like shape)."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    v = mesh.vertices * np.asarray(radii)
    bump = 1.0 + bumpiness * _smooth_noise(mesh.vertices * np.mean(radii), rng, 6, wavelength)
    mesh.vertices = v * bump[:, None] + np.asarray(center)
    return _outward(mesh)


def make_tube(path: np.ndarray, radius: float, *, sides: int = 12) -> trimesh.Trimesh:
    """A closed tube of constant radius along a polyline (N, 3)."""
    path = np.asarray(path, dtype=np.float64)
    tangents = np.gradient(path, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    ref = np.array([0.0, 0.0, 1.0])
    verts = []
    for p, t in zip(path, tangents):
        a = np.cross(t, ref)
        if np.linalg.norm(a) < 1e-6:
            a = np.cross(t, [1.0, 0.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(t, a)
        ang = np.linspace(0, 2 * np.pi, sides, endpoint=False)
        verts.append(p + radius * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b))
    verts = np.concatenate(verts + [path[:1], path[-1:]])
    n, faces = len(path), []
    for i in range(n - 1):
        for j in range(sides):
            a0, a1 = i * sides + j, i * sides + (j + 1) % sides
            b0, b1 = a0 + sides, a1 + sides
            faces += [[a0, b0, a1], [a1, b0, b1]]
    cap0, cap1 = n * sides, n * sides + 1
    for j in range(sides):
        faces.append([cap0, (j + 1) % sides, j])
        last = (n - 1) * sides
        faces.append([cap1, last + j, last + (j + 1) % sides])
    return _outward(trimesh.Trimesh(verts, np.array(faces), process=True))


def make_anatomy(seed: int = 0) -> Anatomy:
    """Prostate, neurovascular bundles, seminal vesicles, a tumour and the tissue bed."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(0.92, 1.08)
    prostate = make_blob([0, 0, 0], np.array([0.022, 0.018, 0.017]) * s, rng,
                     subdivisions=4, bumpiness=0.06, wavelength=0.03)
    tumour = make_blob([0.008 * s, 0.004 * s, 0.004 * s], [0.0045, 0.004, 0.0038], rng,
                   subdivisions=2, bumpiness=0.1, wavelength=0.008)
    structures = {'prostate': prostate}
    for side, name in ((-1, 'nvb_left'), (1, 'nvb_right')):
        t = np.linspace(-1, 1, 24)
        path = np.column_stack([side * (0.019 - 0.004 * t ** 2) * s,
                                0.024 * t * s,
                                (0.011 + 0.003 * t) * s])
        structures[name] = make_tube(path, 0.0022)
    vesicles = trimesh.util.concatenate([
        make_blob([side * 0.016 * s, -0.02 * s, 0.012 * s], [0.013, 0.006, 0.005], rng,
              subdivisions=2, bumpiness=0.12, wavelength=0.01)
        for side in (-1, 1)])
    structures['seminal_vesicles'] = vesicles
    structures['tumour'] = tumour
    return Anatomy(structures, _make_bed(rng))


def _make_bed(rng: np.random.Generator, half: float = 0.09, cells: int = 72) -> trimesh.Trimesh:
    """The tissue around the prostate: a bumpy bowl behind it, facing -z."""
    g = np.linspace(-half, half, cells + 1)
    x, y = np.meshgrid(g, g)
    r2 = x ** 2 + y ** 2
    z = 0.016 - 2.2 * r2 + 0.003 * _smooth_noise(np.column_stack([x.ravel(), y.ravel(),
                                                                  np.zeros(x.size)]),
                                                 rng, 10, 0.03).reshape(x.shape)
    verts = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    idx = np.arange(verts.shape[0]).reshape(x.shape)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    # Normals by the right-hand rule point to -z, towards the endoscope.
    faces = np.concatenate([np.column_stack([a, c, b]), np.column_stack([b, c, d])])
    return trimesh.Trimesh(verts, faces, process=False)


def make_instrument(length: float = 0.12, radius: float = 0.0045) -> trimesh.Trimesh:
    """A straight instrument shaft along +x from the origin (its tip)."""
    path = np.column_stack([np.linspace(0, length, 8), np.zeros(8), np.zeros(8)])
    return make_tube(path, radius, sides=16)
