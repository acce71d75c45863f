"""How much of a studio subject's registered training poses is the template's shape? The
selected frames registered to their cleaned scans as `train` registers them (from the
keypoints' fitted solve, the default registration settings), once with the template
`train` starts from (the subject's skeleton fitted to its keypoints) and once with the
subject's true rest shape on its true skeleton (``truth/rest.ply``,
``truth/bone_lengths.npy``); or, with ``--run``, the registered (and registered again)
poses a run cached (``RUN/poses/*.npz``), on its own template:

    python bench/pose_shape.py SUBJECT [--run RUN] [--json FILE]

Each hand is posed by DQS at the registered and at the true poses (the studio's true local
rotations and wrist) and compared with itself: ``vertex`` = the mean vertex distance (mm),
``shared`` = the length of the displacement every frame has in common (the mean over frames
of each frame's mean displacement, in the true wrist's frame: a shift that the identity
corrective can learn as shape and that no later registration with that shape undoes),
``spread`` = the RMS over frames of what is left of it, ``wrist`` = the wrist's rotation
error (degrees). Prints a table and a JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import torch


def pose_error(hand, q, root, q_true, root_true) -> dict:
    """``hand`` (a :class:`~dhmlite.rig.hand.HandModel`) posed at ``q, root`` against itself
    at the true ``q_true, root_true`` (``(N, 22, 4)`` quaternions, ``(N, 3)`` mm)."""
    from dhmlite.rig.kinematics import forward_kinematics, pose_mesh, quaternion_to_matrix

    t = hand.tensors(dtype=torch.float64)
    R, Rt = quaternion_to_matrix(q.double()), quaternion_to_matrix(q_true.double())
    v, vt = pose_mesh(t, R, root.double(), method="dqs"), pose_mesh(t, Rt, root_true.double(), method="dqs")
    wrist_true = forward_kinematics(Rt, t["bind"], t["parents"], root_true.double())[:, 0, :3, :3]
    wrist = forward_kinematics(R, t["bind"], t["parents"], root.double())[:, 0, :3, :3]
    per_frame = torch.einsum("nji,nvj->nvi", wrist_true, v - vt).mean(1)  # (N, 3), the wrist's frame
    shared = per_frame.mean(0)
    rel = wrist_true.transpose(1, 2) @ wrist
    cos = ((rel.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)
    return {"vertex_mm": float((v - vt).norm(dim=-1).mean()), "shared_mm": float(shared.norm()),
            "shared_xyz_mm": shared.tolist(), "spread_mm": float((per_frame - shared).norm(dim=1).pow(2).mean().sqrt()),
            "wrist_deg": float(torch.rad2deg(torch.arccos(cos)).mean()), "frames": len(q)}  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("subject", type=Path, help="a studio subject folder (synth, clean, select, render)")
    ap.add_argument("--run", type=Path, default=None, help="read a run's cached registered poses instead")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    from machine import cpu_name, emit_json

    from dhmlite.io import load_mesh, load_subject
    from dhmlite.io.hand_model import load_hand_model
    from dhmlite.model import data
    from dhmlite.model.config import TrainConfig
    from dhmlite.pose.solver import PoseSolver

    t0 = time.perf_counter()
    sub = load_subject(args.subject)
    rows = {}
    if args.run is not None:
        hand = load_hand_model(args.run / "template")
        for name in ("registered", "reregistered"):
            path = args.run / "poses" / f"{name}.npz"
            if path.exists():
                with np.load(path) as z:
                    ids, q, root = [str(i) for i in z["ids"]], torch.as_tensor(z["quaternions"]), torch.as_tensor(z["root"])
                rows[f"{args.run.name}: {name}"] = pose_error(hand, q, root, *data.true_poses(sub, ids))
    else:
        cfg = TrainConfig()
        ids = data.training_frame_ids(sub, cfg)
        template, _ = data.subject_template(sub, cfg.skeleton)
        truth = sub.hand.with_bone_lengths(np.load(args.subject / "truth" / "bone_lengths.npy"))
        rest = load_mesh(args.subject / "truth" / "rest.ply")[0]
        truth = dataclasses.replace(truth, verts=np.asarray(rest, dtype=truth.verts.dtype))
        for name, hand in (("the template train starts from", template), ("the true shape and skeleton", truth)):
            start = PoseSolver(hand, dtype=torch.float64, method="fit")
            q0, r0 = data.frame_poses(sub, ids, start, hand.bone_lengths())
            q, root = data.registered_poses(sub, ids, hand, q0, r0, None, True, **data.registration_options(cfg))
            rows[name] = pose_error(hand, q, root, *data.true_poses(sub, ids))
    print(f"{args.subject}: registered training poses against the true ones (DQS, mm)")
    print(f"{'hand':40s} {'frames':>6s} {'vertex':>7s} {'shared':>7s} {'spread':>7s} {'wrist deg':>9s}")
    for name, r in rows.items():
        print(f"{name:40s} {r['frames']:6d} {r['vertex_mm']:7.3f} {r['shared_mm']:7.3f} {r['spread_mm']:7.3f} "
              f"{r['wrist_deg']:9.2f}")  # fmt: skip
    out = {"subject": str(args.subject), "cpu": cpu_name(), "seconds": time.perf_counter() - t0, "rows": rows}
    return emit_json(out, args.json)


if __name__ == "__main__":
    raise SystemExit(main())
