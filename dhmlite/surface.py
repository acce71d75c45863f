"""Surface against surface: how far one triangle mesh lies from another (a cleaned scan
from the true surface, a learned hand from the truth).

Distances are exact point-to-triangle distances from Open3D's ``RaycastingScene``, from
points sampled evenly on each surface (trimesh), in mm:

- ``chamfer``: the mean of the two directed mean distances (scan -> truth, truth -> scan);
- ``hausdorff``: the larger of the two directed maxima;
- ``scan_to_truth_p99``: the 99th percentile of scan -> truth (spikes, fragments);
- ``truth_covered``: the fraction of the true surface within ``tol`` mm of the scan.

:func:`surface_distance` is the symmetric (chamfer) distance alone, of one mesh pair;
:func:`surface_distances` the same for sequences of candidate meshes against one sequence
of true meshes (``evaluate``: the model and the LBS baseline against the truth), each
true surface sampled and its scene built once for all candidates.

For a studio scan, :func:`dhmlite.synth.scans.truth_with_forearm` rebuilds the surface
the scanner should have seen. :func:`vertex_normals` is the one vertex-normal rule of the
package (the studio's, the registration's and the decoder's); :func:`closest_on_mesh`
gives closest points as barycentrics (the training's scan term); :func:`nearest_within` a
k-d tree's nearest points within a distance (the registrations' pairs).
"""

from __future__ import annotations

import numpy as np

from dhmlite.checks import check_shape
from dhmlite.errors import InputError

#: queries of at least this many points run on ``QUERY_WORKERS`` threads (below, threads
#: cost more than they save)
BIG_QUERY = 1000
#: threads of a big query: -1 every core (a worker process that is one core sets 1)
QUERY_WORKERS = -1


def nearest_within(tree, points: np.ndarray, bound: float) -> tuple[np.ndarray, np.ndarray]:
    """``tree.query(points)`` (a ``scipy.spatial.cKDTree``) searched only within ``bound``
    mm (a far query costs ten times a near one): distances beyond are inf, their indices 0,
    a placeholder (callers cap or drop those pairs). Large queries use every core
    (:data:`QUERY_WORKERS`)."""
    d, i = tree.query(points, distance_upper_bound=bound, workers=QUERY_WORKERS if len(points) >= BIG_QUERY else 1)
    return d, np.where(np.isfinite(d), i, 0)


def vertex_normals(verts, faces) -> np.ndarray:
    """``(V, 3)`` unit normals: the area-weighted mean of the adjacent faces' normals
    (0 for a vertex on no face); float64."""
    v = np.asarray(verts, np.float64)
    f = np.asarray(faces)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _scene(verts, faces):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(verts, np.float32)),
                        o3d.core.Tensor(np.asarray(faces, np.uint32)))  # fmt: skip
    return scene


def closest_on_mesh(points, verts, faces):
    """For ``points (P, 3)``, the closest point of the mesh ``(verts, faces)`` (Open3D's
    RaycastingScene): ``(face (P,) int64, barycentrics (P, 3), distance (P,))``, with the
    closest point ``sum_k b_k verts[faces[face, k]]``."""
    import open3d as o3d

    x = np.asarray(points, np.float32)
    q = _scene(verts, faces).compute_closest_points(o3d.core.Tensor(x))
    face = q["primitive_ids"].numpy().astype(np.int64)
    uv = q["primitive_uvs"].numpy().astype(np.float64)
    bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
    return face, bary, np.linalg.norm(q["points"].numpy() - x, axis=1).astype(np.float64)


def _distance(scene, points) -> np.ndarray:
    import open3d as o3d

    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy().astype(np.float64)


def point_to_surface(points, verts, faces) -> np.ndarray:
    """``(N,)`` distance of ``points (N, 3)`` to the surface ``(verts, faces)``, mm."""
    return _distance(_scene(verts, faces), points)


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


def surface_distances(candidates: dict, faces, truth, truth_faces, n: int = 5000, seed: int = 0) -> dict:
    """Symmetric surface-to-surface distance of candidate meshes to true meshes, frame by frame.

    For each frame, ``n`` points are sampled evenly on the candidate (seed ``seed``) and
    ``n`` on the truth (seed ``seed + 1``; the same points for every candidate); each
    point's exact distance to the other mesh's triangles is taken (Open3D), and the two
    directed means are averaged.

    Args:
        candidates: ``{name: verts (N, V, 3)}`` mm, all with the triangles ``faces (F, 3)``.
        truth: ``(N, W, 3)`` mm, with the triangles ``truth_faces (G, 3)``.
        n: points sampled on each surface (fixed, so that the cost is known: 2 (1 + C) x
            ``n`` queries a frame for ``C`` candidates).
        seed: the sampling seed (fixed: the same meshes give the same value).

    Returns:
        ``{name: (N,) float64 mm}``.
    """
    if not isinstance(n, int | np.integer) or isinstance(n, bool) or n < 1:
        raise InputError(f"expected an integer >= 1, got {n!r}", "n")
    truth = np.asarray(truth, np.float64)
    N = check_shape(truth, ("N", "W", 3), "truth")["N"]
    for name, v in candidates.items():
        check_shape(np.asarray(v), (N, "V", 3), f"candidates[{name!r}]")
    out = {name: np.empty(N) for name in candidates}
    for i in range(N):
        tp, _ = sample_surface(truth[i], truth_faces, n, seed + 1)
        truth_scene = _scene(truth[i], truth_faces)
        for name, verts in candidates.items():
            v = np.asarray(verts[i], np.float64)
            cp, _ = sample_surface(v, faces, n, seed)
            c2t = _distance(truth_scene, cp)
            t2c = point_to_surface(tp, v, faces)
            out[name][i] = 0.5 * (c2t.mean() + t2c.mean())
    return out


def surface_distance(verts_a, faces_a, verts_b, faces_b, n: int = 5000, seed: int = 0) -> float:
    """Symmetric surface distance of two meshes, mm: the mean of the two directed mean
    point-to-triangle distances of ``n`` points sampled evenly on each (see
    :func:`surface_distances`; ``a`` takes ``seed``, ``b`` ``seed + 1``)."""
    a = np.asarray(verts_a, np.float64)[None]
    return float(surface_distances({"a": a}, faces_a, np.asarray(verts_b, np.float64)[None], faces_b, n, seed)["a"][0])
