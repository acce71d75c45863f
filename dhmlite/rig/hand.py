"""The hand model: template mesh, skeleton, skinning weights and bind poses.

Conventions (see DESIGN.md): millimetres; right hand; DeepHandMesh's 22 joints in
:data:`JOINT_NAMES` order; ``bind[j]`` maps joint ``j``'s frame to the world at rest, and a
joint frame's negative x-axis points at its child, its y-axis lies in the joint's
rotation plane (flexion is a rotation about z).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dhmlite.checks import check_finite, check_shape
from dhmlite.errors import InputError

#: DeepHandMesh's 22 joints, in the order of its ``skeleton.txt``.
JOINT_NAMES: tuple[str, ...] = (
    "b_r_wrist",
    "b_r_thumb0", "b_r_thumb1", "b_r_thumb2", "b_r_thumb3", "b_r_thumb_null",
    "b_r_index1", "b_r_index2", "b_r_index3", "b_r_index_null",
    "b_r_middle1", "b_r_middle2", "b_r_middle3", "b_r_middle_null",
    "b_r_ring1", "b_r_ring2", "b_r_ring3", "b_r_ring_null",
    "b_r_pinky1", "b_r_pinky2", "b_r_pinky3", "b_r_pinky_null",
)  # fmt: skip

#: Parent of each joint in :data:`JOINT_NAMES` (-1 for the root, ``b_r_wrist``).
PARENTS: tuple[int, ...] = (
    -1,
    0, 1, 2, 3, 4,
    0, 6, 7, 8,
    0, 10, 11, 12,
    0, 14, 15, 16,
    0, 18, 19, 20,
)  # fmt: skip

#: DeepHandMesh's 21 keypoints in its ``.pts`` row order (every joint but ``b_r_thumb0``).
KEYPOINT_NAMES: tuple[str, ...] = (
    "b_r_thumb_null", "b_r_thumb3", "b_r_thumb2", "b_r_thumb1",
    "b_r_index_null", "b_r_index3", "b_r_index2", "b_r_index1",
    "b_r_middle_null", "b_r_middle3", "b_r_middle2", "b_r_middle1",
    "b_r_ring_null", "b_r_ring3", "b_r_ring2", "b_r_ring1",
    "b_r_pinky_null", "b_r_pinky3", "b_r_pinky2", "b_r_pinky1",
    "b_r_wrist",
)  # fmt: skip

#: For each keypoint, the index of its joint in :data:`JOINT_NAMES`.
KEYPOINT_TO_JOINT: tuple[int, ...] = tuple(JOINT_NAMES.index(n) for n in KEYPOINT_NAMES)

#: The digits: name -> joint indices from the base of the digit to its tip.
DIGITS: dict[str, tuple[int, ...]] = {
    "thumb": (1, 2, 3, 4, 5),
    "index": (6, 7, 8, 9),
    "middle": (10, 11, 12, 13),
    "ring": (14, 15, 16, 17),
    "pinky": (18, 19, 20, 21),
}

WRIST = 0
N_JOINTS = 22
N_KEYPOINTS = 21


def tree_levels(parents) -> list[np.ndarray]:
    """Group joints by depth in the tree: ``levels[d]`` holds the joints at depth ``d``.

    Used to vectorise forward kinematics per level (a hand has at most 6 levels).
    """
    parents = np.asarray(parents, dtype=np.int64)
    depth = np.full(len(parents), -1, dtype=np.int64)
    for _ in range(len(parents) + 1):
        root = parents < 0
        depth[root] = 0
        known = (~root) & (depth[np.maximum(parents, 0)] >= 0)
        depth[known] = depth[parents[known]] + 1
        if np.all(depth >= 0):
            break
    if np.any(depth < 0):
        raise InputError("the skeleton has a cycle or a parent outside the tree", "parents")
    return [np.flatnonzero(depth == d) for d in range(int(depth.max()) + 1)]


def _check_rotations(R: np.ndarray, names, tol: float, where: str) -> None:
    """Raise :class:`InputError` naming the first joint whose ``R (J, 3, 3)`` is not a
    rotation (off orthonormal by more than ``tol``, or a reflection)."""
    off = np.abs(R.transpose(0, 2, 1) @ R - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero(off > tol)
    if len(bad):
        j = bad[0]
        raise InputError(f"joint {names[j]!r} is not a rotation: max |R^T R - I| = {off[j]:.3g} "
                         f"(tolerance {tol:g}; a scaled or sheared frame)", where)  # fmt: skip
    det = np.linalg.det(R)
    bad = np.flatnonzero(det < 0)
    if len(bad):
        raise InputError(f"joint {names[bad[0]]!r} is not a rotation: a reflection (determinant "
                         f"{det[bad[0]]:.3g})", where)  # fmt: skip


def ancestors(parents) -> np.ndarray:
    """``(J, J)``: ``A[j, k] = 1`` when bone k (k's link to its parent) lies on the path from
    the root to j (k = j included, the root excluded)."""
    parents = np.asarray(parents)
    J = len(parents)
    A = np.zeros((J, J))
    for j in range(J):
        k = j
        while parents[k] >= 0:
            A[j, k] = 1.0
            k = parents[k]
    return A


@dataclass
class HandModel:
    """A rigged template hand.

    Attributes:
        verts: ``(V, 3)`` float64, mm, rest pose.
        faces: ``(F, 3)`` int64, counter-clockwise seen from outside.
        joint_names: ``J`` names; DeepHandMesh's 22 for a hand of this toolkit.
        parents: ``(J,)`` int64, parent index per joint, -1 for the root.
        bind: ``(J, 4, 4)`` float64, joint-to-world transforms at rest (translation in mm).
        weights: ``(V, J)`` float64, dense skinning weights, rows sum to 1.
        uv: optional ``(T, 2)`` texture coordinates.
        face_uv: optional ``(F, 3)`` int64 indices into ``uv``.
    """

    verts: np.ndarray
    faces: np.ndarray
    joint_names: list[str]
    parents: np.ndarray
    bind: np.ndarray
    weights: np.ndarray
    uv: np.ndarray | None = None
    face_uv: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.verts = np.asarray(self.verts, dtype=np.float64)
        self.faces = np.asarray(self.faces, dtype=np.int64)
        self.joint_names = [str(n) for n in self.joint_names]
        self.parents = np.asarray(self.parents, dtype=np.int64)
        self.bind = np.asarray(self.bind, dtype=np.float64)
        self.weights = np.asarray(self.weights, dtype=np.float64)
        if self.uv is not None:
            self.uv = np.asarray(self.uv, dtype=np.float64)
        if self.face_uv is not None:
            self.face_uv = np.asarray(self.face_uv, dtype=np.int64)

    # ------------------------------------------------------------------ checks
    def validate(self, where: str = "hand model", weight_tol: float = 1e-3,
                 rotation_tol: float = 1e-3) -> HandModel:
        """Check shapes, indices, the tree, the bind frames and the weights; raise
        :class:`InputError`.

        Each bind frame's ``(3, 3)`` part must be a rotation: ``max |R^T R - I| <=
        rotation_tol`` and ``det R > 0`` (the fast decoder inverts it by transposing). The
        default, 1e-3, passes matrices written with 4 or more decimals (DeepHandMesh's text
        files) and rejects a 0.1% scale or shear.
        """
        sizes = check_shape(self.verts, ("V", 3), f"{where}: verts")
        check_shape(self.faces, ("F", 3), f"{where}: faces")
        J = len(self.joint_names)
        check_shape(self.parents, (J,), f"{where}: parents")
        check_shape(self.bind, (J, 4, 4), f"{where}: bind")
        check_shape(self.weights, (sizes["V"], J), f"{where}: weights")
        check_finite(self.verts, f"{where}: verts")
        check_finite(self.bind, f"{where}: bind")
        check_finite(self.weights, f"{where}: weights")
        _check_rotations(self.bind[:, :3, :3], self.joint_names, rotation_tol, f"{where}: bind")
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= len(self.verts)):
            raise InputError(
                f"face indices must lie in [0, {len(self.verts) - 1}], got "
                f"[{self.faces.min()}, {self.faces.max()}]",
                where,
            )
        if len(set(self.joint_names)) != J:
            raise InputError("joint names are not unique", where)
        if (self.parents < 0).sum() != 1:
            raise InputError(f"expected exactly one root joint, got {(self.parents < 0).sum()}", where)
        if self.parents.max() >= J:
            raise InputError(f"a parent index is >= the joint count {J}", where)
        tree_levels(self.parents)
        if (self.weights < -1e-9).any():
            raise InputError("skinning weights must be >= 0", where)
        sums = self.weights.sum(axis=1)
        bad = np.flatnonzero(np.abs(sums - 1.0) > weight_tol)
        if len(bad):
            raise InputError(
                f"skinning weights of {len(bad)} vertices do not sum to 1 "
                f"(vertex {bad[0]} sums to {sums[bad[0]]:.6g})",
                where,
            )
        return self

    # --------------------------------------------------------------- geometry
    @property
    def n_verts(self) -> int:
        return len(self.verts)

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def joint_positions(self) -> np.ndarray:
        """``(J, 3)`` joint positions at rest, mm."""
        return self.bind[:, :3, 3].copy()

    def local_bind(self) -> np.ndarray:
        """``(J, 4, 4)`` bind transform of each joint relative to its parent."""
        local = self.bind.copy()
        child = self.parents >= 0
        local[child] = np.linalg.inv(self.bind[self.parents[child]]) @ self.bind[child]
        return local

    def joint_index(self, name: str) -> int:
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise InputError(f"no joint named {name!r}", "joint name") from None

    def bone_lengths(self) -> np.ndarray:
        """``(J,)`` distance of each joint to its parent at rest (0 for the root), mm."""
        p = self.joint_positions
        out = np.zeros(self.n_joints)
        child = self.parents >= 0
        out[child] = np.linalg.norm(p[child] - p[self.parents[child]], axis=1)
        return out

    def with_bone_lengths(self, lengths) -> HandModel:
        """This template re-proportioned to other bone lengths (a personalised skeleton).

        ``lengths (J,)`` mm, distance of each joint to its parent (the root's is ignored).
        Each joint moves along its bind bone direction so its bone gets the new length
        (children follow their parents); the joint frames keep their orientation. The
        mesh follows by skinning with the joints' translations (``v + sum_j w_vj d_j``),
        so a vertex between two joints is stretched with its bone.
        """
        lengths = np.asarray(lengths, dtype=np.float64)
        check_shape(lengths, (self.n_joints,), "lengths")
        check_finite(lengths, "lengths")
        child = self.parents >= 0
        if (lengths[child] <= 0).any():
            raise InputError("bone lengths must be > 0", "lengths")
        p = self.joint_positions
        new = p.copy()
        for level in tree_levels(self.parents)[1:]:
            par = self.parents[level]
            d = p[level] - p[par]
            n = np.linalg.norm(d, axis=1, keepdims=True)
            new[level] = new[par] + d / np.maximum(n, 1e-12) * lengths[level, None]
        return self.with_joint_positions(new)

    def palm_axis(self) -> np.ndarray:
        """``(3,)`` unit vector across the palm at rest: from the pinky's base toward the
        index's, square to the wrist -> middle-base direction."""
        p = self.joint_positions
        along = p[DIGITS["middle"][0]] - p[WRIST]
        along = along / max(float(np.linalg.norm(along)), 1e-12)
        a = p[DIGITS["index"][0]] - p[DIGITS["pinky"][0]]
        a = a - (a @ along) * along
        n = float(np.linalg.norm(a))
        if n < 1e-9:
            raise InputError("the index and pinky bases coincide across the palm: no palm axis", "hand")
        return a / n

    def _palm_unit(self, axis) -> np.ndarray:
        """``axis`` as a unit vector, or :meth:`palm_axis` where it is None."""
        if axis is None:
            return self.palm_axis()
        u = np.asarray(axis, np.float64)
        check_shape(u, (3,), "axis")
        return u / max(float(np.linalg.norm(u)), 1e-12)

    def palm_width_field(self, axis=None) -> tuple[np.ndarray, np.ndarray]:
        """What widening the palm by 100% moves: ``(joints (J, 3), verts (V, 3))`` mm at rest.

        Widening is across ``axis`` (default :meth:`palm_axis`) about the middle finger's
        base: each digit moves sideways rigidly by its base's offset from the middle's,
        the skin follows its digits by its weights, and the wrist's own skin stretches in
        proportion to its offset. :meth:`with_palm_width` scales it."""
        u = self._palm_unit(axis)
        p = self.joint_positions
        c = p[DIGITS["middle"][0]]
        dj = np.zeros_like(p)
        for idx in DIGITS.values():
            dj[list(idx)] = float((p[idx[0]] - c) @ u) * u
        dv = self.weights[:, WRIST, None] * ((self.verts - c) @ u)[:, None] * u + self.weights @ dj
        return dj, dv

    def palm_width_of(self, positions, axis=None) -> float:
        """How much wider than this template's a palm whose rest joints are ``positions
        (J, 3)``: the least-squares ratio of the digits' bases' sideways offsets from the
        middle finger's base (along ``axis``, default :meth:`palm_axis`)."""
        u = self._palm_unit(axis)
        new = np.asarray(positions, np.float64)
        check_shape(new, (self.n_joints, 3), "positions")
        bases = [idx[0] for name, idx in DIGITS.items() if name != "middle"]
        m = DIGITS["middle"][0]
        a = (new[bases] - new[m]) @ u
        b = (self.joint_positions[bases] - self.joint_positions[m]) @ u
        return float(a @ b / max(float(b @ b), 1e-12))

    def with_palm_width(self, scale: float, axis=None) -> HandModel:
        """This template with its palm ``scale`` times as wide (:meth:`palm_width_field`);
        the joint frames keep their orientation."""
        scale = float(scale)
        if not (np.isfinite(scale) and scale > 0):
            raise InputError(f"palm width scale must be a positive number, got {scale!r}", "palm_width")
        dj, dv = self.palm_width_field(axis)
        out = self.copy()
        out.bind[:, :3, 3] = self.joint_positions + (scale - 1.0) * dj
        out.verts = self.verts + (scale - 1.0) * dv
        return out

    def with_proportions(self, lengths, palm_width: float = 1.0) -> HandModel:
        """This template with its palm ``palm_width`` times as wide (:meth:`with_palm_width`),
        then its bones ``lengths (J,)`` mm long (:meth:`with_bone_lengths`; the root's entry
        ignored): the proportions `curate keypoints` estimates."""
        wide = self.with_palm_width(palm_width) if palm_width != 1.0 else self
        return wide.with_bone_lengths(np.where(self.parents >= 0, np.asarray(lengths, np.float64), 1.0))

    def with_joint_positions(self, positions) -> HandModel:
        """This template with its joints moved to ``positions (J, 3)`` mm at rest (a
        personalised skeleton, e.g. :func:`dhmlite.pose.skeleton.fit_skeleton`'s). The joint
        frames keep their orientation; the mesh follows by skinning with the joints'
        translations (``v + sum_j w_vj d_j``), as :meth:`with_bone_lengths`."""
        new = np.asarray(positions, dtype=np.float64)
        check_shape(new, (self.n_joints, 3), "positions")
        check_finite(new, "positions")
        out = self.copy()
        out.bind[:, :3, 3] = new
        out.verts = self.verts + self.weights @ (new - self.joint_positions)
        return out

    def tensors(self, dtype=None, device=None) -> dict:
        """The arrays as torch tensors (``verts, faces, parents, bind, weights``)."""
        import torch

        dtype = dtype or torch.float32
        return {
            "verts": torch.as_tensor(self.verts, dtype=dtype, device=device),
            "faces": torch.as_tensor(self.faces, dtype=torch.int64, device=device),
            "parents": torch.as_tensor(self.parents, dtype=torch.int64, device=device),
            "bind": torch.as_tensor(self.bind, dtype=dtype, device=device),
            "weights": torch.as_tensor(self.weights, dtype=dtype, device=device),
        }

    def copy(self) -> HandModel:
        return HandModel(
            self.verts.copy(), self.faces.copy(), list(self.joint_names), self.parents.copy(),
            self.bind.copy(), self.weights.copy(),
            None if self.uv is None else self.uv.copy(),
            None if self.face_uv is None else self.face_uv.copy(),
            dict(self.meta),
        )  # fmt: skip
