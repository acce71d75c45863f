"""Captured hand keypoints in other joint orders -> DeepHandMesh's 21 keypoints.

Two orders are mapped (see ../shared/data/real/README.md for the files):

- **WebXR** (25 joints, the order of the WebXR Hand Input spec, Handy.js, OpenXR minus the
  palm): ``wrist``, ``thumb-metacarpal`` (the CMC), ``thumb-phalanx-proximal`` (MCP),
  ``thumb-phalanx-distal`` (IP), ``thumb-tip``, then for index, middle, ring, pinky:
  ``*-metacarpal`` (near the wrist; no DeepHandMesh keypoint), ``*-phalanx-proximal``
  (the knuckle, MCP), ``*-phalanx-intermediate`` (PIP), ``*-phalanx-distal`` (DIP),
  ``*-tip``. Mapping: wrist -> ``b_r_wrist``; thumb metacarpal / proximal / distal / tip
  -> thumb1 / 2 / 3 / null; finger proximal / intermediate / distal / tip -> 1 / 2 / 3 / null.
- **Leap** (21 points, Leap Motion v2 as leapjs-playback records it): ``palm`` (the palm
  centre, not the wrist), then ``{thumb,index,middle,ring,pinky}_{mcp,pip,dip,tip}``;
  Leap's thumb ``mcp`` is the CMC. Mapping: thumb mcp / pip / dip / tip -> thumb1 / 2 / 3 /
  null, finger mcp / pip / dip / tip -> 1 / 2 / 3 / null. Leap has no wrist point: it is
  estimated (:func:`estimate_wrist`) from the knuckles and the thumb CMC with the palm
  proportions of the Handy.js captures (the wrist sits 1.31 knuckle widths proximal of
  the knuckle centre, 0.31 towards the pinky and 0.53 off the palm plane, dorsally), so
  the wrist of a Leap frame is an estimate, good to a few mm, not a measurement.

All functions take and return millimetres; arrays may have any leading batch shape.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dhmlite.errors import InputError
from dhmlite.rig.hand import KEYPOINT_NAMES

__all__ = [
    "WEBXR_JOINT_NAMES", "LEAP_JOINT_NAMES", "WEBXR_TO_KEYPOINT", "LEAP_TO_KEYPOINT",
    "RealKeypoints", "webxr_to_keypoints", "leap_to_keypoints", "estimate_wrist",
    "load_real_keypoints", "real_data_dir",
]  # fmt: skip

_FINGERS = ("index", "middle", "ring", "pinky")
_DIGITS = ("thumb", *_FINGERS)

#: The 25 WebXR hand joints, in the spec's order.
WEBXR_JOINT_NAMES: tuple[str, ...] = (
    "wrist", "thumb-metacarpal", "thumb-phalanx-proximal", "thumb-phalanx-distal", "thumb-tip",
    *(f"{f}-finger-{p}" for f in _FINGERS
      for p in ("metacarpal", "phalanx-proximal", "phalanx-intermediate", "phalanx-distal", "tip")),
)  # fmt: skip

#: The 21 Leap points as leapjs-playback records them.
LEAP_JOINT_NAMES: tuple[str, ...] = ("palm", *(f"{d}_{p}" for d in _DIGITS for p in ("mcp", "pip", "dip", "tip")))


def _dhm_name(digit: str, k: int) -> str:  # k = 1, 2, 3 or 4 (the tip)
    return f"b_r_{digit}_null" if k == 4 else f"b_r_{digit}{k}"


def _webxr_table() -> tuple[int, ...]:
    src = {"b_r_wrist": "wrist"}
    thumb = ("thumb-metacarpal", "thumb-phalanx-proximal", "thumb-phalanx-distal", "thumb-tip")
    for k, n in enumerate(thumb, 1):
        src[_dhm_name("thumb", k)] = n
    for f in _FINGERS:
        for k, p in enumerate(("phalanx-proximal", "phalanx-intermediate", "phalanx-distal", "tip"), 1):
            src[_dhm_name(f, k)] = f"{f}-finger-{p}"
    return tuple(WEBXR_JOINT_NAMES.index(src[n]) for n in KEYPOINT_NAMES)


def _leap_table() -> tuple[int, ...]:
    src = {"b_r_wrist": None}
    for d in _DIGITS:
        for k, p in enumerate(("mcp", "pip", "dip", "tip"), 1):
            src[_dhm_name(d, k)] = f"{d}_{p}"
    return tuple(-1 if src[n] is None else LEAP_JOINT_NAMES.index(src[n]) for n in KEYPOINT_NAMES)


#: For each DeepHandMesh keypoint (:data:`dhmlite.rig.hand.KEYPOINT_NAMES`), its WebXR joint index.
WEBXR_TO_KEYPOINT: tuple[int, ...] = _webxr_table()
#: For each DeepHandMesh keypoint, its Leap point index (-1: the wrist, estimated).
LEAP_TO_KEYPOINT: tuple[int, ...] = _leap_table()

# the wrist relative to the knuckle centre in the palm frame of estimate_wrist (a, u, n), in
# knuckle widths: the mean over the 55 Handy.js poses
_WRIST_IN_PALM = np.array([-0.3056, -1.3146, 0.5311])


def _kp(name: str) -> int:
    return KEYPOINT_NAMES.index(name)


def estimate_wrist(keypoints: np.ndarray) -> np.ndarray:
    """Estimate the wrist from the knuckles and the thumb CMC: ``(..., 21, 3)`` -> ``(..., 3)``.

    Palm frame: ``a`` = unit(index MCP - pinky MCP), ``n`` = unit((middle MCP - thumb CMC)
    x a), ``u`` = a x n (distal); origin the centre of the four MCPs, unit the knuckle
    width |index MCP - pinky MCP|. The wrist is placed at the mean position the 55
    Handy.js poses (which do measure it) give in that frame. Only ``b_r_thumb1`` and the
    MCP rows are read.
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    I, M, R, P = (kp[..., _kp(f"b_r_{f}1"), :] for f in _FINGERS)
    T = kp[..., _kp("b_r_thumb1"), :]
    c = (I + M + R + P) / 4
    a = I - P
    width = np.linalg.norm(a, axis=-1, keepdims=True)
    a = a / np.maximum(width, 1e-9)
    n = np.cross(M - T, a)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    u = np.cross(a, n)
    w = _WRIST_IN_PALM
    return c + width * (w[0] * a + w[1] * u + w[2] * n)


def _check(joints, count: int, name: str) -> np.ndarray:
    arr = np.asarray(joints, dtype=np.float64)
    if arr.ndim < 2 or arr.shape[-2:] != (count, 3):
        raise InputError(f"expected shape (..., {count}, 3), got {arr.shape}", name)
    if not np.isfinite(arr).all():
        raise InputError("holds NaN or inf", name)
    return arr


def webxr_to_keypoints(joints) -> np.ndarray:
    """``(..., 25, 3)`` WebXR joints (mm) -> ``(..., 21, 3)`` DeepHandMesh keypoints."""
    arr = _check(joints, len(WEBXR_JOINT_NAMES), "joints")
    return arr[..., list(WEBXR_TO_KEYPOINT), :]


def leap_to_keypoints(joints) -> np.ndarray:
    """``(..., 21, 3)`` Leap points (mm) -> ``(..., 21, 3)`` DeepHandMesh keypoints, the
    wrist estimated with :func:`estimate_wrist` (Leap has only the palm centre)."""
    arr = _check(joints, len(LEAP_JOINT_NAMES), "joints")
    idx = np.array(LEAP_TO_KEYPOINT)
    out = arr[..., np.maximum(idx, 0), :].copy()
    out[..., _kp("b_r_wrist"), :] = estimate_wrist(out)
    return out


@dataclass
class RealKeypoints:
    """Captured keypoints mapped to DeepHandMesh's order.

    Attributes:
        keypoints: ``(N, 21, 3)`` float64 mm, :data:`dhmlite.rig.hand.KEYPOINT_NAMES` order.
        source: ``"webxr"`` or ``"leap"``.
        names: ``(N,)`` pose names (Handy.js) or None.
        timestamp_us: ``(N,)`` capture times (Leap) or None.
        path: the file.
    """

    keypoints: np.ndarray
    source: str
    names: np.ndarray | None
    timestamp_us: np.ndarray | None
    path: Path


def load_real_keypoints(path: str | os.PathLike) -> RealKeypoints:
    """Load a ``.npz`` of captured joints (``joints_mm`` plus ``joint_names``) in the WebXR
    25-joint or the Leap 21-point order and map it to DeepHandMesh's 21 keypoints."""
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path)
    try:
        data = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise InputError(f"not a readable .npz file ({e})", path) from None
    for key in ("joints_mm", "joint_names"):
        if key not in data:
            raise InputError(f"expected an array {key!r}, found {sorted(data.keys())}", path)
    names = tuple(str(n) for n in data["joint_names"])
    joints = data["joints_mm"]
    if names == WEBXR_JOINT_NAMES:
        kp, source = webxr_to_keypoints(joints), "webxr"
    elif names == LEAP_JOINT_NAMES:
        kp, source = leap_to_keypoints(joints), "leap"
    else:
        raise InputError(f"joint_names are neither the WebXR 25 nor the Leap 21 order (got {len(names)} names, "
                         f"first {names[:3]})", path)  # fmt: skip
    if kp.ndim == 2:
        kp = kp[None]
    return RealKeypoints(
        kp, source,
        np.asarray(data["pose_names"]) if "pose_names" in data else None,
        np.asarray(data["timestamp_us"]) if "timestamp_us" in data else None,
        path,
    )  # fmt: skip


def real_data_dir(root: str | os.PathLike | None = None) -> Path | None:
    """The shared real-data folder (``../shared/data/real`` from the repository root, or
    from ``root``), or None where it is absent."""
    base = Path(root) if root is not None else Path(__file__).resolve().parents[2]
    folder = base.parent / "shared" / "data" / "real"
    return folder if folder.is_dir() else None

