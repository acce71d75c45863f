"""Surface against surface: how far one triangle mesh lies from another (a cleaned scan
from the true surface, a learned hand from the truth).

Distances are exact point-to-triangle distances from Open3D's ``RaycastingScene``, from
points sampled evenly on each surface (trimesh), in mm:

- ``chamfer``: the mean of the two directed mean distances (scan -> truth, truth -> scan);
- ``hausdorff``: the larger of the two directed maxima;
- ``scan_to_truth_p99``: the 99th percentile of scan -> truth (spikes, fragments);
- ``truth_covered``: the fraction of the true surface within ``tol`` mm of the scan.

For a studio scan, :func:`dhmlite.synth.scans.truth_with_forearm` rebuilds the surface
the scanner should have seen.
"""

from __future__ import annotations

import numpy as np


def _scene(verts, faces):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(verts, np.float32)),
                        o3d.core.Tensor(np.asarray(faces, np.uint32)))  # fmt: skip
    return scene


def point_to_surface(points, verts, faces) -> np.ndarray:
    """``(N,)`` distance of ``points (N, 3)`` to the surface ``(verts, faces)``, mm."""
    import open3d as o3d

    d = _scene(verts, faces).compute_distance(o3d.core.Tensor(np.asarray(points, np.float32)))
    return d.numpy().astype(np.float64)


def sample_surface(verts, faces, n: int, seed: int = 0) -> tuple[np.ndarray, float]:
    """``n`` points spread evenly over the surface, and its area (mm^2)."""
    import trimesh

    m = trimesh.Trimesh(verts, faces, process=False)
    pts, _ = trimesh.sample.sample_surface(m, n, seed=seed)
    return np.asarray(pts), float(m.area)


def compare_surfaces(scan_v, scan_f, truth_v, truth_f, n: int = 30000, tol: float = 1.5,
                     seed: int = 0) -> dict:
    """Chamfer, Hausdorff, p99 and coverage of a scan against a true surface (see above)."""
    sp, _ = sample_surface(scan_v, scan_f, n, seed)
    tp, area = sample_surface(truth_v, truth_f, n, seed + 1)
    # scan vertices too: a spike's tip is a vertex, and area sampling may miss it
    s2t = np.concatenate([point_to_surface(sp, truth_v, truth_f), point_to_surface(scan_v, truth_v, truth_f)])
    t2s = point_to_surface(tp, scan_v, scan_f)
    return {
        "chamfer": float(0.5 * (s2t.mean() + t2s.mean())),
        "hausdorff": float(max(s2t.max(), t2s.max())),
        "scan_to_truth_p99": float(np.percentile(s2t, 99)),
        "truth_covered": float((t2s <= tol).mean()),
        "truth_area_mm2": area,
        "_t2s": t2s,
    }
