"""Units: everything inside dhmlite is in millimetres. Inputs in metres or centimetres
are recognised from the hand's size (a hand spans about 150-250 mm): a mesh or one set of
points by its extent (:func:`guess_units`), keypoint frames each by its own palm, wrist to
middle-finger MCP (:func:`guess_keypoint_units`), never by how far the hand moves."""

from __future__ import annotations

import warnings

import numpy as np

from dhmlite.errors import InputError
from dhmlite.rig.hand import KEYPOINT_NAMES

UNIT_SCALE = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


def guess_units(points: np.ndarray) -> str:
    """Guess the units of hand-sized ``points (N, 3)`` from their extent."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) < 2:
        return "mm"
    extent = float(np.max(pts.max(axis=0) - pts.min(axis=0)))
    if extent < 0.5:
        return "m"
    if extent < 50.0:
        return "cm"
    return "mm"


def to_mm(points: np.ndarray, valid: np.ndarray | None = None, where=None, refuse: bool = False):
    """Return ``points`` in mm, converting (with a warning) from metres or centimetres.

    With ``refuse`` a non-mm input raises :class:`InputError` instead of being converted.
    """
    pts = np.asarray(points, dtype=np.float64)
    sel = pts if valid is None else pts[np.asarray(valid, bool)]
    units = guess_units(sel)
    if units == "mm":
        return pts
    if refuse:
        raise InputError(
            f"looks like it is in {'metres' if units == 'm' else 'centimetres'} (the hand spans "
            f"{np.ptp(sel.reshape(-1, 3), axis=0).max():.3g} units); dhmlite works in millimetres: "
            f"scale it by {UNIT_SCALE[units]:g}",
            where,
        )
    warnings.warn(
        f"{where or 'input'}: looks like {units}; converted to mm (x{UNIT_SCALE[units]:g})",
        stacklevel=3,
    )
    return pts * UNIT_SCALE[units]


#: Wrist to middle-finger MCP is about 70-100 mm on an adult, 40-50 on a child: a palm
#: shorter than ``PALM_LIMITS["m"]`` is in metres, than ``PALM_LIMITS["cm"]`` in centimetres.
PALM_LIMITS = {"m": 1.5, "cm": 15.0}


def palm_length(keypoints, valid=None) -> np.ndarray:
    """``(T, 21, 3)`` (or ``(21, 3)``) keypoints in DeepHandMesh's order -> ``(T,)`` the
    wrist to middle-finger MCP distance of each frame, in the keypoints' units; NaN where
    either keypoint is missing (``valid (T, 21)`` False) or not finite."""
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, len(KEYPOINT_NAMES), 3)
    w, m = KEYPOINT_NAMES.index("b_r_wrist"), KEYPOINT_NAMES.index("b_r_middle1")
    d = np.linalg.norm(kp[:, m] - kp[:, w], axis=-1)
    if valid is not None:
        v = np.asarray(valid, bool).reshape(len(kp), -1)
        d = np.where(v[:, w] & v[:, m], d, np.nan)
    return np.where(np.isfinite(d), d, np.nan)


def guess_keypoint_units(keypoints, valid=None) -> list[str | None]:
    """The units of each keypoint frame (``(T, 21, 3)`` or one ``(21, 3)``), from its palm's
    length (:func:`palm_length`, :data:`PALM_LIMITS`): ``"mm"``, ``"cm"``, ``"m"``, or
    None where the frame lacks its wrist or middle-finger MCP."""
    out = []
    for d in palm_length(keypoints, valid):
        if not np.isfinite(d):
            out.append(None)
        else:
            out.append("m" if d < PALM_LIMITS["m"] else "cm" if d < PALM_LIMITS["cm"] else "mm")
    return out


def keypoints_to_mm(keypoints, valid=None, where=None) -> np.ndarray:
    """``(T, 21, 3)`` keypoint frames in mm, converted (with a warning) from metres or
    centimetres guessed per frame (:func:`guess_keypoint_units`). Frames that disagree
    raise :class:`InputError` naming ``where`` and the frames; frames without a palm
    follow the others."""
    kp = np.asarray(keypoints, dtype=np.float64)
    units = guess_keypoint_units(kp, valid)
    seen = {u for u in units if u is not None}
    if len(seen) > 1:
        counts = {u: [i for i, x in enumerate(units) if x == u] for u in seen}
        major = max(counts, key=lambda u: len(counts[u]))
        minor = sorted(i for u in seen - {major} for i in counts[u])
        shown = ", ".join(f"{i} ({units[i]})" for i in minor[:5]) + (f" and {len(minor) - 5} more"
                                                                  if len(minor) > 5 else "")
        raise InputError(f"the frames disagree on their units (guessed from each hand's wrist to middle-MCP "
                         f"length): frame(s) {shown}, the other {len(counts[major])} {major}; "
                         "give every frame in one unit", where)  # fmt: skip
    if not seen or seen == {"mm"}:
        return kp
    (u,) = seen
    warnings.warn(f"{where or 'keypoints'}: looks like {u} (a palm of {np.nanmedian(palm_length(kp, valid)):.3g} "
                  f"units); converted to mm (x{UNIT_SCALE[u]:g})", stacklevel=3)  # fmt: skip
    return kp * UNIT_SCALE[u]
