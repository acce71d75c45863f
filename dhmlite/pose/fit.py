"""The fitted pose solve (``PoseSolver(method="fit")``): least squares of the
forward-kinematic keypoints against the observed ones, on top of the closed form.

Unknowns, per frame: the root (wrist) position ``t (3,)`` mm and an axis-angle increment
``w_j (3,)`` for each of the 16 joints with a keypoint below them (:data:`FREE_JOINTS`:
the wrist, thumb1..3, and 1..3 of each finger), applied on the right of the closed-form
local rotation: ``R_j = R0_j exp(w_j)`` (:func:`~dhmlite.rig.kinematics.axis_angle_to_matrix`).
``b_r_thumb0`` and the tips keep ``R = I``, as in the closed form. The skeleton is the
template's with the subject's bone lengths (``hand.with_bone_lengths(bone_lengths)``: each
bind bone keeps its direction and takes its length), so the fit moves joints, never
stretches bones.

Objective, ``0.5 |r|^2`` with ``r`` the concatenation of (all dimensionless):

- **keypoints** ``(B, 21, 3)``: ``(FK(t, R)_k - keypoint_k) / keypoint_sigma``, zero rows
  where a keypoint is missing (``valid`` False, or a non-finite row);
- **anatomy** ``(B, 16, 6)``, per joint, weighted per joint class
  (:func:`joint_terms`; flexion ``f = atan2(d_y, -d_x)`` and abduction ``a = asin(d_z)``
  of the child bone ``d = R (-x)``, positive towards the palm / towards +z as in
  :mod:`dhmlite.synth.poses`):

  * *hinge* (PIPs, DIPs, the thumb's IP): ``R e_z - e_z`` over ``hinge_sigma``, how far
    R moves the flexion axis z (zero iff R turns about z only; its third component tells a
    half turn about the bone, which moves no keypoint, from no turn);
  * *twist* (finger MCPs, the thumb's MCP): ``(R[2, 1] - R[1, 2]) / 2`` over
    ``twist_sigma`` (``sin(angle) n_x``: zero iff the rotation's axis is normal to the
    bone, a swing: flexion and abduction without axial twist); the thumb's CMC has 3 DoF
    (its twist follows opposition): the same row with a weak weight (``cmc_twist_sigma``);
  * *limits* on ``f`` and ``a`` (:data:`LIMITS_DEG`, generic anatomical ranges, wider
    than the studio's): ``(relu(x - hi) - relu(lo - x)) / limit_sigma``, zero inside;
- **prior** ``(B, 16, 3)``: ``w_j / prior_sigma``, a weak pull towards the closed form.

Solver: Levenberg-Marquardt steps with a fixed damping (``(H + damping diag(H)) dx = -g``,
``H = J^T J``, ``g = J^T r``), a fixed number of iterations (``iterations``) so the graph
traces; the Jacobian is analytic: a keypoint's derivative with respect to the right
increment of ancestor joint ``j`` about its world axis ``a_ji`` (column i of its posed
global rotation) is ``a_ji x (p_k - p_j)``, carried to ``w_j`` by the exponential map's
right Jacobian (:func:`~dhmlite.rig.kinematics.axis_angle_right_jacobian`'s formula); the
anatomical terms are linear (or atan2/asin) in ``R_j`` and differentiate through
``R_j [e_i]_x``. Each step's normal equations are solved by their block structure
(:func:`fit_pose`).
:func:`fit_residuals` is the same objective as one plain residual vector, the reference
the tests hand to ``scipy.optimize.least_squares``.

**Missing keypoints** (:func:`fill_missing`): the closed form needs all 21, so missing
ones are first filled: by the template's rest keypoints (the subject's bone lengths) moved
rigidly onto the valid ones (weighted Kabsch, the palm's six keypoints weighted 1, the
others far less: :func:`_fill_weights`); then, level by level from base to tip, a missing
middle or distal joint whose child is valid on the circle its two bone lengths allow
between parent and child, on the side its parent bone points to, and a missing joint without
a valid child, or tip, by continuing its digit's last bend (``u3 = 2 (u1 . u2) u2 -
u1``: the parent bone turned by the angle between the two bones before it, in their plane). The fit then leaves them out:
what the other keypoints determine (a missing MCP or wrist rides on the palm, a missing
PIP sits where its known bone lengths and the hinges put it) is fitted; what nothing
observes stays at the closed form of the filled points: a missing tip's DIP (the continued
bend), and a missing thumb MCP's place around the chord from the CMC to the IP (the CMC's
twist, held only by its weak term).

**A pose library** (``PoseSolver(library=...)``: keypoints of poses the hand has taken,
such as the subject's training frames) fills missing keypoints better than the bend rule:
:func:`library_fill` moves every library pose rigidly onto the frame's valid keypoints,
keeps the ``library_k`` that land closest, and fills the missing coordinates by the
conditional mean of their Gaussian given the valid ones (a local linear prediction: how
the missing keypoints moved with the observed ones in the hand's nearby poses). The palm's
rows are filled so too: the palm is rigid, but a missing wrist leaves its tilt about the
knuckles to the thumb's CMC alone, and the hand's poses know more. The fills then enter
the fit as weak observations (``library_weight``), so that what the frame leaves
unobserved follows the hand's own poses. On the full studio (148 test frames, 2 mm
keypoint noise, 3 of 21 keypoints dropped at random per frame, the 1,070 training poses as
the library, the skeleton fitted to the training keypoints) the true hand at the fitted
poses is 2.083 mm from its true meshes, 1.076 times its error with all 21 (1.936); the
rigid rest palm and per-digit averages of the 5 nearest poses gave 2.270 (1.17x).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

from dhmlite.errors import InputError
from dhmlite.rig.hand import (
    DIGITS,
    JOINT_NAMES,
    KEYPOINT_TO_JOINT,
    N_JOINTS,
    N_KEYPOINTS,
    PARENTS,
    ancestors,
    tree_levels,
)
from dhmlite.rig.kinematics import (
    axis_angle_to_matrix,
    forward_kinematics,
    homogeneous,
    kabsch_rotation,
)

__all__ = ["FitSettings", "FREE_JOINTS", "LIMITS_DEG", "fill_missing", "fit_pose", "fit_residuals",
           "joint_terms", "library_fill", "FitModel", "PALM_KEYPOINTS"]  # fmt: skip

_J = {n: i for i, n in enumerate(JOINT_NAMES)}
_FINGERS = ("index", "middle", "ring", "pinky")
#: The 16 joints the fit turns (the wrist, thumb1..3, then 1..3 of each finger), in the
#: order of the unknowns ``w (B, 16, 3)``.
FREE_JOINTS: tuple[int, ...] = (_J["b_r_wrist"], *DIGITS["thumb"][1:4],
                                *(j for f in _FINGERS for j in DIGITS[f][:3]))  # fmt: skip
#: The keypoints of the palm's six joints (the wrist, the thumb's CMC, the four MCPs): the
#: rigid part of the hand.
PALM_KEYPOINTS: tuple[int, ...] = tuple(
    KEYPOINT_TO_JOINT.index(_J[n]) for n in ("b_r_wrist", "b_r_thumb1", "b_r_index1", "b_r_middle1", "b_r_ring1",
                                             "b_r_pinky1"))  # fmt: skip
_PALM = PALM_KEYPOINTS

#: Soft joint limits, degrees ``(lo, hi)`` of flexion (towards the palm positive) and
#: abduction, per joint class; ``None``: no limit. Generic anatomical ranges, wider than
#: the studio's (:data:`dhmlite.synth.poses.LIMITS`) so that they only catch what noise
#: pushes out of a hand's range.
LIMITS_DEG = {
    "mcp": ((-30.0, 100.0), (-30.0, 30.0)),
    "pip": ((-15.0, 120.0), None),
    "dip": ((-20.0, 95.0), None),
    "thumb_cmc": ((-40.0, 75.0), (-45.0, 50.0)),
    "thumb_mcp": ((-20.0, 80.0), (-25.0, 25.0)),
    "thumb_ip": ((-25.0, 95.0), None),
}
_CLASS = {_J["b_r_thumb1"]: "thumb_cmc", _J["b_r_thumb2"]: "thumb_mcp", _J["b_r_thumb3"]: "thumb_ip"}
for _f in _FINGERS:
    _CLASS.update({DIGITS[_f][0]: "mcp", DIGITS[_f][1]: "pip", DIGITS[_f][2]: "dip"})
_HINGE = ("pip", "dip", "thumb_ip")
_SWING = ("mcp", "thumb_mcp")


@dataclass(frozen=True)
class FitSettings:
    """Settings of the fitted solve (module text); defaults in brackets.

    Attributes:
        iterations: Levenberg-Marquardt steps, a fixed count [3: on the full studio's 39
            validation frames 3 steps are as close to the true meshes as 5 or 8, within
            0.002 mm, and 2 are 0.014 mm farther; ``bench/pose.py --split val``].
        keypoint_sigma: mm, the keypoints' expected noise per axis [2.0].
        hinge_sigma: sine of the tilt of a hinge's flexion axis counted as one sigma [0.02].
        twist_sigma: ``sin(angle) n_x`` of an MCP's axial twist counted as one sigma [0.05].
        cmc_twist_sigma: the same for the thumb's CMC, whose twist follows opposition: a
            weak pull [0.3].
        limit_sigma: radians beyond a joint limit counted as one sigma [0.02].
        prior_sigma: radians of departure from the closed form counted as one sigma [1.0].
        damping: the Levenberg-Marquardt factor on ``diag(H)`` [1e-3].
        library_k: with a pose library (``PoseSolver(library=...)``), the number of nearest
            library poses whose local Gaussian fills the missing keypoints [150].
        library_ridge: mm^2 added to the variance of each valid coordinate in that
            Gaussian (the frame's own noise; it keeps the solve well posed) [12.0].
        library_weight: the weight of a library-filled keypoint in the fit, relative to an
            observed one (its sigma is ``keypoint_sigma / library_weight``) [0.8].

    The library's three were chosen on the full studio's 39 validation frames with 3 of 21
    keypoints dropped (``bench/pose.py --split val``, 5 draws): the true hand at the solved
    poses 1.928 mm, 1.049 times its 1.837 with all 21, against 2.042 (1.112x) for 0.2.4's
    per-digit averages of 5 neighbours (docs/results.md, dhmlite 0.2.5).
    """

    iterations: int = 3
    keypoint_sigma: float = 2.0
    hinge_sigma: float = 0.02
    twist_sigma: float = 0.05
    cmc_twist_sigma: float = 0.3
    limit_sigma: float = 0.02
    prior_sigma: float = 1.0
    damping: float = 1e-3
    library_k: int = 150
    library_ridge: float = 12.0
    library_weight: float = 0.8

    def __post_init__(self):
        if not (isinstance(self.iterations, int) and 0 <= self.iterations <= 100):
            raise InputError(f"expected an integer in [0, 100], got {self.iterations!r}", "fit.iterations")
        if not (isinstance(self.library_k, int) and self.library_k >= 1):
            raise InputError(f"expected a positive integer, got {self.library_k!r}", "fit.library_k")
        for f in fields(self)[1:]:
            v = getattr(self, f.name)
            may_be_zero = f.name == "damping"
            if not (isinstance(v, (int, float)) and np.isfinite(v) and (v > 0 or (may_be_zero and v >= 0))):
                raise InputError(f"expected a positive number, got {v!r}", f"fit.{f.name}")


def _joint_weights(s: FitSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``weights (16, 6)``: the anatomy rows' weights per free joint (hinge x, y, z, twist,
    flexion limit, abduction limit); ``lo, hi (16, 2)`` radians, the limits of
    flexion and abduction (+-inf where none)."""
    w = np.zeros((len(FREE_JOINTS), 6))
    lo = np.full((len(FREE_JOINTS), 2), -np.inf)
    hi = np.full((len(FREE_JOINTS), 2), np.inf)
    for i, j in enumerate(FREE_JOINTS):
        cls = _CLASS.get(j)
        if cls is None:  # the wrist: global, free
            continue
        if cls in _HINGE:
            w[i, :3] = 1.0 / s.hinge_sigma
        if cls in _SWING:
            w[i, 3] = 1.0 / s.twist_sigma
        if cls == "thumb_cmc":
            w[i, 3] = 1.0 / s.cmc_twist_sigma
        for k, lim in enumerate(LIMITS_DEG[cls]):
            if lim is not None:
                w[i, 4 + k] = 1.0 / s.limit_sigma
                lo[i, k], hi[i, k] = np.deg2rad(lim[0]), np.deg2rad(lim[1])
    return w, lo, hi


_E = torch.tensor([[[0, 0, 0], [0, 0, -1], [0, 1, 0]], [[0, 0, 1], [0, 0, 0], [-1, 0, 0]],
                   [[0, -1, 0], [1, 0, 0], [0, 0, 0]]], dtype=torch.float64)  # [e_i]_x, i = x, y, z  # fmt: skip


def joint_terms(R: torch.Tensor, weights: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
                E: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """The anatomy rows of the free joints and their derivatives (module text).

    Args:
        R: ``(B, 16, 3, 3)`` local rotations of :data:`FREE_JOINTS`.
        weights: ``(16, 6)`` per-row weights (hinge x, y, z, twist, flexion limit,
            abduction limit); lo, hi: ``(16, 2)`` radians, flexion and abduction limits.
        E: optional ``(3, 3, 3)`` the cross-product matrices of the unit axes (dtype of R).

    Returns:
        ``r (B, 16, 6)`` and ``dr (B, 16, 6, 3)``, the derivative with respect to the right
        increment ``d`` of each joint (``R exp(d)``, d at 0).
    """
    if E is None:
        E = _E.to(R)
    RE = R.unsqueeze(2) @ E  # (B, 16, 3 axes, 3, 3): dR/dd_i = R [e_i]_x
    hinge, d_hinge = R[..., :, 2] - E[0, :, 1], RE[..., :, 2]  # R e_z - e_z (E[0] e_y = e_x x e_y = e_z)
    twist = 0.5 * (R[..., 2, 1] - R[..., 1, 2])
    d_twist = 0.5 * (RE[..., 2, 1] - RE[..., 1, 2])  # (B, 16, 3i)
    d, dd = -R[..., :, 0], -RE[..., :, 0]  # child bone (B, 16, 3), (B, 16, 3i, 3)
    dx, dy, dz = d[..., 0:1], d[..., 1:2], d[..., 2:3]
    flex = torch.atan2(dy, -dx)[..., 0]
    d_flex = (dy * dd[..., 0] - dx * dd[..., 1]) / (dx * dx + dy * dy).clamp_min(1e-12)
    dzc = dz.clamp(-0.999, 0.999)
    abd = torch.asin(dzc)[..., 0]
    d_abd = dd[..., 2] * torch.rsqrt(1 - dzc * dzc)
    ang = torch.stack([flex, abd], -1)  # (B, 16, 2)
    over, under = ang - hi, lo - ang
    lim = over.clamp_min(0) - under.clamp_min(0)
    active = ((over > 0) | (under > 0)).to(R.dtype)
    d_ang = torch.stack([d_flex, d_abd], -1) * active.unsqueeze(2)  # (B, 16, 3i, 2)
    r = torch.cat([hinge, twist[..., None], lim], -1) * weights
    dr = torch.cat([d_hinge, d_twist[..., None], d_ang], -1) * weights.unsqueeze(1)  # (B, 16, 3i, 6)
    return r, dr.transpose(-1, -2)


class FitModel:
    """The skeleton and constants of the fit for one template (built by
    :class:`~dhmlite.pose.solver.PoseSolver`, which holds the tensors as buffers).

    ``tensors(dtype)`` -> dict of: ``bone_dirs (22, 3)`` unit bind bone directions in the
    parent's frame (root: 0), ``bind_rot_local (22, 3, 3)``, ``world_dirs (22, 3)`` unit
    bind bone directions in the world, ``bind_root (3,)``, ``ancestors (22, 22)`` (bone k on
    the path root -> j), ``weights (16, 6)``, ``lo, hi (16, 2)``.
    """

    def __init__(self, hand, settings: FitSettings):
        bind = np.asarray(hand.bind, dtype=np.float64)
        local = np.asarray(hand.local_bind(), dtype=np.float64)
        par = np.asarray(PARENTS)
        t = local[:, :3, 3].copy()
        t[0] = 0
        self.bind_local_t = t
        n = np.linalg.norm(t, axis=1, keepdims=True)
        self.bone_dirs = np.where(n > 1e-12, t / np.maximum(n, 1e-12), 0.0)
        self.bind_rot_local = local[:, :3, :3]
        pos = bind[:, :3, 3]
        wd = np.zeros((N_JOINTS, 3))
        wd[1:] = pos[1:] - pos[par[1:]]
        self.world_dirs = wd / np.maximum(np.linalg.norm(wd, axis=1, keepdims=True), 1e-12)
        self.bind_root = pos[0]
        self.ancestors = ancestors(par)
        self.weights, self.lo, self.hi = _joint_weights(settings)
        self.levels = tree_levels(par)

    def arrays(self) -> dict:
        return {"fit_bone_dirs": self.bone_dirs, "fit_bind_rot_local": self.bind_rot_local,
                "fit_world_dirs": self.world_dirs, "fit_ancestors": self.ancestors,
                "fit_weights": self.weights, "fit_lo": self.lo, "fit_hi": self.hi, "fit_bind_root": self.bind_root,
                "fit_lengths": np.concatenate([[0.0], np.linalg.norm(self.bind_local_t[1:], axis=1)]),
                "fit_fill_weight": _fill_weights()}  # fmt: skip


def _fill_weights() -> np.ndarray:
    """``(21,)`` weights of the keypoints in the rigid fill: 1 for the palm's six, 1e-4 for
    the digits' (a digit's pose moves them by tens of mm from the rest pose: they only
    settle a palm whose valid keypoints are too few or near collinear)."""
    w = np.full(N_KEYPOINTS, 1e-4)
    w[list(_PALM)] = 1.0
    return w


def _bind_local(buf: dict, lengths: torch.Tensor) -> torch.Tensor:
    """``(22, 4, 4)`` bind transforms relative to the parents, bones of ``lengths (22,)``."""
    top = torch.cat([buf["fit_bind_rot_local"], (buf["fit_bone_dirs"] * lengths[:, None])[..., None]], -1)
    bottom = torch.zeros_like(top[:, :1])
    bottom[..., 3] = 1
    return torch.cat([top, bottom], 1)


def _full_rotations(Rf: torch.Tensor) -> torch.Tensor:
    """``(B, 16, 3, 3)`` rotations of the free joints -> ``(B, 22, 3, 3)`` (I elsewhere)."""
    B = Rf.shape[0]
    eye = torch.eye(3, dtype=Rf.dtype, device=Rf.device).expand(B, N_JOINTS - len(FREE_JOINTS), 3, 3)
    return torch.cat([Rf, eye], 1)[:, _PERM.to(Rf.device)]


_OTHERS = [j for j in range(N_JOINTS) if j not in FREE_JOINTS]
_PERM = torch.as_tensor(np.argsort([*FREE_JOINTS, *_OTHERS]))
_FREE_T = torch.as_tensor(FREE_JOINTS)
_KP_T = torch.as_tensor(KEYPOINT_TO_JOINT)
_LEVELS = [torch.as_tensor(lv) for lv in tree_levels(np.asarray(PARENTS))]


def _forward(buf: dict, R0f: torch.Tensor, t: torch.Tensor, w: torch.Tensor, bind_local: torch.Tensor):
    """FK of ``R0f exp(w)`` with root ``t``: ``Rf (B, 16, 3, 3)`` local, ``G (B, 22, 4, 4)``."""
    Rf = R0f @ axis_angle_to_matrix(w)
    G = forward_kinematics(_full_rotations(Rf), bind_local, PARENTS, t, bind_local=bind_local, levels=_LEVELS)
    return Rf, G


def fit_residuals(buf: dict, R0f: torch.Tensor, x: torch.Tensor, keypoints: torch.Tensor, valid: torch.Tensor,
                  lengths: torch.Tensor, settings: FitSettings) -> torch.Tensor:  # fmt: skip
    """The objective of the fit as one residual vector (the reference for tests).

    Args:
        buf: the solver's fit buffers (``{name: tensor}``, :meth:`FitModel.arrays`).
        R0f: ``(B, 16, 3, 3)`` the closed-form local rotations of :data:`FREE_JOINTS`.
        x: ``(B, 51)`` unknowns: root ``t`` (mm), then ``w (16, 3)`` radians.
        keypoints: ``(B, 21, 3)`` mm (any finite values where not valid); valid ``(B, 21)``.
        lengths: ``(22,)`` mm bone lengths.

    Returns:
        ``(B, 63 + 96 + 48)`` residuals: keypoints, anatomy, prior.
    """
    B = x.shape[0]
    t, w = x[:, :3], x[:, 3:].reshape(B, len(FREE_JOINTS), 3)
    Rf, G = _forward(buf, R0f, t, w, _bind_local(buf, lengths))
    vk = valid.to(x.dtype)[..., None]
    r_kp = (G[:, _KP_T.to(x.device), :3, 3] - keypoints) * vk / settings.keypoint_sigma
    r_j, _ = joint_terms(Rf, buf["fit_weights"], buf["fit_lo"], buf["fit_hi"])
    return torch.cat([r_kp.reshape(B, -1), r_j.reshape(B, -1), w.reshape(B, -1) / settings.prior_sigma], 1)


def _level_order() -> dict:
    """The fit's skeleton in tree-level order (the wrist; the five digits' first joints;
    ...; the thumb's tip), every level's parents in the level before, and its block
    structure (module text, "Solver"). Keys: ``order (22,)`` the joints in level order;
    ``perm (22,)`` the level-order rows of ``[free joints, other joints]``; ``spans``, per
    level after the root, ``(start, size, parents)`` with ``parents`` None where each
    joint's parent has its place in the level before (or that level is one joint), else
    the start of the run of the level before that holds them; ``unlevel (22,)`` the
    inverse of ``order``; ``parent (21,)`` the parents
    of the joints after the root and ``paths (22, 21)`` which of them lie on each joint's
    path from the root (all in level order); per digit (thumb, index, middle, ring,
    pinky), ``chain5 (5 * 5,)`` the root and the digit's four keypointed joints (base to
    tip), ``anc (5 * 4,)`` the root and the digit's three free joints (the chain's first
    three; level order), ``anc_free`` the same as places in :data:`FREE_JOINTS`, and
    ``chain_kp (5 * 4,)`` the keypoints of the four. A digit's keypoints move with the root
    (``t`` and the wrist's increment) and with its own three free joints only."""
    levels = [lv.tolist() for lv in tree_levels(np.asarray(PARENTS))]
    order = [j for lv in levels for j in lv]
    at = {j: i for i, j in enumerate(order)}
    spans, start = [], 1
    for prev, lv in zip(levels, levels[1:], strict=False):
        par = [prev.index(PARENTS[j]) for j in lv]
        if len(prev) == 1 or par == list(range(len(lv))):
            parents = None
        elif par == list(range(par[0], par[0] + len(lv))):
            parents = par[0]
        else:  # pragma: no cover - DeepHandMesh's skeleton has none
            raise ValueError("the fit's FK needs each level's parents as a run of the level before")
        spans.append((start, len(lv), parents))
        start += len(lv)
    names = ("thumb", *_FINGERS)
    chain = [j for d in names for j in DIGITS[d][-4:]]
    free = [FREE_JOINTS.index(j) for d in names for j in DIGITS[d][-4:-1]]
    assert free == list(range(1, len(FREE_JOINTS))), free  # the wrist, then digit by digit, base to tip
    rows = [*FREE_JOINTS, *_OTHERS]
    paths = ancestors(PARENTS)[np.ix_(order, order[1:])]  # paths[j, k - 1]: bone k (not the root's) on j's path
    root5 = [[order[0], *chain[4 * d:4 * d + 4]] for d in range(len(names))]
    return {"order": np.array(order), "unlevel": np.argsort(order), "perm": np.array([rows.index(j) for j in order]), "spans": spans,
            "parent": np.array([at[PARENTS[j]] for j in order[1:]]), "paths": paths,
            "chain5": np.array([at[j] for r in root5 for j in r]),
            "anc": np.array([at[j] for r in root5 for j in r[:4]]),
            "anc_free": np.array([FREE_JOINTS.index(j) for r in root5 for j in r[:4]]),
            "chain_kp": np.array([KEYPOINT_TO_JOINT.index(j) for j in chain])}  # fmt: skip


_OTHERS_T = torch.as_tensor(_OTHERS)
_TREE = _level_order()
_N_DIGITS = len(_TREE["chain_kp"]) // 4
_WRIST_KP = KEYPOINT_TO_JOINT.index(_J["b_r_wrist"])
#: ``(4 keypoints, 4 unknowns)``: whether a digit's keypoint (base to tip) moves with the
#: wrist's rotation (column 0, always) and with each of the digit's free joints above it.
_CHAIN_MASK = np.concatenate([np.ones((4, 1)), np.tri(4, 3, -1)], 1)


def _joint_maps() -> np.ndarray:
    """``(9, 28)``: the linear parts of :func:`joint_terms` as maps of a rotation's nine
    entries (row-major): columns 0-6 ``R e_z`` (the hinge, 3), ``(R[2, 1] - R[1, 2]) / 2``
    (the twist) and ``-R e_x`` (the child bone, 3); then, for each axis ``i``, the same of
    ``R [e_i]_x``: their derivatives with respect to the right increment about ``e_i``."""
    E = _E.numpy()
    q = np.zeros((7, 3, 3))
    q[0:3, [0, 1, 2], 2] = np.eye(3)
    q[3, 2, 1], q[3, 1, 2] = 0.5, -0.5
    q[4:7, [0, 1, 2], 0] = -np.eye(3)
    # sum_rc a_rc (R E)_rc = sum_rk (a E^T)_rk R_rk
    return np.concatenate([q.reshape(7, 9)] + [(q @ E[i].T).reshape(7, 9) for i in range(3)], 0).T


_JOINT_MAPS = torch.as_tensor(_joint_maps())
_HINGE_ZERO = torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])  # e_z of "R e_z - e_z"
#: ``[e_i]_x`` flattened: ``v @ _CROSS`` is the cross-product matrix of ``v``, row-major.
_CROSS = _E.reshape(3, 9)


def _joint_terms_fast(R: torch.Tensor, maps: torch.Tensor, weights: torch.Tensor, weights_t: torch.Tensor,
                      lo: torch.Tensor, hi: torch.Tensor, zero: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """:func:`joint_terms` (``r (B, 16, 6)``, ``dr (B, 16, 6, 3)``), its linear parts as one
    product with :func:`_joint_maps` (``maps``); ``weights_t`` is ``weights[:, :, None]``,
    ``zero`` :data:`_HINGE_ZERO` (dtype and device of R)."""
    X = R.flatten(-2) @ maps  # (B, 16, 28)
    v, dv = X[..., :7], X[..., 7:].unflatten(-1, (3, 7))  # (B, 16, 7), (B, 16, 3i, 7)
    dx, dy, dz = v[..., 4], v[..., 5], v[..., 6]
    ddx, ddy, ddz = dv[..., 4], dv[..., 5], dv[..., 6]  # (B, 16, 3i)
    dzc = dz.clamp(-0.999, 0.999)
    ang = torch.stack([torch.atan2(dy, -dx), torch.asin(dzc)], -1)  # flexion, abduction (B, 16, 2)
    d_flex = (dy.unsqueeze(-1) * ddx - dx.unsqueeze(-1) * ddy) / (dx * dx + dy * dy).clamp_min(1e-12).unsqueeze(-1)
    d_ang = torch.stack([d_flex, ddz * torch.rsqrt(1 - dzc * dzc).unsqueeze(-1)], -2)  # (B, 16, 2, 3i)
    over, under = ang - hi, lo - ang
    active = ((over > 0) | (under > 0)).to(R.dtype)
    r = (torch.cat([v[..., :4], over.clamp_min(0) - under.clamp_min(0)], -1) - zero) * weights
    dr = torch.cat([dv[..., :4].transpose(-1, -2), d_ang * active.unsqueeze(-1)], -2) * weights_t
    return r, dr


def _exp_and_right_jacobian(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`~dhmlite.rig.kinematics.axis_angle_to_matrix` and
    :func:`~dhmlite.rig.kinematics.axis_angle_right_jacobian` of ``v (..., 3)`` at once
    (the same formulas, their common factors computed once)."""
    t2 = (v * v).sum(-1, keepdim=True).unsqueeze(-1)
    t = t2.sqrt()
    a = torch.sinc(t / torch.pi)  # sin(t) / t
    b = 0.5 * torch.sinc(t / (2 * torch.pi)) ** 2  # (1 - cos t) / t^2 = 2 sin^2(t / 2) / t^2
    t2s = t2.clamp_min(1e-8)  # read only where t2 >= 1e-8: below, the series
    c = torch.where(t2 < 1e-8, 1.0 / 6 - t2 / 120, (t2s.sqrt() - a * t) / (t2s * t2s.sqrt()))  # (t - sin t) / t^3
    K = (v @ _CROSS.to(v)).unflatten(-1, (3, 3))
    K2 = K @ K
    eye = torch.eye(3, dtype=v.dtype, device=v.device)
    return eye + a * K + b * K2, eye - b * K + c * K2


def _cholesky_solve(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``A^-1 b`` for symmetric positive definite ``A (..., n, n)``: Cholesky, then two
    triangular solves (at batch 1, a third cheaper than ``torch.cholesky_solve``)."""
    L = torch.linalg.cholesky_ex(A)[0]
    return torch.linalg.solve_triangular(L.mT, torch.linalg.solve_triangular(L, b, upper=False), upper=True)


class _Kinematics:
    """FK of the fit's skeleton (the bind's local rotations, bones of the subject's
    lengths) in :data:`_TREE`'s level order: ``(Rf (B, 16, 3, 3), t (B, 3))`` -> global
    rotations ``(B, 22, 3, 3)``, level by level, and positions ``(B, 22, 3)``, the root
    plus the sum of the bones on each joint's path (one product with ``paths``), with the
    local rotations ``Rf`` at the free joints and I elsewhere."""

    def __init__(self, buf: dict, lengths: torch.Tensor):
        dev = lengths.device
        rot = buf["fit_bind_rot_local"]
        self.rot_free, self.rot_others = rot[_FREE_T.to(dev)], rot[_OTHERS_T.to(dev)]
        self.perm = torch.as_tensor(_TREE["perm"], device=dev)
        order = torch.as_tensor(_TREE["order"][1:], device=dev)
        self.bones = (buf["fit_bone_dirs"] * lengths[:, None])[order, :, None]  # (21, 3, 1)
        self.parent = torch.as_tensor(_TREE["parent"], device=dev)
        self.paths = torch.as_tensor(_TREE["paths"], dtype=lengths.dtype, device=dev)

    def __call__(self, Rf: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B = Rf.shape[0]
        local = torch.cat([self.rot_free @ Rf, self.rot_others.expand(B, -1, 3, 3)], 1).index_select(1, self.perm)
        rots = [local.narrow(1, 0, 1)]
        for start, n, parents in _TREE["spans"]:
            rots.append((rots[-1] if parents is None else rots[-1].narrow(1, parents, n)) @ local.narrow(1, start, n))
        rot = torch.cat(rots, 1)
        bones = (rot.index_select(1, self.parent) @ self.bones).squeeze(-1)  # (B, 21, 3) in the world
        return rot, t.unsqueeze(1) + self.paths @ bones


def fit_pose(buf: dict, R0: torch.Tensor, root0: torch.Tensor, keypoints: torch.Tensor, valid: torch.Tensor,
             lengths: torch.Tensor, settings: FitSettings, iterations: int | None = None):  # fmt: skip
    """Levenberg-Marquardt from the closed form (module text).

    Each step solves the damped normal equations of all 51 unknowns exactly, by their block
    structure: a digit's keypoints and anatomical terms involve the root's six unknowns
    (``t`` and the wrist's increment) and the digit's own nine only, so the system is an
    arrow of five ``9 x 9`` digit blocks and a ``6 x 6`` root block, solved by Cholesky and
    the root's Schur complement instead of one dense ``51 x 51`` solve (the dense step is
    the reference in the tests). FK runs by tree level and the joint terms' linear parts
    are one product (:func:`_joint_terms_fast`): at batch 1 the cost is the number of small
    ops, traced (:meth:`dhmlite.runtime.fast.FastDecoder.solve_graph`) or eager.

    Args:
        buf: the solver's fit buffers; R0: ``(B, 22, 3, 3)`` closed-form local rotations;
        root0: ``(B, 3)`` mm its root; keypoints ``(B, 21, 3)`` mm (finite; missing rows
        any value); valid ``(B, 21)`` bool, or a float weight per keypoint (1 observed, 0
        left out, between: a keypoint trusted less, such as a library fill); lengths
        ``(22,)`` mm.
        iterations: overrides ``settings.iterations``.

    Returns:
        ``R (B, 22, 3, 3)`` local rotations, ``G (B, 22, 4, 4)`` their posed global
        transforms (joints ``G[..., :3, 3]``, root included).
    """
    B, dt, dev = keypoints.shape[0], keypoints.dtype, keypoints.device
    F, D = len(FREE_JOINTS), _N_DIGITS
    s = settings
    fk = _Kinematics(buf, lengths)
    chain5, anc, anc_free, chain_kp = (torch.as_tensor(_TREE[k], device=dev)
                                       for k in ("chain5", "anc", "anc_free", "chain_kp"))  # fmt: skip
    R0f = R0[:, _FREE_T.to(dev)]
    t, w = root0, torch.zeros(B, F, 3, dtype=dt, device=dev)
    vk = valid.to(dt) / s.keypoint_sigma  # (B, 21) each keypoint's weight on its residual
    kp_chain, v_chain = keypoints[:, chain_kp].view(B, D, 4, 3), vk[:, chain_kp].view(B, D, 4, 1)
    kp_wrist, v_wrist2 = keypoints[:, _WRIST_KP], vk[:, _WRIST_KP, None] ** 2
    eye3 = torch.eye(3, dtype=dt, device=dev)
    # constant over the steps: the digits' keypoint Jacobian with respect to t, the mask of
    # the unknowns that move each keypoint (times its weight), the wrist keypoint's block
    J_t = (v_chain.unsqueeze(-1) * eye3).reshape(B, D, 12, 3)
    mask = (torch.as_tensor(_CHAIN_MASK, dtype=dt, device=dev) * v_chain)[..., None, None]  # (B, D, 4k, 4a, 1, 1)
    H_t = torch.nn.functional.pad(v_wrist2.unsqueeze(-1) * eye3, (0, 3, 0, 3))  # (B, 6, 6)
    maps, zero = _JOINT_MAPS.to(dt).to(dev), _HINGE_ZERO.to(dt).to(dev)
    weights, lo, hi = buf["fit_weights"], buf["fit_lo"], buf["fit_hi"]
    weights_t = weights.unsqueeze(-1)
    prior = 1.0 / s.prior_sigma**2
    prior_eye, block_eye = prior * eye3, eye3[:, :, None, None]
    scale = 1.0 + s.damping
    Rf, Jr = R0f, None  # at w = 0 the right Jacobian is I
    rot, pos = fk(Rf, t)
    for _ in range(s.iterations if iterations is None else iterations):
        # keypoints: residuals and, per digit, the Jacobian of its 4 keypoints with respect
        # to [t, the wrist's increment, its 3 joints' increments] (B, D, 12, 15)
        p5 = pos.index_select(1, chain5).view(B, D, 5, 3)  # the root, then the digit's keypointed joints
        p_chain, p_anc = p5.narrow(2, 1, 4), p5.narrow(2, 0, 4)
        r_chain = ((p_chain - kp_chain) * v_chain).view(B, D, 12, 1)
        # column j of M: the world axis that w_aj turns about; of dp_k / dw_a: m_aj x (p_k - p_a)
        M = rot.index_select(1, anc)
        M = (M if Jr is None else M @ Jr.index_select(1, anc_free)).view(B, D, 4, 3, 3)
        d = (p_chain.unsqueeze(3) - p_anc.unsqueeze(2)).unsqueeze(-2)  # (B, D, 4k, 4a, 1, 3)
        Jw = torch.linalg.cross(M.transpose(-1, -2).unsqueeze(2), d, dim=-1) * mask
        J = torch.cat([J_t, Jw.permute(0, 1, 2, 5, 3, 4).reshape(B, D, 12, 12)], -1)
        Jt = J.transpose(-1, -2)
        H_dig, g_dig = Jt @ J, Jt @ r_chain  # (B, D, 15, 15), (B, D, 15, 1)
        # anatomy and prior, per joint (B, 16, 3, 3)
        r_j, dr_j = _joint_terms_fast(Rf, maps, weights, weights_t, lo, hi, zero)
        Jj = dr_j if Jr is None else dr_j @ Jr
        Jjt = Jj.transpose(-1, -2)
        H_j = Jjt @ Jj + prior_eye
        g_j = (Jjt @ r_j.unsqueeze(-1)).squeeze(-1) + prior * w
        # the arrow: root block (B, 6, 6), root-digit blocks (B, D, 6, 9), digit blocks (B, D, 9, 9)
        H_r, H_d = H_dig.narrow(-2, 0, 6), H_dig.narrow(-2, 6, 9)
        H_rr = H_r.narrow(-1, 0, 6).sum(1) + H_t + torch.nn.functional.pad(H_j.select(1, 0), (3, 0, 3, 0))
        g_r = g_dig.narrow(-2, 0, 6).sum(1) + torch.cat([(t - kp_wrist) * v_wrist2, g_j.select(1, 0)], -1).unsqueeze(-1)
        H_rd = H_r.narrow(-1, 6, 9)
        H_jd = (H_j.narrow(1, 1, F - 1).view(B, D, 3, 1, 3, 3) * block_eye).transpose(3, 4)  # block diagonal
        H_dd = H_d.narrow(-1, 6, 9) + H_jd.reshape(B, D, 9, 9)
        g_d = g_dig.narrow(-2, 6, 9) + g_j.narrow(1, 1, F - 1).reshape(B, D, 9, 1)
        H_rr.diagonal(dim1=-2, dim2=-1).mul_(scale)  # LM damping: diag(H) (1 + damping)
        H_dd.diagonal(dim1=-2, dim2=-1).mul_(scale)
        Y = _cholesky_solve(H_dd, torch.cat([H_rd.transpose(-1, -2), g_d], -1))
        Y_r, Y_g = Y.narrow(-1, 0, 6), Y.narrow(-1, 6, 1)  # (B, D, 9, 6), (B, D, 9, 1)
        S = H_rr - (H_rd @ Y_r).sum(1)  # the root's Schur complement
        x_r = _cholesky_solve(S, g_r - (H_rd @ Y_g).sum(1))  # (B, 6, 1)
        x_d = Y_g - Y_r @ x_r.unsqueeze(1)  # (B, D, 9, 1)
        t = t - x_r.narrow(1, 0, 3).squeeze(-1)
        w = w - torch.cat([x_r.narrow(1, 3, 3).view(B, 1, 3), x_d.view(B, F - 1, 3)], 1)
        Ew, Jr = _exp_and_right_jacobian(w)
        Rf = R0f @ Ew
        rot, pos = fk(Rf, t)
    unlevel = torch.as_tensor(_TREE["unlevel"], device=dev)
    return _full_rotations(Rf), homogeneous(rot.index_select(1, unlevel), pos.index_select(1, unlevel))


def _kabsch_weighted(src: torch.Tensor, dst: torch.Tensor, weight: torch.Tensor):
    """Rigid ``(Q (B, 3, 3), t (B, 3))`` minimising ``sum_i w_i |Q src_i + t - dst_i|^2``;
    ``src (21, 3)``, ``dst (B, 21, 3)``, ``weight (B, 21)`` >= 0."""
    wn = weight / weight.sum(1, keepdim=True)
    cs = (wn[..., None] * src).sum(1, keepdim=True)  # (B, 1, 3)
    cd = (wn[..., None] * dst).sum(1, keepdim=True)
    H = ((src - cs) * wn[..., None]).transpose(1, 2) @ (dst - cd)  # sum w b x^T
    Q = kabsch_rotation(H)
    return Q, (cd - cs @ Q.transpose(1, 2))[:, 0]


def library_fill(keypoints: torch.Tensor, valid: torch.Tensor, library: torch.Tensor, k: int = 150,
                 ridge: float = 12.0, chunk: int = 64) -> torch.Tensor:  # fmt: skip
    """``(B, 21, 3)`` keypoints with the rows where ``valid (B, 21)`` is False filled from a
    pose library ``(N, 21, 3)`` (keypoints of poses the same hand has taken, such as its
    training frames) by a local Gaussian: every library pose is moved rigidly onto the
    frame's valid keypoints (Kabsch); the ``k`` that land closest (squared distance summed
    over the valid keypoints) give a mean ``mu`` and a covariance ``C`` of the 63
    coordinates; the missing coordinates ``m`` are the Gaussian's conditional mean given the
    valid ones ``o``, ``mu_m + C_mo (C_oo + ridge I)^-1 (x_o - mu_o)``. ``ridge`` (mm^2)
    stands for the frame's own keypoint noise and keeps the solve well posed when ``k`` is
    small. A non-parametric pose prior that is linear near the frame: where its keypoints
    leave a joint unobserved (a missing tip's DIP, a missing wrist's place below the
    knuckles), it follows how that joint moves with the observed ones in the hand's own
    nearby poses. ``k = 1`` copies the nearest pose. Valid rows are kept as they are;
    ``chunk`` frames at a time bound the ``(chunk, N, 21, 3)`` buffer."""
    out = []
    lib = library.to(keypoints)
    n = min(k, lib.shape[0])
    for s in range(0, keypoints.shape[0], chunk):
        kp, v = keypoints[s:s + chunk], valid[s:s + chunk]
        b = kp.shape[0]
        w = v.to(kp.dtype)[:, None, :, None]  # (b, 1, 21, 1)
        dst = torch.where(v[..., None], kp, torch.zeros_like(kp))[:, None]  # (b, 1, 21, 3)
        count = w.sum(2, keepdim=True)
        cs = (lib[None] * w).sum(2, keepdim=True) / count  # (b, N, 1, 3)
        cd = (dst * w).sum(2, keepdim=True) / count  # (b, 1, 1, 3)
        H = ((lib[None] - cs) * w).transpose(-1, -2) @ (dst - cd)  # (b, N, 3, 3) = sum w b x^T
        Q = kabsch_rotation(H)
        moved = (lib[None] - cs) @ Q.transpose(-1, -2) + cd  # (b, N, 21, 3)
        res = (((moved - dst) ** 2).sum(-1) * w[..., 0]).sum(-1)  # (b, N)
        near = res.topk(n, dim=1, largest=False).indices  # (b, n)
        X = torch.gather(moved.reshape(b, -1, 3 * N_KEYPOINTS), 1, near[..., None].expand(-1, -1, 3 * N_KEYPOINTS))
        mu = X.mean(1)  # (b, 63)
        Xc = X - mu[:, None]
        C = Xc.transpose(1, 2) @ Xc / max(n - 1, 1)  # (b, 63, 63)
        o = v.repeat_interleave(3, dim=1).to(kp.dtype)  # (b, 63): 1 where observed
        # C_oo + ridge I on the observed block, the identity elsewhere: one SPD solve whose
        # missing entries come out zero, so that C y is C_mo (C_oo + ridge I)^-1 (x_o - mu_o)
        A = C * o[:, :, None] * o[:, None, :] + torch.diag_embed(ridge * o + (1 - o))
        y = torch.cholesky_solve(((dst[:, 0].reshape(b, -1) - mu) * o)[..., None], torch.linalg.cholesky(A))
        fill = (mu + (C @ y)[..., 0]).view(b, N_KEYPOINTS, 3)
        out.append(torch.where(v[..., None], kp, fill))
    return torch.cat(out, 0)


def _chains() -> np.ndarray:
    """``(10, 5)``: for the middle joints of the five digits (PIPs, the thumb's MCP), then
    their distal joints (DIPs, the thumb's IP), the keypoint to fill and the keypoints of
    its child, parent, grandparent and great-grandparent joints (a joint without a
    keypoint, ``b_r_thumb0``, stands in by its parent, the wrist)."""
    kp_of = {j: k for k, j in enumerate(KEYPOINT_TO_JOINT)}

    def up(j):
        j = PARENTS[j]
        return j if j in kp_of else PARENTS[j]

    rows = []
    for lv in (-3, -2):
        for d in ("thumb", *_FINGERS):
            j = DIGITS[d][lv]
            p = up(j)
            g = up(p)
            rows.append([kp_of[j], kp_of[DIGITS[d][lv + 1]], kp_of[p], kp_of[g], kp_of[up(g)]])
    return np.asarray(rows)


_CHAINS = _chains()
_TIPS_KP = np.array([KEYPOINT_TO_JOINT.index(DIGITS[d][-1]) for d in ("thumb", *_FINGERS)])


def _unit(x: torch.Tensor) -> torch.Tensor:
    return x / torch.linalg.vector_norm(x, dim=-1, keepdim=True).clamp_min(1e-9)


def fill_missing(buf: dict, keypoints: torch.Tensor, valid: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """``(B, 21, 3)`` keypoints with the rows where ``valid (B, 21)`` is False filled (the
    module text: the rest keypoints moved rigidly onto the valid ones, then the distal
    joints and tips continuing their digit's bend). Valid rows are kept as they are."""
    kp = torch.where(valid[..., None], keypoints, torch.zeros_like(keypoints))
    rest_j = buf["fit_bind_root"] + buf["fit_ancestors"] @ (buf["fit_world_dirs"] * lengths[:, None])
    rest = rest_j[_KP_T.to(kp.device)]  # (21, 3)
    Q, t = _kabsch_weighted(rest, kp, valid.to(kp.dtype) * buf["fit_fill_weight"])
    guess = rest @ Q.transpose(1, 2) + t[:, None]
    kp = torch.where(valid[..., None], kp, guess)
    L = lengths[_KP_T.to(kp.device)]  # each keypoint's bone length (to its parent)
    tips = torch.as_tensor(_TIPS_KP, device=kp.device)
    for rows in (_CHAINS[:5], _CHAINS[5:]):  # middle joints, then distal joints
        k, c, p, g, gg = (torch.as_tensor(rows[:, i], device=kp.device) for i in range(5))
        # between a parent and a valid child: on the circle of the two bone lengths, on the
        # side the parent bone points to (a bent joint's knuckle lies out of the chord)
        u1, u2 = _unit(kp[:, g] - kp[:, gg]), _unit(kp[:, p] - kp[:, g])
        d = kp[:, c] - kp[:, p]
        D = torch.linalg.vector_norm(d, dim=-1, keepdim=True).clamp_min(1e-9)
        e = d / D
        l1, l2 = L[k, None], L[c, None]
        a = ((l1 * l1 - l2 * l2 + D * D) / (2 * D)).clamp(-l1, l1)
        v = _unit(u2 - (u2 * e).sum(-1, keepdim=True) * e)
        between = kp[:, p] + a * e + (l1 * l1 - a * a).clamp_min(0).sqrt() * v
        # no valid child: continue the digit's last bend (the parent bone turned by the
        # angle between the two bones before it, in their plane)
        cont = kp[:, p] + (2 * (u1 * u2).sum(-1, keepdim=True) * u2 - u1) * l1
        fill = torch.where(valid[:, c, None], between, cont)
        kp = kp.index_copy(1, k, torch.where(valid[:, k, None], kp[:, k], fill))
    k, p, g, gg = tips, *(torch.as_tensor(_CHAINS[5:, i], device=kp.device) for i in (0, 2, 3))
    u1, u2 = _unit(kp[:, g] - kp[:, gg]), _unit(kp[:, p] - kp[:, g])
    cont = kp[:, p] + (2 * (u1 * u2).sum(-1, keepdim=True) * u2 - u1) * L[k, None]
    return kp.index_copy(1, k, torch.where(valid[:, k, None], kp[:, k], cont))
