"""Skinning weights from the geometry: bone heat (Baran & Popovic 2007, "Pinocchio")
with libigl's cotangent Laplacian and mass matrix.

Each joint ``j`` owns the bones from it to its children (the wrist owns the five bones
into the palm); tips own none and get zero weight. Weight ``w_j`` solves the heat
equilibrium ``(-L + M H) w_j = M H p_j`` over the surface: ``L`` the cotangent Laplacian,
``M`` the (Voronoi) mass matrix, ``H = c / d^2`` the heat a vertex receives from its nearest
bone at distance ``d``, ``p_j`` 1 where ``j`` owns that bone. Rows are kept to the
``max_influences`` largest weights and renormalised to sum to 1.

Pinocchio uses ``c = 1``; on a hand that makes the 20-30 mm phalanges blend along their
whole length (no more than 0.8-0.9 of their own joint anywhere). The default ``c = 4``
keeps the middle of each phalanx at >= 0.95 of its joint, with transitions about 5 mm
either side of a joint.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from dhmlite.checks import check_finite, check_positive_int, check_shape
from dhmlite.errors import InputError


def point_segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(V, S)`` distances from ``points (V, 3)`` to segments ``a (S, 3) -> b (S, 3)``."""
    ab = b - a  # (S, 3)
    L2 = np.maximum((ab * ab).sum(1), 1e-12)
    t = np.clip(((points[:, None, :] - a[None]) * ab[None]).sum(-1) / L2, 0.0, 1.0)  # (V, S)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=-1)


def bones(joints: np.ndarray, parents: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bone segments: ``(a (S, 3), b (S, 3), owner (S,))`` from each parent to each child."""
    child = np.flatnonzero(parents >= 0)
    return joints[parents[child]], joints[child], parents[child]


def keep_largest(weights: np.ndarray, k: int) -> np.ndarray:
    """Keep the ``k`` largest entries of each row of ``weights (V, J)``, rows renormalised."""
    weights = np.maximum(weights, 0.0)
    if k < weights.shape[1]:
        drop = np.argpartition(-weights, k, axis=1)[:, k:]
        weights = weights.copy()
        np.put_along_axis(weights, drop, 0.0, axis=1)
    s = weights.sum(1, keepdims=True)
    return weights / np.where(s > 0, s, 1.0)


def compute_weights(verts, faces, joints, parents, max_influences: int = 4,
                    heat: float = 4.0) -> np.ndarray:
    """Bone-heat skinning weights of a closed (or open) triangle mesh.

    Args:
        verts: ``(V, 3)`` float, mm, rest pose.
        faces: ``(F, 3)`` int, one connected surface.
        joints: ``(J, 3)`` joint positions, mm (same frame as ``verts``).
        parents: ``(J,)`` parent indices, -1 for the root.
        max_influences: weights kept per vertex (the largest), >= 1.
        heat: the constant ``c`` of ``H = c / d^2`` (Pinocchio uses 1; see above).

    Returns:
        ``(V, J)`` float64 weights >= 0, rows summing to 1, at most ``max_influences``
        non-zero per row; joints without children (tips) get 0.
    """
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    joints = np.asarray(joints, dtype=np.float64)
    parents = np.asarray(parents, dtype=np.int64)
    V = check_shape(verts, ("V", 3), "verts")["V"]
    check_shape(faces, ("F", 3), "faces")
    J = check_shape(joints, ("J", 3), "joints")["J"]
    check_shape(parents, (J,), "parents")
    check_finite(verts, "verts")
    check_finite(joints, "joints")
    max_influences = check_positive_int(max_influences, "max_influences")
    if len(faces) == 0 or faces.min() < 0 or faces.max() >= V:
        raise InputError(f"face indices must lie in [0, {V - 1}]", "faces")
    if (parents >= 0).sum() == 0:
        raise InputError("the skeleton needs at least one bone", "parents")
    import igl

    a, b, owner = bones(joints, parents)
    dist = point_segment_distance(verts, a, b)  # (V, S)
    # nearest owner per vertex, ties (within 1%) shared
    d_joint = np.full((V, J), np.inf)
    np.minimum.at(d_joint.T, owner, dist.T)
    dmin = d_joint.min(1)
    near = d_joint <= dmin[:, None] * 1.01 + 1e-9
    P = near / near.sum(1, keepdims=True)  # (V, J)
    H = heat / np.maximum(dmin, 1e-3) ** 2
    L = igl.cotmatrix(verts, faces)
    M = igl.massmatrix(verts, faces, igl.MASSMATRIX_TYPE_VORONOI)
    MH = sp.diags(M.diagonal() * H)
    A = (-L + MH).tocsc()
    lu = splu(A)
    used = np.flatnonzero(P.any(0))
    W = np.zeros((V, J))
    W[:, used] = lu.solve(np.asarray(MH @ P[:, used]))
    return keep_largest(W, max_influences)
