"""The template's skeleton: joint positions of a procedural right hand and bind frames in
the joint-frame convention of docs/contracts.md.

World frame of the template at rest: x towards the little finger (ulnar), y towards the
fingertips (distal), z dorsal (the back of the hand); the palm faces -z. Millimetres.
"""

from __future__ import annotations

import numpy as np

from dhmlite.rig.hand import DIGITS, N_JOINTS, PARENTS
from dhmlite.rig.skeleton import bind_frames

#: Direction the thumb's pad faces at rest (its flexion side), template world frame.
THUMB_PALMAR = np.array([0.55, 0.0, -0.835])
#: Palm normal on the palmar side.
PALMAR = np.array([0.0, 0.0, -1.0])

# finger bases (MCP), fan angle (deg, + towards the little finger), phalanx lengths
_FINGERS = {
    "index": ((-24.0, 85.0, -1.0), -6.0, (40.0, 24.0, 19.0)),
    "middle": ((-5.0, 88.0, 0.0), -1.0, (45.0, 28.0, 20.0)),
    "ring": ((13.0, 83.0, -1.0), 5.0, (42.0, 27.0, 20.0)),
    "pinky": ((29.0, 73.0, -3.0), 11.0, (33.0, 19.0, 18.0)),
}
_THUMB0 = (-13.0, 13.0, -7.0)
_THUMB1 = (-24.0, 25.0, -9.0)  # CMC
_THUMB_DIR = (-0.576, 0.775, -0.262)
_THUMB_LENGTHS = (42.0, 32.0, 25.0)  # metacarpal, proximal, distal (to the tip joint)


def template_joints(scale: float = 1.0) -> np.ndarray:
    """``(22, 3)`` float64, mm: joint positions of the template at rest (JOINT_NAMES order)."""
    p = np.zeros((N_JOINTS, 3))
    for name, (base, fan, lengths) in _FINGERS.items():
        a = np.deg2rad(fan)
        d = np.array([np.sin(a), np.cos(a), 0.0])
        idx = DIGITS[name]
        p[idx[0]] = base
        for k, L in enumerate(lengths):
            p[idx[k + 1]] = p[idx[k]] + L * d
    t = DIGITS["thumb"]
    p[t[0]] = _THUMB0
    p[t[1]] = _THUMB1
    d = np.asarray(_THUMB_DIR) / np.linalg.norm(_THUMB_DIR)
    for k, L in enumerate(_THUMB_LENGTHS):
        p[t[k + 2]] = p[t[k + 1]] + L * d
    return p * scale


def template_palmar() -> np.ndarray:
    """``(22, 3)`` the flexion side of each template joint (thumb: its pad's direction)."""
    out = np.tile(PALMAR, (N_JOINTS, 1))
    out[list(DIGITS["thumb"])] = THUMB_PALMAR / np.linalg.norm(THUMB_PALMAR)
    return out


def template_bind(scale: float = 1.0) -> np.ndarray:
    """``(22, 4, 4)`` the template's bind poses."""
    return bind_frames(template_joints(scale), np.asarray(PARENTS), template_palmar())
