"""How good a cleaned scan is, measured against a true surface (studio subjects).

Distances are exact point-to-triangle distances from Open3D's ``RaycastingScene``, from
points sampled evenly on each surface (trimesh), in mm:

- ``chamfer``: the mean of the two directed mean distances (scan -> truth, truth -> scan);
- ``hausdorff``: the larger of the two directed maxima;
- ``scan_to_truth_p99``: the 99th percentile of scan -> truth (spikes, fragments);
- ``truth_covered``: the fraction of the true surface within ``tol`` mm of the scan.

:func:`truth_with_forearm` rebuilds a studio scan's clean surface (the true posed hand
joined to its forearm, before any spoiling) with the studio's own code and the forearm
recorded in ``truth/scans.json``, so raw and cleaned scans can be compared with what the
scanner should have seen.
"""

from __future__ import annotations

import json
from pathlib import Path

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


def truth_with_forearm(subject: str | Path, frame_id: str):
    """``(verts, faces)`` the studio scan's surface before spoiling: the true posed mesh
    joined to the forearm that ``truth/scans.json`` records, remeshed as the studio does."""
    import torch

    from dhmlite.io import load_hand_model, load_mesh
    from dhmlite.synth.config import load_config
    from dhmlite.synth.scans import Forearm, hand_with_forearm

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
