"""2D-3D registration of a cue by its silhouette: the paper's Adam loop and a faster LM one.

Convention:
    Poses are ``T_cam_model`` 4x4 (metres, OpenCV optical frame); masks are (H, W) arrays
    whose nonzero pixels are the cue; key points are pixels ``(u, v)``.

The paper's method (method ``silhouette``, :func:`fit_adam`): the cue's soft silhouette is
rendered (plain SoftRas) on a grid around the cue, compared with the target mask by mean
squared error, and the pose (translation and 6D rotation) optimised with Adam; the pose of
the lowest loss is the result.

The refinement of this project (methods ``lm`` and ``hybrid``, :func:`fit_lm`): the
renderer without seams and the mask in the render's own edge profile, with
Levenberg-Marquardt steps on the per-pixel residuals (the Jacobian by finite differences,
six renders), coarse to fine in grid size and blur, so a few tens of renders replace
hundreds, the wide blur of the first levels reaches a far start and the sharp last level
keeps the edges. Tracked key points, when given, join the residuals with a robust (Huber)
weight: they fix the cue's in-plane rotation that a symmetric silhouette cannot.

The mask is only the *visible* part of the cue. The refinement compares only the pixels
it can trust (:meth:`SilhouetteProblem.trusted`): inside the image, not behind the organ
(when its mesh is given), and, after the first level, not where the cue should be seen
deep inside its silhouette but the mask is empty (an instrument or another unknown
occluder); each with a band of the blur's reach around it, where the mask's edge is the
occluder's and not the cue's.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from ..errors import RegistrationError
from ..geometry import CameraModel, is_rigid, make_pose
from ..render.raster import rasterize
from .soft_render import (Grid, SoftSilhouetteRenderer, axis_angle_to_matrix,
                          grid_intrinsics, matrix_to_rotation_6d, project,
                          rotation_6d_to_matrix)

__all__ = ['AdamSettings', 'LMSettings', 'SilhouetteProblem', 'SilhouetteResult', 'preload',
           'fit_adam', 'fit_lm']

_REACH = 3.0      # the blur's reach, in sqrt(sigma): beyond it an edge does not show


@dataclass(frozen=True)
class AdamSettings:
    """The paper's optimisation: fixed grid and blur, Adam on translation + 6D rotation."""

    grid_px: int = 256               # long side of the render grid
    steps: int = 100
    # From ``overlay-tune --method silhouette --trials 10 --limit 12`` on the param split,
    # as the paper tuned: the cost fell from 0.0105 (sigma 2, 5e-4 m, 5e-3) to 0.0096.
    sigma: float = 2.5               # blur, squared grid pixels
    lr_translation: float = 3e-4     # metres per step (Adam's step size)
    lr_rotation: float = 8.5e-3      # per step, on the 6D entries
    margin: float = 0.3              # grid margin around the cue, of its size


@dataclass(frozen=True)
class LMSettings:
    """Coarse-to-fine Levenberg-Marquardt: one (grid_px, sigma, iterations) per level."""

    levels: tuple[tuple[int, float, int], ...] = ((48, 2.0, 4), (96, 1.0, 3), (192, 0.5, 3))
    keypoint_weight: float = 1.0     # per key point residual, in grid pixels, vs per pixel
    prior_weight: float = 1.0        # a deviation of one prior sigma from the start pose costs
                                     # this squared, per degree of freedom
    prior_rotation_deg: float = 5.0  # the start pose's uncertainty (the paper's +-5 deg)
    prior_translation_m: float = 0.005
    huber_px: float = 2.0            # key point residuals beyond this (grid px) count linearly
    damping: float = 1e-3            # initial lambda, relative to diag(J^T J)
    margin: float = 0.3
    occlusion_px: float = 0.5        # an unexplained empty region this deep (grid px) inside
                                     # the cue's silhouette is taken for an occluder
    occlusion_from_level: int = 1    # looked for from this level on (once the cue is near)
    min_step: float = 1e-7           # stop a level when the step is this small (rad or m)
    align_centroid: bool = True      # start by turning the silhouette's centroid onto the mask's
    fd_step: float = 2e-5            # finite-difference step of the Jacobian (rad, m)
    matched_target: bool = True      # compare with the mask given the render's edge profile


@dataclass(frozen=True)
class SilhouetteResult:
    """The pose of the lowest loss and how it was reached."""

    T_cam_model: np.ndarray
    loss: float                      # the method's own loss at T_cam_model
    iou: float                       # hard IoU of the rendered cue and the mask, on the grid
    renders: int                     # silhouette renders spent
    history: tuple[float, ...] = field(default=(), repr=False)


class SilhouetteProblem:
    """One frame: a cue mesh, a camera, a target mask and optionally key points.

    Args:
        vertices, faces: the cue mesh (model frame, metres).
        K: (3, 3) intrinsics of the image.
        mask: (H, W) target mask of the image.
        keypoints_3d, keypoints_2d: optional (N, 3) / (N, 2) correspondences.
        seamless: render only outline edges blurred (False: plain SoftRas, as the paper's
            PyTorch3D shader).
        occluder: optional ``(vertices, faces)`` of a closed mesh around the cue (the organ
            it lies on, model frame): where it is nearer than the cue, the cue is hidden.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, K: np.ndarray,
                 mask: np.ndarray, *, keypoints_3d: np.ndarray | None = None,
                 keypoints_2d: np.ndarray | None = None, seamless: bool = True,
                 occluder: tuple[np.ndarray, np.ndarray] | None = None):
        self.K = np.asarray(K, dtype=np.float64)
        self.mask = np.asarray(mask) > 0
        if not self.mask.any():
            raise RegistrationError('the target mask has no pixels')
        self.renderer = SoftSilhouetteRenderer(vertices, faces, seamless=seamless)
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces)
        self.centroid = self.vertices.mean(0)
        self.occluder = None if occluder is None else (
            np.asarray(occluder[0], np.float64), np.asarray(occluder[1]))
        self.keypoints_3d = self.keypoints_2d = None
        if keypoints_3d is not None and keypoints_2d is not None and len(keypoints_3d):
            k3 = np.asarray(keypoints_3d, np.float64).reshape(-1, 3)
            k2 = np.asarray(keypoints_2d, np.float64).reshape(-1, 2)
            ok = np.all(np.isfinite(k3), 1) & np.all(np.isfinite(k2), 1)
            self.keypoints_3d, self.keypoints_2d = k3[ok], k2[ok]
        v, u = np.nonzero(self.mask)
        self.mask_box = (u.min(), v.min(), u.max(), v.max())
        self._sdt: np.ndarray | None = None
        self._sdt_origin = (0, 0)

    def grid(self, T: np.ndarray, long_side: int, margin: float) -> Grid:
        """The grid around the mask and the cue projected at ``T``."""
        p = self.vertices @ T[:3, :3].T + T[:3, 3]
        if np.any(p[:, 2] <= 1e-3):
            raise RegistrationError('the cue is behind the camera at the start pose')
        uv = p[:, :2] / p[:, 2:] @ self.K[:2, :2].T + self.K[:2, 2]
        box = (min(self.mask_box[0], uv[:, 0].min()), min(self.mask_box[1], uv[:, 1].min()),
               max(self.mask_box[2], uv[:, 0].max()), max(self.mask_box[3], uv[:, 1].max()))
        return Grid.around(box, long_side, margin=margin)

    @torch.no_grad()
    def render_at(self, T: np.ndarray, grid: Grid, sigma: float) -> torch.Tensor:
        """The cue's soft silhouette (H, W) at pose ``T`` on ``grid``, without gradients."""
        return self.renderer(torch.tensor(T[:3, :3], dtype=torch.float32),
                             torch.tensor(T[:3, 3], dtype=torch.float32),
                             torch.tensor(grid_intrinsics(self.K, grid), dtype=torch.float32),
                             grid.width, grid.height, sigma)

    def target(self, grid: Grid) -> torch.Tensor:
        """The mask averaged over each grid pixel's footprint (H, W) in [0, 1]."""
        k = int(np.clip(np.ceil(1.0 / grid.scale), 1, 6))
        s = grid.scale * k
        M = np.array([[s, 0, s * (0.5 - grid.u0) - 0.5],
                      [0, s, s * (0.5 - grid.v0) - 0.5]])
        fine = cv2.warpAffine(self.mask.astype(np.float32), M, (grid.width * k, grid.height * k),
                              flags=cv2.INTER_NEAREST, borderValue=0)
        coarse = cv2.resize(fine, (grid.width, grid.height), interpolation=cv2.INTER_AREA)
        return torch.from_numpy(coarse)

    def matched_target(self, grid: Grid, sigma: float) -> torch.Tensor:
        """The mask given the renderer's own edge profile (H, W): ``sigmoid(+-d^2/sigma)``
        of each grid pixel's signed distance ``d`` (grid px) to the mask's outline.

        A soft render and a box-filtered mask disagree at every corner of the outline (the
        render's coverage falls off with the distance to the corner, the box filter's does
        not), which biases the pose by a few tenths of a millimetre; this target has the
        render's profile everywhere, so the residual vanishes at the true pose.
        """
        sdt = self._signed_distance()
        ij = np.stack(np.meshgrid(np.arange(grid.width), np.arange(grid.height)), -1)
        uv = grid.to_image(ij.reshape(-1, 2)) - np.array(self._sdt_origin)
        mx = np.ascontiguousarray(uv[:, 0].reshape(grid.height, grid.width), np.float32)
        my = np.ascontiguousarray(uv[:, 1].reshape(grid.height, grid.width), np.float32)
        d = cv2.remap(sdt, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                      borderValue=-1e4) * grid.scale
        return torch.sigmoid(torch.from_numpy(np.sign(d) * d * d / sigma).float())

    def trusted(self, T: np.ndarray, grid: Grid, sigma: float, *,
                unexplained: float = 0.0) -> np.ndarray:
        """(H, W) bool: the grid pixels whose mask value says something about the pose ``T``.

        Left out, each with a band of the blur's reach: pixels outside the image; pixels
        where the occluder mesh is nearer than the cue; with ``unexplained`` > 0, pixels of
        an empty mask region that lies more than ``unexplained`` grid px inside the cue's
        silhouette at ``T`` (far from its outline, so not a misalignment).
        """
        ij = np.stack(np.meshgrid(np.arange(grid.width), np.arange(grid.height)), -1)
        uv = grid.to_image(ij.reshape(-1, 2)).reshape(grid.height, grid.width, 2)
        h, w = self.mask.shape
        inside = (uv[..., 0] > -0.5) & (uv[..., 0] < w - 0.5) & (uv[..., 1] > -0.5) & \
            (uv[..., 1] < h - 0.5)
        bad = ~inside
        if self.occluder is not None or unexplained > 0:
            camera = CameraModel(grid_intrinsics(self.K, grid), np.zeros(5), grid.width,
                                 grid.height)
            cue = rasterize(camera, self.vertices @ T[:3, :3].T + T[:3, 3], self.faces,
                            cull_backfaces=False)
            covered = cue.face_index[0] >= 0
            if self.occluder is not None:
                v, f = self.occluder
                organ = rasterize(camera, v @ T[:3, :3].T + T[:3, 3], f).depth[0]
                # The cue lies on the occluder: it is hidden where the occluder's surface is
                # clearly nearer (a tolerance for the two meshes' rounding).
                bad |= covered & (organ < cue.depth[0] * (1 - 2e-3))
            if unexplained > 0:
                depth_in = cv2.distanceTransform(covered.astype(np.uint8), cv2.DIST_L2, 3)
                empty = self.target(grid).numpy() < 0.5
                bad |= empty & (depth_in > unexplained)
        band = int(np.ceil(_REACH * np.sqrt(sigma))) + 1
        bad = cv2.dilate(bad.astype(np.uint8), np.ones((2 * band + 1, 2 * band + 1), np.uint8))
        return bad == 0

    def _signed_distance(self) -> np.ndarray:
        """Signed distance (image px, positive inside) to the outline, on a crop."""
        if self._sdt is None:
            u0, v0, u1, v1 = self.mask_box
            pad = int(0.6 * max(u1 - u0, v1 - v0)) + 16
            x0, y0 = max(0, u0 - pad), max(0, v0 - pad)
            crop = self.mask[y0:v1 + pad + 1, x0:u1 + pad + 1].astype(np.uint8)
            inside = cv2.distanceTransform(crop, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
            outside = cv2.distanceTransform(1 - crop, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
            # Distances run from pixel centres; the outline lies half a pixel beyond them.
            self._sdt = np.where(crop > 0, inside - 0.5, 0.5 - outside).astype(np.float32)
            self._sdt_origin = (x0, y0)
        return self._sdt


def _iou(render: torch.Tensor, target: torch.Tensor,
         trusted: torch.Tensor | None = None) -> float:
    a, b = render.detach() > 0.5, target > 0.5
    if trusted is not None:
        a, b = a & trusted, b & trusted
    union = int((a | b).sum())
    return float((a & b).sum()) / union if union else 0.0


def _pose(R: torch.Tensor, t: torch.Tensor) -> np.ndarray:
    return make_pose(R.detach().double().numpy(), t.detach().double().numpy())


def preload() -> None:
    """Load what the first fit would: building the first optimiser imports
    ``torch._dynamo``, seconds of imports that should not fall on a frame."""
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])


def fit_adam(problem: SilhouetteProblem, T_init: np.ndarray,
             settings: AdamSettings = AdamSettings()) -> SilhouetteResult:
    """The paper's method: MSE of soft silhouettes, Adam on ``t`` and the 6D rotation.

    Returns:
        The pose of the lowest loss seen (the start pose if no step improved it).
    """
    T_init = np.asarray(T_init, dtype=np.float64)
    grid = problem.grid(T_init, settings.grid_px, settings.margin)
    K = torch.tensor(grid_intrinsics(problem.K, grid), dtype=torch.float32)
    target = problem.target(grid)
    t = torch.nn.Parameter(torch.tensor(T_init[:3, 3], dtype=torch.float32))
    r6 = torch.nn.Parameter(matrix_to_rotation_6d(torch.tensor(T_init[:3, :3],
                                                               dtype=torch.float32)))
    opt = torch.optim.Adam([{'params': [t], 'lr': settings.lr_translation},
                            {'params': [r6], 'lr': settings.lr_rotation}])
    best = (np.inf, T_init, 0.0)
    history = []
    for _ in range(settings.steps + 1):
        opt.zero_grad()
        R = rotation_6d_to_matrix(r6)
        render = problem.renderer(R, t, K, grid.width, grid.height, settings.sigma)
        loss = torch.mean((render - target) ** 2)
        value = float(loss.detach())
        history.append(value)
        if value < best[0]:
            best = (value, _pose(R, t), _iou(render, target))
        loss.backward()
        opt.step()
    return SilhouetteResult(best[1], best[0], best[2], settings.steps + 1, tuple(history))


class _Residuals:
    """Residuals of one LM level as a function of a 6-vector update (rotation about the
    cue's centroid in the camera frame, then translation)."""

    def __init__(self, problem: SilhouetteProblem, T: np.ndarray, grid: Grid, sigma: float,
                 settings: LMSettings, T_prior: np.ndarray, *, unexplained: float = 0.0):
        self.problem, self.grid, self.sigma = problem, grid, sigma
        self.trusted = torch.from_numpy(problem.trusted(T, grid, sigma,
                                                        unexplained=unexplained)).reshape(-1)
        self.weight = self.trusted.float()
        # The start pose as a weak prior: rotation deviation (first order in the update)
        # and the displacement of the cue's centroid.
        self.prior = None
        if settings.prior_weight > 0:
            dR = T[:3, :3] @ T_prior[:3, :3].T
            w0 = cv2.Rodrigues(dR)[0].ravel()
            c_prior = T_prior[:3, :3] @ problem.centroid + T_prior[:3, 3]
            scale = np.r_[np.full(3, np.radians(settings.prior_rotation_deg)),
                          np.full(3, settings.prior_translation_m)]
            self.prior = (torch.tensor(np.r_[w0, -c_prior], dtype=torch.float32),
                          torch.tensor(settings.prior_weight / scale, dtype=torch.float32))
        self.R0 = torch.tensor(T[:3, :3], dtype=torch.float32)
        self.t0 = torch.tensor(T[:3, 3], dtype=torch.float32)
        self.c = torch.tensor(T[:3, :3] @ problem.centroid + T[:3, 3], dtype=torch.float32)
        self.K = torch.tensor(grid_intrinsics(problem.K, grid), dtype=torch.float32)
        self.target = (problem.matched_target(grid, sigma) if settings.matched_target
                       else problem.target(grid)).reshape(-1)
        self.kp_weight = None
        if problem.keypoints_3d is not None and settings.keypoint_weight > 0:
            self.k3 = torch.tensor(problem.keypoints_3d, dtype=torch.float32)
            self.k2 = torch.tensor(grid.from_image(problem.keypoints_2d), dtype=torch.float32)
            self.kp_weight = settings.keypoint_weight
            self.huber = settings.huber_px

    def pose(self, xi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dR = axis_angle_to_matrix(xi[:3])
        return dR @ self.R0, dR @ (self.t0 - self.c) + self.c + xi[3:]

    def __call__(self, xi: torch.Tensor) -> torch.Tensor:
        R, t = self.pose(xi)
        render = self.problem.renderer(R, t, self.K, self.grid.width, self.grid.height,
                                       self.sigma)
        res = (render.reshape(-1) - self.target) * self.weight
        if self.kp_weight is not None:
            d = project(self.k3, R, t, self.K)[0] - self.k2
            # Huber as iteratively reweighted least squares: the weight is held constant.
            err = d.detach().norm(dim=1, keepdim=True).clamp_min(1e-9)
            w = self.kp_weight * torch.where(err > self.huber, torch.sqrt(self.huber / err),
                                             torch.ones_like(err))
            res = torch.cat([res, (w * d).reshape(-1)])
        if self.prior is not None:
            offset, weight = self.prior
            dev = torch.cat([xi[:3], self.c + xi[3:]]) + offset
            res = torch.cat([res, weight * dev])
        return res


def _jacobian(res: _Residuals, xi: torch.Tensor, r: torch.Tensor, step: float) -> torch.Tensor:
    """(P, 6) Jacobian by forward differences: six renders, several times cheaper on the
    CPU than forward-mode autodiff through the sparse renderer (its gradient is checked
    separately)."""
    eye = torch.eye(6) * step
    return torch.stack([(res(xi + e) - r) / step for e in eye], 1).double()


@torch.no_grad()
def _lm_level(res: _Residuals, settings: LMSettings, iterations: int
              ) -> tuple[np.ndarray, float, int]:
    xi = torch.zeros(6)
    r = res(xi)
    cost = float((r * r).sum())
    lam, renders = settings.damping, 1
    for _ in range(iterations):
        J = _jacobian(res, xi, r, settings.fd_step)
        renders += 6
        H = J.T @ J
        g = J.T @ r.double()
        while True:
            A = H + lam * torch.diag(torch.diag(H).clamp_min(1e-12))
            step = -torch.linalg.solve(A, g).float()
            trial = xi + step
            r_new = res(trial)
            renders += 1
            cost_new = float((r_new * r_new).sum())
            if cost_new < cost:
                xi, r, cost, lam = trial, r_new, cost_new, max(lam / 3, 1e-7)
                break
            lam *= 8
            if lam > 1e6:
                break
        if lam > 1e6 or float(step.norm()) < settings.min_step:
            break
    R, t = res.pose(xi)
    return _pose(R, t), cost, renders


def _centroid(image: np.ndarray, grid: Grid) -> np.ndarray:
    """Centroid (image px) of a coverage on ``grid``."""
    m = cv2.moments(image.astype(np.float32))
    if m['m00'] <= 1e-6:
        raise RegistrationError('the cue projects to no pixel at the start pose')
    return grid.to_image(np.array([[m['m10'] / m['m00'], m['m01'] / m['m00']]]))[0]


def align_centroid(problem: SilhouetteProblem, T: np.ndarray, *, grid_px: int = 96,
                   sigma: float = 0.5) -> np.ndarray:
    """Turn the camera about its centre until the cue's silhouette has the mask's centroid,
    both measured over the pixels :meth:`SilhouetteProblem.trusted` keeps.

    Only the centroid: the mask may be a part of the cue (hidden by the organ, an
    instrument or the border), and then its area and principal axes are not the cue's;
    matching them too moved partly hidden cues' starts far off.
    """
    grid = problem.grid(T, grid_px, 0.3)
    trusted = problem.trusted(T, grid, sigma)
    c_r = _centroid(problem.render_at(T, grid, sigma).numpy() * trusted, grid)
    c_t = _centroid(problem.target(grid).numpy() * trusted, grid)
    Kinv = np.linalg.inv(problem.K)
    r_r, r_t = (Kinv @ np.r_[c, 1.0] for c in (c_r, c_t))
    r_r, r_t = r_r / np.linalg.norm(r_r), r_t / np.linalg.norm(r_t)
    axis = np.cross(r_r, r_t)
    angle = np.arctan2(np.linalg.norm(axis), r_r @ r_t)
    turn = cv2.Rodrigues(axis / max(np.linalg.norm(axis), 1e-12) * angle)[0]
    return make_pose(turn @ T[:3, :3], turn @ T[:3, 3])


def fit_lm(problem: SilhouetteProblem, T_init: np.ndarray,
           settings: LMSettings = LMSettings()) -> SilhouetteResult:
    """Coarse-to-fine Levenberg-Marquardt on soft-silhouette (and key point) residuals.

    Returns:
        The refined pose; ``loss`` is the last level's mean squared silhouette residual.
    """
    T = T_prior = np.asarray(T_init, dtype=np.float64)
    renders, history = 0, []
    if settings.align_centroid:
        T = align_centroid(problem, T)
        renders += 1
    grid = res = None
    for level, (long_side, sigma, iterations) in enumerate(settings.levels):
        grid = problem.grid(T, long_side, settings.margin)
        # Unknown occluders are looked for once the cue is near (from a far start, after
        # the first level).
        res = _Residuals(problem, T, grid, sigma, settings, T_prior,
                         unexplained=settings.occlusion_px * long_side / settings.levels[0][0]
                         if level >= settings.occlusion_from_level else 0.0)
        T, cost, n = _lm_level(res, settings, iterations)
        renders += n
        history.append(cost)
        if not is_rigid(T, tol=1e-4):
            raise RegistrationError('the silhouette refinement diverged')
    # The last level's target, at the pose it reached, over the pixels it trusted.
    render = problem.render_at(T, grid, settings.levels[-1][1]).reshape(-1)
    loss = float(torch.mean(((render - res.target) * res.weight) ** 2))
    return SilhouetteResult(T, loss, _iou(render, res.target, res.trusted), renders + 1,
                            tuple(history))
