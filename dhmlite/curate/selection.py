"""``selection.json``: pose selection for a subject folder (read back by
:func:`dhmlite.io.selection.read_selection`).

Format (docs/contracts.md)::

    {"frames": [ids], "method": "fps"|"ransac", "seed": S, "n": N,
     "scores": {"mean": mm, "max": mm, "rom_coverage": 0..1, "objective": ..},
     "random_baseline": {"draws": 32, "mean": .., "mean_std": .., ...},
     "library": {"size": N_train, "split": "train", "pose_source": "keypoints"},
     "settings": {...}}
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from dhmlite._lazy import lazy_exports
from dhmlite.curate.select import SelectSettings, select_poses
from dhmlite.errors import InputError
from dhmlite.io import load_subject, write_json
from dhmlite.io.selection import SELECTION


def library_poses(subject, pose_source: str = "keypoints", split: str = "train"):
    """The pose library of ``subject``: ``(ids, quaternions (N, 22, 4) float64)``.

    ``pose_source``: ``"keypoints"`` (``dhmlite.pose.solver.keypoints_to_pose`` of each frame's
    21 keypoints) or ``"truth"`` (``truth/poses.npz``, studio subjects only). Frames with
    an invalid keypoint are left out of a keypoint library.
    """
    frames = subject.split(split)
    if pose_source == "truth":
        path = subject.root / "truth" / "poses.npz"
        if not path.exists():
            raise InputError("no truth/poses.npz (only studio subjects have one; use --poses keypoints)", path)
        import torch

        from dhmlite.rig.kinematics import matrix_to_quaternion

        data = np.load(path)
        index = {str(i): k for k, i in enumerate(data["ids"])}
        missing = [f.id for f in frames if f.id not in index]
        if missing:
            raise InputError(f"has no pose for frame(s) {missing[:3]}", path)
        R = torch.as_tensor(data["rotations"][[index[f.id] for f in frames]], dtype=torch.float64)
        return [f.id for f in frames], matrix_to_quaternion(R).numpy()
    if pose_source != "keypoints":
        raise InputError(f"unknown pose source {pose_source!r} (use keypoints or truth)", "--poses")
    frames = [f for f in frames if bool(np.all(f.valid))]
    if not frames:
        raise InputError(f"no {split} frame with all 21 keypoints valid", subject.root)
    try:
        from dhmlite.pose.solver import PoseSolver
    except ImportError:
        raise InputError("dhmlite.model.keypoints_to_pose is not available in this install; "
                         "use --poses truth on a studio subject", "--poses") from None  # fmt: skip
    import torch

    kp = torch.as_tensor(np.stack([f.keypoints for f in frames]), dtype=torch.float64)
    pose = PoseSolver(subject.hand).double()(kp)  # rotations relative to the subject's template
    q = pose.quaternions
    q = q.detach().cpu().numpy() if hasattr(q, "detach") else np.asarray(q)
    return [f.id for f in frames], np.asarray(q, dtype=np.float64)


def select_subject(folder: str | os.PathLike, settings: SelectSettings | None = None,
                   out: str | os.PathLike | None = None, pose_source: str = "keypoints",
                   quiet: bool = True) -> dict:
    """Select poses of the subject in ``folder`` and write ``selection.json`` (atomically).

    Returns the written content plus ``path``, ``library_size`` and ``seconds``.
    """
    settings = settings or SelectSettings()
    t0 = time.perf_counter()
    subject = load_subject(folder)
    ids, q = library_poses(subject, pose_source)
    if settings.n > len(ids):
        raise InputError(f"asked for {settings.n} poses but the subject has only {len(ids)} "
                         f"usable training frames", "--n")  # fmt: skip
    bar = None
    if not quiet and settings.method == "ransac":
        from tqdm import tqdm

        bar = tqdm(total=settings.candidates, desc="select", unit="cand", leave=False)

    def progress(done, total):
        bar.n = done
        bar.refresh()

    sel = select_poses(q, settings, bone_lengths=subject.hand.bone_lengths(),
                       progress=progress if bar is not None else None)  # fmt: skip
    if bar is not None:
        bar.close()
    obj = sel.to_json(ids)
    obj["library"] = {"size": len(ids), "split": "train", "pose_source": pose_source}
    path = Path(out) if out is not None else Path(folder) / SELECTION
    write_json(path, obj)
    return {**obj, "path": str(path), "library_size": len(ids), "seconds": time.perf_counter() - t0}


# dhmlite 0.1 read the file here; the reader moved to dhmlite.io.selection.
__getattr__, _ = lazy_exports(globals(), {}, {"read_selection": "dhmlite.io.selection"})
