"""Units: everything inside dhmlite is in millimetres. Inputs in metres or centimetres
are recognised from the hand's size (a hand spans about 150-250 mm)."""

from __future__ import annotations

import warnings

import numpy as np

from dhmlite.errors import InputError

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
