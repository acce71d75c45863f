"""Slow, obviously-correct references for the renderer tests."""

from __future__ import annotations

import numpy as np


def numpy_raycast(verts, faces, cameras, chunk: int = 4096):
    """Depth (N, H, W) float64 and face (N, H, W) by brute-force Moller-Trumbore over every
    ray x triangle pair (float64), nearest hit; for small meshes and images only."""
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces)
    n, h, w = len(cameras), cameras.height, cameras.width
    v, u = np.mgrid[0:h, 0:w]
    pix = np.stack([u.ravel(), v.ravel(), np.ones(h * w)], 1).astype(np.float64)
    Kinv = np.linalg.inv(cameras.K)
    dirs = np.einsum("nji,njk,pk->npi", cameras.R, Kinv, pix).reshape(-1, 3)
    orig = np.repeat(cameras.centers, h * w, axis=0)
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    e1, e2 = v1 - v0, v2 - v0
    depth = np.full(len(dirs), np.inf)
    face = np.full(len(dirs), -1)
    for s in range(0, len(dirs), chunk):
        d, o = dirs[s:s + chunk, None], orig[s:s + chunk, None]
        pvec = np.cross(d, e2[None])
        det = np.sum(e1[None] * pvec, -1)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tvec = o - v0[None]
        uu = np.sum(tvec * pvec, -1) * inv
        qvec = np.cross(tvec, e1[None])
        vv = np.sum(d * qvec, -1) * inv
        tt = np.sum(e2[None] * qvec, -1) * inv
        hit = ok & (uu >= 0) & (vv >= 0) & (uu + vv <= 1) & (tt > 0)
        tt = np.where(hit, tt, np.inf)
        depth[s:s + chunk] = tt.min(1)
        face[s:s + chunk] = np.where(np.isfinite(tt.min(1)), tt.argmin(1), -1)
    depth = np.where(np.isfinite(depth), depth, 0.0)  # unit camera z: t is the depth
    return depth.reshape(n, h, w), face.reshape(n, h, w)
