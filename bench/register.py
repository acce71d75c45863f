"""Training poses on a studio subject: keypoint-solved, registered to the scans, true.

    python bench/register.py SUBJECT [--frames selection|train] [--json FILE] [--set key=value ...]

For each frame (``selection.json``'s by default), the template that training poses
(``hand.with_bone_lengths`` of the keypoints' mean bone lengths, the solver on it) is
posed by LBS at (a) the keypoint-solved pose (what ``train`` uses), (b) that pose
registered to the frame's cleaned scan (:func:`dhmlite.register.register_frames`) and
(c) the true pose (``truth/poses.npz``: the true local rotations and wrist), and compared
with the true mesh (``truth/meshes``): the mean vertex error, mm; and the posed joints
against the true joints (``truth/poses.npz: joints``), mm. ``--set`` overrides a
:class:`RegisterSettings` field (``--set prior_rotation=4``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np
import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("subject")
    ap.add_argument("--frames", choices=("selection", "train"), default="selection")
    ap.add_argument("--json")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)

    from dhmlite.io import load_mesh, load_subject
    from dhmlite.io.selection import read_selection
    from dhmlite.model.data import frame_poses, subject_bone_lengths
    from dhmlite.pose.solver import PoseSolver
    from dhmlite.register import RegisterSettings, register_frames
    from dhmlite.rig.kinematics import forward_kinematics, pose_mesh, quaternion_to_matrix
    from dhmlite.synth.studio import load_truth

    subject = load_subject(args.subject)
    if args.frames == "selection":
        ids = read_selection(subject.root / "selection.json", [f.id for f in subject.frames])
    else:
        ids = [f.id for f in subject.split("train")]
    over = {}
    for kv in args.set:
        k, v = kv.split("=", 1)
        typ = {f.name: f.type for f in dataclasses.fields(RegisterSettings)}[k]
        over[k] = (int if typ == "int" else float)(v)
    settings = RegisterSettings(**over)

    bl = subject_bone_lengths(subject, subject.hand)
    template = subject.hand.with_bone_lengths(bl)
    solver = PoseSolver(template, dtype=torch.float64)
    q, root = frame_poses(subject, ids, solver, bl)
    t0 = time.perf_counter()
    reg = register_frames(subject, ids, template, q, root, settings)
    seconds = time.perf_counter() - t0

    truth = load_truth(subject.root)
    index = {str(i): k for k, i in enumerate(truth["ids"])}
    sel = np.array([index[i] for i in ids])
    R_true = torch.as_tensor(truth["rotations"][sel])
    root_true = torch.as_tensor(truth["root"][sel])
    joints_true = truth["joints"][sel]
    meshes = np.stack([load_mesh(subject.frame(i).truth)[0] for i in ids])

    t = template.tensors(dtype=torch.float64)
    poses = {"keypoints": (quaternion_to_matrix(q), root), "registered": (quaternion_to_matrix(reg.quaternions), reg.root),
             "true": (R_true, root_true)}  # fmt: skip
    rows = {}
    for name, (R, r) in poses.items():
        v = pose_mesh(t, R, r).numpy()
        j = forward_kinematics(R, t["bind"], t["parents"], r)[..., :3, 3].numpy()
        ve = np.linalg.norm(v - meshes, axis=-1).mean(1)  # (N,)
        je = np.linalg.norm(j - joints_true, axis=-1).mean(1)
        rows[name] = {"vertex_mm": float(ve.mean()), "vertex_mm_max_frame": float(ve.max()),
                      "joint_mm": float(je.mean()), "per_frame_vertex": ve.tolist()}  # fmt: skip
    out = {"subject": str(subject.root), "frames": len(ids), "skipped": reg.skipped, "seconds": seconds,
           "settings": dataclasses.asdict(settings), "rows": rows,
           "status": dict(zip(ids, reg.status, strict=True)), "reports": reg.reports}  # fmt: skip
    print(f"{len(ids)} frames, {len(reg.skipped)} skipped, registration {seconds:.1f} s "
          f"({seconds / len(ids):.2f} s a frame)")
    print("| poses | LBS vertex error, mm | worst frame, mm | joint error, mm |")
    print("| --- | --- | --- | --- |")
    for name, row in rows.items():
        print(f"| {name} | {row['vertex_mm']:.3f} | {row['vertex_mm_max_frame']:.3f} | {row['joint_mm']:.3f} |")
    better = np.mean(np.array(rows["registered"]["per_frame_vertex"]) < np.array(rows["keypoints"]["per_frame_vertex"]))
    print(f"registered better than keypoints on {100 * better:.0f}% of frames")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
