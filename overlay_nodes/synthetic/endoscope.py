"""Endoscope-like rendering of a synthetic scene: headlight, falloff, speculars, noise."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from ..geometry import CameraModel, transform_points
from ..render.raster import rasterize
from .texture import TissueTexture

__all__ = ['SceneObject', 'render_frame', 'EndoscopeOptics']


@dataclass(frozen=True)
class SceneObject:
    """A textured mesh; ``in_camera_frame`` objects (instruments) ignore the camera pose."""

    mesh: trimesh.Trimesh
    texture: TissueTexture
    in_camera_frame: bool = False


@dataclass(frozen=True)
class EndoscopeOptics:
    """Light and sensor of the simulated endoscope."""

    ambient: float = 0.10
    light_distance_m: float = 0.09   # distance at which the headlight gives unit exposure
    shininess: float = 40.0
    vignetting: float = 0.35
    blur_sigma_px: float = 0.6
    noise_sigma: float = 1.2         # grey levels


def render_frame(camera: CameraModel, T_cam_model: np.ndarray, objects: list[SceneObject],
                 rng: np.random.Generator, optics: EndoscopeOptics = EndoscopeOptics(),
                 T_cam_instrument: np.ndarray | None = None,
                 deform: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
    """Render one RGB uint8 frame of the scene at ``T_cam_model``; ``deform`` moves the
    tissue's vertices (model frame) first, its texture moving with it."""
    verts_cam, verts_tex, normals, faces, owner = [], [], [], [], []
    offset = 0
    for i, obj in enumerate(objects):
        T = T_cam_instrument if obj.in_camera_frame else T_cam_model
        if T is None:
            continue
        v = np.asarray(obj.mesh.vertices)
        moved = v if deform is None or obj.in_camera_frame else deform(v)
        verts_cam.append(transform_points(T, moved))
        verts_tex.append(v)
        normals.append(np.asarray(obj.mesh.vertex_normals) @ T[:3, :3].T)
        faces.append(np.asarray(obj.mesh.faces) + offset)
        owner.append(np.full(len(obj.mesh.faces), i))
        offset += len(v)
    verts_cam, verts_tex = np.concatenate(verts_cam), np.concatenate(verts_tex)
    normals, faces, owner = np.concatenate(normals), np.concatenate(faces), np.concatenate(owner)

    frags = rasterize(camera, verts_cam, faces, need_bary=True)
    fid = frags.face_index[0].ravel()
    hit = np.flatnonzero(fid >= 0)
    bary = frags.bary[0].reshape(-1, 3)[hit].astype(np.float64)
    tri = faces[fid[hit]]
    pos = np.einsum('nk,nkj->nj', bary, verts_cam[tri])
    tex = np.einsum('nk,nkj->nj', bary, verts_tex[tri])
    nrm = np.einsum('nk,nkj->nj', bary, normals[tri])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12

    dist = np.linalg.norm(pos, axis=1)
    to_light = -pos / dist[:, None]
    cos = np.clip(np.einsum('ij,ij->i', nrm, to_light), 0, 1)
    falloff = (optics.light_distance_m / dist) ** 2
    albedo = np.zeros((len(hit), 3))
    specular = np.zeros(len(hit))
    obj_of_pixel = owner[fid[hit]]
    for i, obj in enumerate(objects):
        sel = obj_of_pixel == i
        if sel.any():
            albedo[sel] = obj.texture.albedo(tex[sel])
            specular[sel] = obj.texture.specular
    light = albedo * (optics.ambient + (1 - optics.ambient) * cos * falloff)[:, None]
    light += (specular * cos ** optics.shininess * falloff)[:, None]

    H, W = camera.height, camera.width
    img = np.zeros((H * W, 3))
    img[hit] = light
    img = img.reshape(H, W, 3)
    yy, xx = np.mgrid[0:H, 0:W]
    r2 = ((xx - camera.K[0, 2]) ** 2 + (yy - camera.K[1, 2]) ** 2) / (0.25 * (W ** 2 + H ** 2))
    img *= (1 - optics.vignetting * r2)[..., None]
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), optics.blur_sigma_px)
    img = img * 255 + rng.normal(0, optics.noise_sigma, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)
