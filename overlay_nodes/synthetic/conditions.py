"""What a real surgery does to the picture beside the camera's path: smoke, motion blur,
exposure changes, and tissue that breathes.

Each is a pure function of the time and of a few numbers of :class:`.surgery.SurgerySpec`,
so that one seed gives one recording. They act on the rendered frame (smoke, blur,
exposure) or on the anatomy's vertices before rendering (breathing); the ground truth
stays the rigid pose, so a deformation is an error no rigid registration can remove.

Convention: pixels ``(u, v)``; model points in metres; times in seconds.
"""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ['smoke_opacity', 'Smoke', 'exposure_gain', 'motion_blur', 'Breathing']

SMOKE_RAMP_S = 0.3           # smoke thickens and clears over this long
EXPOSURE_PERIOD_S = 3.7      # the auto-exposure's slow swing
BREATHING_PERIOD_S = 4.0     # one breath
RIM_M = 0.02
BREATHING_WAVELENGTH_M = 0.12   # three organs long: a mild strain, not ripples


def smoke_opacity(haze: tuple[float, ...], t: float) -> float:
    """The smoke's peak opacity at ``t`` for ``haze = (start, end, opacity)`` (or ())."""
    if len(haze) != 3 or not haze[0] - SMOKE_RAMP_S < t < haze[1] + SMOKE_RAMP_S:
        return 0.0
    start, end, peak = haze
    rise = np.clip((t - start + SMOKE_RAMP_S) / SMOKE_RAMP_S, 0, 1)
    fall = np.clip((end + SMOKE_RAMP_S - t) / SMOKE_RAMP_S, 0, 1)
    return float(peak * min(rise, fall))


class Smoke:
    """Cautery smoke: a bright, patchy veil that drifts across the view."""

    def __init__(self, width: int, height: int, seed: int):
        rng = np.random.default_rng(seed)
        coarse = rng.random((6, 10)).astype(np.float32)
        field = cv2.resize(coarse, (2 * width, 2 * height), interpolation=cv2.INTER_CUBIC)
        self.field = np.clip(0.35 + 0.9 * field, 0, 1)
        self.width, self.height = width, height
        self.colour = np.array([215.0, 210.0, 205.0], np.float32)

    def apply(self, rgb: np.ndarray, opacity: float, t: float) -> np.ndarray:
        """``rgb`` (uint8) seen through smoke of peak ``opacity`` at ``t``."""
        if opacity <= 0:
            return rgb
        dx = int(t * 0.05 * self.width) % self.width
        dy = int(t * 0.03 * self.height) % self.height
        alpha = opacity * self.field[dy:dy + self.height, dx:dx + self.width, None]
        out = rgb.astype(np.float32) * (1 - alpha) + self.colour * alpha
        return np.clip(out, 0, 255).astype(np.uint8)


def exposure_gain(amplitude: float, t: float) -> float:
    """The sensor's gain at ``t``: a slow swing of ``amplitude`` around 1 (0: fixed)."""
    return 1.0 + amplitude * float(np.sin(2 * np.pi * t / EXPOSURE_PERIOD_S + 0.4))


def motion_blur(rgb: np.ndarray, shift_px: np.ndarray) -> np.ndarray:
    """``rgb`` smeared along ``shift_px`` (the image's motion while the shutter is open)."""
    length = float(np.hypot(*shift_px))
    if length < 1.0:
        return rgb
    size = int(np.ceil(length)) | 1
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    d = np.asarray(shift_px, np.float64) / length * (length / 2)
    cv2.line(kernel, (int(round(c - d[0])), int(round(c - d[1]))),
             (int(round(c + d[0])), int(round(c + d[1]))), 1.0, 1, cv2.LINE_AA)
    return cv2.filter2D(rgb, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REPLICATE)


class Breathing:
    """A smooth, periodic deformation of the tissue: the organ's rim (2 cm from its
    centre) moves by about ``amplitude_m`` relative to the centre, which stays put.

    The rigid part of a breath is the camera's motion relative to the organ (in the path
    already); this is the rest: a displacement field that varies slowly across the organ
    (a strain of about ``amplitude / RIM_M``)."""

    def __init__(self, amplitude_m: float, seed: int):
        rng = np.random.default_rng(seed)
        self.amplitude = amplitude_m
        self.dirs = rng.normal(size=(3, 3))
        self.dirs /= np.linalg.norm(self.dirs, axis=1, keepdims=True)
        self.phase = rng.uniform(0, 2 * np.pi, 3)
        self.k = 2 * np.pi / BREATHING_WAVELENGTH_M

    def __call__(self, vertices: np.ndarray, t: float) -> np.ndarray:
        """``vertices`` (N, 3, model frame) at time ``t``."""
        if self.amplitude <= 0:
            return vertices
        breath = np.sin(2 * np.pi * t / BREATHING_PERIOD_S) ** 2
        field = np.sin(self.k * vertices @ self.dirs.T + self.phase) - np.sin(self.phase)
        scale = self.amplitude / (self.k * RIM_M)      # the rim's displacement ~ amplitude
        return vertices + scale * breath * field / np.sqrt(3)
