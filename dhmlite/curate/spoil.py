"""A cleaning test bench that is not the studio: real hand meshes, spoiled the way real
scanners spoil them, with the unspoiled mesh kept as the truth.

:func:`load_real_hand` reads an artist-made hand (``../shared/data/real/templates``; glTF
in metres) into mm and Loop-subdivides it to a scanner's density (about 1.4 mm edges).
:func:`spoil_real` then, with a fixed seed:

1. re-meshes the wrist end (``cap_mm`` of the principal axis) in large triangles, by
   isotropic remeshing of that region alone to ``cap_edge_mm`` edges (pymeshlab): a sparse
   cap beside a dense region, the issue's case (triangles of ~28 mm^2, up to ~50, against
   ~0.6-0.9 mm^2 elsewhere). The result is the *truth*:
   what the scanner should have given, uneven sampling included;
2. cuts a hole of diameter ``hole_mm`` in the dense surface, and a second one-sided hole
   on the border of the sparse cap (dense on one side, large triangles on the other);
3. adds noise along the normals that rises toward grazing angles from a viewpoint:
   ``sigma = noise_mm * (2 - |cos angle|)`` (``noise_mm`` facing the viewpoint, twice that
   at grazing incidence);
4. pushes ``n_spikes`` vertices out along their normals by ``spike_mm`` (a fifth of them
   inside the sparse cap, where removing a vertex deletes a fan of large triangles);
5. adds ``n_fragments`` floating fragments (copies of small surface patches, lifted off
   the surface) and duplicated shells (a patch repeated with its own vertex indices at
   the same place, and a patch repeated 0.4 mm off the surface: two scans that overlap).

Used by ``tests/curate/test_clean_real.py`` and ``bench/curate.py``; distances are
measured with :mod:`dhmlite.surface`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: The artist-made hands of the shared real-data folder (templates/).
REAL_HANDS = ("godot_xr_hand_r.gltf", "webxr_generic_hand_right.glb")


@dataclass(frozen=True)
class SpoiledReal:
    """A spoiled real mesh and its truth (mm).

    Attributes:
        verts, faces: the spoiled scan, ``(V, 3)`` mm and ``(F, 3)``.
        truth_verts, truth_faces: the unspoiled mesh (closed, unevenly sampled).
        cap_faces: ``(F_truth,)`` bool, the truth's faces in the sparse cap.
        spike_verts: indices into ``verts`` of the spike tips.
        largest_hole_mm: perimeter of the largest hole the spoiling cut, mm.
        counts: what was planted (``spikes``, ``fragments``, ``shells``, ``holes``).
    """

    verts: np.ndarray
    faces: np.ndarray
    truth_verts: np.ndarray
    truth_faces: np.ndarray
    cap_faces: np.ndarray
    spike_verts: np.ndarray
    largest_hole_mm: float
    counts: dict


def load_real_hand(path: str | os.PathLike, subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """An artist's hand mesh in mm, vertices merged, Loop-subdivided ``subdivisions`` times:
    ``(verts (V, 3) mm, faces (F, 3))``."""
    import trimesh

    loaded = trimesh.load(Path(path), process=False)
    m = loaded.to_geometry() if isinstance(loaded, trimesh.Scene) else loaded
    from dhmlite.io.units import UNIT_SCALE, guess_units

    v = np.asarray(m.vertices, np.float64)
    units = guess_units(v)
    v = v if units == "mm" else v * UNIT_SCALE[units]
    m = trimesh.Trimesh(v, m.faces, process=True)
    if subdivisions:
        m = m.subdivide_loop(subdivisions)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _wrist_axis(verts, faces):
    """``(centre (3,), axis (3,))``: the principal axis, pointing from the wrist end (the end
    whose cross-section 25 mm in is one loop, not several fingers) into the hand."""
    import trimesh

    m = trimesh.Trimesh(verts, faces, process=False)
    centre = verts.mean(0)
    _, U = np.linalg.eigh(np.cov((verts - centre).T))
    ax = U[:, -1]
    loops = []
    for sign in (1.0, -1.0):
        lo = (sign * (verts - centre) @ ax).min()
        sec = m.section(plane_origin=centre + sign * ax * (lo + 25.0), plane_normal=ax)
        loops.append(len(sec.entities) if sec is not None else 99)
    sign = 1.0 if loops[0] <= loops[1] else -1.0
    return centre, sign * ax


def _disc(verts, faces, centre, radius):
    """``(F,)`` bool: faces whose centroid lies within ``radius`` of ``centre``."""
    return np.linalg.norm(verts[faces].mean(1) - centre, axis=1) < radius


def _loops_max(verts, faces) -> float:
    from dhmlite.curate.clean import boundary_loops

    _, per = boundary_loops(verts, faces)
    return float(per.max()) if len(per) else 0.0


def spoil_real(verts, faces, seed: int = 0, cap_mm: float = 45.0, cap_edge_mm: float = 8.0,
               noise_mm: float = 0.3, n_spikes: int = 40, spike_mm=(6.0, 12.0), n_fragments: int = 3,
               hole_mm: float = 12.0) -> SpoiledReal:  # fmt: skip
    """Spoil a dense real mesh (see the module docstring). ``verts (V, 3)`` mm, closed."""
    import pymeshlab
    import trimesh

    from dhmlite.curate.clean import _arrays, _compact, _meshset

    rng = np.random.default_rng(seed)
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    # 1. the sparse cap: decimate the wrist end alone
    centre, ax = _wrist_axis(verts, faces)
    t = (verts[faces].mean(1) - centre) @ ax
    in_cap = t < t.min() + cap_mm
    ms = _meshset(verts, faces, face_quality=in_cap.astype(np.float64))
    ms.compute_selection_by_condition_per_face(condselect="fq > 0.5")
    ms.meshing_isotropic_explicit_remeshing(targetlen=pymeshlab.PureValue(cap_edge_mm), selectedonly=True,
                                            iterations=6, featuredeg=60)  # fmt: skip
    cap = np.asarray(ms.current_mesh().face_selection_array(), bool)
    tv, tf = _arrays(ms)
    truth = trimesh.Trimesh(tv, tf, process=False)
    normals = np.asarray(truth.vertex_normals, np.float64)
    v, f = tv.copy(), tf.copy()

    # 2. holes: one in the dense surface, one on the cap's border (one-sided)
    along = (tv - centre) @ ax
    far_from_cap = np.flatnonzero(along > along.min() + cap_mm + 30.0)
    c1 = tv[rng.choice(far_from_cap)]
    cap_v = np.zeros(len(tv), bool)
    cap_v[tf[cap]] = True
    dense_v = np.zeros(len(tv), bool)
    dense_v[tf[~cap]] = True
    border = np.flatnonzero(cap_v & dense_v)
    c2 = tv[rng.choice(border)]
    cut = _disc(tv, tf, c1, hole_mm / 2) | (_disc(tv, tf, c2, hole_mm / 2) & ~cap)
    f = f[~cut]
    largest_hole = _loops_max(v, f)

    # 3. noise along the normals, rising toward grazing angles from a viewpoint
    eye = centre + 400.0 * rng.normal(size=3) / np.linalg.norm(rng.normal(size=3))
    ray = eye - v
    cos = np.abs((normals * ray).sum(1)) / np.linalg.norm(ray, axis=1)
    sigma = noise_mm * (2.0 - cos)
    v = v + normals * rng.normal(size=(len(v), 1)) * sigma[:, None]

    # 4. spikes: a fifth inside the sparse cap, the rest anywhere on the surface left
    used = np.unique(f)
    in_cap_v = np.intersect1d(np.unique(tf[cap]), used)
    n_cap = min(n_spikes // 5, len(in_cap_v))
    sv = rng.choice(in_cap_v, n_cap, replace=False)
    rest = np.setdiff1d(used, sv)
    sv = np.concatenate([sv, rng.choice(rest, n_spikes - n_cap, replace=False)])
    v[sv] += normals[sv] * rng.uniform(*spike_mm, size=(len(sv), 1))

    # 5. fragments (lifted patches) and duplicated shells
    parts_v, parts_f, off = [v], [f], len(v)

    def patch(radius):
        c = rng.choice(used)
        sel = f[_disc(v, f, v[c], radius)]
        pv, pf = _compact(v, sel)
        return pv, pf, normals[c]

    for _ in range(n_fragments):
        pv, pf, n = patch(rng.uniform(4.0, 8.0))
        parts_v.append(pv + n * rng.uniform(15.0, 40.0))
        parts_f.append(pf + off)
        off += len(pv)
    pv, pf, _ = patch(10.0)  # the same patch again, its own vertices at the same places
    parts_v.append(pv)
    parts_f.append(pf + off)
    off += len(pv)
    pv, pf, n = patch(12.0)  # a second, overlapping scan of a patch, 0.4 mm off
    parts_v.append(pv + 0.4 * n)
    parts_f.append(pf + off)
    v, f = np.concatenate(parts_v), np.concatenate(parts_f)
    counts = {"spikes": len(sv), "spikes_in_cap": int(n_cap), "fragments": n_fragments, "shells": 2, "holes": 2}
    return SpoiledReal(v, f, tv, tf, cap, sv, largest_hole, counts)


def measure_clean(cleaned_verts, cleaned_faces, spoiled: SpoiledReal, n: int = 60000, seed: int = 0) -> dict:
    """The bench's figures of a cleaned scan against the unspoiled mesh (mm):

    - ``mean``: the symmetric mean surface distance (:func:`dhmlite.surface.compare_surfaces`'s
      chamfer); ``clean_to_truth_mean`` and ``truth_to_clean_mean`` the two directions;
    - ``truth_within_2mm``: fraction of the unspoiled surface within 2.0 mm of the cleaned;
    - ``verts_within_3mm``: fraction of the cleaned vertices within 3.0 mm of the unspoiled
      surface; ``vert_max`` the farthest cleaned vertex;
    - ``cap_within_2mm``: the same as ``truth_within_2mm`` on the sparse cap alone;
    - ``largest_hole_before_mm`` / ``largest_hole_after_mm``: boundary loop perimeters.
    """
    from dhmlite.surface import point_to_surface, sample_surface

    tv, tf = spoiled.truth_verts, spoiled.truth_faces
    cp, _ = sample_surface(cleaned_verts, cleaned_faces, n, seed)
    tp, _ = sample_surface(tv, tf, n, seed + 1)
    c2t = point_to_surface(cp, tv, tf)
    t2c = point_to_surface(tp, cleaned_verts, cleaned_faces)
    vd = point_to_surface(cleaned_verts, tv, tf)
    capp, _ = sample_surface(tv, tf[spoiled.cap_faces], n // 4, seed + 2)
    cap2c = point_to_surface(capp, cleaned_verts, cleaned_faces)
    return {
        "mean": float(0.5 * (c2t.mean() + t2c.mean())),
        "clean_to_truth_mean": float(c2t.mean()),
        "truth_to_clean_mean": float(t2c.mean()),
        "truth_within_2mm": float((t2c <= 2.0).mean()),
        "truth_p99": float(np.percentile(t2c, 99)),
        "cap_within_2mm": float((cap2c <= 2.0).mean()),
        "verts_within_3mm": float((vd <= 3.0).mean()),
        "vert_max": float(vd.max()),
        "largest_hole_before_mm": spoiled.largest_hole_mm,
        "largest_hole_after_mm": _loops_max(cleaned_verts, cleaned_faces),
    }
