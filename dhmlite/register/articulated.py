"""Articulated registration of the rigged template to one scan (beyond the paper).

The pose of a frame (its 22 local rotations and the wrist's position, as the pose solver
gives them from keypoints) is refined against the frame's cleaned scan by
Levenberg-Marquardt on point-to-plane distances in both directions:

- **scan -> model**: each scan point ``p`` against its closest point ``c`` on the posed
  mesh (Open3D's ``RaycastingScene``; ``c`` kept as barycentric coordinates of its
  triangle, so it moves with the pose), residual ``n_c . (p - c)`` with ``n_c`` the
  triangle's normal;
- **model -> scan**: each posed vertex ``v`` against its closest scan point ``s``
  (``scipy.spatial.cKDTree``), residual ``n_s . (v - s)`` with ``n_s`` the scan's normal.

Unknowns ``x (P,)``: an axis-angle increment per free joint, in the joint's own frame
(``R_j = R0_j exp(d_j)``, ``d_j`` radians), then the root's translation ``(3,)`` mm.
Free joints are those whose rotation moves some skin, less ``RegisterSettings.fixed``
(``b_r_thumb0`` by default: the solver and the studio keep it at I). With
``RegisterSettings.lengths`` the bones' relative lengths are unknowns too, and with
``palm_width`` the palm's relative width (``HandModel.with_palm_width``): the template's
proportions, for scans of a hand it was not made from. Correspondences,
their robust weights (Geman-McClure, a distance cut, a normal check) and the forearm cut
are recomputed at each outer iteration; between, a few damped Gauss-Newton steps
minimise the fixed quadratic problem

    E(x) = mean_s w_s r_s^2 + mean_m w_m r_m^2 + prior_rotation |d|^2 + prior_root |t|^2

whose last two terms pull weakly toward the initial pose (``x = 0``). The residuals'
Jacobian is in closed form for LBS (:meth:`ArticulatedModel.residual_jacobian`: each
joint's turn about its posed origin); DQS, and the tests' reference, differentiate the
skinning transforms by ``torch.func.jacfwd``.

The forearm is left out: scan points and posed vertices beyond the plane through the
posed wrist joint (moved by ``wrist_offset`` mm) whose normal is the wrist frame's +x axis
(toward the forearm, docs/contracts.md) take no part.

A registration that cannot be trusted raises :class:`RegistrationError`: an empty scan,
no scan point on the hand's side of the wrist plane, or a final fit (the mean distance of
the two directions, each point's distance capped at ``max_distance``) above
``max_fit_mm`` or too few points within ``inlier_mm`` of the other surface (another
pose's scan, a scan of something else).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields

import numpy as np
import torch

from dhmlite.checks import check_finite, check_shape
from dhmlite.errors import InputError
from dhmlite.rig.hand import DIGITS, ancestors, tree_levels
from dhmlite.rig.kinematics import (
    axis_angle_right_jacobian,
    axis_angle_to_matrix,
    check_skinning,
    dq_apply_jacobian,
    dqs_signed_weights,
    dual_quaternions,
    forward_kinematics,
    local_bind,
    matrix_to_quaternion,
    quaternion_to_matrix,
    skin,
    skinning_transforms,
)
from dhmlite.surface import closest_on_mesh, nearest_within, vertex_normals

log = logging.getLogger(__name__)


class RegistrationError(InputError):
    """A scan the template could not be registered to (empty, or fitting no nearby pose)."""


@dataclass(frozen=True)
class RegisterSettings:
    """Settings of :func:`register_scan` (defaults: chosen on the quick studio's training
    frames, see docs/accuracy.md).

    Attributes:
        iterations: outer iterations (correspondences recomputed at each).
        inner: damped Gauss-Newton steps per outer iteration.
        rigid_iterations: the first outer iterations move the hand rigidly (the wrist's
            rotation and the root) before every joint is free.
        tol: stop when an outer iteration moves no unknown by more than this (radians or mm).
        prior_rotation: mm^2 per rad^2, the pull of each joint's increment toward 0.
        prior_root: mm^2 per mm^2, the pull of the root's translation toward 0.
        sigma: mm, the Geman-McClure scale at the end: weight ``(s^2 / (s^2 + r^2))^2``.
        sigma_start: mm, the scale at the first outer iteration; it shrinks geometrically
            to ``sigma`` over the first half of the iterations (far pairs count early on,
            when the start is far; they are outliers at the end).
        max_distance: mm, pairs farther apart (Euclidean) are dropped.
        normal_cos: pairs whose normals make a larger angle than ``acos(normal_cos)`` are dropped.
        wrist_offset: mm along the wrist's +x (toward the elbow) of the forearm cut.
        max_points: scan points used (a fixed random subset when the scan has more).
        damping: the initial Levenberg-Marquardt damping (times the diagonal).
        max_step: radians, the largest change of one rotation component in one step
            (larger steps are scaled down: the correspondences hold for small turns).
        max_fit_mm: a final fit above this raises :class:`RegistrationError`.
        inlier_mm, min_inliers: the fraction of points (both directions) within
            ``inlier_mm`` of the other surface must reach ``min_inliers``.
        fixed: joints whose rotation stays as initialised.
        seed: of the scan's subset.
        lengths: the bone lengths are unknowns too (each a relative change ``s``, the bone
            ``L0 (1 + s)``; the rest mesh follows as ``HandModel.with_bone_lengths`` moves it).
        prior_length: mm^2 per unit of ``s^2``, the pull of each length's change toward 0.
        max_length_change: the largest ``|s|`` (a hard bound: the anatomical range about the
            template's proportions).
        palm_width: the palm's width is an unknown too (a relative change ``s``, the palm
            ``1 + s`` times as wide: ``HandModel.with_palm_width``), with the lengths' prior
            and bound. Bone lengths along the template's directions cannot widen a palm:
            without it, a wider palm's metacarpals come out long and its wrist short.
        anatomy: the weight (mm^2 per squared row) of the pose solver's anatomy rows
            (:func:`dhmlite.pose.fit.joint_terms`: hinges that flex about their own axis,
            MCPs that do not twist, soft joint limits, with :class:`~dhmlite.pose.fit.FitSettings`'
            sigmas); 0 for none. Registration from a distant start needs them: without, a
            finger can fold its last joint backward into a gap of the scan.
        skinning: how the template is posed, ``"lbs"`` or ``"dqs"``: as the decoder whose
            training poses are registered skins (``train`` passes its own).
    """

    iterations: int = 12
    inner: int = 3
    rigid_iterations: int = 2
    tol: float = 1e-4
    prior_rotation: float = 1.0
    prior_root: float = 1e-3
    sigma: float = 2.0
    sigma_start: float = 8.0
    max_distance: float = 10.0
    normal_cos: float = 0.3
    wrist_offset: float = 0.0
    max_points: int = 6000
    damping: float = 1e-3
    max_step: float = 0.1
    max_fit_mm: float = 2.5
    inlier_mm: float = 3.0
    min_inliers: float = 0.75
    fixed: tuple[str, ...] = ("b_r_thumb0",)
    seed: int = 0
    lengths: bool = False
    prior_length: float = 2.0
    max_length_change: float = 0.2
    palm_width: bool = False
    anatomy: float = 0.0
    skinning: str = "lbs"

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "rigid_iterations" and (not isinstance(v, int) or v < 0):
                raise InputError(f"expected an integer >= 0, got {v!r}", f.name)
            if f.name in ("iterations", "inner", "max_points") and (not isinstance(v, int) or v < 1):
                raise InputError(f"expected an integer >= 1, got {v!r}", f.name)
            if f.name in ("tol", "prior_rotation", "prior_root", "prior_length", "damping", "anatomy") and not v >= 0:
                raise InputError(f"expected a number >= 0, got {v!r}", f.name)
            if f.name in ("sigma", "sigma_start", "max_distance", "max_step", "max_fit_mm", "inlier_mm",
                          "max_length_change") and not v > 0:
                raise InputError(f"expected a number > 0 (mm), got {v!r}", f.name)
        check_skinning(self.skinning)
        if not -1 <= self.normal_cos <= 1:
            raise InputError(f"expected a cosine in [-1, 1], got {self.normal_cos!r}", "normal_cos")
        if not 0 <= self.min_inliers <= 1:
            raise InputError(f"expected a fraction in [0, 1], got {self.min_inliers!r}", "min_inliers")


@dataclass
class Registration:
    """What :func:`register_scan` returns (float64 tensors).

    Attributes:
        quaternions: ``(22, 4)`` local rotations (w, x, y, z), w >= 0, of the template.
        root: ``(3,)`` mm, the wrist's world position.
        joints: ``(22, 3)`` mm, posed joint positions.
        verts: ``(V, 3)`` mm, the posed mesh.
        residuals: per outer iteration, the robust energy ``E`` (mm^2) at its start, then
            the final one (``iterations + 1`` values at most).
        fit_mm: the final mean of the two directed mean distances (capped at ``max_distance``).
        inliers: the final fraction of points within ``inlier_mm`` of the other surface.
        status: ``"converged"`` (steps below ``tol``) or ``"max_iterations"``.
        iterations: outer iterations run.
        rotation_deg: ``(22,)`` how far each joint turned from the initial pose, degrees.
        translation_mm: how far the root moved, mm.
        bone_lengths: ``(22,)`` mm, the rest skeleton's bone lengths the fit ended with (the
            template's unless ``RegisterSettings.lengths``).
        palm_width: the palm's width the fit ended with, relative to the template's (1
            unless ``RegisterSettings.palm_width``).
    """

    quaternions: torch.Tensor
    root: torch.Tensor
    joints: torch.Tensor
    verts: torch.Tensor
    residuals: list[float]
    fit_mm: float
    inliers: float
    status: str
    iterations: int
    rotation_deg: torch.Tensor = field(repr=False, default=None)
    translation_mm: float = 0.0
    bone_lengths: torch.Tensor = field(repr=False, default=None)
    palm_width: float = 1.0

    def summary(self) -> dict:
        """A JSON-able digest (no tensors but the pose)."""
        return {"status": self.status, "iterations": self.iterations, "fit_mm": self.fit_mm,
                "inliers": self.inliers, "residuals": self.residuals,
                "rotation_deg_max": float(self.rotation_deg.max()), "translation_mm": self.translation_mm}  # fmt: skip


# ------------------------------------------------------------------ the posed template
class ArticulatedModel:
    """The template posed by ``x``: buffers of a :class:`dhmlite.rig.HandModel` (float64),
    the free joints, and the posing function with its Jacobian.

    Args:
        hand: the rigged template.
        rest_offsets: optional ``(V, 3)`` mm added to the rest vertices before skinning
            (a decoder's identity corrective).
        fixed: names of joints whose rotation is not an unknown.
        lengths: the bone lengths are unknowns too.
        palm: the palm's width is an unknown too (after the lengths: a relative change
            ``s``, the palm ``1 + s`` times as wide, as ``HandModel.with_palm_width``).
        skinning: ``"lbs"`` or ``"dqs"``, as the decoder whose training poses are
            registered skins (:func:`dhmlite.rig.kinematics.skin`).
    """

    def __init__(self, hand, rest_offsets=None, fixed=("b_r_thumb0",), lengths: bool = False,
                 skinning: str = "lbs", palm: bool = False):
        d = torch.float64
        self.hand = hand
        self.method = check_skinning(skinning)
        self.rest = torch.as_tensor(np.asarray(hand.verts), dtype=d)
        if rest_offsets is not None:
            off = torch.as_tensor(np.asarray(rest_offsets), dtype=d)
            check_shape(off, (hand.n_verts, 3), "rest_offsets")
            check_finite(off, "rest_offsets")
            self.rest = self.rest + off
        self.faces = np.asarray(hand.faces, dtype=np.int64)
        self.weights = torch.as_tensor(np.asarray(hand.weights), dtype=d)
        self.bind = torch.as_tensor(np.asarray(hand.bind), dtype=d)
        self.bind_inv = torch.linalg.inv(self.bind)
        self.parents = np.asarray(hand.parents)
        self.bind_local = local_bind(self.bind, self.parents)
        self.levels = [torch.as_tensor(lv) for lv in tree_levels(self.parents)]
        unknown = [n for n in fixed if n not in hand.joint_names]
        if unknown:
            raise InputError(f"no joint named {unknown[0]!r} (fixed joints)", "fixed")
        moves = self._moves_skin()
        self.free = np.flatnonzero(moves & ~np.isin(hand.joint_names, list(fixed)))
        self.n_rot = 3 * len(self.free)
        #: bones whose length is an unknown (``lengths=True``): each joint below the root
        #: whose subtree carries skin (a fingertip's ``_null`` joint carries none: it rides
        #: with its parent's frame)
        self.length_bones = np.flatnonzero(moves & (self.parents >= 0)) if lengths else np.zeros(0, np.int64)
        self.palm = bool(palm)
        #: the proportion unknowns: the bones' relative lengths, then the palm's width
        self.n_shape = len(self.length_bones) + int(self.palm)
        self.n_params = self.n_rot + 3 + self.n_shape
        self.root_slice = slice(self.n_rot, self.n_rot + 3)
        self.length_slice = slice(self.n_rot + 3, self.n_params)
        self._joints0 = self.bind[:, :3, 3].clone()
        # Each proportion unknown moves rest joints by columns: a column (joint b, vector u)
        # moves b and every joint below it by u per unit. A bone's length is one column (b,
        # its bone: s scales it); the palm's width is one column per digit (its base, the
        # base's sideways offset) plus a stretch of the wrist's own skin. ``_mix`` (unknowns,
        # columns) sums the columns of each unknown.
        b = self.length_bones
        col_joint, col_vec = [torch.as_tensor(b)], [self._joints0[b] - self._joints0[self.parents[b]]]
        #: (V, 3): the palm unknown's move of the rest skin that its joints do not carry
        self._palm_skin = None
        if self.palm:
            dj, dv = hand.palm_width_field()
            roots = np.array([idx[0] for idx in DIGITS.values()])
            col_joint.append(torch.as_tensor(roots))
            col_vec.append(torch.as_tensor(dj[roots], dtype=d))
            self._palm_skin = torch.as_tensor(dv - np.asarray(hand.weights) @ dj, dtype=d)
        self._col_joint = torch.cat(col_joint).numpy()
        self._vec = torch.cat(col_vec)  # (C, 3)
        C = len(self._col_joint)
        mix = torch.zeros(self.n_shape, C, dtype=d)
        mix[torch.arange(len(b)), torch.arange(len(b))] = 1.0
        if self.palm:
            mix[-1, len(b):] = 1.0
        self._mix = mix
        # which free joints' rotations and which columns move each joint (its own rotation,
        # its own bone included): (J, F), (J, C)
        anc = ancestors(self.parents)
        below = anc.copy()
        below[:, self.parents < 0] = 1.0  # the root turns every joint
        self._moved_by = torch.as_tensor(below[:, self.free])
        self._on_path = torch.as_tensor(anc[:, self._col_joint])
        # (J, 3, n_shape): how far each rest joint moves per unit of each unknown
        # (``with_bone_lengths``: a joint moves along its bone's bind direction, its
        # descendants with it), so joints = joints0 + basis @ s
        self._length_basis = (self._on_path[:, None, :] * self._vec.T[None]) @ mix.T
        # the rest vertices' derivative in the proportion unknowns: (V, 3, n_shape), constant
        self._rest_basis = torch.einsum("vj,jcl->vcl", self.weights, self._length_basis)
        if self.palm:
            self._rest_basis[:, :, -1] += self._palm_skin
        #: the unknowns of a rigid move: the root joint's rotation (when free) and translation
        root = int(np.flatnonzero(self.parents < 0)[0])
        k = np.flatnonzero(self.free == root)
        self.rigid = np.concatenate([3 * k[0] + np.arange(3) if len(k) else np.zeros(0, np.int64),
                                     self.n_rot + np.arange(3)])  # fmt: skip

    def rest_joints(self, x) -> torch.Tensor:
        """``(J, 3)`` rest joint positions at the length unknowns of ``x``."""
        if not self.n_shape:
            return self._joints0
        return self._joints0 + self._length_basis @ x[self.length_slice]

    def bone_lengths(self, x) -> torch.Tensor:
        """``(J,)`` mm, each joint's distance to its parent at rest (0 for the root)."""
        p = self.rest_joints(x)
        out = torch.zeros(len(self.parents), dtype=p.dtype)
        c = torch.as_tensor(self.parents >= 0)
        out[c] = torch.linalg.vector_norm(p[c] - p[torch.as_tensor(self.parents[self.parents >= 0])], dim=-1)
        return out

    def palm_width(self, x) -> float:
        """The palm's width at ``x``, relative to the template's (1 unless ``palm``)."""
        return 1.0 + float(x[self.n_params - 1]) if self.palm else 1.0

    def _bind(self, x):
        """``bind (J, 4, 4)``, its inverse and local form at the length unknowns of ``x``."""
        if not self.n_shape:
            return self.bind, self.bind_inv, self.bind_local
        bind = self.bind.clone()
        bind[:, :3, 3] = self.rest_joints(x)
        R = self.bind[:, :3, :3]
        inv = torch.zeros_like(bind)
        inv[:, :3, :3] = R.transpose(1, 2)
        inv[:, :3, 3] = -(R.transpose(1, 2) @ bind[:, :3, 3, None])[..., 0]
        inv[:, 3, 3] = 1.0
        return bind, inv, local_bind(bind, self.parents)

    def rest_verts(self, x) -> torch.Tensor:
        """``(V, 3)`` rest vertices at the length unknowns of ``x`` (``with_joint_positions``)."""
        if not self.n_shape:
            return self.rest
        return self.rest + self._rest_basis @ x[self.length_slice]

    def _moves_skin(self) -> np.ndarray:
        """``(J,)`` bool: joints whose rotation moves some vertex (weight on it or below it)."""
        below = np.eye(len(self.parents), dtype=bool)  # below[a, j]: j is a or a descendant of a
        for lv in reversed(tree_levels(self.parents)[1:]):  # leaves first, up the tree
            np.logical_or.at(below, self.parents[lv], below[lv])
        carried = (self.weights.numpy() > 0).any(0)
        return (below & carried[None]).any(1)

    def rotations(self, R0: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``(J, 3, 3)``: ``R0 (J, 3, 3)`` with each free joint turned by its increment."""
        d = x[: 3 * len(self.free)].view(-1, 3)
        return R0.index_copy(0, torch.as_tensor(self.free), R0[self.free] @ axis_angle_to_matrix(d))

    def transforms(self, R0, root0, x) -> torch.Tensor:
        """``(J, 4, 4)`` posed joint-to-world transforms."""
        R = self.rotations(R0, x)
        bind, _, bind_local = self._bind(x)
        return forward_kinematics(R[None], bind, self.parents, (root0 + x[self.root_slice])[None],
                                  bind_local=bind_local, levels=self.levels)[0]  # fmt: skip

    def verts(self, R0, root0, x) -> torch.Tensor:
        """``(V, 3)`` posed vertices, mm."""
        G = self.transforms(R0, root0, x)
        bind, bind_inv, _ = self._bind(x)
        return skin(self.rest_verts(x), self.weights, skinning_transforms(G[None], bind, bind_inv), self.method)[0]

    def skinning(self, R0, root0, x) -> torch.Tensor:
        """``(J, 3, 4)`` the skinning transforms' top rows (rest point -> posed point)."""
        G = self.transforms(R0, root0, x)
        bind, bind_inv, _ = self._bind(x)
        return skinning_transforms(G[None], bind, bind_inv)[0, :, :3]

    def jacobian(self, R0, root0, x) -> tuple[torch.Tensor, torch.Tensor]:
        """``verts (V, 3)`` and their Jacobian ``(V, 3, P)`` with respect to ``x (P,)``.

        LBS is linear in the skinning transforms, so only those are differentiated
        (``torch.func.jacfwd``, 22 x 12 outputs); the vertices' Jacobian is then one
        product: ``dv/dx = sum_j w_vj (dA_j/dx) [rest_v; 1]``. DQS is linear in the joints'
        dual quaternions up to its per-vertex normalisation: those (22 x 8) are
        differentiated, blended with the signed weights, and chained through each vertex's
        normalise-and-apply (:func:`~dhmlite.rig.kinematics.dq_apply_jacobian`, in closed form)."""
        if self.method == "dqs":
            return self._jacobian_dqs(R0, root0, x)

        def skin(y):
            A = self.skinning(R0, root0, y)
            return A, A

        dA, A = torch.func.jacfwd(skin, has_aux=True)(x)  # (J, 3, 4, P), (J, 3, 4)
        rest = self.rest_verts(x)
        V, J, P = len(rest), len(A), len(x)
        rest_h = torch.cat([rest, torch.ones_like(rest[:, :1])], 1)  # (V, 4)
        WR = (self.weights[:, :, None] * rest_h[:, None, :]).reshape(V, J * 4)  # w_vj [rest_v; 1]
        Jv = (WR @ dA.permute(0, 2, 1, 3).reshape(J * 4, 3 * P)).view(V, 3, P)
        v = WR @ A.permute(0, 2, 1).reshape(J * 4, 3)
        if self.n_shape:  # the rest vertices move with the proportions too
            Abar = (self.weights @ A[:, :, :3].reshape(J, 9)).view(V, 3, 3)  # sum_j w_vj A_j
            Jv[:, :, self.length_slice] += Abar @ self._rest_basis
        return v, Jv

    def residual_jacobian(self, R0, root0, x, corr: Correspondences) -> tuple[torch.Tensor, torch.Tensor]:
        """``verts (V, 3)`` and the Jacobian ``(S + M, P)`` of :func:`residuals` at ``x``.

        LBS in closed form: turning free joint ``k`` by its increment's component ``c``
        turns every joint below it about its posed origin ``o_k`` with angular velocity
        ``w_kc = Rot(G_k) J_r(d_k) e_c`` (world frame; ``J_r`` the exponential map's right
        Jacobian), so a vertex moves by ``w_kc x z_vk`` with ``z_vk = sum_{j below k} w_vj
        (A_j rest_v - o_k)``, and a residual ``n . v`` by ``w_kc . (z_vk x n)``. The root's
        translation moves every vertex by itself. A bone's relative length ``s_b`` moves
        the rest joints below it along the bone (``bone_b``), hence each skinning transform
        below it by ``(Arot_parent(b) - Arot_j) bone_b`` and the rest vertices by their
        weights' share. :meth:`jacobian` (``torch.func.jacfwd``) is the reference in the
        tests; DQS goes through it."""
        if self.method == "dqs":
            v, Jv = self.jacobian(R0, root0, x)
            return v, _residual_jacobian(Jv, corr)
        G = self.transforms(R0, root0, x)
        A = (G @ self._bind(x)[1])[:, :3]  # (J, 3, 4) skinning transforms
        rest, W = self.rest_verts(x), self.weights  # (V, 3), (V, J)
        J, V = W.shape[1], len(rest)
        free = torch.as_tensor(self.free)
        # Y[v, :, j] = w_vj A_j [rest_v; 1]: each joint's share of each posed vertex (one GEMM)
        Y = ((rest @ A[:, :, :3].permute(2, 1, 0).reshape(3, 3 * J)) + A[:, :, 3].T.reshape(1, 3 * J)).view(V, 3, J) * W[:, None, :]
        v = Y.sum(-1)
        # rotations: z_vk = sum_{j below k} Y[v, :, j] - (sum_{j below k} w_vj) o_k
        z = (Y.view(3 * V, J) @ self._moved_by).view(V, 3, -1) - (W @ self._moved_by)[:, None, :] * G[free, :3, 3].T
        Om = G[free, :3, :3] @ axis_angle_right_jacobian(x[: self.n_rot].view(-1, 3))  # (F, 3, 3): columns w_kc
        n_rows, sw = _row_normals(corr)
        F, rows = len(free), len(sw)
        zr = _at_rows(z.view(V, -1), corr).view(rows, 3, F)
        n = [n_rows[:, a, None] for a in range(3)]
        zn = [zr[:, 1] * n[2] - zr[:, 2] * n[1], zr[:, 2] * n[0] - zr[:, 0] * n[2], zr[:, 0] * n[1] - zr[:, 1] * n[0]]
        out = torch.empty(rows, self.n_params, dtype=v.dtype)
        rot = out[:, : self.n_rot].view(rows, F, 3)
        for c in range(3):  # residual . (w_kc x z) = w_kc . (z x n)
            rot[:, :, c] = zn[0] * Om[:, 0, c] + zn[1] * Om[:, 1, c] + zn[2] * Om[:, 2, c]
        out[:, self.root_slice] = n_rows
        if self.n_shape:
            b, vec = self._col_joint, self._vec
            Arot = A[:, :, :3]
            E = (Arot @ vec.T).transpose(1, 2)  # (J, C, 3): Arot_j u_c
            Ep = E[torch.as_tensor(self.parents[b]), torch.arange(len(b))]  # (C, 3): Arot_parent(b) u_c
            share = W @ self._on_path  # (V, C): the weights below column c's joint
            Abar = (W @ Arot.reshape(J, 9)).view(3 * V, 3)  # sum_j w_vj Arot_j, row by row
            below = (W @ (self._on_path[..., None] * E).reshape(J, -1)).view(V, -1, 3)  # sum_j w_vj [c on j's path] E_jc
            D = share[..., None] * (Ep[None] + (Abar @ vec.T).view(V, 3, -1).transpose(1, 2)) - below  # (V, C, 3): dv/du_c
            if self.palm:  # columns -> unknowns, and the wrist skin's own stretch
                D = torch.einsum("vcd,pc->vpd", D, self._mix)
                D[:, -1] += (Abar.view(V, 3, 3) @ self._palm_skin[:, :, None])[..., 0]
            Dr = _at_rows(D.reshape(V, -1), corr).view(rows, -1, 3)
            out[:, self.length_slice] = torch.bmm(Dr, n_rows[:, :, None])[..., 0]  # n . dv/ds_b, row by row
        return v, out.mul_(sw[:, None])

    def _jacobian_dqs(self, R0, root0, x) -> tuple[torch.Tensor, torch.Tensor]:
        def dual(y):
            qr, qd = dual_quaternions(self.skinning(R0, root0, y))
            Q = torch.cat([qr, qd], -1)
            return Q, Q

        dQ, Q = torch.func.jacfwd(dual, has_aux=True)(x)  # (J, 8, P), (J, 8)
        ws = dqs_signed_weights(self.weights, Q[None, :, :4])[0]  # (V, J)
        b = ws @ Q  # (V, 8) each vertex's blend
        db = (ws @ dQ.reshape(len(Q), -1)).view(len(b), 8, -1)  # (V, 8, P)
        v, Jb, Jr = dq_apply_jacobian(b[:, :4], b[:, 4:], self.rest_verts(x))  # (V, 3), (V, 3, 8), (V, 3, 3)
        Jv = Jb @ db
        if self.n_shape:  # the rest vertices move with the proportions too
            Jv[:, :, self.length_slice] += Jr @ self._rest_basis
        return v, Jv


# ------------------------------------------------------------------ geometry helpers
def scan_from_mesh(verts, faces) -> tuple[np.ndarray, np.ndarray]:
    """A scan mesh as ``points (N, 3)`` mm and unit ``normals (N, 3)``: its vertices that
    lie on a face, with :func:`vertex_normals`."""
    v = np.asarray(verts, np.float64)
    f = np.asarray(faces, np.int64)
    if len(f) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    n = vertex_normals(v, f)
    return v[used], n[used]


def beyond_wrist(points: np.ndarray, G: np.ndarray, offset: float) -> np.ndarray:
    """``(N,)`` bool: ``points (N, 3)`` beyond the plane through the posed wrist joint
    (``G (J, 4, 4)``'s joint 0) moved ``offset`` mm along its +x axis (toward the forearm)."""
    x = G[0, :3, 0]
    return (points - G[0, :3, 3]) @ x > offset


def _geman_mcclure(r: np.ndarray, sigma: float) -> np.ndarray:
    s2 = sigma * sigma
    return (s2 / (s2 + r * r)) ** 2


@dataclass
class Correspondences:
    """Pairs of one outer iteration, fixed while the Gauss-Newton steps run.

    ``scan_*``: scan points ``points (S, 3)`` against barycentric points ``bary (S, 3)`` of
    the posed triangles ``tri (S, 3)`` (vertex indices), with the triangles' normals
    ``normals (S, 3)`` and weights ``weights (S,)``. ``model_*``: posed vertices ``verts
    (M,)`` (indices) against scan points ``points (M, 3)`` with the scan's normals and
    weights. Weights include ``1 / count`` of their direction (each direction a mean).
    """

    scan_points: torch.Tensor
    scan_tri: torch.Tensor
    scan_bary: torch.Tensor
    scan_normals: torch.Tensor
    scan_weights: torch.Tensor
    model_verts: torch.Tensor
    model_points: torch.Tensor
    model_normals: torch.Tensor
    model_weights: torch.Tensor


def residuals(verts: torch.Tensor, corr: Correspondences) -> torch.Tensor:
    """``(S + M,)`` weighted point-to-plane residuals ``sqrt(w) n . (a - b)`` of posed
    ``verts (V, 3)`` (differentiable in ``verts``), scan -> model then model -> scan."""
    c = (verts[corr.scan_tri] * corr.scan_bary[..., None]).sum(1)
    r_s = ((corr.scan_points - c) * corr.scan_normals).sum(-1) * corr.scan_weights.sqrt()
    r_m = ((verts[corr.model_verts] - corr.model_points) * corr.model_normals).sum(-1) * corr.model_weights.sqrt()
    return torch.cat([r_s, r_m])


def prior_scale(model: ArticulatedModel, settings: RegisterSettings) -> torch.Tensor:
    """``(P,)`` square roots of the prior's weights (rotations then the root)."""
    s = torch.full((model.n_params,), float(np.sqrt(settings.prior_rotation)), dtype=torch.float64)
    s[model.root_slice] = float(np.sqrt(settings.prior_root))
    s[model.length_slice] = float(np.sqrt(settings.prior_length))
    return s


def anatomy_rows(model: ArticulatedModel, R0, x, settings: RegisterSettings, jacobian: bool = True):
    """``(r (A,), J (A, P))``: the anatomy rows (``RegisterSettings.anatomy``) at ``x`` and
    their Jacobian (``joint_terms``' derivative in each joint's right increment, times the
    axis-angle right Jacobian of the joint's unknown); empty when the weight is 0 or the
    free joints are not DeepHandMesh's. ``jacobian=False``: ``J`` is None."""
    from dhmlite.pose.fit import FREE_JOINTS, FitSettings, _joint_weights, joint_terms

    P = len(x)
    if settings.anatomy <= 0 or not np.array_equal(model.free, FREE_JOINTS):
        return torch.zeros(0, dtype=x.dtype), torch.zeros(0, P, dtype=x.dtype)
    w, lo, hi = (torch.as_tensor(a, dtype=x.dtype) for a in _joint_weights(FitSettings()))
    scale = float(np.sqrt(settings.anatomy))
    R = model.rotations(R0, x)[torch.as_tensor(FREE_JOINTS)]
    r, dr = joint_terms(R[None], w, lo, hi)  # (1, 16, 6), (1, 16, 6, 3)
    r = (r[0] * scale).reshape(-1)
    if not jacobian:
        return r, None
    d = x[: model.n_rot].view(-1, 3)
    dr = (dr[0] * scale) @ axis_angle_right_jacobian(d)  # (16, 6, 3)
    J = torch.zeros(len(FREE_JOINTS), 6, P, dtype=x.dtype)
    for k in range(len(FREE_JOINTS)):
        J[k, :, 3 * k: 3 * k + 3] = dr[k]
    return r, J.reshape(-1, P)


def residual_vector(model, R0, root0, x, corr, settings) -> torch.Tensor:
    """The whole least-squares residual of the fixed problem: :func:`residuals`, the
    prior's ``sqrt(lambda) x``, the anatomy rows; ``E(x)`` is its squared norm."""
    return torch.cat([residuals(model.verts(R0, root0, x), corr), prior_scale(model, settings) * x,
                      anatomy_rows(model, R0, x, settings, jacobian=False)[0]])  # fmt: skip


def gauss_newton_step(Jr: torch.Tensor, r: torch.Tensor, x: torch.Tensor, prior: torch.Tensor,
                      damping: float) -> torch.Tensor:
    """The Levenberg-Marquardt step ``dx (P,)`` of ``|r + Jr dx|^2 + |prior (x + dx)|^2``
    with damping ``damping * diag(H)``: ``(H + damping diag H) dx = -g``, ``H = Jr^T Jr +
    diag(prior^2)``, ``g = Jr^T r + prior^2 x``. ``Jr (R, P)``, ``r (R,)``."""
    p2 = prior * prior
    H = Jr.T @ Jr + torch.diag(p2)
    g = Jr.T @ r + p2 * x
    Hd = H + damping * torch.diag(H.diagonal().clamp_min(1e-12))
    return -torch.linalg.solve(Hd, g)


def solve_fixed(model, R0, root0, x, corr, settings, steps: int, damping: float, active=None):
    """``steps`` Levenberg-Marquardt steps on the fixed problem from ``x``; returns ``(x,
    damping, E)``. A step that does not lower ``E`` is refused and the damping raised.
    ``active``: optional indices of the unknowns that may move (the others stay)."""
    prior = prior_scale(model, settings)
    act = torch.arange(model.n_params) if active is None else torch.as_tensor(active)
    rot = act < model.n_rot
    lengths = act >= model.length_slice.start
    E = float(residual_vector(model, R0, root0, x, corr, settings).square().sum())
    for _ in range(steps):
        v, Jres = model.residual_jacobian(R0, root0, x, corr)
        ra, Ja = anatomy_rows(model, R0, x, settings)
        r = torch.cat([residuals(v, corr), ra])
        Jr = torch.cat([Jres, Ja])[:, act]
        for _ in range(8):
            dx_a = gauss_newton_step(Jr, r, x[act], prior[act], damping)
            big = float(dx_a[rot].abs().max()) if bool(rot.any()) else 0.0
            if big > settings.max_step:  # a trust region: the linearisation holds for small turns
                dx_a = dx_a * (settings.max_step / big)
            x_new = x.index_add(0, act, dx_a)
            if bool(lengths.any()):  # the anatomical range: a hard bound on each length's change
                li = act[lengths]
                x_new[li] = x_new[li].clamp(-settings.max_length_change, settings.max_length_change)
            E_new = float(residual_vector(model, R0, root0, x_new, corr, settings).square().sum())
            if E_new <= E:
                x, E, damping = x_new, E_new, max(damping / 3, 1e-9)
                break
            damping *= 10
        else:
            break
    return x, damping, E


def _at_rows(f: torch.Tensor, corr: Correspondences) -> torch.Tensor:
    """``(S + M, C)``: a per-vertex field ``f (V, C)`` at the residuals' points: each scan
    pair's barycentric point on its triangle, then each model pair's vertex."""
    at_scan = torch.bmm(corr.scan_bary[:, None, :], f[corr.scan_tri])[:, 0]
    return torch.cat([at_scan, f[corr.model_verts]])


def _row_normals(corr: Correspondences) -> tuple[torch.Tensor, torch.Tensor]:
    """``(S + M, 3)`` each residual's normal and ``(S + M,)`` its factor, ``sqrt(w)`` signed
    as the residual reads the point it differentiates (scan rows ``n . (p - c)``: minus)."""
    return (torch.cat([corr.scan_normals, corr.model_normals]),
            torch.cat([-corr.scan_weights.sqrt(), corr.model_weights.sqrt()]))  # fmt: skip


def _residual_jacobian(Jv: torch.Tensor, corr: Correspondences) -> torch.Tensor:
    """``(S + M, P)`` Jacobian of :func:`residuals` from the vertices' ``Jv (V, 3, P)``."""
    n_rows, sw = _row_normals(corr)
    Jp = _at_rows(Jv.reshape(len(Jv), -1), corr).view(len(sw), 3, -1)  # the residuals' points
    return (Jp * n_rows[:, :, None]).sum(1) * sw[:, None]


# ------------------------------------------------------------------ correspondences
class _Scan:
    """The scan's points, normals and k-d tree (built once)."""

    def __init__(self, points, normals, settings: RegisterSettings):
        from scipy.spatial import cKDTree

        self.points = np.asarray(points, np.float64)
        self.normals = np.asarray(normals, np.float64)
        self.tree = cKDTree(self.points)
        n = len(self.points)
        if n > settings.max_points:
            rng = np.random.default_rng(settings.seed)
            self.subset = np.sort(rng.choice(n, settings.max_points, replace=False))
        else:
            self.subset = np.arange(n)


def sigma_at(settings: RegisterSettings, iteration: int) -> float:
    """The Geman-McClure scale (mm) of outer iteration ``iteration`` (1-based)."""
    half = max(1, settings.iterations // 2)
    k = min(iteration - 1, half) / half
    return float(settings.sigma_start ** (1 - k) * settings.sigma ** k)


def correspondences(verts: np.ndarray, G: np.ndarray, faces: np.ndarray, scan: _Scan,
                    settings: RegisterSettings, sigma: float | None = None) -> tuple[Correspondences, dict]:
    """The pairs and weights at the posed ``verts (V, 3)`` with transforms ``G (J, 4, 4)``
    (Geman-McClure scale ``sigma``, default ``settings.sigma``), and the fit's measures
    (``fit_mm``, ``inliers``, counts)."""
    sigma = settings.sigma if sigma is None else sigma
    d = torch.float64
    hand_side = ~beyond_wrist(scan.points, G, settings.wrist_offset)
    idx = scan.subset[hand_side[scan.subset]]
    if len(idx) == 0:
        raise RegistrationError("no scan point on the hand's side of the wrist plane (a scan of the forearm "
                                "only, or a pose far from the scan)", "scan")  # fmt: skip
    p, ps_n = scan.points[idx], scan.normals[idx]
    face_n = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    face_n /= np.maximum(np.linalg.norm(face_n, axis=1, keepdims=True), 1e-12)
    tri, bary, _ = closest_on_mesh(p, verts, faces)
    closest = (verts[faces[tri]] * bary[..., None]).sum(1)
    dist_s = np.linalg.norm(p - closest, axis=1)
    n_c = face_n[tri]
    r_s = ((p - closest) * n_c).sum(1)
    keep_s = (dist_s < settings.max_distance) & ((ps_n * n_c).sum(1) > settings.normal_cos)
    w_s = _geman_mcclure(r_s, sigma) * keep_s / max(int(keep_s.sum()), 1)
    # model -> scan: the posed vertices on the hand's side against the scan (hand side)
    v_keep = np.flatnonzero(~beyond_wrist(verts, G, settings.wrist_offset))
    reach = max(settings.max_distance, settings.inlier_mm)  # farther pairs count only as far
    dist_m, nn = nearest_within(scan.tree, verts[v_keep], reach)  # beyond: inf, dropped
    vn = vertex_normals(verts, faces)[v_keep]
    target, t_n = scan.points[nn], scan.normals[nn]
    r_m = ((verts[v_keep] - target) * t_n).sum(1)
    keep_m = (dist_m < settings.max_distance) & ((vn * t_n).sum(1) > settings.normal_cos) & hand_side[nn]
    w_m = _geman_mcclure(r_m, sigma) * keep_m / max(int(keep_m.sum()), 1)
    cap = settings.max_distance
    fit = 0.5 * (np.minimum(dist_s, cap).mean() + np.minimum(dist_m, cap).mean())
    inl = float(np.mean(np.concatenate([dist_s, dist_m]) <= settings.inlier_mm))
    corr = Correspondences(
        torch.as_tensor(p, dtype=d), torch.as_tensor(faces[tri]), torch.as_tensor(bary, dtype=d),
        torch.as_tensor(n_c, dtype=d), torch.as_tensor(w_s, dtype=d),
        torch.as_tensor(v_keep), torch.as_tensor(target, dtype=d), torch.as_tensor(t_n, dtype=d),
        torch.as_tensor(w_m, dtype=d))  # fmt: skip
    return corr, {"fit_mm": float(fit), "inliers": inl, "scan_pairs": int(keep_s.sum()),
                  "model_pairs": int(keep_m.sum())}  # fmt: skip


# ------------------------------------------------------------------ the registration
def _initial_rotations(quaternions, n_joints: int) -> torch.Tensor:
    q = torch.as_tensor(np.asarray(quaternions) if not torch.is_tensor(quaternions) else quaternions)
    check_shape(q, (n_joints, 4), "quaternions")
    check_finite(q, "quaternions")
    return quaternion_to_matrix(q.detach().to(torch.float64))


def register_scan(hand, quaternions, root, points, normals, settings: RegisterSettings | None = None,
                  rest_offsets=None, model: ArticulatedModel | None = None, where: str = "scan") -> Registration:
    """Fit the pose of ``hand`` to a scan (the module docstring).

    Args:
        hand: the rigged template (:class:`dhmlite.rig.HandModel`), mm.
        quaternions: ``(22, 4)`` initial local rotations (w, x, y, z).
        root: ``(3,)`` mm, the initial wrist position.
        points: ``(N, 3)`` mm, the cleaned scan's points (forearm and all).
        normals: ``(N, 3)`` unit outward normals of the scan at ``points``.
        settings: :class:`RegisterSettings`.
        rest_offsets: optional ``(V, 3)`` mm added to the rest vertices.
        model: a prebuilt :class:`ArticulatedModel` of ``hand`` (frames of one template).
        where: the scan's name in errors and logs.

    Returns:
        :class:`Registration`.

    Raises:
        RegistrationError: an empty scan, no point on the hand's side, or a final fit that
            says the scan shows another pose (``max_fit_mm``, ``min_inliers``).
    """
    settings = settings or RegisterSettings()
    model = model or ArticulatedModel(hand, rest_offsets, settings.fixed, settings.lengths, settings.skinning,
                                      settings.palm_width)  # fmt: skip
    points = np.asarray(points.detach().cpu() if torch.is_tensor(points) else points, np.float64)
    normals = np.asarray(normals.detach().cpu() if torch.is_tensor(normals) else normals, np.float64)
    if points.ndim != 2 or len(points) == 0:
        raise RegistrationError(f"the scan is empty (points of shape {points.shape})", where)
    check_shape(points, ("N", 3), "points")
    check_shape(normals, (len(points), 3), "normals")
    check_finite(points, "points")
    check_finite(normals, "normals")
    R0 = _initial_rotations(quaternions, hand.n_joints)
    root0 = torch.as_tensor(np.asarray(root.detach().cpu() if torch.is_tensor(root) else root), dtype=torch.float64)
    check_shape(root0, (3,), "root")
    check_finite(root0, "root")
    scan = _Scan(points, normals, settings)
    x = torch.zeros(model.n_params, dtype=torch.float64)
    damping = settings.damping
    energies: list[float] = []
    status, it = "max_iterations", 0
    try:
        for it in range(1, settings.iterations + 1):
            with torch.no_grad():
                G = model.transforms(R0, root0, x).numpy()
                v = model.verts(R0, root0, x).numpy()
            corr, _ = correspondences(v, G, model.faces, scan, settings, sigma_at(settings, it))
            energies.append(float(residual_vector(model, R0, root0, x, corr, settings).square().sum()))
            rigid = it <= settings.rigid_iterations
            x_new, damping, _ = solve_fixed(model, R0, root0, x, corr, settings, settings.inner, damping,
                                            model.rigid if rigid else None)  # fmt: skip
            step = float((x_new - x).abs().max())
            x = x_new
            if step < settings.tol and not rigid and sigma_at(settings, it) == settings.sigma:
                status = "converged"
                break
        with torch.no_grad():
            G = model.transforms(R0, root0, x)
            v = model.verts(R0, root0, x)
        corr, fit = correspondences(v.numpy(), G.numpy(), model.faces, scan, settings)
    except RegistrationError as e:
        raise RegistrationError(e.detail, where) from None
    energies.append(float(residual_vector(model, R0, root0, x, corr, settings).square().sum()))
    if fit["fit_mm"] > settings.max_fit_mm or fit["inliers"] < settings.min_inliers:
        raise RegistrationError(
            f"the registered template does not fit the scan (mean distance {fit['fit_mm']:.2f} mm, limit "
            f"{settings.max_fit_mm:g}; {100 * fit['inliers']:.0f}% of points within {settings.inlier_mm:g} mm, "
            f"at least {100 * settings.min_inliers:.0f}% needed): another pose, or not this hand", where)
    R = model.rotations(R0, x)
    d = x[: 3 * len(model.free)].view(-1, 3)
    turned = torch.zeros(hand.n_joints, dtype=torch.float64)
    turned[model.free] = torch.rad2deg(torch.linalg.vector_norm(d, dim=-1))
    return Registration(matrix_to_quaternion(R), G[0, :3, 3].clone(), G[:, :3, 3].clone(), v, energies,
                        fit["fit_mm"], fit["inliers"], status, it, turned, float(x[model.root_slice].norm()),
                        model.bone_lengths(x), model.palm_width(x))  # fmt: skip
