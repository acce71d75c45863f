"""``dhmlite info PATH``: describe and validate a hand model, subject, keypoint file or scan."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dhmlite.errors import InputError


def register(sub, formatter):
    p = sub.add_parser(
        "info",
        help="describe and validate a hand_model folder, subject folder, keypoint file or scan",
        description="Load PATH with the reader its kind needs, check it, and print a summary.\n"
        "PATH: a DeepHandMesh hand_model/ folder, a subject folder (manifest.json), a keypoint\n"
        "file (.pts/.npy/.npz/.json) or a mesh (.ply/.obj/.off/.stl/.glb).",
        formatter_class=formatter,
    )
    p.add_argument("path", type=Path, help="what to inspect")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run_info)


def describe(path: Path) -> dict:
    """A summary of whatever ``path`` holds (raises :class:`InputError` if it is invalid)."""
    from dhmlite import io

    path = Path(path)
    if not path.exists():
        raise InputError("not found", path)
    if path.is_dir() and (path / "hand.obj").exists():
        hand = io.load_hand_model(path)
        ext = hand.verts.max(0) - hand.verts.min(0)
        return {"kind": "hand_model", "verts": hand.n_verts, "faces": len(hand.faces),
                "joints": hand.n_joints, "root": hand.joint_names[int(np.flatnonzero(hand.parents < 0)[0])],
                "extent_mm": ext.round(1).tolist()}  # fmt: skip
    if path.is_dir():
        subject = io.load_subject(path)
        from dhmlite.io.subject import SPLITS

        splits = {s: len(subject.split(s)) for s in SPLITS}
        return {"kind": "subject", "name": subject.name, "frames": len(subject.frames), **splits,
                "sequences": len({f.sequence for f in subject.frames}),
                "template_verts": subject.hand.n_verts,
                "has_selection": (path / "selection.json").exists(),
                "has_views": (path / "views").is_dir()}  # fmt: skip
    if path.suffix.lower() in (".pts", ".npy", ".npz", ".json"):
        kp, valid = io.load_keypoints(path)
        return {"kind": "keypoints", "valid": int(valid.sum()),
                "extent_mm": np.ptp(kp[valid], axis=0).round(1).tolist()}  # fmt: skip
    verts, faces = io.load_mesh(path)
    return {"kind": "mesh", "verts": len(verts), "faces": len(faces),
            "extent": np.ptp(verts, axis=0).round(3).tolist()}  # fmt: skip


def run_info(args) -> int:
    info = describe(args.path)
    if args.json:
        print(json.dumps(info))
    else:
        print(f"{args.path}: {info.pop('kind')}")
        for k, v in info.items():
            print(f"  {k}: {v}")
    return 0
