"""Keypoint files: DeepHandMesh ``.pts``, NumPy ``.npy``/``.npz`` and ``.json``.

Every reader returns the right hand's 21 keypoints in DeepHandMesh's keypoint order
(:data:`dhmlite.rig.hand.KEYPOINT_NAMES`: thumb tip first, wrist last), in millimetres,
with a ``(21,)`` validity mask. Invalid keypoints are 0.

- ``.pts``: lines ``joint_idx x y z score num_view``; rows 0-20 the right hand, 21-41 the
  left (in the same order). A row with score <= 0 is an invalid (undetected) keypoint.
- ``.npy``: ``(21, 3)``, or ``(21, 4)`` whose last column is the validity.
- ``.npz``: arrays ``keypoints (21, 3)`` and optionally ``valid (21,)``.
- ``.json``: ``{"keypoints": [[x, y, z] x 21], "valid": [...], "units": "mm"}`` or a bare
  list of 21 triples.

Units: ``.json`` may say ``"units": "m"|"cm"|"mm"``; otherwise they are guessed from the
hand's size, wrist to middle-finger MCP (below 1.5 metres, below 15 centimetres), and
converted with a warning (:func:`dhmlite.io.units.keypoints_to_mm`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from dhmlite.errors import InputError
from dhmlite.io.atomic import atomic_open, atomic_path
from dhmlite.io.files import load_npy, load_npz, read_json
from dhmlite.io.units import UNIT_SCALE, keypoints_to_mm
from dhmlite.rig.hand import N_KEYPOINTS


def _finite(kp: np.ndarray, path) -> None:
    if not np.isfinite(kp).all():
        row = int(np.argwhere(~np.isfinite(kp))[0][0])
        raise InputError(f"keypoint {row} holds NaN or inf", path)


def read_pts(path: str | os.PathLike, hand: str = "right"):
    """Read a DeepHandMesh ``.pts`` file: ``(keypoints (21,3), valid (21,), scores (21,))``.

    Values are returned in the file's units (DeepHandMesh's are mm).
    """
    path = Path(path)
    if hand not in ("right", "left"):
        raise InputError(f"hand must be 'right' or 'left', got {hand!r}", "hand")
    offset = 0 if hand == "right" else N_KEYPOINTS
    kp = np.zeros((N_KEYPOINTS, 3))
    score = np.zeros(N_KEYPOINTS)
    seen = np.zeros(N_KEYPOINTS, dtype=bool)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise InputError("keypoint file not found", path) from None
    for lineno, line in enumerate(lines, 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        if len(tok) != 6:
            raise InputError(f"line {lineno}: expected 'joint_idx x y z score num_view', got {len(tok)} fields", path)
        try:
            vals = [float(t) for t in tok]
        except ValueError:
            raise InputError(f"line {lineno}: not a number in {line.strip()!r}", path) from None
        if not np.isfinite(vals).all():
            raise InputError(f"line {lineno}: NaN or inf in {line.strip()!r}", path)
        idx = int(vals[0])
        if idx != vals[0] or not 0 <= idx < 2 * N_KEYPOINTS:
            raise InputError(f"line {lineno}: joint_idx must be an integer in 0..41, got {tok[0]}", path)
        k = idx - offset
        if 0 <= k < N_KEYPOINTS:
            if seen[k]:
                raise InputError(f"line {lineno}: keypoint {idx} appears twice", path)
            kp[k] = vals[1:4]
            score[k] = vals[4]
            seen[k] = True
    if not seen.all():
        raise InputError(
            f"the {hand} hand needs all 21 rows (joint_idx {offset}..{offset + 20}); "
            f"found {seen.sum()}, missing joint_idx {[int(i) + offset for i in np.flatnonzero(~seen)]}",
            path,
        )
    valid = score > 0
    kp[~valid] = 0.0
    return kp, valid, score


def write_pts(path: str | os.PathLike, keypoints, valid=None, scores=None, num_view=None, hand: str = "right") -> None:
    """Write one hand's 21 keypoints (mm) as a DeepHandMesh ``.pts`` file, atomically: a
    right hand in rows 0-20, a left one (``hand="left"``) in rows 21-41."""
    if hand not in ("right", "left"):
        raise InputError(f"hand must be 'right' or 'left', got {hand!r}", "hand")
    offset = 0 if hand == "right" else N_KEYPOINTS
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.shape != (N_KEYPOINTS, 3):
        raise InputError(f"expected keypoints of shape (21, 3), got {kp.shape}", "keypoints")
    _finite(kp, "keypoints")
    valid = np.ones(N_KEYPOINTS, bool) if valid is None else np.asarray(valid, bool)
    scores = valid.astype(np.float64) if scores is None else np.asarray(scores, np.float64)
    num_view = np.where(valid, 10, 0) if num_view is None else np.asarray(num_view)
    with atomic_open(path, "w", encoding="utf-8") as f:
        for i in range(N_KEYPOINTS):
            x, y, z = kp[i].tolist()
            f.write(f"{i + offset} {x!r} {y!r} {z!r} {float(scores[i])!r} {int(num_view[i])}\n")


def _check_array(kp, path):
    kp = np.asarray(kp, dtype=np.float64)
    if kp.ndim != 2 or kp.shape[0] != N_KEYPOINTS or kp.shape[1] not in (3, 4):
        raise InputError(f"expected 21 keypoints of 3 coordinates, got an array of shape {kp.shape}", path)
    _finite(kp, path)
    if kp.shape[1] == 4:
        return kp[:, :3].copy(), kp[:, 3] > 0
    return kp, np.ones(N_KEYPOINTS, dtype=bool)


def load_keypoints(path: str | os.PathLike, hand: str = "right", units: str | None = None):
    """Load one frame of keypoints: ``(keypoints (21, 3) float64 mm, valid (21,) bool)``.

    Right hand, DeepHandMesh's keypoint order. ``units`` overrides the file's or the
    guessed units (``"mm"``, ``"cm"``, ``"m"``). Raises :class:`InputError` naming the file
    for a missing file, a wrong row count, NaN, or an unknown format.
    """
    path = Path(path)
    if not path.exists():
        raise InputError("keypoint file not found", path)
    suffix = path.suffix.lower()
    file_units = None
    if suffix == ".pts":
        kp, valid, _ = read_pts(path, hand)
    elif suffix == ".npy":
        kp, valid = _check_array(load_npy(path), path)
    elif suffix == ".npz":
        data = load_npz(path)
        if "keypoints" not in data:
            raise InputError(f"expected an array 'keypoints', found {list(data.keys())}", path)
        kp, valid = _check_array(data["keypoints"], path)
        if "valid" in data:
            valid = np.asarray(data["valid"], bool).reshape(-1)
    elif suffix == ".json":
        obj = read_json(path)
        if isinstance(obj, dict):
            if "keypoints" not in obj:
                raise InputError("expected a 'keypoints' entry", path)
            file_units = obj.get("units")
            try:
                kp, valid = _check_array(np.array(obj["keypoints"], dtype=np.float64), path)
            except (TypeError, ValueError) as e:
                if isinstance(e, InputError):
                    raise
                raise InputError("'keypoints' must be 21 lists of 3 numbers", path) from None
            if "valid" in obj:
                valid = np.asarray(obj["valid"], bool)
        else:
            try:
                kp, valid = _check_array(np.array(obj, dtype=np.float64), path)
            except (TypeError, ValueError) as e:
                if isinstance(e, InputError):
                    raise
                raise InputError("expected 21 lists of 3 numbers", path) from None
    else:
        raise InputError(f"unknown keypoint format {suffix!r} (use .pts, .npy, .npz or .json)", path)
    if valid.shape != (N_KEYPOINTS,):
        raise InputError(f"'valid' must have 21 entries, got {valid.shape}", path)
    units = units or file_units
    if units is not None:
        if units not in UNIT_SCALE:
            raise InputError(f"unknown units {units!r} (use mm, cm or m)", path)
        kp = kp * UNIT_SCALE[units]
    else:
        kp = keypoints_to_mm(kp[None], valid[None] & np.isfinite(kp).all(-1)[None], where=path)[0]
    kp[~valid] = 0.0
    return kp, valid


def save_keypoints(path: str | os.PathLike, keypoints, valid=None) -> None:
    """Write 21 keypoints (mm) in the format named by ``path``'s suffix, atomically."""
    path = Path(path)
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.shape != (N_KEYPOINTS, 3):
        raise InputError(f"expected keypoints of shape (21, 3), got {kp.shape}", "keypoints")
    _finite(kp, "keypoints")
    valid = np.ones(N_KEYPOINTS, bool) if valid is None else np.asarray(valid, bool)
    suffix = path.suffix.lower()
    if suffix == ".pts":
        write_pts(path, kp, valid)
    elif suffix == ".npy":
        with atomic_path(path) as tmp:
            np.save(tmp, np.concatenate([kp, valid[:, None].astype(np.float64)], axis=1))
    elif suffix == ".npz":
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, keypoints=kp, valid=valid)
    elif suffix == ".json":
        with atomic_open(path, "w", encoding="utf-8") as f:
            json.dump({"units": "mm", "keypoints": kp.tolist(), "valid": valid.tolist()}, f)
    else:
        raise InputError(f"unknown keypoint format {suffix!r} (use .pts, .npy, .npz or .json)", path)
