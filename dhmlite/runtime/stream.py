"""Keypoint frames in, meshes out: reading keypoint files and streams, loading a model for
decoding, decoding a batch of frames with per-frame errors, and the JSON-lines stream loop
of ``dhmlite decode --keypoints -``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import torch

from dhmlite.errors import InputError
from dhmlite.io import load_keypoints
from dhmlite.io.files import load_npy, load_npz, read_json
from dhmlite.io.units import UNIT_SCALE, guess_keypoint_units, keypoints_to_mm, palm_length
from dhmlite.model.decoder import lbs_baseline
from dhmlite.model.run import load_run
from dhmlite.pose.solver import (
    HANDEDNESS_MARGIN,
    bone_lengths_of,
    keypoints_to_joints,
    mirror_points,
)
from dhmlite.rig.hand import KEYPOINT_NAMES, N_KEYPOINTS
from dhmlite.runtime import STREAM_FORMATS

log = logging.getLogger(__name__)

KEYPOINT_SUFFIXES = (".npy", ".npz", ".json", ".pts")



# ---------------------------------------------------------------------------- loading
def load_model(spec: str | Path):
    """A :class:`~dhmlite.model.decoder.Decoder` from a run folder, a checkpoint, or a
    template folder (``hand_model/`` or a subject folder holding one); eval mode.

    A template is no trained model: it decodes as the template posed by skinning alone
    (:func:`~dhmlite.model.decoder.lbs_baseline`, no correctives), re-proportioned to a
    subject's mean bone lengths over its training keypoints where a subject folder with
    keypoints is given (as training does, :func:`~dhmlite.model.data.subject_bone_lengths`),
    else with the template's own; a warning says so."""
    p = Path(spec)
    if not p.exists():
        raise InputError("not found (expected a run folder, a checkpoint .pt or a hand_model folder)", p)
    if p.is_dir() and (p / "hand.obj").exists():
        from dhmlite.io import load_hand_model

        log.warning("%s: no trained model (a template): decoding the template posed by skinning alone, no "
                    "correctives, with the template's bone lengths", p)  # fmt: skip
        return lbs_baseline(load_hand_model(p)).eval()
    if p.is_dir() and (p / "hand_model" / "hand.obj").exists() and not (p / "run.json").exists():
        from dhmlite.io import load_hand_model, load_subject
        from dhmlite.io.subject import MANIFEST
        from dhmlite.model.data import subject_bone_lengths

        hand = load_hand_model(p / "hand_model")
        if (p / MANIFEST).exists() or any((p / "keypoints").rglob("*.pts")):
            subject = load_subject(p, hand)
            if subject.split("train"):
                n = len(subject.split("train"))
                log.warning("%s: no trained model (a subject folder): decoding its template posed by skinning "
                            "alone, no correctives, with the subject's mean bone lengths over %d training "
                            "frame(s)", p, n)  # fmt: skip
                return lbs_baseline(hand.with_bone_lengths(subject_bone_lengths(subject, hand))).eval()
        log.warning("%s: no trained model (a subject folder without training keypoints): decoding its template "
                    "posed by skinning alone, no correctives, with the template's bone lengths", p)  # fmt: skip
        return lbs_baseline(hand).eval()
    return load_run(p).eval()


def _frames_from_array(arr, where) -> tuple[np.ndarray, np.ndarray]:
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1] != N_KEYPOINTS or arr.shape[2] not in (3, 4):
        raise InputError(f"expected frames of 21 keypoints, shape (T, 21, 3) or (T, 21, 4), got {arr.shape}",
                         where)  # fmt: skip
    if arr.shape[2] == 4:
        return arr[..., :3].copy(), arr[..., 3] > 0
    return arr, np.ones(arr.shape[:2], dtype=bool)


def _frame_from_json(obj, where) -> tuple[np.ndarray, np.ndarray, str | None]:
    """One frame from a parsed JSON value: a list of 21 triples (``null`` for a missing
    keypoint) or ``{"keypoints": [...], "valid": [...], "units": "mm"|"cm"|"m"}``."""
    units = None
    valid = None
    if isinstance(obj, dict):
        if "keypoints" not in obj:
            raise InputError("expected a 'keypoints' entry", where)
        units = obj.get("units")
        if units is not None and units not in UNIT_SCALE:
            raise InputError(f"unknown units {units!r} (use mm, cm or m)", where)
        valid = obj.get("valid")
        obj = obj["keypoints"]
    if not isinstance(obj, list):
        raise InputError(f"expected a list of 21 [x, y, z] keypoints, got {type(obj).__name__}", where)
    if len(obj) != N_KEYPOINTS:
        raise InputError(f"expected 21 keypoints, got {len(obj)}", where)
    kp = np.zeros((N_KEYPOINTS, 3))
    ok = np.ones(N_KEYPOINTS, dtype=bool)
    for i, row in enumerate(obj):
        if row is None:
            ok[i] = False
            continue
        if not isinstance(row, list | tuple) or len(row) != 3:
            raise InputError(f"keypoint {i} ({KEYPOINT_NAMES[i]}): expected [x, y, z], got {row!r}"[:200], where)
        try:
            kp[i] = [float(v) if v is not None else np.nan for v in row]
        except (TypeError, ValueError):
            raise InputError(f"keypoint {i} ({KEYPOINT_NAMES[i]}): not numbers: {row!r}"[:200], where) from None
    if valid is not None:
        v = np.asarray(valid, dtype=bool).reshape(-1)
        if v.shape != (N_KEYPOINTS,):
            raise InputError(f"'valid' must have 21 entries, got {v.size}", where)
        ok &= v
    if units is not None:
        kp = kp * UNIT_SCALE[units]
    return kp, ok, units


def read_frames(path: str | Path, units: str | None = None) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Keypoint frames from a file or folder: ``(keypoints (T, 21, 3) mm, valid (T, 21),
    names (T,))``, right hand, DeepHandMesh's keypoint order.

    ``.npy``: ``(T, 21, 3)``, ``(T, 21, 4)`` (last column: validity) or one ``(21, 3)``
    frame; ``.npz``: ``keypoints`` (and optionally ``valid``, ``names``), or a WebXR/Leap
    capture (``joints_mm``, ``joint_names``: :mod:`dhmlite.io.realdata`); ``.json``: a list
    of frames (each 21 triples or ``{"keypoints": ...}``), ``{"frames": [...]}`` or one
    frame; ``.pts``: one DeepHandMesh frame; a folder: its ``.pts`` files in name order.
    Frames are checked one by one later (:func:`frame_error`), so one bad frame does not
    spoil a file. Units: ``units`` (mm, cm or m) for every frame; else a JSON frame's own
    ``"units"``; else guessed per frame from the hand's size
    (:func:`~dhmlite.io.units.keypoints_to_mm`: m/cm converted with a warning, frames that
    disagree refused).
    """
    path = Path(path)
    if not path.exists():
        raise InputError("keypoint file not found", path)
    if units is not None and units not in UNIT_SCALE:
        raise InputError(f"unknown units {units!r} (use mm, cm or m)", "--units")
    names = None
    units_given = None  # (T,) frames whose units the file gives
    suffix = path.suffix.lower()
    if path.is_dir() or suffix == ".pts":
        files = sorted(path.glob("*.pts")) if path.is_dir() else [path]
        if not files:
            raise InputError("no .pts files in this folder", path)
        frames = [load_keypoints(f, units="mm") for f in files]  # as written; units below
        kp = np.stack([f[0] for f in frames])
        valid = np.stack([f[1] for f in frames])
        names = [f.stem for f in files]
    elif suffix == ".npy":
        kp, valid = _frames_from_array(load_npy(path), path)
    elif suffix == ".npz":
        data = load_npz(path)
        if "keypoints" not in data and "joints_mm" in data and "joint_names" in data:
            from dhmlite.io.realdata import load_real_keypoints  # WebXR / Leap captures

            cap = load_real_keypoints(path)
            names = [str(n) for n in cap.names] if cap.names is not None else None
            kp, valid = cap.keypoints, np.ones(cap.keypoints.shape[:2], dtype=bool)
            return kp, valid, names or [f"{i:06d}" for i in range(len(kp))]
        if "keypoints" not in data:
            raise InputError(f"expected an array 'keypoints' (T, 21, 3), found {list(data.keys())}", path)
        kp, valid = _frames_from_array(data["keypoints"], path)
        if "valid" in data:
            v = np.asarray(data["valid"], dtype=bool)
            if v.shape != valid.shape:
                raise InputError(f"'valid' must have shape {valid.shape}, got {v.shape}", path)
            valid = valid & v
        if "names" in data:
            names = [str(n) for n in data["names"]]
    elif suffix == ".json":
        obj = read_json(path)
        if isinstance(obj, dict) and "frames" in obj:
            obj = obj["frames"]
        single = isinstance(obj, dict) or (isinstance(obj, list) and len(obj) == N_KEYPOINTS
                                           and all(isinstance(r, list | tuple) and len(r) == 3
                                                   and not isinstance(r[0], list | dict) for r in obj if r))
        items = [obj] if single else obj
        if not isinstance(items, list) or not items:
            raise InputError("expected a list of frames", path)
        parsed = [_frame_from_json(o, f"{path} (frame {i})") for i, o in enumerate(items)]
        kp = np.stack([p[0] for p in parsed])
        valid = np.stack([p[1] for p in parsed])
        units_given = np.array([p[2] is not None for p in parsed])
    else:
        raise InputError(f"unknown keypoint format {suffix!r} (use .npy, .npz, .json, .pts or a folder of .pts)",
                         path)  # fmt: skip
    if units_given is None:
        units_given = np.zeros(len(kp), dtype=bool)
    if units is not None:
        kp = np.where(units_given[:, None, None], kp, kp * UNIT_SCALE[units])
    elif not units_given.all():
        guess = ~units_given
        kp[guess] = keypoints_to_mm(kp[guess], valid[guess] & np.isfinite(kp[guess]).all(-1), where=path)
    if names is None or len(names) != len(kp):
        names = [f"{i:06d}" for i in range(len(kp))]
    return kp, valid, names


#: With the fitted pose solve (``--pose-solve fit``) a frame may miss up to this many of
#: its 21 keypoints (``null``, NaN, ``valid`` False, a ``.pts`` score of 0): they are filled
#: (from the run's pose library, else by the bend rule) and left out of the fit. The closed
#: form needs all 21.
MAX_MISSING_FIT = 6


def max_missing(fast) -> int:
    """How many missing keypoints a frame may have for ``fast``'s pose solve."""
    return MAX_MISSING_FIT if getattr(fast, "pose_solve", "closed") == "fit" else 0


def frame_error(kp: np.ndarray, valid: np.ndarray, allowed_missing: int = 0) -> str | None:
    """Why a ``(21, 3)`` keypoint frame can't be decoded, or None when it can.
    ``allowed_missing``: how many keypoints (``valid`` False or not finite) the pose solve
    can do without (:func:`max_missing`)."""
    if kp.shape != (N_KEYPOINTS, 3):
        return f"expected 21 keypoints of 3 coordinates, got shape {kp.shape}"
    finite = np.isfinite(kp).all(-1)
    if allowed_missing:
        gone = ~(valid & finite)
        if gone.sum() > allowed_missing:
            names = ", ".join(KEYPOINT_NAMES[i] for i in np.flatnonzero(gone))
            return f"{int(gone.sum())} keypoints missing ({names}): the fitted solve takes at most {allowed_missing}"
    else:
        if not valid.all():
            missing = [KEYPOINT_NAMES[i] for i in np.flatnonzero(~valid)]
            return (f"missing keypoint(s) {', '.join(missing)} (the closed-form pose solve needs all 21; "
                    f"--pose-solve fit takes up to {MAX_MISSING_FIT} missing)")  # fmt: skip
        if not finite.all():
            bad = ", ".join(KEYPOINT_NAMES[i] for i in np.flatnonzero(~finite))
            return f"NaN or inf in keypoint(s) {bad}"
    extent = float(np.ptp(kp[valid & finite], axis=0).max())
    if extent < 1e-6:
        return "all keypoints coincide"
    return None


def solve_input(kp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``kp (..., 21, 3)`` with the rows that are not ``valid`` set to NaN: what the fitted
    solve leaves out (and the One Euro filter passes through, holding their state)."""
    return np.where(valid[..., None], kp, np.nan)


def complete_keypoints(fast, kp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``kp (T, 21, 3)`` with its missing rows filled as ``fast``'s pose solve fills them
    (:meth:`dhmlite.pose.solver.PoseSolver.fill`), for the checks that need all 21 (units,
    size, handedness); frames without a missing row come back as they are."""
    ok = valid & np.isfinite(kp).all(-1)
    if ok.all():
        return kp
    out = np.array(kp, dtype=np.float64, copy=True)
    rows = np.flatnonzero(~ok.all(-1))
    with torch.inference_mode():
        filled = fast.pose_solver().fill(torch.as_tensor(np.nan_to_num(kp[rows])), torch.as_tensor(ok[rows]),
                                         fast.bone_lengths.cpu())  # fmt: skip
    out[rows] = filled.double().numpy()
    return out


# ---------------------------------------------------------------------------- decode
#: Keypoints whose bones are more than this many times the template's (or less than its
#: inverse) are refused: wrong units, or another hand's template.
MAX_SIZE_RATIO = 2.0


def size_ratio(fast, kp: np.ndarray) -> np.ndarray:
    """``(T,)`` the summed bone lengths of each frame of ``kp (T, 21, 3)`` mm (joints as the
    pose solver places them) over the decoder's (``fast.bone_lengths``)."""
    with torch.inference_mode():
        joints = keypoints_to_joints(torch.as_tensor(kp, dtype=torch.float64), fast.pose_solver())
        return (bone_lengths_of(joints).sum(-1) / fast.bone_lengths.double().cpu().sum()).numpy()


def size_error(ratio: float, what: str = "the hand") -> str | None:
    """Why keypoints whose bones are ``ratio`` times the template's can't be decoded, or None."""
    if 1 / MAX_SIZE_RATIO <= ratio <= MAX_SIZE_RATIO:
        return None
    return (f"{what} is {ratio:.1f}x the size of the template (its bone lengths against the template's): wrong "
            "units (pass --units, or \"units\" in a JSON frame) or another hand's template")


def check_size_of_frames(fast, kp: np.ndarray, valid: np.ndarray, where=None) -> None:
    """Raise :class:`InputError` (naming ``where``) when the frames' median :func:`size_ratio`
    is beyond :data:`MAX_SIZE_RATIO` either way."""
    m = max_missing(fast)
    good = [i for i in range(len(kp)) if frame_error(kp[i], valid[i], m) is None]
    if good:
        full = complete_keypoints(fast, kp[good], valid[good])
        err = size_error(float(np.median(size_ratio(fast, full))), f"the hand (median of {len(good)} frames)")
        if err is not None:
            raise InputError(err, where)


def check_side_of_frames(fast, kp: np.ndarray, valid: np.ndarray, side: str = "right", where=None) -> None:
    """Refuse a whole capture of the other hand: raise :class:`InputError` (naming ``where``)
    when every frame of ``kp (T, 21, 3)`` whose palm shows a handedness (beyond the margin
    of :meth:`~dhmlite.pose.solver.PoseSolver.handedness`) is the other hand than ``side``.
    A few such frames among many of the right side are left to :func:`decode_frames`,
    which reports them one by one."""
    m = max_missing(fast)
    good = [i for i in range(len(kp)) if frame_error(kp[i], valid[i], m) is None]
    if not good:
        return
    k = torch.as_tensor(complete_keypoints(fast, kp[good], valid[good]), dtype=torch.float32)
    with torch.inference_mode():
        h = fast.pose_solver().handedness(mirror_points(k) if side == "left" else k)
    clear = h.abs() >= HANDEDNESS_MARGIN
    if bool(clear.any()) and bool((h[clear] < 0).all()):
        other = "right" if side == "left" else "left"
        raise InputError(f"all {len(good)} frames look like a {other} hand, not {side} (median palm handedness "
                         f"{float(h.median()):.2f}, -1 is the mirror image of the template's palm): "
                         f"pass --side {other}", where)  # fmt: skip


def filter_frames(fast, kp: np.ndarray, valid: np.ndarray, keypoint_filter, side: str = "right") -> np.ndarray:
    """``kp (T, 21, 3)`` mm run through ``keypoint_filter`` (e.g. a
    :class:`~dhmlite.runtime.filters.OneEuroFilter`, fresh: one frame per call, in order):
    ``(T, 21, 3)``. Only the frames that can be decoded feed it (no :func:`frame_error`, the
    template's size, the hand of ``side``: what :func:`decode_frames` would refuse one by
    one); the others come back as they were, and only the filter's clock moves for them
    (``keypoint_filter.skip()``), so one bad frame does not spoil its neighbours."""
    T, m = len(kp), max_missing(fast)
    good = np.array([frame_error(kp[i], valid[i], m) is None for i in range(T)], dtype=bool)
    idx = np.flatnonzero(good)
    if len(idx):
        full = complete_keypoints(fast, kp[idx], valid[idx])
        ok = np.array([size_error(float(r)) is None for r in size_ratio(fast, full)])
        k = torch.as_tensor(full, dtype=torch.float32)
        with torch.inference_mode():
            h = fast.pose_solver().handedness(mirror_points(k) if side == "left" else k)
        good[idx] = ok & (h >= -HANDEDNESS_MARGIN).numpy()
    out = np.array(kp, dtype=np.float64, copy=True)
    for i in range(T):  # a recursion in time
        if good[i]:
            out[i] = keypoint_filter(solve_input(kp[i], valid[i]) if m else kp[i])
        else:
            keypoint_filter.skip()
    return out


def decode_frames(fast, kp: np.ndarray, valid: np.ndarray, batch: int = 64, side: str = "right",
                  on_error=None, where=None) -> np.ndarray:
    """Decode ``kp (T, 21, 3)`` mm in batches: ``(T, V, 3)`` float32 mm, NaN rows for the
    frames :func:`frame_error` or the pose solver refuses (``on_error(index, message)`` is
    told of each). A capture all of the other hand than ``side``, or of another size than
    the template, raises :class:`InputError` naming ``where`` (:func:`check_side_of_frames`,
    :func:`check_size_of_frames`)."""
    check_size_of_frames(fast, kp, valid, where)
    check_side_of_frames(fast, kp, valid, side, where)
    T = len(kp)
    out = np.full((T, fast.n_verts, 3), np.nan, dtype=np.float32)
    good, m = [], max_missing(fast)
    for i in range(T):
        err = frame_error(kp[i], valid[i], m)
        if err is None:
            good.append(i)
        elif on_error is not None:
            on_error(i, err)
    good = np.asarray(good, dtype=np.int64)
    if m:
        kp = solve_input(kp, valid & np.isfinite(kp).all(-1))
    for s in range(0, len(good), batch):
        idx = good[s:s + batch]
        k = torch.as_tensor(kp[idx], dtype=torch.float32)
        try:
            v = fast.from_keypoints(k, side=side)
        except InputError as e:  # one frame the solver refuses: go frame by frame
            for i in idx:
                try:
                    out[i] = fast.from_keypoints(torch.as_tensor(kp[i:i + 1], dtype=torch.float32), side=side)[0]
                except InputError as e1:
                    if on_error is not None:
                        on_error(int(i), e1.detail)
            del e
            continue
        out[idx] = v.numpy()
    return out


class StreamDecoder:
    """The streaming loop: one JSON frame per input line -> one output frame per line.

    Input lines: a list of 21 ``[x, y, z]`` (mm; ``null`` for a missing keypoint) or
    ``{"keypoints": [...], "valid": [...], "units": "mm", "id": ..., "t": seconds}``; blank
    lines are skipped. Output per line: ``f32``: ``V * 3`` little-endian float32 (x, y, z
    per vertex, mm; all NaN for a bad frame, so the output stays aligned with the input);
    ``jsonl``: ``{"frame": n, "id": ..., "verts": [[x, y, z], ...]}`` or ``{"frame": n,
    "error": ...}``. A bad line never stops the loop: its error goes to ``err`` (stderr).

    ``keypoint_filter``: e.g. a :class:`~dhmlite.runtime.filters.OneEuroFilter`, applied
    to each good frame's keypoints before the pose solve, at the line's ``"t"`` where it
    gives one (seconds, increasing), else at the filter's frame rate; a bad frame (not
    JSON, missing or NaN keypoints, wrong units or size, the other hand) does not feed it,
    only its clock moves (:meth:`~dhmlite.runtime.filters.OneEuroFilter.skip`).
    """

    def __init__(self, fast, fmt: str = "f32", side: str = "right", decimals: int = 3, keypoint_filter=None):
        if fmt not in STREAM_FORMATS:
            raise InputError(f"expected one of {STREAM_FORMATS}, got {fmt!r}", "--stream-format")
        self.fast, self.fmt, self.side, self.decimals = fast, fmt, side, decimals
        self.keypoint_filter = keypoint_filter
        self.buffer = torch.empty(1, fast.n_verts, 3)
        self.nan = np.full((fast.n_verts, 3), np.nan, dtype="<f4").tobytes()
        self.frames = self.errors = 0

    def decode_line(self, line: str, n: int):
        """``(verts (V, 3) float32 or None, error message or None, id)`` for one line."""
        return self._decode(line)[:3]

    def _skip(self, t=None) -> None:
        """A bad frame: the filter's clock moves (where ``t`` is a time it can take)."""
        if self.keypoint_filter is not None:
            try:
                self.keypoint_filter.skip(t)
            except InputError:
                pass

    def _decode(self, line: str):
        """:meth:`decode_line`'s triple and the line's keypoints ``(21, 3)`` mm as parsed
        (before any filter; None where the line holds none)."""
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            self._skip()
            return None, f"not valid JSON ({e.msg} at column {e.colno})", None, None
        fid = obj.get("id") if isinstance(obj, dict) else None
        t = obj.get("t") if isinstance(obj, dict) else None
        if t is not None and (isinstance(t, bool) or not isinstance(t, int | float)):
            self._skip()
            return None, f"'t' must be a time in seconds, got {t!r}"[:200], fid, None
        try:
            kp, valid, _ = _frame_from_json(obj, "frame")
        except InputError as e:
            self._skip(t)
            return None, e.detail, fid, None
        m = max_missing(self.fast)
        v, err = None, frame_error(kp, valid, m)
        full = kp
        if err is None:
            full = complete_keypoints(self.fast, kp[None], valid[None])[0]
            units = guess_keypoint_units(full)[0]
            if not (isinstance(obj, dict) and obj.get("units")) and units != "mm":
                err = (f"looks like {units}, not mm (wrist to middle MCP {palm_length(full)[0]:.3g}); "
                       "give \"units\" in the frame")  # fmt: skip
            else:
                err = size_error(float(size_ratio(self.fast, full[None])[0]))
        solve = solve_input(kp, valid & np.isfinite(kp).all(-1)) if m else kp
        if self.keypoint_filter is not None:
            if err is None:  # the other hand would not be decoded: it must not feed the filter
                try:
                    self.fast.pose_solver().check_side(torch.as_tensor(full[None], dtype=torch.float32), self.side)
                    solve = self.keypoint_filter(kp, t)
                except InputError as e:
                    err = e.detail
            if err is not None:
                self._skip(t)
        if err is None:
            try:
                v = self.fast.from_keypoints(torch.as_tensor(solve[None], dtype=torch.float32), out=self.buffer,
                                             side=self.side)[0].numpy()  # fmt: skip
            except InputError as e:
                err = e.detail
        if v is not None and not np.isfinite(v).all():
            v, err = None, "the decoded mesh holds NaN (degenerate keypoints?)"
        return (None if err else v), err, fid, kp

    def decode_lines(self, lines):
        """Yield ``(n, keypoints (21, 3) mm or None, verts or None, error or None, id)`` for
        every non-blank line of ``lines`` (str or bytes), numbered from 0; the keypoints as
        the line gave them (before any filter); no line's error stops the loop."""
        n = 0
        for line in lines:
            if isinstance(line, bytes):
                line = line.decode("utf-8", errors="replace")
            if not line.strip():
                continue
            try:
                v, msg, fid, kp = self._decode(line)
            except Exception as e:  # nothing crashes the loop
                v, msg, fid, kp = None, f"internal error: {type(e).__name__}: {e}", None, None
            yield n, kp, v, msg, fid
            n += 1

    def run(self, lines, out, err) -> int:
        """Decode every line of ``lines`` to ``out`` (binary for ``f32``, text for
        ``jsonl``); errors to ``err``. Returns the number of bad frames."""
        for n, _, v, msg, fid in self.decode_lines(lines):
            if msg is not None:
                self.errors += 1
                print(f"dhmlite decode: frame {n}: {msg}", file=err, flush=True)
            if self.fmt == "f32":
                out.write(self.nan if v is None else v.astype("<f4", copy=False).tobytes())
            else:
                rec = {"frame": n}
                if fid is not None:
                    rec["id"] = fid
                if v is None:
                    rec["error"] = msg
                else:
                    rec["verts"] = np.round(v.astype(np.float64), self.decimals).tolist()
                out.write(json.dumps(rec, separators=(",", ":")) + "\n")
            out.flush()
            self.frames += 1
        return self.errors


def stream_out(verts: np.ndarray, out, fmt: str) -> None:
    """Write ``verts (T, V, 3)`` as ``f32`` frames or ``jsonl`` records (see StreamDecoder)."""
    for i, v in enumerate(verts):
        if fmt == "f32":
            out.write(v.astype("<f4").tobytes())
        elif np.isfinite(v).all():
            out.write(json.dumps({"frame": i, "verts": np.round(v.astype(np.float64), 3).tolist()}) + "\n")
        else:
            out.write(json.dumps({"frame": i, "error": "bad frame"}) + "\n")
    out.flush()


# ---------------------------------------------------------------------------- export
