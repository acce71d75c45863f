"""Signed distance functions of a few primitives and smooth CSG, vectorised in NumPy.

Points are ``(N, 3)`` float arrays in mm; each function returns ``(N,)`` signed distances
(negative inside). Formulas after Inigo Quilez's "distance functions"; the squashed and
ellipsoidal ones are bounds, not exact distances, which marching cubes does not mind.
"""

from __future__ import annotations

import numpy as np


def smooth_union(a: np.ndarray, b: np.ndarray, k: float | np.ndarray) -> np.ndarray:
    """Polynomial smooth minimum of two distances; ``k`` (mm) is the blend radius (0 = min)."""
    k = np.maximum(np.asarray(k, dtype=a.dtype), 1e-6)
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def smooth_intersection(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    return -smooth_union(-a, -b, k)


def squash(p: np.ndarray, centre, axis, factor: float) -> np.ndarray:
    """Stretch points along unit ``axis`` about ``centre`` by ``1/factor`` so that a
    primitive evaluated on the result is flattened by ``factor`` along ``axis``."""
    axis = np.asarray(axis, dtype=p.dtype)
    axis = axis / np.linalg.norm(axis)
    s = (p - centre) @ axis
    return p + (1.0 / factor - 1.0) * s[:, None] * axis


def round_cone(p: np.ndarray, a, b, r1: float, r2: float) -> np.ndarray:
    """Exact distance to the convex hull of a sphere ``(a, r1)`` and a sphere ``(b, r2)``."""
    a = np.asarray(a, dtype=p.dtype)
    ba = np.asarray(b, dtype=p.dtype) - a
    l2 = float(ba @ ba)
    rr = r1 - r2
    a2 = l2 - rr * rr
    il2 = 1.0 / l2
    pa = p - a
    y = pa @ ba
    z = y - l2
    q = pa * l2 - y[:, None] * ba
    x2 = (q * q).sum(1)
    y2 = y * y * l2
    z2 = z * z * l2
    k = np.sign(rr) * rr * rr * x2
    d_b = np.sqrt(x2 + z2) * il2 - r2
    d_a = np.sqrt(x2 + y2) * il2 - r1
    d_side = (np.sqrt(np.maximum(x2 * a2 * il2, 0.0)) + y * rr) * il2 - r1
    return np.where(np.sign(z) * a2 * z2 > k, d_b, np.where(np.sign(y) * a2 * y2 < k, d_a, d_side))


def ellipsoid(p: np.ndarray, centre, axes: np.ndarray, radii) -> np.ndarray:
    """Approximate distance to an ellipsoid; ``axes (3, 3)`` rows are its unit axes."""
    q = (p - np.asarray(centre, dtype=p.dtype)) @ np.asarray(axes, dtype=p.dtype).T
    r = np.asarray(radii, dtype=p.dtype)
    k0 = np.linalg.norm(q / r, axis=1)
    k1 = np.linalg.norm(q / (r * r), axis=1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


def round_box(p: np.ndarray, centre, axes: np.ndarray, half, radius: float) -> np.ndarray:
    """Distance to a box of half-extents ``half`` (along the rows of ``axes``) with
    edges rounded by ``radius``. ``half`` may be ``(N, 3)`` (a box that varies, for tapers)."""
    q = np.abs((p - np.asarray(centre, dtype=p.dtype)) @ np.asarray(axes, dtype=p.dtype).T) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return outside + np.minimum(q.max(1), 0.0) - radius


def capped_cone(p: np.ndarray, a, b, ra: float, rb: float) -> np.ndarray:
    """Exact distance to a cone frustum from disc ``(a, ra)`` to disc ``(b, rb)`` (flat caps)."""
    a = np.asarray(a, dtype=p.dtype)
    ba = np.asarray(b, dtype=p.dtype) - a
    baba = float(ba @ ba)
    pa = p - a
    paba = (pa @ ba) / baba
    x = np.sqrt(np.maximum((pa * pa).sum(1) - paba * paba * baba, 0.0))
    cax = np.maximum(0.0, x - np.where(paba < 0.5, ra, rb))
    cay = np.abs(paba - 0.5) - 0.5
    k = rb - ra
    f = np.clip((k * (x - ra) + paba * baba) / (k * k + baba), 0.0, 1.0)
    cbx = x - ra - f * k
    cby = paba - f
    s = np.where((cbx < 0.0) & (cay < 0.0), -1.0, 1.0)
    return s * np.sqrt(np.minimum(cax * cax + cay * cay * baba, cbx * cbx + cby * cby * baba))
