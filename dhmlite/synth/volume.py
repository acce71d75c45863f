"""Narrow-band sampling of a signed distance and marching cubes (scikit-image).

A signed distance is sampled exactly only near its zero level: first on a coarse grid,
then on the fine grid only where the (trilinearly upsampled) coarse values lie within a
band of the surface. Marching cubes then runs on the band cells only (its ``mask``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import ndimage


@dataclass(frozen=True)
class Volume:
    """A sampled signed distance: ``values (nx, ny, nz)`` float32 mm (negative inside),
    sample ``[i, j, k]`` at ``origin + spacing * (i, j, k)``; ``band`` marks the exact samples."""

    values: np.ndarray
    origin: np.ndarray
    spacing: float
    band: np.ndarray


def grid_points(origin, shape, spacing: float) -> np.ndarray:
    """``(prod(shape), 3)`` float32 grid sample positions, C order (x slowest)."""
    axes = [origin[d] + spacing * np.arange(shape[d], dtype=np.float64) for d in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    return g.reshape(-1, 3).astype(np.float32)


def upsample_linear(coarse: np.ndarray, factor: int, shape) -> np.ndarray:
    """Trilinear upsampling of a grid by an integer ``factor``: fine sample ``i`` lies at
    coarse coordinate ``i / factor``; the result is cropped to ``shape`` (each at most
    ``(n - 1) * factor + 1``). Separable, one pass per axis with broadcast views (no fancy
    indexing); the same values as ``scipy.ndimage.map_coordinates(order=1)``."""
    out = coarse
    r = (np.arange(factor) / factor).astype(coarse.dtype)
    for axis in range(3):
        x = np.moveaxis(out, axis, 0)
        a, b = x[:-1], x[1:]
        w = r.reshape((1, factor) + (1,) * (x.ndim - 1))
        fine = (a[:, None] + (b - a)[:, None] * w).reshape((-1,) + x.shape[1:])
        fine = np.concatenate([fine, x[-1:]], axis=0)[: shape[axis]]
        out = np.moveaxis(fine, 0, axis)
    return np.ascontiguousarray(out)


def sample_narrow_band(fn: Callable[[np.ndarray], np.ndarray], lo, hi, spacing: float,
                       coarse_factor: int = 3, band_mm: float | None = None,
                       coarse_fn: Callable[[np.ndarray], np.ndarray] | None = None) -> Volume:
    """Sample ``fn`` (``(N, 3)`` points -> ``(N,)`` signed distances) on a grid over the box
    ``[lo, hi]`` with ``spacing``: exactly where the trilinear interpolation of a grid
    ``coarse_factor`` times coarser lies within ``band_mm`` of zero (default 1.5 coarse
    cells, safe for any distance field; a smooth surface allows about 2.5 fine cells),
    interpolated elsewhere. ``coarse_fn`` (default ``fn``) may be a cheaper function for the
    coarse grid: its sign must be right and its magnitude must not exceed the distance."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    shape = np.maximum(np.ceil((hi - lo) / spacing).astype(int) + 1, 2)
    cs = spacing * coarse_factor
    cshape = np.ceil((shape - 1) / coarse_factor).astype(int) + 1
    coarse = (coarse_fn or fn)(grid_points(lo, cshape, cs)).reshape(cshape).astype(np.float32)
    values = np.ascontiguousarray(upsample_linear(coarse, coarse_factor, shape), dtype=np.float32)
    band = np.abs(values) < (1.5 * cs if band_mm is None else band_mm)
    idx = np.flatnonzero(band)
    if len(idx):
        ijk = np.stack(np.unravel_index(idx, tuple(shape)), -1)
        pts = (lo + spacing * ijk).astype(np.float32)
        values.reshape(-1)[idx] = fn(pts).astype(np.float32)
    return Volume(values, lo, float(spacing), band)


def marching_cubes(vol: Volume) -> tuple[np.ndarray, np.ndarray]:
    """The zero level of ``vol``: ``(verts (V, 3) float64 mm, faces (F, 3) int64)``, faces
    counter-clockwise seen from outside (positive side)."""
    from skimage import measure

    mask = ndimage.binary_dilation(vol.band, iterations=1)
    verts, faces, _, _ = measure.marching_cubes(vol.values, level=0.0, spacing=(vol.spacing,) * 3,
                                                mask=mask, allow_degenerate=False)
    verts = verts.astype(np.float64) + vol.origin
    faces = faces.astype(np.int64)
    # orientation: the signed volume of a closed outward mesh is positive
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0:
        faces = faces[:, ::-1].copy()
    return verts, faces
