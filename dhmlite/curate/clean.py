"""Scan cleaning: from a raw scan to a surface fit for training, with pymeshlab, Open3D and
libigl doing the geometry.

:func:`clean_mesh` is the pure core (arrays in, arrays and counts out); :func:`clean_scan`
reads and writes one file; :func:`clean_subject` and :func:`clean_folder` run it over many
scans in parallel processes, write atomically, skip what is already cleaned, and keep a
``clean_report.json``.

The steps, in order (each counted in the report):

1. units: a scan whose extent says metres or centimetres is refused (dhmlite works in mm);
2. duplicate vertices merged, duplicate faces and degenerate (zero-area) faces removed
   (pymeshlab);
3. spikes: a vertex is judged by its distance to the plane fitted to its neighbours
   (its 1-ring), against the scan's own noise (``spike_sigmas`` robust standard
   deviations of that distance over the scan, at least ``spike_min_mm``), by how far it
   stands beyond its neighbours' own distances to their planes (a curved region lifts
   them all alike; more than ``spike_ratio`` of the ring's size, so that a coarse, curved
   region is not a spike) and against the ring's own thickness (three times its
   neighbours' RMS distance to that plane, so that a vertex on a crease is not one). A
   spike vertex (the largest such distance among its neighbours) is moved back to its
   ring's centroid and then onto the quadric surface fitted to its 2-ring (a centroid is
   a chord: on a sparse cap it lies millimetres inside the skin), never deleted: deleting
   it would delete its whole fan of triangles, large ones in a sparsely sampled region,
   and leave a hole too big to fill.
   Three passes (a spike's neighbours are judged again once it is back). Optionally
   (``sor_std_ratio`` > 0, off by default) Open3D's statistical outlier removal deletes
   vertices far from their ``sor_neighbors`` nearest ones, sparing a hole's rim and any
   vertex of a triangle larger than four times the median (sparse, not an outlier);
4. non-manifold edges (faces removed) and vertices (split) repaired (pymeshlab);
5. floating fragments: connected components whose bounding-box diagonal is below
   ``fragment_fraction`` of the largest one's (the hand and forearm are one component of
   a scan, or a few large ones) are removed; a scan whose largest component is smaller
   than ``min_hand_diagonal`` holds no hand and is refused;
6. holes: boundary loops (libigl) of perimeter up to ``max_hole_perimeter`` mm are closed
   with refined, non-self-intersecting patches (pymeshlab ``meshing_close_holes``); larger
   openings (the forearm's cut, big occlusions) are left and reported;
7. optional Taubin smoothing and quadric decimation to ``target_faces``.

The report's ``area_removed_mm2`` gives the surface each step removed (``duplicates``,
``outliers``, ``nonmanifold``, ``fragments``); the spikes' repair removes none.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from dhmlite.errors import InputError
from dhmlite.io import load_manifest, load_mesh, save_mesh, write_json
from dhmlite.io.files import read_toml
from dhmlite.io.meshes import MESH_SUFFIXES
from dhmlite.io.units import to_mm

REPORT = "clean_report.json"


@dataclass(frozen=True)
class CleanSettings:
    """Settings of :func:`clean_mesh` (lengths in mm; defaults in brackets).

    Attributes:
        spike_sigmas: a vertex farther from its neighbours' plane than this many robust
            standard deviations of that distance (the scan's noise) is a spike; 0 turns
            the repair off [4.0].
        spike_min_mm: ... and farther than this [1.0 mm].
        spike_ratio: ... and farther than this fraction of its ring's radius (the RMS
            distance of its neighbours to their centroid) [0.3].
        sor_neighbors: neighbours of Open3D's statistical outlier removal [16].
        sor_std_ratio: its threshold, in standard deviations; 0 turns the step off [0].
            It suits dense, evenly sampled scans only: on an unevenly sampled one it takes
            the vertices of sparse regions for outliers (vertices of large triangles are
            spared, but their neighbours are not).
        fragment_fraction: components whose bounding-box diagonal is below this fraction of
            the largest component's are fragments [0.25].
        min_hand_diagonal: a scan whose largest component's diagonal is below this holds no
            hand [60 mm; a hand's is about 200 mm].
        max_hole_perimeter: holes up to this perimeter are filled [80 mm].
        smooth_steps: Taubin smoothing steps, 0 for none [0].
        target_faces: quadric decimation target, 0 to keep the resolution [0].
    """

    spike_sigmas: float = 4.0
    spike_min_mm: float = 1.0
    spike_ratio: float = 0.3
    sor_neighbors: int = 16
    sor_std_ratio: float = 0.0
    fragment_fraction: float = 0.25
    min_hand_diagonal: float = 60.0
    max_hole_perimeter: float = 80.0
    smooth_steps: int = 0
    target_faces: int = 0

    @classmethod
    def load(cls, path: str | os.PathLike | None) -> CleanSettings:
        """Settings from a TOML file of field names (a ``[clean]`` table or top level)."""
        if path is None:
            return cls()
        path = Path(path)
        data = read_toml(path)
        data = data.get("clean", data)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(f"unknown setting(s) {unknown}; known: {sorted(known)}", path)
        return cls().replace(**data)

    def replace(self, **kw) -> CleanSettings:
        out = replace(self, **kw)
        out.check()
        return out

    def check(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, int | float) or isinstance(v, bool) or not np.isfinite(v) or v < 0:
                raise InputError(f"expected a number >= 0, got {v!r}", f.name)
        if self.sor_neighbors < 2:
            raise InputError(f"expected at least 2, got {self.sor_neighbors}", "sor_neighbors")
        if self.fragment_fraction >= 1:
            raise InputError(f"expected a fraction below 1, got {self.fragment_fraction}", "fragment_fraction")


# ------------------------------------------------------------------ helpers
def _meshset(verts, faces, face_quality=None):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    kw = {} if face_quality is None else {"f_scalar_array": np.asarray(face_quality, np.float64)}
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(verts, np.float64),
                               face_matrix=np.asarray(faces, np.int32), **kw))  # fmt: skip
    return ms


def _arrays(ms):
    m = ms.current_mesh()
    return m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)


def _compact(verts, faces):
    """Drop unreferenced vertices, renumbering faces."""
    used = np.zeros(len(verts), bool)
    used[faces.ravel()] = True
    remap = np.cumsum(used) - 1
    return verts[used], remap[faces]


def face_areas(verts, faces) -> np.ndarray:
    """``(F,)`` triangle areas."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def component_diagonals(verts, faces):
    """Connected components of the faces (libigl): ``(labels (F,), diagonals (C,))`` with the
    bounding-box diagonal of each component, mm."""
    import igl

    if len(faces) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    _, labels = igl.facet_components(np.asarray(faces, np.int64))
    labels = np.asarray(labels, dtype=np.int64).ravel()
    C = int(labels.max()) + 1
    corner = verts[faces].reshape(-1, 3)  # (3F, 3)
    lab = np.repeat(labels, 3)
    lo = np.full((C, 3), np.inf)
    hi = np.full((C, 3), -np.inf)
    np.minimum.at(lo, lab, corner)
    np.maximum.at(hi, lab, corner)
    return labels, np.linalg.norm(hi - lo, axis=1)


def boundary_loops(verts, faces):
    """Boundary loops (libigl) and their perimeters in mm: ``(loops, perimeters (L,))``."""
    import igl

    if len(faces) == 0:
        return [], np.zeros(0)
    loops = [np.asarray(lp, np.int64) for lp in igl.boundary_loop_all(np.asarray(faces, np.int64))]
    per = np.array([np.linalg.norm(verts[lp] - verts[np.roll(lp, -1)], axis=1).sum() for lp in loops])
    return loops, per  # one entry per hole, not per vertex


def _boundary_vertices(faces, n_verts) -> np.ndarray:
    """``(V,)`` bool: vertices on an edge used by one face only."""
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    key = e[:, 0] * n_verts + e[:, 1]
    uniq, count = np.unique(key, return_counts=True)
    out = np.zeros(n_verts, bool)
    once = uniq[count == 1]
    out[once // n_verts] = True
    out[once % n_verts] = True
    return out



def _ring_planes(verts, faces):
    """The plane fitted to each vertex's 1-ring: ``(centroid (V, 3), normal (V, 3),
    radius (V,) RMS distance of the neighbours to the centroid, thickness (V,) RMS distance
    of the neighbours to their plane, valid (V,) bool, (a, b) the directed edges)``;
    ``valid`` is False where the ring has fewer than 3 vertices or is (nearly) a line."""
    V = len(verts)
    e = np.unique(np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    a, b = np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]])  # a's neighbour b
    k = np.bincount(a, minlength=V).astype(np.float64)
    s1 = np.zeros((V, 3))
    np.add.at(s1, a, verts[b])
    s2 = np.zeros((V, 3, 3))
    np.add.at(s2, a, verts[b][:, :, None] * verts[b][:, None, :])
    kk = np.maximum(k, 1.0)
    c = s1 / kk[:, None]
    cov = s2 / kk[:, None, None] - c[:, :, None] * c[:, None, :]
    w, U = np.linalg.eigh(cov)  # ascending: U[..., 0] is the normal
    w = np.maximum(w, 0.0)
    valid = (k >= 3) & (w[:, 1] > 0.05 * w[:, 2])
    return c, U[:, :, 0], np.sqrt(w.sum(1)), np.sqrt(w[:, 0]), valid, (a, b)


def repair_spikes(verts, faces, sigmas: float = 4.0, min_mm: float = 1.0, ratio: float = 0.3,
                  passes: int = 3) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Move spike vertices back to the centroid of their neighbours, then onto their
    2-ring's quadric (see the module docstring, step 3). ``verts (V, 3)`` mm, ``faces (F, 3)``. Returns ``(verts (V, 3), moved (V,)
    bool)``; no vertex or face is removed."""
    verts = np.array(verts, np.float64)
    moved = np.zeros(len(verts), bool)
    for _ in range(passes):
        c, n, r, thick, valid, (a, b) = _ring_planes(verts, faces)
        off = ((verts - c) * n).sum(1)  # signed distance to the ring's plane
        d = np.abs(off)
        if not valid.any():
            break
        sigma = float(np.median(d[valid])) / 0.6745  # robust sigma of |N(0, s)|
        limit = max(sigmas * sigma, min_mm)
        top = np.zeros(len(verts))
        np.maximum.at(top, a, d[b])
        # a curved surface lifts every vertex off its ring's plane alike (by about r^2 / 2R:
        # 4.5 mm for a 15 mm ring on a 25 mm cap), a spike alone: it is judged by how far it
        # stands beyond its neighbours' own offsets
        around = np.zeros(len(verts))
        np.add.at(around, a, off[b])
        around /= np.maximum(np.bincount(a, minlength=len(verts)), 1)
        excess = np.abs(off - around)
        # a vertex on a crease (a cap's rim) is off its ring's plane as its ring is: not a spike
        spike = (valid & (d > limit) & (excess > limit) & (excess > ratio * r) & (d > 3.0 * thick)
                 & (d >= top))  # fmt: skip
        if not spike.any():
            break
        # back to the ring's centroid: the fitted plane's tilt is noisy on a small ring,
        # its centroid is not (a curved ring's sags by r^2 / 2R: 1 mm for 7 mm on a wrist)
        verts[spike] = c[spike]
        moved |= spike
    if moved.any():  # the centroid is a chord: put the vertex back on its 2-ring's quadric
        verts = _onto_quadrics(verts, a, b, np.flatnonzero(moved))
    return verts, moved


def _onto_quadrics(verts, a, b, idx) -> np.ndarray:
    """``verts`` with each vertex of ``idx`` moved along its 2-ring's normal onto the
    quadric ``z = a x^2 + b xy + c y^2 + d x + e y + f`` fitted (least squares) to that 2-ring
    (itself and the other vertices of ``idx`` left out) in the ring plane's frame: the
    surface's own bulge, where the ring's centroid lies on its chord. ``(a, b)``: the
    mesh's directed edges (:func:`_ring_planes`'). A vertex whose 2-ring holds fewer than 8
    others keeps its place."""
    import scipy.sparse as sp

    V = len(verts)
    A = sp.csr_matrix((np.ones(len(a)), (a, b)), shape=(V, V))
    R2 = (A + A @ A).tocsr()
    skip = np.zeros(V, bool)
    skip[idx] = True
    out = verts.copy()
    for i in idx:
        nb = R2.indices[R2.indptr[i]:R2.indptr[i + 1]]
        nb = nb[(nb != i) & ~skip[nb]]
        if len(nb) < 8:
            continue
        p = verts[nb]
        c = p.mean(0)
        U = np.linalg.svd(p - c, full_matrices=False)[2]  # rows: tangent, tangent, normal
        x, y, z = ((p - c) @ U.T).T
        q = (verts[i] - c) @ U.T
        M = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], 1)
        coef = np.linalg.lstsq(M, z, rcond=None)[0]
        zq = np.array([q[0] ** 2, q[0] * q[1], q[1] ** 2, q[0], q[1], 1.0]) @ coef
        out[i] = c + q[0] * U[0] + q[1] * U[1] + zq * U[2]
    return out


def _count_bad_faces(verts, faces):
    """``(duplicates, degenerates)``: faces repeating another's vertex set, and faces with a
    repeated index or (near) zero area."""
    s = np.sort(faces, axis=1)
    degenerate = (s[:, 0] == s[:, 1]) | (s[:, 1] == s[:, 2])
    area = face_areas(verts, faces)
    scale = np.median(area[~degenerate]) if (~degenerate).any() else 1.0
    degenerate |= area <= 1e-10 * max(scale, 1e-30)
    _, first = np.unique(s[~degenerate], axis=0, return_index=True)
    duplicates = int((~degenerate).sum() - len(first))
    return duplicates, int(degenerate.sum())


# --------------------------------------------------------------------- core
def check_scan_units(verts, where) -> None:
    """Refuse a scan whose extent says it is not in millimetres."""
    to_mm(verts, where=where, refuse=True)


def clean_mesh(verts, faces, settings: CleanSettings | None = None, where: str = "scan"):
    """Clean one scan (the steps of the module docstring).

    Args:
        verts: ``(V, 3)`` mm. faces: ``(F, 3)`` vertex indices.
        settings: :class:`CleanSettings`.
        where: the file or argument named in errors.

    Returns:
        ``(verts (V', 3), faces (F', 3), report)``; ``report`` counts what each step did
        (``hole_area_filled_mm2``, ``fragments_removed``, ...).

    Raises:
        InputError: empty scan, a scan not in mm, or no hand-sized component.
    """
    import open3d as o3d
    import pymeshlab

    s = settings or CleanSettings()
    s.check()
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) < 3:
        raise InputError(f"expected at least 3 vertices of 3 coordinates, got {verts.shape}", where)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise InputError("holds no triangles", where)
    if not np.isfinite(verts).all():
        raise InputError("vertex coordinates hold NaN or inf", where)
    if faces.min() < 0 or faces.max() >= len(verts):
        raise InputError("face indices point outside the vertex list", where)
    check_scan_units(verts, where)
    rep = {"verts_in": len(verts), "faces_in": len(faces), "area_in_mm2": float(face_areas(verts, faces).sum())}

    # 2. duplicate vertices/faces, degenerate faces
    removed = {}  # surface removed per reason, mm^2
    rep["duplicate_faces_removed"], rep["degenerate_faces_removed"] = _count_bad_faces(verts, faces)
    a0 = rep["area_in_mm2"]
    ms = _meshset(verts, faces)
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    verts, faces = _arrays(ms)
    removed["duplicates"] = a0 - float(face_areas(verts, faces).sum())

    # 3. spikes: moved back to their neighbours' centroid (no face removed)
    rep["spike_verts_moved"] = 0
    if s.spike_sigmas > 0:
        a0 = float(face_areas(verts, faces).sum())
        verts, moved = repair_spikes(verts, faces, s.spike_sigmas, s.spike_min_mm, s.spike_ratio)
        rep["spike_verts_moved"] = int(moved.sum())
        rep["spike_area_flattened_mm2"] = a0 - float(face_areas(verts, faces).sum())
    # optional statistical outlier removal (dense, even scans only)
    outlier = np.zeros(len(verts), bool)
    if s.sor_std_ratio > 0:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(verts))
        _, keep = pcd.remove_statistical_outlier(nb_neighbors=int(s.sor_neighbors), std_ratio=float(s.sor_std_ratio))
        outlier[:] = True
        outlier[np.asarray(keep, np.int64)] = False
        # a vertex on a hole's rim has neighbours on one side only, so its mean distance
        # is larger: the filter would eat the rims away; spikes stand inside the surface
        outlier[_boundary_vertices(faces, len(verts))] = False
        # a vertex of a large triangle is sparse, not an outlier: never delete its fan
        area = face_areas(verts, faces)
        outlier[faces[area > 4.0 * np.median(area)].ravel()] = False
    rep["outlier_verts_removed"] = int(outlier.sum())
    gone = outlier[faces].any(1)
    removed["outliers"] = float(face_areas(verts, faces)[gone].sum())
    faces = faces[~gone]
    if len(faces) == 0:
        raise InputError("nothing is left after outlier removal (not a surface scan?)", where)
    verts, faces = _compact(verts, faces)

    # 4. non-manifold edges and vertices
    a0 = float(face_areas(verts, faces).sum())
    ms = _meshset(verts, faces)
    f0 = ms.current_mesh().face_number()
    ms.meshing_repair_non_manifold_edges(method="Remove Faces")
    rep["nonmanifold_faces_removed"] = f0 - ms.current_mesh().face_number()
    v0 = ms.current_mesh().vertex_number()
    ms.meshing_repair_non_manifold_vertices()
    rep["nonmanifold_verts_split"] = ms.current_mesh().vertex_number() - v0
    ms.meshing_remove_unreferenced_vertices()
    verts, faces = _arrays(ms)
    removed["nonmanifold"] = a0 - float(face_areas(verts, faces).sum())

    # 5. fragments
    labels, diag = component_diagonals(verts, faces)
    if len(diag) == 0 or diag.max() < s.min_hand_diagonal:
        raise InputError(
            f"no hand-sized component: the largest connected piece spans "
            f"{(diag.max() if len(diag) else 0):.1f} mm (a hand spans about 200 mm; at least "
            f"{s.min_hand_diagonal:g} mm needed)",
            where,
        )
    small = diag < s.fragment_fraction * diag.max()
    rep["components_in"] = len(diag)
    rep["fragments_removed"] = int(small.sum())
    rep["fragment_faces_removed"] = int(small[labels].sum())
    rep["fragment_area_removed_mm2"] = removed["fragments"] = float(face_areas(verts, faces)[small[labels]].sum())
    rep["area_removed_mm2"] = {k: max(v, 0.0) for k, v in removed.items()}
    faces = faces[~small[labels]]
    verts, faces = _compact(verts, faces)
    rep["components_kept"] = int((~small).sum())

    # 6. holes: close those of perimeter <= max_hole_perimeter
    loops, per = boundary_loops(verts, faces)
    fill = per <= s.max_hole_perimeter
    rep["holes_in"] = len(loops)
    rep["largest_hole_in_mm"] = float(per.max()) if len(per) else 0.0
    rep["holes_filled"] = 0
    rep["hole_area_filled_mm2"] = 0.0
    if fill.any():
        edge = float(np.median(np.linalg.norm(verts[faces[:, 0]] - verts[faces[:, 1]], axis=1)))
        border = np.zeros(len(verts), bool)
        border[np.concatenate([lp for lp, f in zip(loops, fill, strict=True) if f])] = True
        quality = border[faces].any(1).astype(np.float64)  # faces on the rim of a hole to fill
        ms = _meshset(verts, faces, face_quality=quality)
        ms.compute_selection_by_condition_per_face(condselect="fq > 0.5")
        max_edges = int(max(len(lp) for lp, f in zip(loops, fill, strict=True) if f)) + 1
        for careful in (True, False):  # holes the careful pass leaves are closed plainly
            ms.meshing_close_holes(maxholesize=max_edges, selected=True, newfaceselected=True,
                                   selfintersection=careful, refinehole=False)  # fmt: skip
        # refine the patches' long edges towards the scan's density (LS3 Loop on the new
        # faces only; pymeshlab's refinehole option costs ten times more)
        ms.meshing_surface_subdivision_ls3_loop(iterations=2, selected=True,
                                                threshold=pymeshlab.PureValue(2.0 * edge))  # fmt: skip
        v2, f2 = _arrays(ms)
        # closing only adds faces (refinement stays inside the patches): the added area
        new_area = float(face_areas(v2, f2).sum() - face_areas(verts, faces).sum())
        loops2, per2 = boundary_loops(v2, f2)
        # existing vertices keep their indices (faces and vertices are only appended)
        still = np.zeros(len(v2), bool)
        if loops2:
            still[np.concatenate(loops2)] = True
        grown = len(per2) and per2.max() > (per.max() + 1e-6)
        if not grown:  # a patch that leaves a larger opening than it closed is not kept
            rep["holes_filled"] = int(sum(not still[lp].any() for lp, f in zip(loops, fill, strict=True) if f))
            rep["hole_area_filled_mm2"] = new_area
            verts, faces = v2, f2
            loops, per = loops2, per2
    rep["holes_left"] = len(loops)
    rep["largest_hole_left_mm"] = float(per.max()) if len(per) else 0.0

    # 7. optional smoothing and decimation
    if s.smooth_steps or (s.target_faces and s.target_faces < len(faces)):
        ms = _meshset(verts, faces)
        if s.smooth_steps:
            ms.apply_coord_taubin_smoothing(stepsmoothnum=int(s.smooth_steps))
        if s.target_faces and s.target_faces < len(faces):
            ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(s.target_faces),
                                                        preservenormal=True, autoclean=True)  # fmt: skip
        ms.meshing_remove_unreferenced_vertices()
        verts, faces = _arrays(ms)
    rep["verts_out"] = len(verts)
    rep["faces_out"] = len(faces)
    rep["area_out_mm2"] = float(face_areas(verts, faces).sum())
    return verts, faces, rep


# --------------------------------------------------------------------- files
def clean_scan(src: str | os.PathLike, dst: str | os.PathLike, settings: CleanSettings | None = None) -> dict:
    """Clean the scan file ``src`` into ``dst`` (written atomically; ``src`` is only read)."""
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise InputError("the cleaned scan would overwrite the raw one", dst)
    t0 = time.perf_counter()
    verts, faces = load_mesh(src)
    v, f, rep = clean_mesh(verts, faces, settings, where=str(src))
    save_mesh(dst, v, f)
    rep["seconds"] = round(time.perf_counter() - t0, 3)
    rep["src"], rep["dst"] = str(src), str(dst)
    return rep


def _job(task):
    key, src, dst, settings = task
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return key, clean_scan(src, dst, settings), None
    except InputError as e:
        return key, None, str(e)


def _totals(entries: dict, cleaned: int, skipped: int, failed: dict) -> dict:
    keys = ("fragments_removed", "spike_verts_moved", "outlier_verts_removed", "duplicate_faces_removed",
            "degenerate_faces_removed", "nonmanifold_faces_removed", "holes_filled",
            "hole_area_filled_mm2", "holes_left")  # fmt: skip
    t = {k: sum(e.get(k, 0) for e in entries.values()) for k in keys}
    reasons = sorted({r for e in entries.values() for r in e.get("area_removed_mm2", {})})
    t["area_removed_mm2"] = {r: sum(e.get("area_removed_mm2", {}).get(r, 0.0) for e in entries.values())
                             for r in reasons}  # fmt: skip
    t.update(cleaned=cleaned, skipped=skipped, failed=len(failed), scans=len(entries))
    return t


def run_clean_jobs(jobs: list[tuple[str, Path, Path]], report_path: Path, settings: CleanSettings,
                   workers: int = 0, force: bool = False, quiet: bool = True) -> dict:
    """Clean ``jobs`` (``(key, src, dst)``) in ``workers`` processes; merge the per-scan
    counts into ``report_path`` (kept across runs, rewritten atomically as scans finish).

    Scans whose ``dst`` exists are skipped unless ``force``. Scans that fail with bad input
    are reported together, after the others are done, as one :class:`InputError`.
    """
    report_path = Path(report_path)
    entries: dict = {}
    if report_path.exists() and not force:
        try:
            entries = json.loads(report_path.read_text(encoding="utf-8")).get("scans", {})
        except (json.JSONDecodeError, AttributeError):
            entries = {}
    todo = [(k, s, d, settings) for k, s, d in jobs if force or not Path(d).exists()]
    skipped = len(jobs) - len(todo)
    failed: dict = {}

    def write():
        write_json(report_path, {"settings": asdict(settings), "scans": entries,
                                 "failed": failed, "totals": _totals(entries, done, skipped, failed)})  # fmt: skip

    done, last = 0, time.monotonic()
    from tqdm import tqdm

    bar = tqdm(total=len(todo), desc="clean", unit="scan", disable=quiet or not todo)
    workers = int(workers) or (os.cpu_count() or 1)
    if workers < 0:
        raise InputError(f"expected an integer >= 0, got {workers}", "--workers")
    if workers == 1 or len(todo) <= 1:
        results = map(_job, todo)
        pool = None
    else:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(min(workers, len(todo)))
        results = pool.imap_unordered(_job, todo)
    try:
        for key, rep, err in results:
            if err is None:
                entries[key] = rep
                done += 1
            else:
                failed[key] = err
            bar.update(1)
            if time.monotonic() - last > 2.0:
                write()
                last = time.monotonic()
    finally:
        bar.close()
        if pool is not None:
            pool.terminate()
    write()
    report = {"path": str(report_path), "totals": _totals(entries, done, skipped, failed),
              "failed": failed}  # fmt: skip
    if failed:
        first = next(iter(failed.values()))
        if len(jobs) == 1:
            raise InputError(first)
        raise InputError(f"{len(failed)} scan(s) could not be cleaned (the others were; see "
                         f"{report_path}): {first}", "scans")  # fmt: skip
    return report


def clean_subject(folder: str | os.PathLike, settings: CleanSettings | None = None,
                  workers: int = 0, force: bool = False, quiet: bool = True) -> dict:
    """Clean every frame's raw scan of a subject into ``scans/clean/<id>.ply`` and write
    ``clean_report.json`` in the subject folder."""
    root = Path(folder)
    if not root.is_dir():
        raise InputError("subject folder not found", root)
    if (root / "manifest.json").exists():
        jobs = [(str(fr["id"]), root / fr["scan"], root / "scans" / "clean" / f"{fr['id']}.ply")
                for fr in load_manifest(root)["frames"] if fr.get("scan")]  # fmt: skip
    else:
        raw = root / "scans" / "raw"
        files = sorted(p for p in raw.glob("*") if p.suffix.lower() in MESH_SUFFIXES) if raw.is_dir() else []
        jobs = [(p.stem, p, root / "scans" / "clean" / f"{p.stem}.ply") for p in files]
    if not jobs:
        raise InputError("no raw scans found (expected scans/raw/<id>.ply or scans in manifest.json)", root)
    for _, src, _ in jobs:
        if not src.exists():
            raise InputError("scan named in manifest.json not found", src)
    return run_clean_jobs(jobs, root / REPORT, settings or CleanSettings(), workers, force, quiet)


def clean_folder(scans, out: str | os.PathLike, settings: CleanSettings | None = None,
                 workers: int = 0, force: bool = False, quiet: bool = True) -> dict:
    """Clean loose scan files into ``out/<stem>.ply`` with ``out/clean_report.json``."""
    out = Path(out)
    scans = [Path(p) for p in scans]
    for p in scans:
        if not p.is_file():
            raise InputError("scan file not found", p)
    stems = [p.stem for p in scans]
    if len(set(stems)) != len(stems):
        raise InputError("two scans share a file name; their cleaned files would collide", "scans")
    jobs = [(p.stem, p, out / f"{p.stem}.ply") for p in scans]
    return run_clean_jobs(jobs, out / REPORT, settings or CleanSettings(), workers, force, quiet)
