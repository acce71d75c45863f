"""The first-hit depth bias of a view bank: how far the depth maps rendered from the
cleaned scans sit from the same cameras' depth of the true surface, along each ray.

A first-hit raycast of a rough surface (scan noise, spikes moved back, small ridges)
stops at the first bump it meets, so on average it sees the surface a little in front of
where it is: depth maps of noisy scans describe a slightly fatter hand, and a depth loss
rewards one. The studio knows the true surface, so the bias can be measured: per pixel
where both the bank and the truth hit and they agree within ``window`` mm (which leaves
out silhouette misses, the forearm beyond the truth's end and occlusion differences),
``bank - truth`` in mm (< 0: the bank sees the surface in front of the truth).

- :func:`depth_bias`: the figures of one set of depth maps against another;
- :func:`view_bank_bias`: a subject's view banks against its true meshes
  (``curate render``'s banks; a studio subject), per frame and overall.

``bench/bias.py`` prints it for subjects cleaned with and without smoothing.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dhmlite.errors import InputError

__all__ = ["depth_bias", "view_bank_bias"]


def depth_bias(depth: np.ndarray, truth: np.ndarray, window: float = 3.0) -> dict:
    """``depth``, ``truth`` ``(..., H, W)`` mm (0 = no hit) -> ``{"mean", "median",
    "mean_abs", "pixels", "both_hit"}``: over the pixels where both hit and
    ``|depth - truth| <= window``, the signed mean and median of ``depth - truth`` (mm,
    < 0: in front of the truth), its mean absolute value and the pixel count, and how many
    pixels both hit at all."""
    d, both = _differences(depth, truth, window)
    return {**_summary(d), "both_hit": both}


def _differences(depth, truth, window: float) -> tuple[np.ndarray, int]:
    """``depth - truth`` where both hit and they agree within ``window``; how many both hit."""
    depth, truth = np.asarray(depth, dtype=np.float64), np.asarray(truth, dtype=np.float64)
    if depth.shape != truth.shape:
        raise InputError(f"expected depth maps of one shape, got {depth.shape} and {truth.shape}", "depth")
    both = (depth > 0) & (truth > 0)
    d = (depth - truth)[both]
    return d[np.abs(d) <= window], int(both.sum())


def _summary(d: np.ndarray) -> dict:
    if d.size == 0:
        return {"mean": None, "median": None, "mean_abs": None, "pixels": 0}
    return {"mean": float(d.mean()), "median": float(np.median(d)), "mean_abs": float(np.abs(d).mean()),
            "pixels": int(d.size)}  # fmt: skip


def view_bank_bias(subject: str | os.PathLike, split: str | None = None, window: float = 3.0,
                   frames: list[str] | None = None) -> dict:  # fmt: skip
    """The first-hit bias of ``subject``'s view banks (``views/<id>.npz``) against its true
    meshes (``truth`` of each frame in the manifest: a studio subject), every view of
    every frame that has both (of ``split`` or ``frames`` where given).

    Returns ``{"mean", "median", "mean_abs", "pixels", "frames", "per_frame": {id: mean}}``
    (mm; the pixels pooled over all frames and views)."""
    from dhmlite.io import load_mesh, load_subject
    from dhmlite.render.raycast import raycast_depth
    from dhmlite.render.viewbank import load_views

    subj = load_subject(subject)
    chosen = subj.frames if split is None else subj.split(split)
    if frames is not None:
        want = set(frames)
        chosen = [f for f in chosen if f.id in want]
    todo = [f for f in chosen if f.truth is not None and (Path(subj.root) / "views" / f"{f.id}.npz").exists()]
    if not todo:
        raise InputError("no frame has both a view bank (views/) and a true mesh (a studio's truth/)", subj.root)
    diffs, per_frame = [], {}
    for f in todo:
        bank = load_views(Path(subj.root) / "views" / f"{f.id}.npz")
        verts, faces = load_mesh(f.truth)
        d, _ = _differences(bank.depth, raycast_depth(verts, faces, bank.cameras), window)
        per_frame[f.id] = float(d.mean()) if d.size else None
        diffs.append(d)
    return {**_summary(np.concatenate(diffs)), "frames": len(todo), "window_mm": window, "per_frame": per_frame}
