"""Raw scans: the posed true mesh joined to a forearm, re-meshed by marching cubes (a
topology unrelated to the template), then spoiled the way real scans are.

The surface to mesh is the smooth union of the truth's signed distance (unsigned distance
from Open3D, sign from libigl's fast winding number, which stays right where posed
fingers touch) and a capped elliptical cone along the forearm; the blend radius fades
away from the wrist, so fingers near the forearm do not fuse with it. The forearm's far
cap is cut off (scans end open there). Then: holes where the virtual scanner views do not
see (between fingers, inside a fist, grazing angles), Gaussian noise along the normals,
spikes, floating fragments, duplicate and degenerate faces.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from dhmlite.io import load_hand_model, load_mesh
from dhmlite.surface import vertex_normals
from dhmlite.synth import sdf
from dhmlite.synth.config import ScanConfig, load_config
from dhmlite.synth.volume import Volume, marching_cubes, sample_narrow_band


@dataclass(frozen=True)
class Forearm:
    """Where the forearm goes: ``wrist (3,)`` mm, unit ``axis (3,)`` from the wrist towards
    the elbow, unit ``palmar (3,)`` the palm normal, ``length`` mm beyond the wrist."""

    wrist: np.ndarray
    axis: np.ndarray
    palmar: np.ndarray
    length: float
    radius: tuple[float, float] = (26.0, 31.0)  #: lateral half-width at the wrist / far end
    flatten: float = 0.68  #: thickness / width

    def sdf(self, p: np.ndarray) -> np.ndarray:
        c = self.wrist + 3.0 * self.palmar
        q = sdf.squash(p, c, self.palmar, self.flatten)
        return sdf.capped_cone(q, c - 12.0 * self.axis, c + self.length * self.axis, *self.radius) * self.flatten


def mesh_distance(verts: np.ndarray, faces: np.ndarray, sign: str = "parity", nthreads: int = 0):
    """A function ``(N, 3) -> (N,)`` float32 signed distance to a closed mesh (negative
    inside), from Open3D's raycasting scene. ``sign``: ``"parity"`` (Open3D's ray count,
    fast; wrong inside the lens where two parts of a posed mesh overlap) or ``"winding"``
    (libigl's fast winding number, right there too, about twice the cost)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    if sign == "winding":
        import igl

        V, F = np.ascontiguousarray(verts, dtype=np.float64), np.ascontiguousarray(faces, dtype=np.int64)

        def fn(p):
            q = o3d.core.Tensor(np.ascontiguousarray(p, dtype=np.float32))
            d = scene.compute_distance(q, nthreads=nthreads).numpy()
            w = igl.fast_winding_number(V, F, np.ascontiguousarray(p, dtype=np.float64))
            return np.where(w > 0.5, -d, d)

        return fn

    def fn(p):
        q = o3d.core.Tensor(np.ascontiguousarray(p, dtype=np.float32))
        return scene.compute_signed_distance(q, nthreads=nthreads).numpy()

    return fn


def largest_component(verts, faces):
    """The largest connected component (by face count) of a mesh: ``(verts, faces)``."""
    from scipy.sparse.csgraph import connected_components

    n = len(verts)
    e = faces[:, [0, 1, 1, 2]].reshape(-1, 2)
    g = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, label = connected_components(g, directed=False)
    fl = label[faces[:, 0]]
    big = np.bincount(fl).argmax()
    return compact(verts, faces[fl == big])


def hand_with_forearm(verts, faces, arm: Forearm, spacing: float, blend: float = 6.0, nthreads: int = 0):
    """Marching-cubes mesh (``spacing`` mm) of the posed hand ``(verts, faces)`` joined to
    the forearm, open at the forearm's far end, one component. Returns ``(verts, faces)``.

    The hand's distance is sampled only over its own box (narrow band), the forearm's
    analytically, and the two are blended on the common grid."""
    hand = mesh_distance(verts, faces, nthreads=nthreads)
    far = arm.wrist + arm.length * arm.axis
    pts = np.concatenate([verts, far[None] + arm.radius[1] * np.eye(3), far[None] - arm.radius[1] * np.eye(3)])
    lo = pts.min(0) - 4 * spacing
    hi = pts.max(0) + 4 * spacing
    # the hand's box, on the same lattice
    hlo = lo + np.floor((verts.min(0) - 4 * spacing - lo) / spacing).clip(0) * spacing
    hhi = np.minimum(verts.max(0) + 4 * spacing, hi)
    hv = sample_narrow_band(hand, hlo, hhi, spacing, coarse_factor=4 if spacing < 1.5 else 3,
                            band_mm=2.2 * spacing)
    shape = np.ceil((hi - lo) / spacing).astype(int) + 1
    big = np.float32(1e3)
    values = np.full(tuple(shape), big, np.float32)
    o = np.round((hlo - lo) / spacing).astype(int)
    hs = np.minimum(np.array(hv.values.shape), shape - o)
    values[o[0]:o[0] + hs[0], o[1]:o[1] + hs[1], o[2]:o[2] + hs[2]] = hv.values[:hs[0], :hs[1], :hs[2]]
    arm_v = sample_narrow_band(arm.sdf, lo, lo + (shape - 1) * spacing, spacing, band_mm=2.2 * spacing)
    ax = [((lo[d] + spacing * np.arange(shape[d]) - arm.wrist[d]) * arm.axis[d]).astype(np.float32)
          for d in range(3)]
    t = ax[0][:, None, None] + ax[1][None, :, None] + ax[2][None, None, :]  # along the forearm
    k = (blend * np.exp(-0.5 * (t / 15.0) ** 2)).astype(np.float32)
    values = sdf.smooth_union(values, arm_v.values, k)
    band = np.abs(values) < 2.2 * spacing
    v, f = marching_cubes(Volume(values, lo, float(spacing), band))
    # cut the far cap open
    c = v[f].mean(1)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    cap = ((c - arm.wrist) @ arm.axis > arm.length - 0.75 * spacing) & (n @ arm.axis > 0.5)
    return largest_component(*compact(v, f[~cap]))


def compact(verts, faces):
    """Drop unreferenced vertices; returns ``(verts, faces)``."""
    used = np.zeros(len(verts), bool)
    used[faces.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return verts[used], remap[faces]


def face_areas(verts, faces):
    return 0.5 * np.linalg.norm(np.cross(verts[faces[:, 1]] - verts[faces[:, 0]],
                                         verts[faces[:, 2]] - verts[faces[:, 0]]), axis=1)


def adjacency(n: int, faces: np.ndarray) -> sp.csr_matrix:
    """``(n, n)`` row-normalised vertex adjacency (for smoothing scalar fields)."""
    i = faces[:, [0, 1, 2, 1, 2, 0]].reshape(-1)
    j = faces[:, [1, 2, 0, 0, 1, 2]].reshape(-1)
    A = sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    A.data[:] = 1.0
    deg = np.asarray(A.sum(1)).ravel()
    return sp.diags(1.0 / np.maximum(deg, 1)) @ A


def view_directions(n: int, avoid: np.ndarray) -> np.ndarray:
    """``(n, 3)`` scanner view directions (towards the scanner) spread over the sphere
    (Fibonacci), none within 40 degrees of ``avoid`` (the forearm, where no camera sits)."""
    k = np.arange(4 * n) + 0.5
    phi = np.arccos(1 - 2 * k / (4 * n))
    th = np.pi * (1 + 5**0.5) * k
    d = np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1)
    d = d[d @ avoid < np.cos(np.deg2rad(40))]
    return d[np.linspace(0, len(d) - 1, n).round().astype(int)]


def visibility(verts, faces, normals, dirs, max_angle: float = 75.0, max_samples: int = 15000,
               nthreads: int = 0) -> np.ndarray:
    """``(V,)`` sum over views of ``cos(angle)`` for views that see each vertex unoccluded
    (directional rays from the vertex, Open3D), 0 for vertices no view sees. Rays are cast
    from at most ``max_samples`` evenly spread vertices; the others take their nearest
    sample's value (the field is smoothed afterwards anyway)."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    sub = np.arange(len(verts))
    if len(verts) > max_samples:
        sub = np.unique(np.linspace(0, len(verts) - 1, max_samples).round().astype(int))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    V, C = len(sub), len(dirs)
    o = verts[sub, None] + 0.3 * normals[sub, None]
    rays = np.concatenate([np.broadcast_to(o, (V, C, 3)), np.broadcast_to(dirs[None], (V, C, 3))], -1)
    hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)), nthreads=nthreads)["t_hit"].numpy()
    cos = normals[sub] @ dirs.T
    ok = np.isinf(hit) & (cos > np.cos(np.deg2rad(max_angle)))
    vis = (ok * cos).sum(1)
    if len(sub) == len(verts):
        return vis
    return vis[cKDTree(verts[sub]).query(verts)[1]]


def spoil(verts, faces, rng: np.random.Generator, cfg: ScanConfig, forearm_axis, nthreads: int = 0) -> tuple:
    """Spoil a clean scan; returns ``(verts, faces, stats)``. ``stats`` records every draw:
    ``noise_mm``, ``hole_fraction`` (area removed), ``fragments``, ``spikes``,
    ``duplicate_faces``, ``degenerate_faces``."""
    normals = vertex_normals(verts, faces)
    # holes: remove the least visible surface, up to a drawn fraction of the area
    A = adjacency(len(verts), faces)
    vis = visibility(verts, faces, normals, view_directions(cfg.n_views, forearm_axis), nthreads=nthreads)
    for _ in range(4):
        vis = A @ vis
    area = face_areas(verts, faces)
    hole_target = rng.uniform(*cfg.holes)
    score = vis[faces].mean(1) + 1e-6 * rng.random(len(faces))
    order = np.argsort(score)
    csum = np.cumsum(area[order])
    cut_at = hole_target
    for _ in range(3):  # islands cut off by the holes go too: aim so the total hits the target
        keep = np.ones(len(faces), bool)
        keep[order[:np.searchsorted(csum, cut_at * area.sum())]] = False
        v, f = largest_component(verts, faces[keep])  # no islands left between the holes
        hole_fraction = float(1.0 - face_areas(v, f).sum() / area.sum())
        if abs(hole_fraction - hole_target) < 0.002:
            break
        cut_at = max(cut_at - (hole_fraction - hole_target), 0.0)
    n = vertex_normals(v, f)
    # noise along the normals
    sigma = rng.uniform(*cfg.noise_mm)
    v = v + n * rng.normal(0.0, sigma, size=(len(v), 1))
    # spikes
    n_spikes = int(rng.integers(cfg.spikes[0], cfg.spikes[1] + 1))
    sv = rng.choice(len(v), n_spikes, replace=False)
    v[sv] += n[sv] * rng.uniform(*cfg.spike_mm, size=(n_spikes, 1))
    # floating fragments: copies of small surface patches, lifted off the surface (a lift
    # that lands within 3 mm of the surface is drawn again)
    from scipy.spatial import cKDTree

    n_frag = int(rng.integers(cfg.fragments[0], cfg.fragments[1] + 1))
    new_v, new_f = [v], [f]
    base = len(v)
    centroids = v[f].mean(1)
    tree = cKDTree(v)
    for _ in range(n_frag):  # a handful of patches
        for _try in range(10):
            c = int(rng.integers(len(f)))
            r = rng.uniform(*cfg.fragment_radius_mm)
            pv, pf = compact(v, f[np.linalg.norm(centroids - centroids[c], axis=1) < r])
            pv = pv + n[f[c, 0]] * rng.uniform(5.0, 15.0) + rng.normal(0, 2.0, 3)
            if tree.query(pv)[0].min() > 3.0:
                break
        new_v.append(pv)
        new_f.append(pf + base)
        base += len(pv)
    v, f = np.concatenate(new_v), np.concatenate(new_f)
    # duplicate and degenerate faces
    n_dup = int(rng.integers(cfg.duplicate_faces[0], cfg.duplicate_faces[1] + 1))
    n_deg = int(rng.integers(cfg.degenerate_faces[0], cfg.degenerate_faces[1] + 1))
    dup = f[rng.choice(len(f), n_dup, replace=False)]
    src = f[rng.choice(len(f), n_deg, replace=False)]
    deg = src.copy()
    deg[:, 2] = deg[:, 1]  # a repeated vertex: zero area
    f = np.concatenate([f, dup, deg])
    perm = rng.permutation(len(f))  # scanners do not sort their faces
    stats = {"noise_mm": float(sigma), "hole_fraction": hole_fraction, "hole_target": float(hole_target),
             "fragments": n_frag, "spikes": n_spikes, "duplicate_faces": n_dup, "degenerate_faces": n_deg}
    return v, f[perm], stats


def decimate(verts, faces, target_faces: int):
    """Quadric edge-collapse decimation (pymeshlab) to ``target_faces``."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(verts, faces))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(target_faces), preserveboundary=True,
                                                preservenormal=True)
    m = ms.current_mesh()
    return m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)


def make_scan(verts, faces, wrist_transform, rng: np.random.Generator, cfg: ScanConfig, nthreads: int = 0):
    """One raw scan of a posed truth mesh ``(verts (V, 3), faces)``; ``wrist_transform
    (4, 4)`` the posed wrist joint; ``nthreads`` for Open3D (0: all cores; 1 in parallel
    workers). Returns ``(verts, faces, stats)``."""
    length = float(rng.uniform(*cfg.forearm_mm))
    arm = Forearm(wrist_transform[:3, 3].copy(), wrist_transform[:3, 0].copy(),
                  wrist_transform[:3, 1].copy(), length)
    v, f = hand_with_forearm(np.asarray(verts, np.float64), np.asarray(faces), arm, cfg.spacing_mm,
                             cfg.forearm_blend_mm, nthreads)
    clean_faces = len(f)
    if cfg.decimate_faces > 0 and cfg.decimate_faces < len(f):
        v, f = decimate(v, f, cfg.decimate_faces)
    v, f, stats = spoil(v, f, rng, cfg, arm.axis, nthreads)
    stats.update({"forearm_mm": length, "forearm_axis": arm.axis.tolist(), "wrist": arm.wrist.tolist(),
                  "clean_faces": int(clean_faces)})
    return v, f, stats


def truth_with_forearm(subject: str | Path, frame_id: str):
    """``(verts, faces)`` the studio scan's surface before spoiling: the true posed mesh
    joined to the forearm that ``truth/scans.json`` records, remeshed as the studio does."""
    import torch

    root = Path(subject)
    st = json.loads((root / "truth" / "scans.json").read_text())[frame_id]
    cfg = json.loads((root / "truth" / "subject.json").read_text())["config"]
    scans_cfg = load_config().scans
    spacing = float(cfg.get("scans", {}).get("spacing_mm", scans_cfg.spacing_mm))
    blend = float(cfg.get("scans", {}).get("forearm_blend_mm", scans_cfg.forearm_blend_mm))
    poses = np.load(root / "truth" / "poses.npz")
    k = int(np.flatnonzero(poses["ids"] == frame_id)[0])
    hand = load_hand_model(root / "hand_model")  # the truth's joint frames are the template's
    wrist_rot = hand.bind[0, :3, :3] @ poses["rotations"][k, 0]
    axis = np.asarray(st["forearm_axis"])
    if abs(wrist_rot[:, 0] @ axis) < 0.999:
        raise ValueError(f"{frame_id}: recorded forearm axis does not match the wrist's x-axis")
    arm = Forearm(np.asarray(st["wrist"]), axis, wrist_rot[:, 1].copy(), float(st["forearm_mm"]))
    tv, tf = load_mesh(root / "truth" / "meshes" / f"{frame_id}.ply")
    torch.set_num_threads(1)
    return hand_with_forearm(tv, tf, arm, spacing, blend)
