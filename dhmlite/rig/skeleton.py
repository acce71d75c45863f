"""Bind frames from joint positions, in the joint-frame convention of docs/contracts.md:
a joint frame's negative x-axis points at its child, its y-axis lies in the joint's
rotation plane (flexion is a rotation about z). Millimetres.
"""

from __future__ import annotations

import numpy as np

from dhmlite.checks import check_finite, check_shape
from dhmlite.errors import InputError
from dhmlite.rig.hand import JOINT_NAMES, N_JOINTS


def frame_child(parents) -> np.ndarray:
    """``(J,)`` the child that defines each joint's x-axis (-1 for tips): the wrist's is
    ``b_r_middle1``, otherwise a joint's first child."""
    parents = np.asarray(parents)
    child = np.full(len(parents), -1)
    for j in range(len(parents) - 1, -1, -1):  # first child wins
        if parents[j] >= 0:
            child[parents[j]] = j
    if len(parents) == N_JOINTS:
        child[0] = JOINT_NAMES.index("b_r_middle1")
    return child


def bind_frames(joints, parents, palmar) -> np.ndarray:
    """Bind poses from joint positions, in the convention of docs/contracts.md.

    Args:
        joints: ``(J, 3)`` joint positions, mm.
        parents: ``(J,)`` parent indices (-1 root).
        palmar: ``(J, 3)`` or ``(3,)`` direction each joint flexes towards (the palmar
            side); made orthogonal to the bone.

    Returns:
        ``(J, 4, 4)`` joint-to-world transforms: x = -(child - joint)/|.|, y = palmar
        (orthogonalised), z = x cross y; tips (no child) take their parent's orientation.
    """
    joints = np.asarray(joints, dtype=np.float64)
    J = check_shape(joints, ("J", 3), "joints")["J"]
    check_finite(joints, "joints")
    parents = np.asarray(parents, dtype=np.int64)
    check_shape(parents, (J,), "parents")
    palmar = np.broadcast_to(np.asarray(palmar, dtype=np.float64), (J, 3))
    child = frame_child(parents)
    has = child >= 0
    x = np.zeros((J, 3))
    x[has] = -(joints[child[has]] - joints[has])
    n = np.linalg.norm(x, axis=1, keepdims=True)
    if (n[has] < 1e-9).any():
        raise InputError("a joint coincides with its child", "joints")
    x[has] /= n[has]
    y = palmar - (palmar * x).sum(1, keepdims=True) * x
    ny = np.linalg.norm(y, axis=1, keepdims=True)
    if (ny[has] < 1e-6).any():
        raise InputError("a palmar direction is parallel to its bone", "palmar")
    y = y / np.maximum(ny, 1e-12)
    z = np.cross(x, y)
    R = np.stack([x, y, z], axis=2)  # columns are the axes
    tips = np.flatnonzero(~has)
    R[tips] = R[parents[tips]]
    bind = np.tile(np.eye(4), (J, 1, 1))
    bind[:, :3, :3] = R
    bind[:, :3, 3] = joints
    return bind
