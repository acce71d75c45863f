"""Accuracy ladder on a studio subject: how close the decoder gets to the truth, rung by rung.

    python bench/ladder.py capacity SUBJECT [--steps 600] [--lr 1e-3] [--json FILE]
    python bench/ladder.py measure SUBJECT RUN [RUN ...] [--which best|last] [--split test|val] [--json FILE]

``capacity``: the decoder (the training template, ``train --quick``'s settings) fitted
directly to the true meshes of the selected training frames, posed at their true poses,
with a 3D loss (mean vertex distance, full batch, Adam): what the decoder can learn at
all. ``measure``: the same metrics for trained runs (their ``best`` or ``last`` checkpoints).

Every figure is on the test frames (``--split val``: the validation frames, where settings
are chosen), beside the paper's LBS baseline (as `dhmlite evaluate`:
the subject's template re-proportioned to its keypoints' mean bone lengths, LBS, no
correctives, its own solved poses):

- ``vertex``: mean vertex error at the true poses (``truth/poses.npz``), mm;
- ``normal`` / ``tangential``: the mean of the error's component along the truth's vertex
  normal (absolute) and across it; ``offset``: the signed mean normal component (> 0: the
  prediction is outside the true skin);
- ``pose``: the vertex error where the truth's pose effects exceed ``POSE_REGION_MM``;
- ``wrist``: the vertex error of the vertices within 30 mm of the wrist joint at rest;
  ``beyond``: of the vertices beyond the wrist joint's plane (its +x side at rest, toward
  the forearm: what no scan point reaches after the wrist cut); ``offset_hand``: the
  signed mean normal component on the hand's side of that plane;
- ``surface``: the symmetric surface distance at the true poses (5000 points a surface,
  as ``dhmlite evaluate``);
- ``solved``: the mean vertex error at the keypoint-solved poses.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch

WRIST_RADIUS_MM = 30.0


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(N, V, 3)`` unit area-weighted vertex normals of ``verts (N, V, 3)``."""
    a, b, c = (verts[:, faces[:, k]] for k in range(3))
    fn = np.cross(b - a, c - a)  # (N, F, 3), |fn| = 2 area
    n = np.zeros_like(verts)
    for k in range(3):
        np.add.at(n, (slice(None), faces[:, k]), fn)
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def ladder_metrics(subject_folder, decoder, split: str = "test") -> dict:
    """``{"model": {...}, "lbs": {...}}`` of the module docstring's figures on ``split``'s frames."""
    from dhmlite.evaluate.protocol import (
        decode_all,
        load_true_poses,
        load_truth_meshes,
        paper_template,
        test_frames,
        test_poses,
    )
    from dhmlite.io import load_subject
    from dhmlite.model.decoder import lbs_baseline
    from dhmlite.surface import surface_distances
    from dhmlite.synth.gap import POSE_REGION_MM, pose_effects

    subj = load_subject(subject_folder)
    frames = test_frames(subj) if split == "test" else subj.split(split)
    if not frames:
        sys.exit(f"ladder.py: {subject_folder} has no {split!r} frames")
    ids = [f.id for f in frames]
    decoder = decoder.eval()
    base_hand = paper_template(subj)  # the paper's baseline, as `dhmlite evaluate` has it
    base = lbs_baseline(base_hand).eval()
    truth = load_truth_meshes(frames, decoder.n_verts)
    q, root = load_true_poses(subj, ids)
    sq, sroot = test_poses(frames, decoder.hand(), decoder.bone_lengths.cpu().numpy())
    bq, broot = test_poses(frames, base_hand, base_hand.bone_lengths())
    faces = decoder.faces.cpu().numpy()
    normals = vertex_normals(truth, faces)
    region = pose_effects(subj.root, ids, truth) > POSE_REGION_MM
    rest = decoder.template.detach().double().cpu().numpy()
    wrist_joint = decoder.hand().joint_positions[0]
    wrist = np.linalg.norm(rest - wrist_joint, axis=1) < WRIST_RADIUS_MM
    bind = np.asarray(decoder.hand().bind, dtype=np.float64)
    beyond = (rest - bind[0, :3, 3]) @ bind[0, :3, 0] > 0  # the wrist joint's +x: toward the forearm
    at_true = {"model": decode_all(decoder, q, root), "lbs": decode_all(base, q, root)}
    surf = surface_distances(at_true, faces, truth, faces, 5000, seed=0)
    out = {}
    for name, dec in (("model", decoder), ("lbs", base)):
        d = at_true[name] - truth
        e = np.linalg.norm(d, axis=-1)
        dn = (d * normals).sum(-1)
        solved = np.linalg.norm(decode_all(dec, *((sq, sroot) if name == "model" else (bq, broot))) - truth,
                                axis=-1)
        out[name] = {
            "vertex": float(e.mean()), "normal": float(np.abs(dn).mean()),
            "tangential": float(np.linalg.norm(d - dn[..., None] * normals, axis=-1).mean()),
            "offset": float(dn.mean()), "pose": float(e[region].mean()), "wrist": float(e[:, wrist].mean()),
            "beyond": float(e[:, beyond].mean()), "offset_hand": float(dn[:, ~beyond].mean()),
            "surface": float(surf[name].mean()), "solved": float(solved.mean()),
            "solved_frames_better": None,
        }  # fmt: skip
        out[name]["_solved_per_frame"] = solved.mean(1)
    better = out["model"].pop("_solved_per_frame") < out["lbs"].pop("_solved_per_frame")
    out["model"]["solved_frames_better"] = float(better.mean())
    out["n_frames"] = len(ids)
    out["split"] = split
    out["n_wrist_verts"] = int(wrist.sum())
    out["n_beyond_verts"] = int(beyond.sum())
    return out


def fit_capacity(subject_folder, steps: int, lr: float, quiet: bool = False):
    """The decoder of ``train --quick`` fitted to the true meshes at the true poses of the
    selected training frames (mean vertex distance, full batch, Adam)."""
    from dhmlite.evaluate.protocol import load_true_poses, load_truth_meshes
    from dhmlite.model.config import load_config, preset
    from dhmlite.model.data import prepare

    config = load_config(preset("quick"))
    setup = prepare(subject_folder, config, quiet=True)
    dec = setup.decoder.train()
    subj = setup.source.subject
    frames = [subj.frame(i) for i in setup.train_ids]
    truth = torch.as_tensor(load_truth_meshes(frames, dec.n_verts), dtype=torch.float32)
    q, root = (x.float() for x in load_true_poses(subj, setup.train_ids))
    opt = torch.optim.Adam(dec.parameters(), lr=lr)
    t0 = time.perf_counter()
    for s in range(steps):
        loss = (dec(q, root) - truth).norm(dim=-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if not quiet and (s % 100 == 0 or s == steps - 1):
            print(f"step {s:4d}  train vertex error {float(loss):.3f} mm", file=sys.stderr)
    return dec, {"steps": steps, "lr": lr, "train_vertex_mm": float(loss), "seconds": time.perf_counter() - t0}


def table(rows: dict) -> str:
    keys = ("vertex", "normal", "tangential", "offset", "pose", "wrist", "beyond", "offset_hand", "surface",
            "solved")  # fmt: skip
    lines = ["| rung | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for name, m in rows.items():
        for who in ("model", "lbs"):
            lines.append(f"| {name} {who} | " + " | ".join(f"{m[who][k]:.3f}" for k in keys) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("capacity")
    c.add_argument("subject")
    c.add_argument("--steps", type=int, default=600)
    c.add_argument("--lr", type=float, default=1e-3)
    c.add_argument("--json")
    m = sub.add_parser("measure")
    m.add_argument("subject")
    m.add_argument("runs", nargs="+")
    m.add_argument("--which", default="best", choices=("best", "last"), help="the runs' checkpoint")
    m.add_argument("--split", default="test", choices=("test", "val"),
                   help="the frames measured: 'test', or 'val' to choose settings on")
    m.add_argument("--json")
    a = p.parse_args(argv)
    torch.manual_seed(0)
    rows, extra = {}, {}
    if a.cmd == "capacity":
        dec, extra["capacity"] = fit_capacity(a.subject, a.steps, a.lr)
        rows["capacity"] = ladder_metrics(a.subject, dec)
    else:
        from dhmlite.model.run import load_run

        for r in a.runs:
            rows[f"{r} ({a.which}, {a.split})"] = ladder_metrics(a.subject, load_run(r, a.which), a.split)
    print(table(rows))
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rows": rows, **extra}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
