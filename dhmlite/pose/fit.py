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
right Jacobian (:func:`~dhmlite.rig.kinematics.axis_angle_right_jacobian`); the anatomical
terms are linear (or atan2/asin) in ``R_j`` and differentiate through ``R_j [e_i]_x``.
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
:func:`library_fill` moves every library pose rigidly onto the frame's valid keypoints and
averages the ``library_k`` that agree best (a missing palm keypoint still comes from the
rigid rest palm, which the palm is: a library pose aligned on the whole hand can turn it);
the fills then enter the fit as weak
observations (``library_weight``), so that what the frame leaves unobserved follows the
hand's own poses. On the quick studio (41 test frames, 2 mm keypoint noise, 3 of 21
keypoints dropped at random per frame, a 60-pose library) it takes the true hand's
vertex error at the fitted poses from 2.79 to 2.38 mm (all 21 keypoints: 2.03).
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
    axis_angle_right_jacobian,
    axis_angle_to_matrix,
    forward_kinematics,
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
        iterations: Levenberg-Marquardt steps, a fixed count [5].
        keypoint_sigma: mm, the keypoints' expected noise per axis [2.0].
        hinge_sigma: sine of the tilt of a hinge's flexion axis counted as one sigma [0.02].
        twist_sigma: ``sin(angle) n_x`` of an MCP's axial twist counted as one sigma [0.05].
        cmc_twist_sigma: the same for the thumb's CMC, whose twist follows opposition: a
            weak pull [0.3].
        limit_sigma: radians beyond a joint limit counted as one sigma [0.02].
        prior_sigma: radians of departure from the closed form counted as one sigma [1.0].
        damping: the Levenberg-Marquardt factor on ``diag(H)`` [1e-3].
        library_k: with a pose library (``PoseSolver(library=...)``), the number of nearest
            library poses whose keypoints, averaged, fill a frame's missing ones [3].
        library_weight: the weight of a library-filled keypoint in the fit, relative to an
            observed one (its sigma is ``keypoint_sigma / library_weight``) [0.3].
    """

    iterations: int = 5
    keypoint_sigma: float = 2.0
    hinge_sigma: float = 0.02
    twist_sigma: float = 0.05
    cmc_twist_sigma: float = 0.3
    limit_sigma: float = 0.02
    prior_sigma: float = 1.0
    damping: float = 1e-3
    library_k: int = 3
    library_weight: float = 0.3

    def __post_init__(self):
        if not (isinstance(self.iterations, int) and 0 <= self.iterations <= 100):
            raise InputError(f"expected an integer in [0, 100], got {self.iterations!r}", "fit.iterations")
        if not (isinstance(self.library_k, int) and self.library_k >= 1):
            raise InputError(f"expected a positive integer, got {self.library_k!r}", "fit.library_k")
        for f in fields(self)[1:]:
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and (v > 0 or (f.name == "damping" and v >= 0))):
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
    the path root -> j), ``desc (21, 16)`` (keypoint k at or below free joint f),
    ``weights (16, 6)``, ``lo, hi (16, 2)``.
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
        desc = np.zeros((N_KEYPOINTS, len(FREE_JOINTS)))
        for k, j in enumerate(KEYPOINT_TO_JOINT):
            a = j
            while a >= 0:
                if a in FREE_JOINTS:
                    desc[k, FREE_JOINTS.index(a)] = 1.0
                a = par[a]
        self.desc = desc
        self.weights, self.lo, self.hi = _joint_weights(settings)
        self.levels = tree_levels(par)

    def arrays(self) -> dict:
        return {"fit_bone_dirs": self.bone_dirs, "fit_bind_rot_local": self.bind_rot_local,
                "fit_world_dirs": self.world_dirs, "fit_ancestors": self.ancestors, "fit_desc": self.desc,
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


def fit_pose(buf: dict, R0: torch.Tensor, root0: torch.Tensor, keypoints: torch.Tensor, valid: torch.Tensor,
             lengths: torch.Tensor, settings: FitSettings, iterations: int | None = None):  # fmt: skip
    """Levenberg-Marquardt from the closed form (module text).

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
    F = len(FREE_JOINTS)
    bl = _bind_local(buf, lengths)
    R0f = R0[:, _FREE_T.to(dev)]
    t, w = root0, torch.zeros(B, F, 3, dtype=dt, device=dev)
    s = settings
    vk = valid.to(dt)[..., None, None] / s.keypoint_sigma  # (B, 21, 1, 1)
    desc = buf["fit_desc"][None, :, :, None, None]  # (1, 21, 16, 1, 1)
    E = _E.to(dt).to(dev)
    eye3 = torch.eye(3, dtype=dt, device=dev)
    eyeF = torch.eye(F, dtype=dt, device=dev)
    prior = 1.0 / s.prior_sigma**2
    kp_index, free = _KP_T.to(dev), _FREE_T.to(dev)
    n = s.iterations if iterations is None else iterations
    Rf, G = _forward(buf, R0f, t, w, bl)
    for _ in range(n):
        p = G[..., :3, 3]
        pk, pf, axes = p[:, kp_index], p[:, free], G[:, free, :3, :3]  # axes (B, 16, 3c, 3i)
        r_kp = (pk - keypoints) * vk[..., 0]  # (B, 21, 3)
        # dp_k / dd_fi = a_fi x (p_k - p_f), a_fi = column i of f's global rotation
        diff = (pk[:, :, None] - pf[:, None])[:, :, :, None, :]  # (B, 21, 16, 1, 3)
        a = axes.transpose(-1, -2)[:, None]  # (B, 1, 16, 3i, 3)
        Jd = torch.linalg.cross(a.expand(-1, N_KEYPOINTS, -1, -1, -1), diff.expand(-1, -1, -1, 3, -1), dim=-1)
        Jr = axis_angle_right_jacobian(w)  # (B, 16, 3, 3)
        Jw = torch.einsum("bkfic,bfij->bkcfj", Jd * desc * vk[..., None], Jr).reshape(B, 3 * N_KEYPOINTS, 3 * F)
        Jt = (vk * eye3).expand(B, N_KEYPOINTS, 3, 3).reshape(B, 3 * N_KEYPOINTS, 3)
        J = torch.cat([Jt, Jw], 2)  # (B, 63, 51)
        H = J.transpose(1, 2) @ J
        g = (J.transpose(1, 2) @ r_kp.reshape(B, -1, 1))[..., 0]
        r_j, dr_j = joint_terms(Rf, buf["fit_weights"], buf["fit_lo"], buf["fit_hi"], E)
        Jj = dr_j @ Jr  # (B, 16, 6, 3)
        Hj = Jj.transpose(-1, -2) @ Jj + prior * eye3
        gj = (Jj.transpose(-1, -2) @ r_j[..., None])[..., 0] + prior * w
        Hbd = torch.einsum("bfij,fg->bfigj", Hj, eyeF).reshape(B, 3 * F, 3 * F)
        H = H + torch.nn.functional.pad(Hbd, (3, 0, 3, 0))
        g = g + torch.nn.functional.pad(gj.reshape(B, -1), (3, 0))
        H = H + torch.diag_embed(H.diagonal(dim1=-2, dim2=-1) * s.damping)
        step = torch.linalg.solve(H, -g)
        t = t + step[:, :3]
        w = w + step[:, 3:].reshape(B, F, 3)
        Rf, G = _forward(buf, R0f, t, w, bl)
    return _full_rotations(Rf), G


def _kabsch_weighted(src: torch.Tensor, dst: torch.Tensor, weight: torch.Tensor):
    """Rigid ``(Q (B, 3, 3), t (B, 3))`` minimising ``sum_i w_i |Q src_i + t - dst_i|^2``;
    ``src (21, 3)``, ``dst (B, 21, 3)``, ``weight (B, 21)`` >= 0."""
    wn = weight / weight.sum(1, keepdim=True)
    cs = (wn[..., None] * src).sum(1, keepdim=True)  # (B, 1, 3)
    cd = (wn[..., None] * dst).sum(1, keepdim=True)
    H = ((src - cs) * wn[..., None]).transpose(1, 2) @ (dst - cd)  # sum w b x^T
    Q = kabsch_rotation(H)
    return Q, (cd - cs @ Q.transpose(1, 2))[:, 0]


def library_fill(keypoints: torch.Tensor, valid: torch.Tensor, library: torch.Tensor, k: int = 3,
                 chunk: int = 64) -> torch.Tensor:  # fmt: skip
    """``(B, 21, 3)`` keypoints with the rows where ``valid (B, 21)`` is False filled from a
    pose library ``(N, 21, 3)`` (keypoints of poses the same hand has taken, such as its
    training frames): every library pose is moved rigidly onto the frame's valid keypoints
    (Kabsch), the ``k`` that land closest (squared distance summed over the valid
    keypoints) are kept, and their keypoints, averaged, fill the missing rows. A non-parametric pose
    prior: where the frame's own keypoints leave a joint unobserved (a missing tip's DIP),
    it bends as the hand's own poses that agree with the rest of the frame do. Valid rows
    are kept as they are; ``chunk`` frames at a time bound the ``(chunk, N, 21, 3)`` buffer."""
    out = []
    lib = library.to(keypoints)
    for s in range(0, keypoints.shape[0], chunk):
        kp, v = keypoints[s:s + chunk], valid[s:s + chunk]
        w = v.to(kp.dtype)[:, None, :, None]  # (b, 1, 21, 1)
        dst = torch.where(v[..., None], kp, torch.zeros_like(kp))[:, None]  # (b, 1, 21, 3)
        n = w.sum(2, keepdim=True)
        cs = (lib[None] * w).sum(2, keepdim=True) / n  # (b, N, 1, 3)
        cd = (dst * w).sum(2, keepdim=True) / n  # (b, 1, 1, 3)
        H = ((lib[None] - cs) * w).transpose(-1, -2) @ (dst - cd)  # (b, N, 3, 3) = sum w b x^T
        Q = kabsch_rotation(H)
        moved = (lib[None] - cs) @ Q.transpose(-1, -2) + cd  # (b, N, 21, 3)
        res = (((moved - dst) ** 2).sum(-1, keepdim=True) * w).sum((2, 3))  # (b, N)
        near = res.topk(min(k, lib.shape[0]), dim=1, largest=False).indices
        fill = torch.gather(moved, 1, near[..., None, None].expand(-1, -1, 21, 3)).mean(1)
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
