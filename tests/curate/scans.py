"""Spoiled test scans with known defects, made from trimesh primitives (mm).

The clean surface is a capsule of radius 25 mm and length 150 mm (a forearm-and-hand
sized blob, about 200 mm long), remeshed to about 2 mm edges. The defects are placed
so each count is known: floating fragments (small spheres far off the surface), spikes
(single vertices pushed out along the normal), duplicate and degenerate faces, and holes
(faces of small geodesic discs removed).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh


@dataclass
class SpoiledScan:
    verts: np.ndarray
    faces: np.ndarray
    truth: trimesh.Trimesh  # the clean surface
    n_fragments: int
    spike_verts: np.ndarray  # indices (into verts) of the spike tips
    n_duplicate: int
    n_degenerate: int
    hole_area: float  # mm^2 of true surface cut out by the holes
    hole_centres: list = field(default_factory=list)


def clean_surface(radius=25.0, height=150.0, voxel=2.0) -> trimesh.Trimesh:
    """A capsule (cylinder ``height`` plus two caps) from marching cubes of its distance
    field: evenly sampled, as a scanner's surface is, about ``voxel`` mm apart."""
    from skimage.measure import marching_cubes

    h = height / 2
    lo = np.array([-radius, -radius, -h - radius]) - 2 * voxel
    n = np.ceil((-2 * lo) / voxel).astype(int) + 1
    x, y, z = (lo[i] + voxel * np.arange(n[i]) for i in range(3))
    X, Y, Z = np.meshgrid(x, y, z, indexing="ij")
    sdf = np.sqrt(X**2 + Y**2 + np.maximum(np.abs(Z) - h, 0) ** 2) - radius
    v, f, _, _ = marching_cubes(sdf, 0.0, spacing=(voxel,) * 3)
    m = trimesh.Trimesh(v + lo, f[:, ::-1], process=True)
    m.fix_normals()
    return m


def spoil(seed=0, noise=0.3, n_fragments=3, n_spikes=12, spike_height=8.0, n_duplicate=7,
          n_degenerate=5, n_holes=2, hole_radius=6.0) -> SpoiledScan:
    rng = np.random.default_rng(seed)
    truth = clean_surface()
    v = truth.vertices.copy()
    f = truth.faces.copy()
    normals = truth.vertex_normals.copy()
    # holes: remove faces whose centroid lies within hole_radius of a surface point (kept away
    # from the caps so they are flat discs of known area ~ pi r^2)
    cent = v[f].mean(1)
    area = truth.area_faces.copy()
    hole_area, centres = 0.0, []
    cand = np.flatnonzero(np.abs(v[:, 2]) < 50)
    for c in rng.choice(cand, n_holes, replace=False):
        cut = np.linalg.norm(cent - v[c], axis=1) < hole_radius
        hole_area += area[cut].sum()
        centres.append(v[c].copy())
        f = f[~cut]
        cent = cent[~cut]
        area = area[~cut]
    v = v + rng.normal(scale=noise, size=v.shape)
    # spikes: vertices (away from the holes) pushed out along their normal
    far = np.min([np.linalg.norm(v - c, axis=1) for c in centres], axis=0) > 3 * hole_radius
    used = np.unique(f)
    spikes = rng.choice(np.intersect1d(np.flatnonzero(far), used), n_spikes, replace=False)
    v[spikes] += normals[spikes] * spike_height
    # fragments: small spheres 40-60 mm off the surface
    parts_v, parts_f, off = [v], [f], len(v)
    for _ in range(n_fragments):
        s = trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(2, 5))
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        pos = d * (25 + rng.uniform(40, 60))
        parts_v.append(s.vertices + pos)
        parts_f.append(s.faces + off)
        off += len(s.vertices)
    v = np.concatenate(parts_v)
    f = np.concatenate(parts_f)
    # duplicate faces (copies of existing ones) and degenerate faces (a repeated index)
    dup = f[rng.choice(len(f), n_duplicate, replace=False)]
    deg = f[rng.choice(len(f), n_degenerate, replace=False)].copy()
    deg[:, 2] = deg[:, 1]
    f = np.concatenate([f, dup, deg])
    return SpoiledScan(v, f, truth, n_fragments, spikes, n_duplicate, n_degenerate, hole_area, centres)
