"""Small pictures of meshes without a display: Open3D raycasting (Embree), Lambert shading.

``shade`` renders one mesh from one orthographic view; the figure helpers lay several out
with matplotlib for the README (template, raw-scan grid, pose library overview).
"""

from __future__ import annotations

import numpy as np


def look_rotation(direction, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``(3, 3)`` camera-to-world rotation looking along ``direction`` (OpenCV: x right,
    y down, z forward)."""
    f = np.asarray(direction, dtype=np.float64)
    f = f / np.linalg.norm(f)
    up = np.asarray(up, dtype=np.float64)
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-6:
        r = np.cross(f, [0.0, 1.0, 0.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    return np.stack([r, d, f], axis=1)


def shade(verts, faces, direction, up=(0.0, 0.0, 1.0), size: int = 320, pad: float = 0.06,
          color=(0.86, 0.68, 0.58), extent: float | None = None, centre=None) -> np.ndarray:
    """``(size, size, 4)`` float RGBA image of a mesh seen along ``direction`` (orthographic).

    Background transparent; the light comes from the camera, slightly from above."""
    import open3d as o3d

    verts = np.asarray(verts, dtype=np.float32)
    R = look_rotation(direction, up)
    centre = verts.mean(0) if centre is None else np.asarray(centre)
    local = (verts - centre) @ R
    if extent is None:
        extent = np.abs(local[:, :2]).max() * (1 + pad)
    u = (np.arange(size) + 0.5) / size * 2 - 1
    gx, gy = np.meshgrid(u * extent, u * extent)
    depth0 = local[:, 2].min() - 10
    origins = centre + gx[..., None] * R[:, 0] + gy[..., None] * R[:, 1] + depth0 * R[:, 2]
    dirs = np.broadcast_to(R[:, 2], origins.shape)
    rays = np.concatenate([origins, dirs], -1).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy()
    n = hit["primitive_normals"].numpy()
    mask = np.isfinite(t)
    light = -(R[:, 2] - 0.5 * R[:, 1] + 0.3 * R[:, 0])
    light /= np.linalg.norm(light)
    lam = np.abs((n * light).sum(-1))
    img = np.zeros((size, size, 4))
    img[..., :3] = np.asarray(color) * (0.25 + 0.75 * lam[..., None])
    img[..., 3] = mask
    img[~mask, :3] = 1.0
    return img
