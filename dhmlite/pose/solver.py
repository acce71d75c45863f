"""Joint poses from 3D keypoints (DeepHandMesh-Lite, section 3.3): 21 keypoints -> the 22
local joint rotations of a template, bone-length normalisation, mirroring of left hands.

The algorithm, per frame (all of it batched; no loop over joints or samples):

1. **Wrist.** Its global rotation ``Q`` is the Kabsch/SVD fit of the palm points (wrist,
   thumb CMC ``b_r_thumb1`` and the four MCPs) onto the template's bind positions of the
   same joints. ``b_r_thumb0`` has no keypoint: it keeps its bind orientation (local
   rotation = I) and sits where the template has it, rigidly attached to the palm and
   scaled with the hand (``wrist + Q (bind_thumb0 - bind_wrist) |T1 - W| / |T1 - W|_bind``,
   T1 the thumb CMC, W the wrist), i.e. between the wrist and the thumb CMC.
2. **Digits.** Each of the 15 digit joints with a child (thumb1..3, and 1..3 of each
   finger) is oriented so that its negative x-axis points at its child, then turned about
   that x-axis so that its y-axis lies in the joint's rotation plane (z = x cross y is the
   plane's normal, the flexion axis).

   *Base joints* (thumb CMC and the four MCPs) take the anatomical plane of the paper:
   first plane vector the bone, second plane vector ``v_d``, computed from the palm points
   alone (wrist, thumb CMC, MCPs), roughly the palm normal on the palmar side at digit
   ``d``::

       v_Thumb = v9 x v11      v_Index  = v4 x (v7 + v8 + v12) / 3
       v_Middle = v3 x (v6 + v7) / 2      v_Ring = v2 x (v5 + v6) / 2      v_Pinkie = v1 x v5

   The paper's Figure 2 (which draws v1..v12) is not available; our reading, with W the
   wrist, T1 the thumb CMC, T2 the thumb MCP and I, M, R, P the index..pinky MCPs:

       v1 = P - W, v2 = R - W, v3 = M - W, v4 = I - W    (wrist -> MCP: metacarpal directions)
       v5 = P - R, v6 = R - M, v7 = M - I                 (the knuckle line, towards the pinky)
       v8 = I - T1                                        (thumb CMC -> index MCP)
       v9 = T1 - W                                        (wrist -> thumb CMC)
       v10 = T2 - T1                                      (the thumb metacarpal; drawn, unused)
       v11 = M - T1, v12 = R - T1                         (thumb CMC -> middle / ring MCP)

   For a right hand every ``v_d`` then points to the palmar side (v_Thumb tilted towards
   the fingers, as the thumb's pad is), and spans with the bone the digit's flexion plane
   (normal ``bone x v_d``). All of them are rigid with the palm: they follow its
   orientation and, on real hands, its arching. The constant by which ``v_d`` differs
   from the joint's bind y-axis at rest is added back in the palm's frame
   (``unit(v_d) + Q (y_bind - unit(v_d, rest))``), so on a rigid palm the second vector
   is exactly the bind y-axis carried by the palm, and an MCP posed as abduction about
   the bind y then flexion about the new z (a universal joint) is recovered exactly.
   Where a bone comes close to the second vector (an MCP flexed by ~90 degrees: there
   abduction becomes twist and cannot be seen) the plane is degenerate; the base joint's
   bind flexion axis, carried by ``Q``, fades in (weight up to ``fallback_weight``) to
   keep it defined.

   *Middle and distal joints* (thumb MCP and IP, PIPs and DIPs) take their plane directly
   from the three points (parent, joint, child) once the joint is bent past a threshold:
   the normal of the centred 3x3 matrix of the points (its third left singular vector),
   computed in closed form as the cross product of the two bones (the same vector, tested
   against the SVD). Below the threshold, where the three points are near collinear, the
   parent's plane is kept. Between ``bend_range[0]`` and ``bend_range[1]`` degrees (default 20, 35) the
   two blend smoothly (smoothstep), so a finger that slowly straightens never flips; the
   three-point normal is signed to agree with the digit's base plane (so hyperextension is a
   negative flexion, not a flipped frame). Where it turns through the perpendicular of the
   base plane (flexion and hyperextension look alike there, and the sign changes) it hands
   over to the parent's plane between 80 and 88 degrees (:data:`PERPENDICULAR_RANGE`,
   smoothstep), so the frame passes through the parent's instead of turning inside out
   (it flipped by 180 degrees there before: tests/pose/test_continuity.py).
3. **Calibration to the template.** The same construction run on the template's own bind
   positions gives frames ``A_rest``; the constant ``C = A_rest^T bind_rot`` carries them
   onto the template's bind frames. So the template's bind keypoints give identity
   rotations exactly, and a template whose frames deviate a little from the contract
   (docs/contracts.md) is still posed so that every bone points where its keypoints do.
4. **Local rotations** (DESIGN.md convention, posed_local_j = bind_local_j @ R_j):
   ``R_j = bind_local_rot_j^T  G_parent^T  G_j``; tips (``*_null``) take their parent's
   orientation (R = I), as does ``b_r_thumb0``.
5. **Root.** By default (``root="palm"``) the wrist goes where the rigid palm of the
   template, turned by ``Q``, fits its six keypoints best: their centroid minus ``Q``
   times the bind's wrist-to-centroid offset (Kabsch's translation; the template should
   have the subject's bone lengths, as a run's has). The wrist keypoint alone carries
   all of its noise into every vertex: on the studio (2 mm keypoint noise per axis) the
   fit puts the wrist 2.3 mm from the truth on average instead of 3.3 mm, and the true
   hand posed by the solved poses 2.7 mm from its true vertices instead of 3.6 mm.
   ``root="wrist"`` keeps the keypoint (the joints shift with the root either way).

**Handedness.** Mirrored keypoints (a left hand given as a right one) still solve to
proper rotations, with bones off by degrees (tens at worst) and no sign of trouble, so
the solver checks the palm first (:meth:`PoseSolver.handedness`): with ``H`` the palm
fit's matrix (the template's centred palm points against the keypoints'),
``det(H) / |H|_F^3``, divided by its value for the template itself, is +1 for the
template's palm moved, turned and scaled, -1 for its mirror image, and near +1 for noisy
keypoints of the same hand. Frames below ``-HANDEDNESS_MARGIN`` (-0.5) are refused with
an :class:`~dhmlite.errors.InputError` that says which side to pass. On the studio (2 mm
keypoint noise per axis) right hands stay above +0.1. A palm has a handedness only where
its six points are not coplanar (real palms arch, and the thumb's CMC lies palmar of the
knuckles); for a template whose palm is flat (third singular value of the centred points
below ``FLAT_PALM`` = 3 % of the first) left and right look alike and nothing is checked.

Forward kinematics (:func:`dhmlite.rig.kinematics.forward_kinematics`) of the returned
rotations on ``hand.with_bone_lengths(bone_lengths)`` with ``root`` reproduces the
direction of every digit bone exactly; the palm bones (wrist -> MCPs, -> thumb0 ->
thumb1) are reproduced to the residual of the rigid palm fit.

Flexion angle (:func:`flexion_angles`): ``atan2(R[1, 0], R[0, 0])``, the angle about z by
which a joint's local rotation turns its x-axis, in radians. Under the contract's frames
(child on -x, y palmar) a joint flexed towards the palm has a *negative* angle.

Units: millimetres for points; the rotations do not depend on the hand's scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from dhmlite.checks import check_finite, check_shape
from dhmlite.errors import InputError
from dhmlite.pose import POSE_METHODS
from dhmlite.pose.fit import (
    FitModel,
    FitSettings,
    fill_missing,
    fit_pose,
    library_fill,
)
from dhmlite.rig.hand import (
    DIGITS,
    JOINT_NAMES,
    KEYPOINT_TO_JOINT,
    N_JOINTS,
    N_KEYPOINTS,
    PARENTS,
    ancestors,
)
from dhmlite.rig.kinematics import (
    forward_kinematics,
    kabsch_rotation,
    matrix_to_quaternion,
    quat_outer_to_matrix,
)

__all__ = [
    "Pose", "PoseSolver", "keypoints_to_pose", "keypoints_to_joints", "mean_bone_lengths",
    "normalize_bone_lengths", "bone_lengths_of", "flexion_angles", "mirror_points",
    "PALM_JOINTS", "DIGIT_JOINTS", "bone_direction_errors", "HANDEDNESS_MARGIN",
]  # fmt: skip

_J = {n: i for i, n in enumerate(JOINT_NAMES)}
#: How :class:`PoseSolver` solves: the paper's closed form, or the fit on top of it (dhmlite.pose.fit).
METHODS = POSE_METHODS
#: Where :class:`PoseSolver` puts the wrist: the rigid palm's least-squares fit, or the wrist keypoint.
ROOT_MODES = ("palm", "wrist")
#: Keypoints whose palm handedness (+1: the template's, -1: its mirror image) is below
#: ``-HANDEDNESS_MARGIN`` are refused as the other hand (see the module text).
HANDEDNESS_MARGIN = 0.5
#: A template palm flatter than this (third singular value of its centred points over the
#: first) shows no handedness: :meth:`PoseSolver.handedness` is 0 and nothing is refused.
FLAT_PALM = 0.03
#: Cosines of the angles (88 and 80 degrees) between a middle/distal joint's three-point
#: normal and its digit's base normal between which the three-point plane hands over to the
#: parent's (where the two are perpendicular, flexion and hyperextension look alike).
PERPENDICULAR_RANGE = (0.0349, 0.1736)
W_, T0, T1, T2 = _J["b_r_wrist"], _J["b_r_thumb0"], _J["b_r_thumb1"], _J["b_r_thumb2"]
I1, M1, R1, P1 = _J["b_r_index1"], _J["b_r_middle1"], _J["b_r_ring1"], _J["b_r_pinky1"]

#: Joints whose keypoints fix the wrist's rotation (Kabsch against the bind positions).
PALM_JOINTS: tuple[int, ...] = (W_, T1, I1, M1, R1, P1)
_DIGIT_ORDER = ("thumb", "index", "middle", "ring", "pinky")
#: ``(5, 3)`` the digit joints that get a frame from keypoints: base, middle, distal per
#: digit (thumb: thumb1..3; fingers: 1..3), in thumb, index, middle, ring, pinky order.
DIGIT_JOINTS: tuple[tuple[int, int, int], ...] = tuple(
    tuple(DIGITS[d][-4:-1]) for d in _DIGIT_ORDER
)
_TIPS = tuple(DIGITS[d][-1] for d in _DIGIT_ORDER)


def _second_vector_matrices() -> tuple[np.ndarray, np.ndarray]:
    """``(5, 22)`` coefficient matrices ``A, C``: the second plane vector of digit d is
    ``(A @ p)_d x (C @ p)_d`` for joint positions ``p (22, 3)`` (see the module text)."""
    J = N_JOINTS

    def vec(head, tail):  # head - tail
        out = np.zeros(J)
        out[head] += 1.0
        out[tail] -= 1.0
        return out

    v = {
        1: vec(P1, W_), 2: vec(R1, W_), 3: vec(M1, W_), 4: vec(I1, W_),
        5: vec(P1, R1), 6: vec(R1, M1), 7: vec(M1, I1), 8: vec(I1, T1),
        9: vec(T1, W_), 10: vec(T2, T1), 11: vec(M1, T1), 12: vec(R1, T1),
    }  # fmt: skip
    first = np.stack([v[9], v[4], v[3], v[2], v[1]])
    second = np.stack([v[11], (v[7] + v[8] + v[12]) / 3, (v[6] + v[7]) / 2, (v[5] + v[6]) / 2, v[5]])
    return first, second


def _unit(x: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    return x / torch.linalg.vector_norm(x, dim=-1, keepdim=True).clamp_min(eps)


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(-1, keepdim=True)


def _frame(x: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Frame with x-axis ``x`` (unit) and z-axis ``n`` made orthogonal to it; ``(..., 3, 3)``
    with the axes as columns."""
    z = n - (n * x).sum(-1, keepdim=True) * x
    z = z * torch.rsqrt((z * z).sum(-1, keepdim=True).clamp_min(1e-24))
    y = torch.cross(z, x, dim=-1)
    return torch.stack([x, y, z], -1)


def _horn_map() -> np.ndarray:
    """``(9, 16)``: flattened ``H (3, 3)`` (row-major) -> flattened Horn matrix ``N (4, 4)``
    whose top eigenvector is the quaternion (w, x, y, z) of the rotation maximising
    ``tr(Q H)`` (Horn 1987)."""
    M = np.zeros((9, 16))
    for e in range(9):
        S = np.zeros(9)
        S[e] = 1.0
        xx, xy, xz, yx, yy, yz, zx, zy, zz = S
        M[e] = np.array([
            [xx + yy + zz, yz - zy, zx - xz, xy - yx],
            [yz - zy, xx - yy - zz, xy + yx, zx + xz],
            [zx - xz, xy + yx, -xx + yy - zz, yz + zy],
            [xy - yx, zx + xz, yz + zy, -xx - yy + zz],
        ]).reshape(16)  # fmt: skip
    return M


def _outer_to_rotation() -> np.ndarray:
    """``(16, 9)``: flattened ``q q^T`` of a unit quaternion (w, x, y, z) -> its flattened
    rotation matrix (row-major); divide by ``tr(q q^T)`` for a quaternion of any length."""

    return quat_outer_to_matrix().numpy()


#: ``P = N / |N|_F * HORN_SCALE + HORN_SHIFT I``: Horn's matrix shifted by 0.6 |sigma| and
#: scaled by 1 / ((sqrt 3 + 0.6) |sigma|) (see :func:`horn_outer`).
HORN_SCALE = 2.0 / (3.0**0.5 + 0.6)
HORN_SHIFT = 0.6 / (3.0**0.5 + 0.6)


def horn_power(dtype: torch.dtype) -> tuple[int, ...]:
    """The powers (of two) to which :func:`horn_outer` raises the shifted Horn matrix, one
    per round, renormalised between rounds: 2^6 x 2^6 in float32, 2^8 x 2^8 in float64."""
    return (256, 256) if dtype == torch.float64 else (64, 64)


def _matrix_power(P: torch.Tensor, power: int) -> torch.Tensor:
    """``(B, n, n)`` to a power of two, by squaring (what ``torch.linalg.matrix_power`` does,
    in half its time for tiny matrices; and ONNX has no MatrixPower)."""
    for _ in range(power.bit_length() - 1):
        P = torch.bmm(P, P)
    return P


def horn_outer(N: torch.Tensor, powers: tuple[int, ...], shift: torch.Tensor | None = None) -> torch.Tensor:
    """``(B, 4, 4)`` symmetric Horn matrices -> ``(B, 4, 4)`` ``~ c u u^T`` (u the top
    eigenvector, c > 0): ``P = (N / |sigma| + 0.6 I) / (sqrt 3 + 0.6)`` raised to the
    product of ``powers`` (powers of two; P renormalised between them).

    Why it works (``sigma`` the singular values of ``H``): ``N``'s eigenvalues are the sums
    ``+-s1 +- s2 +- s3`` with an even (det H >= 0) or odd (det H < 0) number of minus signs,
    and ``|N|_F = 2 |sigma|``. The top one ``l1`` (``|sigma| <= l1 <= sqrt 3 |sigma|`` when
    det H >= 0) stays the largest in size once shifted by ``0.6 |sigma|`` (more than ``s3 <=
    |sigma| / sqrt 3``, which the case det H < 0 needs); P's top eigenvalue then lies in
    [0.69, 1]. The others shrink by ``((0.6 |sigma| + l2) / (0.6 |sigma| + l1))^power``,
    ``l1 - l2 = 2 (s2 + s3)``: about 0.65 for a palm (6 points, two of their three spreads
    large), so the defaults reach rounding for any fit short of collinear points (ill-posed
    for the SVD too; 2^12 in float32 still resolves ``s2 / s1 ~ 0.02``). ``shift``: optional
    ``HORN_SHIFT I (4, 4)`` prebuilt (dtype and device of N).
    """
    norm = torch.linalg.vector_norm(N, dim=(-2, -1), keepdim=True)
    if shift is None:
        shift = torch.full((4,), HORN_SHIFT, dtype=N.dtype, device=N.device).diag()
    P = torch.add(shift, N / norm, alpha=HORN_SCALE).reshape(-1, 4, 4)
    for i, power in enumerate(powers):
        if i:
            P = P / torch.linalg.vector_norm(P, dim=(-2, -1), keepdim=True)
        P = _matrix_power(P, power)
    return P.view(N.shape)


def _smoothstep(t: torch.Tensor) -> torch.Tensor:
    t = t.clamp(0, 1)
    return t * t * torch.add(t, -1.5).mul_(-2)


def _hinge_normal(parent: torch.Tensor, base: torch.Tensor, c: torch.Tensor, cos: torch.Tensor,
                  cos_range: tuple[float, float]) -> torch.Tensor:  # fmt: skip
    """The plane normal of a middle/distal joint (unit, ``(..., 3)``): its parent's unit
    normal ``parent``, turned towards the joint's unit three-point normal ``c`` by the
    weight ``smoothstep(bend) * smoothstep(|c . base|)``, ``c`` signed like the digit's base
    normal ``base`` (so hyperextension is a negative flexion, not a flipped frame).

    The first factor passes from 0 to 1 as the bend (``cos (..., 1)`` its cosine) passes
    through ``cos_range``; the second as the angle between ``c`` and ``base`` passes from
    88 to 80 degrees (:data:`PERPENDICULAR_RANGE`), so a three-point plane that turns
    through the perpendicular of the base plane, where flexion and hyperextension cannot
    be told apart and the sign of ``c . base`` changes, hands over to the parent's plane
    instead of flipping."""
    proj = (c * base).sum(-1, keepdim=True)
    lo, hi = cos_range
    bend = _smoothstep((cos - lo) * (-1.0 / max(lo - hi, 1e-9)))
    p_lo, p_hi = PERPENDICULAR_RANGE
    side = _smoothstep((proj.abs() - p_lo) * (1.0 / (p_hi - p_lo)))
    return _unit(torch.lerp(parent, torch.sign(proj) * c, bend * side), 1e-12)


def digit_frames(
    bones: torch.Tensor,
    second: torch.Tensor,
    fallback: torch.Tensor | None = None,
    fallback_weight: float = 0.1,
    cos_range: tuple[float, float] = (0.93969, 0.81915),
) -> torch.Tensor:
    """Frames of the 15 digit joints (step 2 of the module text), pure and batched.

    Args:
        bones: ``(B, 5, 3, 3)`` vectors from each digit joint to its child (digit, level
            base/middle/distal, xyz), in :data:`DIGIT_JOINTS` order, mm.
        second: ``(B, 5, 3)`` the base joints' second plane vectors (about unit length).
        fallback: optional ``(B, 5, 3)`` unit flexion axes that fade into the base joints'
            plane normals where the bone nears the second vector (weight
            ``fallback_weight (1 - |x cross v| / 0.3)^2``, 0 beyond 17 degrees).
        cos_range: cosines of the bend angles (defaults 20 and 35 degrees) between which a
            middle/distal joint passes from its parent's plane to its three-point plane
            (smoothstep in the cosine).

    Returns:
        ``(B, 5, 3, 3, 3)`` frames (digit, level, 3x3 with the axes x, y, z as columns).
    """
    u = bones * torch.rsqrt((bones * bones).sum(-1, keepdim=True).clamp_min(1e-18))  # unit bones
    up, uc = u[:, :, :2], u[:, :, 1:]  # (B, 5, 2, 3) parent bone, own bone
    nb = torch.cross(second, u[:, :, 0], dim=-1)  # base: x0 cross v, with x0 = -u0
    if fallback is not None:  # fade in the bind flexion axis where the base plane degenerates
        fade = (1 - (nb * nb).sum(-1, keepdim=True) * (1 / 0.09)).clamp_min(0)
        nb = torch.addcmul(nb, fade.square() * fallback_weight, fallback)
    nb = _unit(nb, 1e-12)
    # middle/distal: the normal of the centred (parent, joint, child) points, in closed
    # form the cross product of the two bones, and the cosines of the bends
    c = _unit(torch.cross(up, uc, dim=-1), 1e-12)
    cos = (up * uc).sum(-1, keepdim=True)  # (B, 5, 2, 1)
    n_mid = _hinge_normal(nb, nb, c[:, :, 0], cos[:, :, 0], cos_range)
    n_dist = _hinge_normal(n_mid, nb, c[:, :, 1], cos[:, :, 1], cos_range)
    return _frame(-u, torch.stack([nb, n_mid, n_dist], 2))


@dataclass(frozen=True)
class Pose:
    """What :func:`keypoints_to_pose` returns (all tensors batched, dtype of the input).

    Attributes:
        rotations: ``(B, 22, 3, 3)`` local joint rotations (DESIGN.md: posed_local_j =
            bind_local_j @ R_j), relative to the solver's template.
        quaternions: ``(B, 22, 4)`` the same as unit quaternions (w, x, y, z), w >= 0.
        root: ``(B, 3)`` mm, the wrist's world position (the palm fit's, or the wrist
            keypoint with ``PoseSolver(root="wrist")``).
        joints: ``(B, 22, 3)`` mm, joint positions (``b_r_thumb0`` placed), re-placed along
            the observed bone directions with the given bone lengths (unchanged where
            ``bone_lengths`` was None).
        mirrored: True if the input was a left hand mirrored into right-hand space; then
            ``root`` and ``joints`` are in the mirrored (right-hand) space too, use
            :func:`mirror_points` to carry them, or posed meshes, back.
    """

    rotations: torch.Tensor
    quaternions: torch.Tensor
    root: torch.Tensor
    joints: torch.Tensor
    mirrored: bool = False

    @property
    def pose_vector(self) -> torch.Tensor:
        """``(B, 88)`` the quaternions flattened (the decoder's pose input)."""
        return self.quaternions.flatten(1)


def mirror_points(points: torch.Tensor, axis: int = 0) -> torch.Tensor:
    """Reflect ``(..., 3)`` points through the plane ``x_axis = 0`` (left <-> right hand).

    Its own inverse. Keypoints of a left hand mirrored this way are a right hand; a mesh
    posed for them is mirrored back with the same call (flip the faces' winding too).
    """
    sign = torch.ones(3, dtype=points.dtype, device=points.device)
    sign[axis] = -1
    return points * sign


_PARENTS_T = torch.as_tensor(PARENTS[1:])  # parents of joints 1..21
_ANCESTORS = torch.as_tensor(ancestors(PARENTS)[:, 1:])  # (22, 21)


def bone_lengths_of(joints: torch.Tensor) -> torch.Tensor:
    """``(..., 22, 3)`` joint positions -> ``(..., 22)`` each joint's distance to its parent
    (0 for the root), mm."""
    check_shape(joints, ("...", N_JOINTS, 3), "joints")
    d = joints[..., 1:, :] - joints[..., _PARENTS_T.to(joints.device), :]
    return torch.cat([torch.zeros_like(d[..., :1, 0]), torch.linalg.vector_norm(d, dim=-1)], -1)


def normalize_bone_lengths(joints: torch.Tensor, bone_lengths: torch.Tensor) -> torch.Tensor:
    """Re-place joints along their bone directions with new bone lengths.

    Args:
        joints: ``(B, 22, 3)`` joint positions, mm.
        bone_lengths: ``(22,)`` or ``(B, 22)`` mm, each joint's distance to its parent (the
            root's is ignored).

    Returns:
        ``(B, 22, 3)``: the root stays; each joint sits at its parent plus the unit
        direction of its observed bone times its new length (one product with the tree's
        ancestor matrix, no loop over levels).
    """
    check_shape(joints, ("B", N_JOINTS, 3), "joints")
    L = torch.as_tensor(bone_lengths, dtype=joints.dtype, device=joints.device)
    check_shape(L, ("...", N_JOINTS), "bone_lengths")
    d = _unit(joints[:, 1:] - joints[:, _PARENTS_T.to(joints.device)])  # (B, 21, 3)
    steps = d * L[..., 1:, None]
    return joints[:, :1] + torch.einsum("jk,bkc->bjc", _ANCESTORS.to(joints), steps)


class PoseSolver(nn.Module):
    """Keypoints -> local rotations for one template (its bind frames held as buffers).

    Args:
        hand: a :class:`dhmlite.rig.hand.HandModel` with DeepHandMesh's 22 joints (only its
            skeleton is used).
        bend_range: degrees, where middle/distal joints pass from the parent's plane to
            their three-point plane (see the module text).
        fallback_weight: weight of the palm-rigid bind flexion axis that fades into a base
            joint's plane normal where its bone nears the second vector.
        dtype: of the buffers (float32 default; float64 for references and gradchecks).
        root: where the wrist goes (step 5 of the module text): ``"palm"`` (default), the
            least-squares fit of the rigid palm to its six keypoints; ``"wrist"``, the wrist
            keypoint itself.
        method: ``"closed"`` (default, the paper's construction above, the reference) or
            ``"fit"``: least squares of the forward-kinematic keypoints against the observed
            ones with the hand's anatomical degrees of freedom and joint limits as soft
            terms, started from the closed form (:mod:`dhmlite.pose.fit`). The fit poses
            the template with ``bone_lengths`` (the template's own when None) and returns
            its forward-kinematic joints and root.
        fit: :class:`dhmlite.pose.fit.FitSettings` of the fit (defaults documented there).
        library: optional ``(N, 21, 3)`` mm keypoints of poses this hand has taken (the
            subject's training frames, right-hand space): with ``method="fit"``, missing
            keypoints are filled from the nearest of them (a local Gaussian's conditional
            mean, :func:`dhmlite.pose.fit.library_fill`) instead of by the bend rule, and
            the fit keeps the fills as weak observations. (The closed form, which takes
            every keypoint as exact, keeps the bend rule: a prediction from library poses
            is no exact keypoint, and on the quick studio an average of them cost the
            closed form 8%.)

    Call it as ``solver(keypoints (B, 21, 3) mm, bone_lengths=None, side="right",
    valid=None) -> Pose``; keypoints of the other hand than ``side`` raise
    :class:`InputError` (:meth:`check_side`). ``valid (B, 21)`` bool (optional): keypoints
    to use; missing ones (False, and with ``method="fit"`` any non-finite row) are filled
    for the closed form (:func:`dhmlite.pose.fit.fill_missing`) and left out of the fit. A
    frame needs 4 valid keypoints. Without ``valid``, the closed form refuses non-finite
    keypoints.
    ``solver.to(device)`` moves it; inputs of another dtype/device are served by a
    converted copy of the buffers (cached; convert the solver to avoid the copy).
    """

    def __init__(self, hand, bend_range: tuple[float, float] = (20.0, 35.0),
                 fallback_weight: float = 0.1, dtype: torch.dtype = torch.float32, root: str = "palm",
                 method: str = "closed", fit: FitSettings | None = None, library=None):  # fmt: skip
        super().__init__()
        if method not in METHODS:
            raise InputError(f"expected one of {METHODS}, got {method!r}", "method")
        if fit is not None and not isinstance(fit, FitSettings):
            raise InputError(f"expected a dhmlite.pose.fit.FitSettings, got {type(fit).__name__}", "fit")
        self.method = method
        self.fit_settings = fit or FitSettings()
        if root not in ROOT_MODES:
            raise InputError(f"expected one of {ROOT_MODES}, got {root!r}", "root")
        self.root_mode = root
        if list(hand.joint_names) != list(JOINT_NAMES):
            raise InputError("expected DeepHandMesh's 22 joints in JOINT_NAMES order", "hand")
        if not (0 <= bend_range[0] < bend_range[1] <= 180):
            raise InputError(f"expected 0 <= lo < hi <= 180 degrees, got {bend_range}", "bend_range")
        self.bend_range = (float(bend_range[0]), float(bend_range[1]))
        self.cos_range = tuple(float(np.cos(np.deg2rad(b))) for b in self.bend_range)
        self.fallback_weight = float(fallback_weight)
        bind = np.asarray(hand.bind, dtype=np.float64)
        check_shape(bind, (N_JOINTS, 4, 4), "hand: bind")
        check_finite(bind, "hand: bind")
        local = np.asarray(hand.local_bind(), dtype=np.float64)
        B_rot, bpos = bind[:, :3, :3], bind[:, :3, 3]
        dj = np.asarray(DIGIT_JOINTS)  # (5, 3)
        base = dj[:, 0]
        kp_of = np.array([KEYPOINT_TO_JOINT.index(j) if j in KEYPOINT_TO_JOINT else -1
                          for j in range(N_JOINTS)])  # fmt: skip
        wrist_kp = int(kp_of[W_])

        # every quantity linear in the keypoints, as one (25, 21) matrix: the 15 digit
        # bones (joint -> child), then the 5 + 5 factors of the second plane vectors
        def to_kp(rows_j):  # (K, 22) joint coefficients -> (K, 21) keypoint coefficients
            out = np.zeros((len(rows_j), N_KEYPOINTS))
            for j in range(N_JOINTS):
                if kp_of[j] >= 0:
                    out[:, kp_of[j]] += rows_j[:, j]
            return out

        bones_j = np.zeros((15, N_JOINTS))
        bones_j[np.arange(15), dj.reshape(-1) + 1] += 1
        bones_j[np.arange(15), dj.reshape(-1)] -= 1
        a, c = _second_vector_matrices()
        linear = to_kp(np.concatenate([bones_j, a, c]))
        palm_kp = kp_of[list(PALM_JOINTS)]
        bind_palm = bpos[list(PALM_JOINTS)]
        centre = np.zeros((len(palm_kp), N_KEYPOINTS))
        centre[np.arange(len(palm_kp)), palm_kp] = 1
        centre -= centre.mean(0, keepdims=True)
        kabsch_m = (bind_palm - bind_palm.mean(0)).T @ centre  # (3, 21): H = kabsch_m @ kp
        palm_mean = np.zeros((1, N_JOINTS))
        palm_mean[0, list(PALM_JOINTS)] = 1.0 / len(PALM_JOINTS)
        palm_offset = bind_palm.mean(0) - bpos[W_]  # bind: wrist -> palm centroid

        # rest frames by the same construction, then the calibration onto the bind frames
        f64 = torch.float64
        rest_kp = torch.as_tensor(bpos[list(KEYPOINT_TO_JOINT)], dtype=f64)
        lin = torch.as_tensor(linear) @ rest_kp
        s_rest = _unit(torch.cross(lin[15:20], lin[20:25], dim=-1))
        offset = torch.as_tensor(B_rot[base, :, 1]) - s_rest  # to the bind y-axes
        zb = torch.as_tensor(B_rot[base, :, 2])  # bind flexion axes of the base joints
        A0 = digit_frames(lin[None, :15].reshape(1, 5, 3, 3), (s_rest + offset)[None], None, 0.0, self.cos_range)
        zb = torch.where((zb * A0[0, :, 0, :, 2]).sum(-1, keepdim=True) < 0, -zb, zb)
        A_rest = digit_frames(lin[None, :15].reshape(1, 5, 3, 3), (s_rest + offset)[None], zb[None],
                              self.fallback_weight, self.cos_range)[0]  # fmt: skip
        calib = A_rest.transpose(-1, -2) @ torch.as_tensor(B_rot[dj])  # (5, 3, 3, 3)

        order = [W_, T0, *dj.reshape(-1).tolist(), *_TIPS]  # joints in the order G is built

        def buf(name, value, kind=None):
            t = torch.as_tensor(np.asarray(value))
            self.register_buffer(name, t.to(kind or dtype), persistent=False)

        buf("linear", linear)
        buf("kabsch_m", kabsch_m)
        buf("palm_mean", to_kp(palm_mean))  # (1, 21): the palm keypoints' centroid
        buf("palm_offset", palm_offset[:, None])  # (3, 1)
        palm_c = bind_palm - bind_palm.mean(0)
        sv = np.linalg.svd(palm_c, compute_uv=False)
        H0 = palm_c.T @ palm_c  # kabsch_m @ the template's own keypoints
        flat = sv[2] < FLAT_PALM * sv[0]
        buf("handedness_scale", 0.0 if flat else np.linalg.norm(H0) ** 3 / np.linalg.det(H0))
        buf("offset_fallback", np.stack([offset.numpy(), zb.numpy()], -1))  # (5, 3, 2)
        buf("calibration", calib.numpy())
        buf("bind_rot_root", B_rot[[W_, T0]])  # (2, 3, 3) wrist, thumb0
        buf("thumb0_offset", (bpos[T0] - bpos[W_])[:, None])
        buf("thumb0_scale", 1.0 / max(np.linalg.norm(bpos[T1] - bpos[W_]), 1e-9))
        buf("local_rot_T", np.swapaxes(local[:, :3, :3], -1, -2))
        buf("tip_local_rot", local[list(_TIPS), :3, :3])
        buf("eye", np.eye(3)[None, None])
        buf("ancestors", ancestors(PARENTS)[:, 1:])
        buf("kp_index", np.where(kp_of >= 0, kp_of, wrist_kp), torch.long)
        buf("perm", np.argsort(order), torch.long)
        buf("parents_ext", np.asarray(PARENTS) + 1, torch.long)  # into [I, G_0..G_21]
        buf("parents_1", np.asarray(PARENTS[1:]), torch.long)
        buf("tip_parent_slot", [3 * k + 2 for k in range(5)], torch.long)
        buf("base_parent_slot", [1, 0, 0, 0, 0], torch.long)  # thumb1 -> thumb0, MCPs -> wrist
        buf("digit_local_rot_T", np.swapaxes(local[dj, :3, :3], -1, -2))
        buf("perm_local", np.argsort([W_, *dj.reshape(-1).tolist(), T0, *_TIPS]), torch.long)
        self.calibrated = bool(np.abs(calib.numpy() - np.eye(3)).max() > 1e-6)
        self.wrist_kp = wrist_kp

        # ---- the fused path (:meth:`_solve`): digit joints in level-major order (base of
        # the 5 digits, then their middle, then their distal joints)
        lm = dj.T.reshape(-1)  # (15,) joints, level-major
        bones_lm = bones_j[[3 * d + lv for lv in range(3) for d in range(5)]]
        placed = np.eye(N_JOINTS)
        placed[T0] = placed[W_]  # thumb0 starts at the wrist; the palm fit moves it
        t1w = np.zeros((1, N_JOINTS))
        t1w[0, T1], t1w[0, W_] = 1.0, -1.0
        bone_diff = np.zeros((N_JOINTS, N_JOINTS))  # joints -> bones (joint - parent; root: 0)
        bone_diff[np.arange(1, N_JOINTS), np.arange(1, N_JOINTS)] = 1.0
        bone_diff[np.arange(1, N_JOINTS), np.asarray(PARENTS[1:])] -= 1.0
        # 120 vectors linear in the keypoints, some with their components rolled by 1 or 2:
        # left = [first plane factors (5), bones of levels 0, 1 (10)] and right = [second
        # factors (5), bones of levels 1, 2 (10)], each rolled by 1 and by 2 (left x right
        # = l1 r2 - l2 r1 are the directions of the v_d and of the middle/distal three-point
        # normals); the 15 bones negated (joint - child: the x-axes); thumb CMC - wrist (1);
        # the joints with thumb0 at the wrist (22); their bones (22)
        left, right = np.concatenate([a, bones_lm[:10]]), np.concatenate([c, bones_lm[5:]])

        def rolled(rows_j, shift):  # (K, 22) -> (63, 3K): out[:, 3r + i] = (row r . kp)[(i + s) % 3]
            return np.kron(to_kp(rows_j).T, np.eye(3)[[(i + shift) % 3 for i in range(3)]].T)

        vectors = [rolled(left, 1), rolled(left, 2), rolled(right, 1), rolled(right, 2),
                   rolled(np.concatenate([-bones_lm, t1w, placed, bone_diff @ placed, palm_mean]), 0)]  # fmt: skip
        to_n = np.einsum("ak,abm->kbm", kabsch_m, _horn_map().reshape(3, 3, 16)).reshape(3 * N_KEYPOINTS, 16)
        buf("fused_linear", np.concatenate([*vectors, to_n], 1))  # (63, 3 * 121 + 16)
        # what the palm rotation Q is needed for, linear in Q and so in Horn's u u^T:
        # [tr(u u^T) | Q thumb0 offset (3), Q offset (5, 3), Q zb (5, 3), the base joints'
        # parents' frames (Q bind_rot)^T (5, 3, 3), the wrist's local rotation B0^T Q B0,
        # Q palm offset (3)]
        parent_rot = B_rot[[T0, W_, W_, W_, W_]]
        offset_np, zb_np, B0 = offset.numpy(), zb.numpy(), B_rot[W_]

        def of_q(Q):
            return np.concatenate([Q @ (bpos[T0] - bpos[W_]), (offset_np @ Q.T).reshape(-1), (zb_np @ Q.T).reshape(-1),
                                   np.swapaxes(Q @ parent_rot, -1, -2).reshape(-1), (B0.T @ Q @ B0).reshape(-1),
                                   Q @ palm_offset])  # fmt: skip

        of_flat = np.stack([of_q(e.reshape(3, 3)) for e in np.eye(9)])  # (9, 90)
        trace = np.zeros((16, 1))
        trace[[0, 5, 10, 15]] = 1.0
        buf("fused_palm", np.concatenate([trace, _outer_to_rotation() @ of_flat], 1))  # (16, 91)
        buf("horn_shift", np.eye(4) * HORN_SHIFT)
        # local rotations from [wrist's (9), Gp_raw^T A_raw of the 15 digit joints (15 x 9)]
        # (A_raw the frames before calibration, Gp_raw the parents'): R_j = L_j^T C_p^T
        # (Gp_raw^T A_raw) C_j, C the calibration (C_p = I for a base joint's parent), one
        # linear map; the joints without a keypoint of their own get I (the bias)
        C = calib.numpy()  # (5, 3, 3, 3) digit, level
        fold = np.zeros((9 + 15 * 9, N_JOINTS * 9))
        fold[np.arange(9), 9 * W_ + np.arange(9)] = 1.0
        for i, j in enumerate(lm):
            d, lv = i % 5, i // 5
            K1 = local[j, :3, :3].T @ (C[d, lv - 1].T if lv else np.eye(3))
            for e in range(9):
                E = np.zeros(9)
                E[e] = 1.0
                fold[9 + 9 * i + e, 9 * j:9 * j + 9] = (K1 @ E.reshape(3, 3) @ C[d, lv]).reshape(-1)
        bias = np.zeros((N_JOINTS, 9))
        bias[[T0, *_TIPS]] = np.eye(3).reshape(-1)
        buf("fused_local", fold)  # (144, 198)
        buf("fused_local_bias", bias.reshape(-1))
        thumb0_place = np.zeros((N_JOINTS, 1))
        thumb0_place[T0] = 1.0 / max(np.linalg.norm(bpos[T1] - bpos[W_]), 1e-9)
        buf("thumb0_place", thumb0_place)  # joints += |T1 - W| thumb0_place Q offset
        buf("thumb0_bones", bone_diff @ thumb0_place)  # the same for the bones
        anc_full = np.zeros((N_JOINTS, N_JOINTS))
        anc_full[:, 1:] = ancestors(PARENTS)[:, 1:]
        buf("ancestors_full", anc_full)  # (22, 22), the root's column 0
        self.horn_power = horn_power(dtype)
        self.fallback_scale = 1.0 / 0.09
        # ---- the fitted solve (dhmlite.pose.fit) and the filling of missing keypoints
        self._fit_names = []
        for name, value in FitModel(hand, self.fit_settings).arrays().items():
            buf(name, value)
            self._fit_names.append(name)
        self.has_library = library is not None
        if library is not None:
            lib = np.asarray(library.detach().cpu() if torch.is_tensor(library) else library, dtype=np.float64)
            check_shape(lib, ("N", N_KEYPOINTS, 3), "library")
            check_finite(lib, "library")
            if len(lib) == 0:
                raise InputError("expected at least one pose in the library", "library")
            buf("fit_library", lib)

    def fit_buffers(self) -> dict:
        """``{name: tensor}``: the buffers :mod:`dhmlite.pose.fit` takes."""
        return {n: getattr(self, n) for n in self._fit_names}

    # ---------------------------------------------------------------- pieces
    def palm_rotation(self, keypoints: torch.Tensor) -> torch.Tensor:
        """``(B, 3, 3)`` rotation of the palm points from the bind (Kabsch, det +1)."""
        return kabsch_rotation(self.kabsch_m @ keypoints)  # H (B, 3, 3) = sum_i b_i x_i^T, both centred

    def handedness(self, keypoints: torch.Tensor) -> torch.Tensor:
        """``(B, 21, 3)`` keypoints -> ``(B,)`` the palm's handedness against the template's
        (module text): +1 for the template's palm moved, turned or scaled, -1 for its mirror
        image, 0 where the template's palm is flat (no handedness to compare)."""
        H = self.kabsch_m @ keypoints  # (B, 3, 3), as palm_rotation
        det = (torch.cross(H[:, 0], H[:, 1], dim=-1) * H[:, 2]).sum(-1)
        norm3 = (H * H).sum((-2, -1)).pow(1.5).clamp_min(torch.finfo(H.dtype).tiny)  # |H|_F^3
        return det / norm3 * self.handedness_scale

    def fill(self, keypoints: torch.Tensor, valid: torch.Tensor, bone_lengths=None) -> torch.Tensor:
        """``(B, 21, 3)`` keypoints with the rows where ``valid (B, 21)`` is False (or not
        finite) filled as the solve fills them before it starts (the pose library with
        ``method="fit"`` where the solver has one, else the bend rule of
        :func:`dhmlite.pose.fit.fill_missing`); right-hand space, no side check."""
        keypoints = torch.as_tensor(keypoints, dtype=self.linear.dtype)
        valid = torch.as_tensor(valid, dtype=torch.bool) & torch.isfinite(keypoints).all(-1)
        keypoints = torch.where(valid[..., None], keypoints, torch.zeros_like(keypoints))
        lengths = self.fit_lengths if bone_lengths is None else torch.as_tensor(bone_lengths, dtype=keypoints.dtype)
        return self._fill(keypoints, valid, lengths)

    @property
    def fills_from_library(self) -> bool:
        """Whether missing keypoints come from the pose library (``method="fit"`` with one)."""
        return self.has_library and self.method == "fit"

    def _fill(self, keypoints: torch.Tensor, valid: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """The rows of ``keypoints`` where ``valid`` is False filled: by the bend rule, or
        from the pose library (:attr:`fills_from_library`)."""
        return self._fills(keypoints, valid, lengths)[0]

    def _fills(self, keypoints: torch.Tensor, valid: torch.Tensor,
               lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
        """``(filled, rigid)``: :meth:`_fill`'s keypoints, and the bend rule's, whose palm is
        the template's rest palm moved onto the valid keypoints (what the side check reads:
        it then judges the valid keypoints alone, never a library pose's palm)."""
        rigid = fill_missing(self.fit_buffers(), keypoints, valid, lengths)
        if not self.fills_from_library:
            return rigid, rigid
        s = self.fit_settings
        return library_fill(keypoints, valid, self.fit_library, s.library_k, s.library_ridge), rigid

    def check_side(self, keypoints: torch.Tensor, side: str = "right", where="keypoints") -> None:
        """Raise :class:`InputError` (naming ``where``) if any of the ``(B, 21, 3)`` keypoints
        (as given, before mirroring) look like the other hand than ``side``: handedness of
        the right-hand (mirrored for ``side="left"``) points below ``-HANDEDNESS_MARGIN``."""
        h = self.handedness(mirror_points(keypoints) if side == "left" else keypoints)
        if bool((h < -HANDEDNESS_MARGIN).any()):
            bad = torch.nonzero(h < -HANDEDNESS_MARGIN)[:, 0].tolist()
            other = "right" if side == "left" else "left"
            frames = "" if len(keypoints) == 1 else f"frame(s) {', '.join(map(str, bad[:5]))}" + (
                f" and {len(bad) - 5} more" if len(bad) > 5 else "") + " "
            raise InputError(
                f"{frames}look{'s' if len(bad) == 1 else ''} like a {other} hand (palm handedness "
                f"{float(h[bad[0]]):.2f}; +1 is the template's {side} palm, -1 its mirror image): "
                f'pass side="{other}" (--side {other})', where)

    def palm_root(self, keypoints: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
        """``(B, 3)`` the wrist of the rigid bind palm turned by ``Q`` and moved onto its six
        keypoints in the least-squares sense: their centroid minus ``Q`` times the bind's
        wrist-to-centroid offset (Kabsch's translation)."""
        return (self.palm_mean @ keypoints)[:, 0] - (Q @ self.palm_offset)[..., 0]

    def joints_from_keypoints(self, keypoints: torch.Tensor, Q: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, 21, 3)`` keypoints -> ``(B, 22, 3)`` joints in JOINT_NAMES order, with
        ``b_r_thumb0`` placed rigidly with the palm (``Q`` from :meth:`palm_rotation`)."""
        if Q is None:
            Q = self.palm_rotation(keypoints)
        p = keypoints[:, self.kp_index]
        scale = torch.linalg.vector_norm(p[:, T1] - p[:, W_], dim=-1)[:, None, None] * self.thumb0_scale
        t0 = p[:, :1] + (Q @ self.thumb0_offset).transpose(-1, -2) * scale
        return torch.cat([p[:, :1], t0, p[:, 2:]], 1)

    def global_rotations(self, keypoints: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
        """``(B, 22, 3, 3)`` posed global joint orientations from keypoints and palm rotation."""
        lin = self.linear @ keypoints  # (B, 25, 3)
        of = Q[:, None] @ self.offset_fallback  # (B, 5, 3, 2)
        second = _unit(torch.cross(lin[:, 15:20], lin[:, 20:25], dim=-1)) + of[..., 0]
        A = digit_frames(lin[:, :15].unflatten(1, (5, 3)), second, of[..., 1], self.fallback_weight, self.cos_range)
        Gd = (A @ self.calibration).flatten(1, 2)  # (B, 15, 3, 3)
        G01 = Q[:, None] @ self.bind_rot_root  # (B, 2, 3, 3)
        Gt = Gd[:, self.tip_parent_slot] @ self.tip_local_rot
        return torch.cat([G01, Gd, Gt], 1)[:, self.perm]

    def rotations(self, keypoints: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
        """``(B, 22, 3, 3)`` local rotations, the fast path: the same as
        ``local_rotations(global_rotations(keypoints, Q))`` but with thumb0 and the tips set
        to I directly (their local rotations are I by construction)."""
        lin = self.linear @ keypoints  # (B, 25, 3)
        of = Q[:, None] @ self.offset_fallback  # (B, 5, 3, 2)
        second = _unit(torch.cross(lin[:, 15:20], lin[:, 20:25], dim=-1)) + of[..., 0]
        A = digit_frames(lin[:, :15].unflatten(1, (5, 3)), second, of[..., 1], self.fallback_weight, self.cos_range)
        if self.calibrated:
            A = A @ self.calibration
        G01 = Q[:, None] @ self.bind_rot_root  # (B, 2, 3, 3) wrist, thumb0
        Gp = torch.cat([G01[:, self.base_parent_slot, None], A[:, :, :2]], 2)  # parents' frames
        Rd = self.digit_local_rot_T @ (Gp.transpose(-1, -2) @ A)  # (B, 5, 3, 3, 3)
        Rw = self.bind_rot_root[0].transpose(0, 1) @ G01[:, :1]  # wrist: B0^T Q B0
        eye = self.eye.expand(keypoints.shape[0], 6, 3, 3)
        return torch.cat([Rw, Rd.flatten(1, 2), eye], 1)[:, self.perm_local]

    def local_rotations(self, G: torch.Tensor) -> torch.Tensor:
        """``(B, 22, 3, 3)`` global orientations -> local rotations (DESIGN.md convention)."""
        Gp = torch.cat([self.eye.expand(G.shape[0], 1, 3, 3), G], 1)[:, self.parents_ext]
        return self.local_rot_T @ (Gp.transpose(-1, -2) @ G)

    def normalize(self, joints: torch.Tensor, bone_lengths: torch.Tensor) -> torch.Tensor:
        """:func:`normalize_bone_lengths` with the solver's buffers."""
        d = _unit(joints[:, 1:] - joints[:, self.parents_1])
        return joints[:, :1] + self.ancestors @ (d * bone_lengths[..., 1:, None])

    # ---------------------------------------------------------------- forward
    def forward(self, keypoints, bone_lengths=None, side: str = "right", valid=None) -> Pose:
        ref = self.linear
        if not torch.is_tensor(keypoints):
            keypoints = torch.as_tensor(np.asarray(keypoints), dtype=ref.dtype, device=ref.device)
        if keypoints.dim() == 2:
            keypoints = keypoints[None]
        check_shape(keypoints, ("B", N_KEYPOINTS, 3), "keypoints")
        if valid is not None:
            valid = torch.as_tensor(np.asarray(valid) if not torch.is_tensor(valid) else valid, device=keypoints.device)
            if valid.dim() == 1:
                valid = valid[None]
            check_shape(valid, (keypoints.shape[0], N_KEYPOINTS), "valid")
            if valid.dtype != torch.bool:
                raise InputError(f"expected a bool mask, got {valid.dtype}", "valid")
        tracing = torch.jit.is_tracing()
        if valid is None and self.method == "closed" and not tracing and not torch.isfinite(keypoints).all():
            check_finite(keypoints, "keypoints")
        if side not in ("right", "left"):
            raise InputError(f"expected 'right' or 'left', got {side!r}", "side")
        solver = self
        if keypoints.dtype != ref.dtype or keypoints.device != ref.device:
            if not keypoints.is_floating_point():
                keypoints = keypoints.to(ref.dtype)
            solver = _converted(self, keypoints.dtype, keypoints.device)
        if bone_lengths is not None:
            bone_lengths = torch.as_tensor(bone_lengths, dtype=keypoints.dtype, device=keypoints.device)
            check_shape(bone_lengths, ("...", N_JOINTS), "bone_lengths")
            if self.method == "fit" and bone_lengths.dim() != 1:
                raise InputError(f"the fit poses one skeleton: expected (22,), got {tuple(bone_lengths.shape)}",
                                 "bone_lengths")  # fmt: skip
        if self.method == "fit" or valid is not None:
            finite = torch.isfinite(keypoints).all(-1)
            valid = finite if valid is None else valid & finite
            if not tracing and bool((valid.sum(1) < 4).any()):
                bad = torch.nonzero(valid.sum(1) < 4)[:, 0].tolist()
                raise InputError(f"frame(s) {bad[:5]} have fewer than 4 valid keypoints (need 4 to place the hand)",
                                 "valid")  # fmt: skip
        mirrored = side == "left"
        if mirrored:
            keypoints = mirror_points(keypoints)
        if (keypoints.requires_grad and torch.is_grad_enabled()) or torch.is_inference_mode_enabled():
            return solver._solve_any(keypoints, bone_lengths, mirrored, valid, side, tracing)  # (a caller in
            # inference mode gets inference tensors, as it asked for: no copies out of it)
        with torch.inference_mode():  # no autograd bookkeeping; outputs cloned out of it
            pose = solver._solve_any(keypoints, bone_lengths, mirrored, valid, side, tracing)
        return Pose(pose.rotations.clone(), pose.quaternions.clone(), pose.root.clone(), pose.joints.clone(),
                    pose.mirrored)  # fmt: skip

    def _solve_any(self, keypoints: torch.Tensor, bone_lengths, mirrored: bool, valid, side: str,
                   tracing: bool) -> Pose:  # fmt: skip
        """``keypoints`` (right-hand space) -> Pose by ``self.method``, missing keypoints
        (``valid`` False, or None: all valid) filled first; the side checked unless tracing."""
        lengths = self.fit_lengths if bone_lengths is None or bone_lengths.dim() != 1 else bone_lengths
        weight, checked = valid, keypoints
        if valid is not None:
            keypoints, checked = self._fills(keypoints, valid, lengths)
            if self.fills_from_library:  # the fills enter the fit as weak observations
                weight = torch.where(valid, 1.0, self.fit_settings.library_weight).to(keypoints.dtype)
        if not tracing:
            self.check_side(mirror_points(checked.detach()) if mirrored else checked.detach(), side)
        pose = self._solve(keypoints, bone_lengths, mirrored)
        if self.method == "closed":
            return pose
        if weight is None:
            weight = torch.ones(keypoints.shape[:2], dtype=torch.bool, device=keypoints.device)
        R, G = fit_pose(self.fit_buffers(), pose.rotations, pose.root, keypoints, weight, lengths, self.fit_settings)
        joints = G[..., :3, 3]
        return Pose(R, matrix_to_quaternion(R), joints[:, 0], joints, mirrored)

    def _solve(self, keypoints: torch.Tensor, bone_lengths, mirrored: bool) -> Pose:
        """The fused path: the same construction as :meth:`_solve_reference` (palm fit,
        :func:`digit_frames`, calibration, local rotations, thumb0, bone normalisation) in
        about 70 tensor ops for any batch: one product for everything linear in the
        keypoints, the palm's rotation by :func:`horn_outer` (no SVD) and one product for
        everything linear in it, the 15 digit frames level by level in batched ops."""
        B = keypoints.shape[0]
        lin = torch.mm(keypoints.reshape(B, 3 * N_KEYPOINTS), self.fused_linear)  # (B, 3 * 121 + 16)
        X, N = lin.split_with_sizes((363, 16), 1)
        l1, l2, r1, r2, x, t1w, p, pb, centroid = X.view(B, 121, 3).split_with_sizes((15, 15, 15, 15, 15, 1, 22, 22, 1), 1)
        # palm rotation Q (Horn, no SVD); everything needed of Q is linear in u u^T
        N = N.view(B, 4, 4)
        Y = torch.mm(horn_outer(N, self.horn_power, self.horn_shift).view(B, 16), self.fused_palm)  # (B, 1 + 90)
        trace, Y = Y.split_with_sizes((1, 90), 1)
        q_off0, off, fallback, G_base_T, R_wrist, q_palm = (Y / trace).split_with_sizes((3, 15, 15, 45, 9, 3), 1)
        # digit frames (digit_frames, level-major): v_d directions and three-point normals
        # (left x right), and the x-axes, normalised together
        Z = torch.cat([torch.addcmul(l1 * r2, l2, r1, value=-1), x], 1)  # (B, 30, 3)
        Z = Z / torch.linalg.vector_norm(Z, dim=-1, keepdim=True).clamp_min(1e-9)
        v, n3, x = Z.split_with_sizes((5, 10, 15), 1)
        nb = torch.cross(x[:, :5], v + off.view(B, 5, 3), dim=-1)  # base: x0 cross v
        fade = (_dot(nb, nb) * -self.fallback_scale).add(1).clamp_min(0)
        nb = torch.addcmul(nb, fade.square(), fallback.view(B, 5, 3), value=self.fallback_weight)
        nb = nb / torch.linalg.vector_norm(nb, dim=-1, keepdim=True).clamp_min(1e-12)
        cos = _dot(x[:, :10], x[:, 5:]).view(B, 2, 5, 1)  # bends of the middle, then the distal joints
        n3 = n3.view(B, 2, 5, 3)
        n_mid = _hinge_normal(nb, nb, n3[:, 0], cos[:, 0], self.cos_range)
        n = torch.stack([nb, n_mid, _hinge_normal(n_mid, nb, n3[:, 1], cos[:, 1], self.cos_range)], 1).view(B, 15, 3)
        z = torch.addcmul(n, _dot(n, x), x, value=-1)
        z = z / torch.linalg.vector_norm(z, dim=-1, keepdim=True).clamp_min(1e-12)
        A_T = torch.stack([x, torch.cross(z, x, dim=-1), z], -2)  # (B, 15, 3, 3) frames, transposed
        Gp_T = torch.cat([G_base_T.view(B, 1, 5, 3, 3), A_T.view(B, 3, 5, 3, 3)[:, :2]], 1)  # parents'
        rel = torch.bmm(Gp_T.view(B * 15, 3, 3), A_T.view(B * 15, 3, 3).transpose(1, 2))
        R = torch.addmm(self.fused_local_bias, torch.cat([R_wrist, rel.view(B, 135)], 1), self.fused_local)
        R = R.view(B, N_JOINTS, 3, 3)
        # joints: thumb0 moved from the wrist by Q offset |T1 - W| / |T1 - W|_bind
        scale = torch.linalg.vector_norm(t1w, dim=-1, keepdim=True)  # (B, 1, 1)
        if bone_lengths is None:
            joints = torch.addcmul(p, scale * self.thumb0_place, q_off0[:, None])
        else:
            d = torch.addcmul(pb, scale * self.thumb0_bones, q_off0[:, None])  # (B, 22, 3), root's 0
            d = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True).clamp_min(1e-9)
            lengths = (self.ancestors_full * bone_lengths.unsqueeze(-2)).expand(B, -1, -1)
            joints = torch.baddbmm(p[:, :1], lengths, d)
        if self.root_mode == "palm":  # the wrist where the rigid palm fits its keypoints best
            joints = joints + (centroid - q_palm[:, None] - p[:, :1])
        return Pose(R, matrix_to_quaternion(R), joints[:, 0], joints, mirrored)

    def _solve_reference(self, keypoints: torch.Tensor, bone_lengths, mirrored: bool) -> Pose:
        """The step-by-step construction (SVD palm fit, :meth:`rotations`,
        :meth:`joints_from_keypoints`, :meth:`normalize`): the reference :meth:`_solve` is
        tested against."""
        Q = self.palm_rotation(keypoints)
        R = self.rotations(keypoints, Q)
        joints = self.joints_from_keypoints(keypoints, Q)
        if bone_lengths is not None:
            joints = self.normalize(joints, bone_lengths)
        if self.root_mode == "palm":
            joints = joints + self.palm_root(keypoints, Q)[:, None] - joints[:, :1]
        return Pose(R, matrix_to_quaternion(R), joints[:, 0], joints, mirrored)


_CONVERTED: dict = {}


def _converted(solver: PoseSolver, dtype, device) -> PoseSolver:
    key = (id(solver), dtype, str(device))
    hit = _CONVERTED.get(key)
    if hit is None or hit[0] is not solver:
        import copy

        other = copy.copy(solver)
        other._buffers = {k: (v.to(device=device, dtype=dtype) if v.is_floating_point() else v.to(device))
                          for k, v in solver._buffers.items()}  # fmt: skip
        hit = (solver, other)
        _CONVERTED[key] = hit
    return hit[1]


def keypoints_to_pose(
    keypoints,
    bone_lengths=None,
    *,
    hand=None,
    solver: PoseSolver | None = None,
    side: str = "right",
) -> Pose:
    """Joint poses from 21 keypoints (paper section 3.3); see the module text.

    Args:
        keypoints: ``(B, 21, 3)`` (or ``(21, 3)``) mm, DeepHandMesh keypoint order
            (:data:`dhmlite.rig.hand.KEYPOINT_NAMES`: thumb tip first, wrist last).
        bone_lengths: optional ``(22,)`` mm, the bone lengths ``joints`` are normalised to
            (e.g. :func:`mean_bone_lengths` of the training poses); None keeps the input's.
        hand: the template (:class:`dhmlite.rig.hand.HandModel`) whose bind frames the local
            rotations refer to. Builds a :class:`PoseSolver` on each call: for many calls
            build one solver and pass ``solver=`` (or call it).
        solver: a prebuilt :class:`PoseSolver` (takes precedence over ``hand``).
        side: ``"right"``, or ``"left"`` to mirror a left hand into right-hand space first.
            Frames whose palm is the other hand's raise :class:`InputError`
            (:meth:`PoseSolver.check_side`).

    Returns:
        :class:`Pose` with ``rotations (B, 22, 3, 3)``, ``quaternions (B, 22, 4)``,
        ``root (B, 3)``, ``joints (B, 22, 3)``.
    """
    if solver is None:
        if hand is None:
            raise InputError("the local rotations refer to a template's bind frames: pass hand= or solver=",
                             "keypoints_to_pose")  # fmt: skip
        f64 = torch.is_tensor(keypoints) and keypoints.dtype == torch.float64
        solver = PoseSolver(hand, dtype=torch.float64 if f64 else torch.float32)
    return solver(keypoints, bone_lengths, side=side)


def keypoints_to_joints(keypoints, hand) -> torch.Tensor:
    """``(B, 21, 3)`` keypoints -> ``(B, 22, 3)`` joints in :data:`JOINT_NAMES` order, with
    ``b_r_thumb0`` placed as :class:`PoseSolver` does (rigidly with the palm of ``hand``,
    or a prebuilt solver)."""
    kp = torch.as_tensor(keypoints)
    if not kp.is_floating_point():
        kp = kp.double()
    solver = hand if isinstance(hand, PoseSolver) else PoseSolver(hand, dtype=kp.dtype)
    if kp.dim() == 2:
        kp = kp[None]
    check_shape(kp, ("B", N_KEYPOINTS, 3), "keypoints")
    if kp.dtype != solver.linear.dtype or kp.device != solver.linear.device:
        solver = _converted(solver, kp.dtype, kp.device)
    return solver.joints_from_keypoints(kp)


def mean_bone_lengths(keypoints, hand=None, valid=None) -> torch.Tensor:
    """Mean length of each bone over poses: ``(N, 21, 3)`` keypoints (mm) -> ``(22,)`` mm.

    Indexed as :data:`JOINT_NAMES` (each joint's distance to its parent, 0 for the root).
    ``b_r_thumb0`` has no keypoint: with ``hand`` (template or :class:`PoseSolver`) it is
    placed as :class:`PoseSolver` places it; without, at the midpoint of the wrist and the
    thumb CMC. ``valid (N, 21)`` optional: a bone counts in a pose only where both of its
    keypoints are valid.
    """
    kp = torch.as_tensor(np.asarray(keypoints) if not torch.is_tensor(keypoints) else keypoints)
    if not kp.is_floating_point():
        kp = kp.double()
    check_shape(kp, ("N", N_KEYPOINTS, 3), "keypoints")
    check_finite(kp, "keypoints")
    if len(kp) == 0:
        raise InputError("need at least one pose", "keypoints")
    if hand is not None:
        joints = keypoints_to_joints(kp, hand)
    else:
        idx = [KEYPOINT_TO_JOINT.index(j) if j in KEYPOINT_TO_JOINT else 0 for j in range(N_JOINTS)]
        joints = kp[:, idx].clone()
        joints[:, T0] = 0.5 * (joints[:, W_] + joints[:, T1])
    lengths = bone_lengths_of(joints)  # (N, 22)
    if valid is None:
        return lengths.mean(0)
    v = torch.as_tensor(np.asarray(valid), dtype=torch.bool)
    check_shape(v, (kp.shape[0], N_KEYPOINTS), "valid")
    jv = v[:, [KEYPOINT_TO_JOINT.index(j) if j in KEYPOINT_TO_JOINT else KEYPOINT_TO_JOINT.index(W_)
               for j in range(N_JOINTS)]]  # fmt: skip
    jv[:, T0] = v[:, KEYPOINT_TO_JOINT.index(W_)] & v[:, KEYPOINT_TO_JOINT.index(T1)]
    par = torch.as_tensor([max(p, 0) for p in PARENTS])
    ok = (jv & jv[:, par]).to(lengths.dtype)
    ok[:, 0] = 1
    count = ok.sum(0)
    if (count[1:] == 0).any():
        bad = JOINT_NAMES[int(torch.nonzero(count == 0)[0])]
        raise InputError(f"no pose has both keypoints of the bone ending at {bad}", "valid")
    return (lengths * ok).sum(0) / count


def flexion_angles(rotations: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` local rotations -> ``(...)`` flexion angle in radians:
    ``atan2(R[1, 0], R[0, 0])``, the angle about z by which the rotation turns the joint's
    x-axis (negative = towards the palmar side under the contract's frames)."""
    check_shape(rotations, ("...", 3, 3), "rotations")
    return torch.atan2(rotations[..., 1, 0], rotations[..., 0, 0])


def bone_direction_errors(pose: Pose, hand, reference_joints, bone_lengths=None) -> torch.Tensor:
    """How well forward kinematics of a pose reproduces observed bones, in degrees.

    Args:
        pose: from :func:`keypoints_to_pose` for ``hand``.
        hand: the template (:class:`dhmlite.rig.hand.HandModel`) the rotations refer to.
        reference_joints: ``(B, 22, 3)`` mm joints to compare with (e.g. the true joints,
            or ``pose.joints``); only bone directions are compared.
        bone_lengths: optional ``(22,)`` mm: FK runs on ``hand.with_bone_lengths(...)``
            (directions do not depend on it unless the bind bones are not along x).

    Returns:
        ``(B, 21)`` angle between each FK bone (joints 1..21 to their parents, in
        JOINT_NAMES order) and the same bone of ``reference_joints``.
    """
    h = hand if bone_lengths is None else hand.with_bone_lengths(np.asarray(torch.as_tensor(bone_lengths).cpu(), dtype=np.float64))
    R = pose.rotations
    bind = torch.as_tensor(h.bind, dtype=R.dtype, device=R.device)
    joints = forward_kinematics(R, bind, h.parents, pose.root)[:, :, :3, 3]
    ref = torch.as_tensor(reference_joints, dtype=R.dtype, device=R.device)
    check_shape(ref, (R.shape[0], N_JOINTS, 3), "reference_joints")
    par = _PARENTS_T.to(R.device)
    a, b = joints[:, 1:] - joints[:, par], ref[:, 1:] - ref[:, par]
    cross = torch.linalg.vector_norm(torch.cross(a, b, dim=-1), dim=-1)
    return torch.rad2deg(torch.atan2(cross, (a * b).sum(-1)))
