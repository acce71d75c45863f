"""Ground-truth depth maps by ray casting with Open3D's ``RaycastingScene`` (Embree).

The rays of every pixel of every view are built at once in NumPy (one matmul per view
batch, no per-pixel Python), cast in one call, and the hit distance is the depth
directly: each ray's direction is ``R^T K^-1 (u, v, 1)``, whose camera-space z is 1, so
the distance along it in its own units is camera-space z in mm.
"""

from __future__ import annotations

import numpy as np

from dhmlite.checks import check_finite, check_shape
from dhmlite.errors import InputError
from dhmlite.render.cameras import Cameras


def pixel_grid(height: int, width: int, dtype=np.float32) -> np.ndarray:
    """``(H * W, 3)`` homogeneous pixel centres ``(u, v, 1)``, row-major (``[v, u]``)."""
    v, u = np.divmod(np.arange(height * width, dtype=np.int64), width)
    return np.stack([u, v, np.ones_like(u)], axis=1).astype(dtype)


def camera_rays(cameras: Cameras, dtype=np.float32) -> np.ndarray:
    """``(N, H, W, 6)`` rays ``[origin, direction]`` of every pixel of every view (world, mm).

    The direction of pixel ``[v, u]`` is ``R^T K^-1 (u, v, 1)`` (unit camera z). Built as
    one batched matmul (torch, on all CPU threads), no per-pixel Python.
    """
    import torch

    n, h, w = len(cameras), cameras.height, cameras.width
    tdt = {np.dtype(np.float32): torch.float32, np.dtype(np.float64): torch.float64}[np.dtype(dtype)]
    rays = torch.empty((n, h * w, 6), dtype=tdt)
    rays[..., :3] = torch.as_tensor(cameras.centers, dtype=tdt)[:, None]
    M = torch.as_tensor(cameras.ray_matrices(), dtype=tdt)  # (N, 3, 3)
    pix = torch.from_numpy(pixel_grid(h, w, dtype))  # (H * W, 3)
    rays[..., 3:] = torch.matmul(pix, M.transpose(1, 2))
    return rays.reshape(n, h, w, 6).numpy()


def _check_mesh(verts, faces) -> tuple[np.ndarray, np.ndarray]:
    verts = np.asarray(verts)
    faces = np.asarray(faces)
    check_shape(verts, ("V", 3), "verts")
    check_shape(faces, ("F", 3), "faces")
    check_finite(verts, "verts")
    if len(faces) == 0:
        raise InputError("the mesh has no faces", "faces")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise InputError(f"face indices must lie in [0, {len(verts) - 1}], got "
                         f"[{faces.min()}, {faces.max()}]", "faces")  # fmt: skip
    return verts, faces


def make_scene(verts: np.ndarray, faces: np.ndarray):
    """An Open3D ``RaycastingScene`` holding one triangle mesh (float32 vertices)."""
    import open3d as o3d

    verts, faces = _check_mesh(verts, faces)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.ascontiguousarray(verts, dtype=np.float32),
                        np.ascontiguousarray(faces, dtype=np.uint32))  # fmt: skip
    return scene


def raycast_depth(verts, faces, cameras: Cameras, return_faces: bool = False):
    """Depth maps of one mesh seen from every camera.

    Args:
        verts: ``(V, 3)`` mm, world coordinates.
        faces: ``(F, 3)`` vertex indices.
        cameras: :class:`Cameras` (``N`` views of ``H x W``).
        return_faces: also return which triangle each pixel sees.

    Returns:
        ``depth (N, H, W)`` float32, camera-space z in mm, 0 where the ray hits nothing;
        with ``return_faces`` also ``face (N, H, W)`` int64, -1 where nothing is hit.
    """
    import open3d as o3d

    scene = make_scene(verts, faces)
    out = scene.cast_rays(o3d.core.Tensor.from_numpy(camera_rays(cameras)))
    depth = out["t_hit"].numpy()
    hit = np.isfinite(depth)
    depth = np.where(hit, depth, np.float32(0))
    if not return_faces:
        return depth
    face = np.where(hit, out["primitive_ids"].numpy().astype(np.int64), -1)
    return depth, face
