"""Solid (3D) procedural tissue textures: colour as a function of model-frame position.

A solid texture needs no UV map and is exactly the same tissue from every viewpoint, so
a tracker sees consistent texture while the camera moves.
"""
from __future__ import annotations

import numpy as np
from scipy.ndimage import map_coordinates

__all__ = ['SolidNoise', 'TissueTexture', 'make_tissues']


class SolidNoise:
    """Multi-octave value noise on periodic random lattices (values roughly in 0..1)."""

    def __init__(self, rng: np.random.Generator, cells_m: tuple[float, ...], size: int = 48):
        self.cells = cells_m
        self.lattices = [rng.random((size, size, size)).astype(np.float32) for _ in cells_m]

    def octave(self, points: np.ndarray, i: int) -> np.ndarray:
        coords = (points / self.cells[i]).T
        return map_coordinates(self.lattices[i], coords, order=1, mode='grid-wrap')

    def __call__(self, points: np.ndarray) -> np.ndarray:
        total, weight = 0.0, 0.0
        for i in range(len(self.cells)):
            w = 0.6 ** i
            total = total + w * self.octave(points, i)
            weight += w
        return total / weight


class TissueTexture:
    """Albedo (RGB 0..1) of a tissue: base colour, blotches, vessels and fine speckle."""

    def __init__(self, rng, base, blotch, vessel, *, vessel_density: float = 0.08,
                 specular: float = 0.35, detail: float = 1.0):
        self.base = np.asarray(base, np.float32)
        self.blotch = np.asarray(blotch, np.float32)
        self.vessel = np.asarray(vessel, np.float32)
        self.vessel_density = vessel_density
        self.specular = specular
        self.detail = detail          # contrast of the fine mottling (trackable texture)
        self.coarse = SolidNoise(rng, (0.012, 0.005))
        self.vessels = SolidNoise(rng, (0.006,))
        self.fine = SolidNoise(rng, (0.0011, 0.0005))
        self.mid = SolidNoise(rng, (0.0028,))

    def albedo(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) albedo at model-frame points (N, 3)."""
        blotch = np.clip((self.coarse(points) - 0.35) * 2.2, 0, 1)[:, None]
        color = self.base * (1 - blotch) + self.blotch * blotch
        ridge = 1.0 - np.abs(2.0 * self.vessels(points) - 1.0)
        vessel = np.clip((ridge - (1 - self.vessel_density)) / self.vessel_density, 0, 1)
        color = color * (1 - 0.8 * vessel[:, None]) + self.vessel * 0.8 * vessel[:, None]
        # Fine mottling with strong contrast: what a point tracker locks on to.
        fine = np.clip((self.fine(points) - 0.5) * 3.0 + 0.5, 0, 1)
        mid = np.clip((self.mid(points) - 0.5) * 2.0 + 0.5, 0, 1)
        speckle = 1.0 + self.detail * (0.55 * fine + 0.35 * mid - 0.5)
        return np.clip(color * speckle[:, None], 0, 1)


def make_tissues(rng: np.random.Generator) -> dict[str, TissueTexture]:
    """The tissue textures of a synthetic scene by name."""
    return {
        'prostate': TissueTexture(rng, (0.80, 0.42, 0.36), (0.66, 0.26, 0.24),
                                  (0.45, 0.06, 0.08), vessel_density=0.09, specular=0.2),
        'nvb': TissueTexture(rng, (0.70, 0.33, 0.35), (0.58, 0.22, 0.28), (0.40, 0.05, 0.10),
                             detail=0.5),
        'vesicle': TissueTexture(rng, (0.86, 0.66, 0.55), (0.75, 0.50, 0.42),
                                 (0.55, 0.15, 0.12), detail=0.5),
        'bed': TissueTexture(rng, (0.90, 0.76, 0.50), (0.80, 0.42, 0.32), (0.55, 0.10, 0.08),
                             vessel_density=0.06, detail=0.25),
        'instrument': TissueTexture(rng, (0.56, 0.58, 0.62), (0.46, 0.48, 0.52),
                                    (0.35, 0.36, 0.40), vessel_density=0.01, specular=0.9,
                                    detail=0.2),
    }
