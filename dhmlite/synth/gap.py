"""The gap the learned correctives must close: linear blend skinning of the template,
re-proportioned to the true bone lengths and driven by the true rotations, against the
truth meshes.

Split of the error at each vertex of each frame (all mm, Euclidean):

- ``total``:    |LBS(template_bl) - truth|
- ``identity``: |LBS(template_bl) - LBS(true rest)|, the identity part (the rest shapes
  differ), carried through the pose;
- ``pose``:     |LBS(true rest) - truth|, the pose-dependent part (what LBS of the right
  rest shape still misses: DQS's volume, knuckles, creases, thenar bulge);
- ``rest``:     |template_bl rest - true rest| at rest, for reference.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from dhmlite.io import load_hand_model, load_mesh, load_subject
from dhmlite.rig.kinematics import pose_mesh


def _summary(err: np.ndarray) -> dict:
    """``err (N, V)`` -> mean (over vertices and frames), max, per-frame mean of means."""
    return {"mean_mm": float(err.mean()), "max_mm": float(err.max()),
            "p95_mm": float(np.percentile(err, 95))}


#: where the truth's pose effects count as present (``pose_effects`` above this), mm
POSE_REGION_MM = 1.0


def _posed(folder: Path, ids):
    """The template re-proportioned to the true bone lengths (as a HandModel and as its
    float64 tensors), the true poses of ``ids`` and the true rest mesh:
    ``(hand_bl, tensors, R (N, 22, 3, 3), root (N, 3), rest_true (V, 3))``."""
    template = load_hand_model(folder / "hand_model")
    lengths = np.load(folder / "truth" / "bone_lengths.npy")
    rest_true, _ = load_mesh(folder / "truth" / "rest.ply")
    with np.load(folder / "truth" / "poses.npz") as z:
        index = {str(fid): k for k, fid in enumerate(z["ids"])}
        sel = np.array([index[str(i)] for i in ids])
        R, root = torch.as_tensor(z["rotations"][sel]), torch.as_tensor(z["root"][sel])
    hand_bl = template.with_bone_lengths(lengths)
    return hand_bl, hand_bl.tensors(dtype=torch.float64), R, root, rest_true


def pose_effects(subject_folder: str | os.PathLike, ids, truth: np.ndarray | None = None) -> np.ndarray | None:
    """``(N, V)`` mm: at each vertex of frames ``ids``, how far the true mesh is from LBS of
    the true rest shape at the true pose, i.e. what the truth's pose effects (DQS's volume,
    knuckles, creases, thenar bulge) move it: the pose corrective's work.

    ``truth``: the frames' true meshes ``(N, V, 3)`` if already loaded. Returns None when
    the folder has no studio truth (``truth/rest.ply``, ``bone_lengths.npy``, ``poses.npz``).
    """
    folder = Path(subject_folder)
    if not all((folder / "truth" / n).exists() for n in ("rest.ply", "bone_lengths.npy", "poses.npz")):
        return None
    _, t, R, root, rest_true = _posed(folder, ids)
    if truth is None:
        subject = load_subject(folder)
        truth = np.stack([load_mesh(subject.frame(i).truth)[0] for i in ids])
    lbs_r = pose_mesh(t, R, root, verts=torch.as_tensor(rest_true)).numpy()
    return np.linalg.norm(lbs_r - truth, axis=-1)


def lbs_gap(subject_folder: str | os.PathLike, split: str = "test") -> dict:
    """Measure the LBS gap on the frames of ``split`` of a studio folder.

    Returns ``{"frames": n, "total": {...}, "identity": {...}, "pose": {...}, "rest": {...}}``,
    each ``{"mean_mm", "max_mm", "p95_mm"}`` over all vertices of all frames.
    """
    folder = Path(subject_folder)
    subject = load_subject(folder)
    frames = [f for f in subject.frames if f.split == split]
    hand_bl, t, R, root, rest_true = _posed(folder, [f.id for f in frames])
    lbs_t = pose_mesh(t, R, root).numpy()
    lbs_r = pose_mesh(t, R, root, verts=torch.as_tensor(rest_true)).numpy()
    truth = np.stack([load_mesh(f.truth)[0] for f in frames])
    return {
        "frames": len(frames),
        "total": _summary(np.linalg.norm(lbs_t - truth, axis=-1)),
        "identity": _summary(np.linalg.norm(lbs_t - lbs_r, axis=-1)),
        "pose": _summary(np.linalg.norm(lbs_r - truth, axis=-1)),
        "rest": _summary(np.linalg.norm(hand_bl.verts - rest_true, axis=-1)[None]),
    }
