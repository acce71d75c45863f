"""The subject's skeleton from its keypoints: where the joints sit in the rest pose.

The paper normalises the template's bone lengths to the subject's mean bone lengths over
its keypoint frames. Two things are lost that way:

- **The mean of a noisy length is too long.** With keypoints off by ``sigma`` mm per
  coordinate, ``E |x_c - x_p|^2 = L^2 + 6 sigma^2``: on a 20 mm phalanx and 2 mm noise,
  the mean length is about 0.6 mm long, and a finger of four such bones ends 2 mm beyond
  its tip.
- **A length is not a place.** The metacarpal heads (the MCP joints) and the thumb's base
  sit where the subject's palm puts them: a wider palm moves them sideways, which bone
  lengths along the template's directions cannot say.

:func:`fit_skeleton` alternates the pose and the skeleton, the way a motion-capture
calibration fits a subject's skeleton to its markers: every frame's pose is solved
(:class:`~dhmlite.pose.solver.PoseSolver`, ``method="fit"`` by default, whose hinges and
joint limits leave a joint far fewer degrees of freedom than its keypoint has); then each
observed bone ``x_j - x_parent`` is carried into its parent's rest frame by the parent's
solved world rotation and averaged over the frames. A palm point (the four finger bases and
the thumb's CMC, measured from the wrist: ``b_r_thumb0`` has no keypoint and never turns, so
it moves no keypoint) keeps the whole averaged vector: the palm's layout. Any other bone keeps
its bind direction and takes the least-squares length along its solved direction,
``mean_i (x_j - x_p)_i . u_i``: a projection, not a norm, so noise across the bone does not
lengthen it. The palm layout is then turned about the wrist so that its hand frame is the
template's, so the skeleton cannot turn as a whole, and the wrist stays where it is.

The keypoints cannot tell a turned palm layout from a turned wrist, so that turn is a
convention, and the one kept is anatomical: the hand's frame is the axis from the wrist to
the middle finger's base and the palm's plane through it, the plane that also holds the
line from the pinky's base to the index's (:func:`hand_frame`). A subject whose bones are
longer or shorter than the template's and whose palm is wider or narrower, with the joint
frames kept (as the studio draws its subjects), has the template's hand frame, so it
comes back without a turn. A least-squares fit of the palm points' positions (Kabsch)
reads uneven changes as a turn: 0.17 degrees on the studio's subject, which put its
knuckles 0.2 to 0.3 mm from the true ones at the true poses (0.04 to 0.12 with the hand
frame).
"""

from __future__ import annotations

import numpy as np
import torch

from dhmlite.checks import check_finite, check_shape
from dhmlite.errors import InputError
from dhmlite.pose.solver import PoseSolver, keypoints_to_joints, mean_bone_lengths
from dhmlite.rig.hand import DIGITS, KEYPOINT_TO_JOINT, N_JOINTS, N_KEYPOINTS, PARENTS, tree_levels
from dhmlite.rig.kinematics import forward_kinematics, kabsch_rotation

#: the fewest frames a skeleton is fitted to; a bone seen in fewer keeps its place
MIN_FRAMES = 5


def fit_skeleton(keypoints, hand, valid=None, iterations: int = 4, method: str = "fit"):
    """The template ``hand`` with its rest joints moved to the subject's skeleton, fitted to
    ``keypoints (N, 21, 3)`` mm of ``N >= 5`` frames of one right hand (the module text).

    ``valid (N, 21)`` bool, optional: a bone counts in a frame only where both of its
    keypoints are valid. ``iterations``: pose / skeleton alternations (the first starts from
    ``hand.with_bone_lengths(mean_bone_lengths(...))``, the paper's normalisation).
    ``method``: the pose solve each iteration uses (``"fit"`` or ``"closed"``).

    Returns ``(HandModel, report)``: the template with the fitted joints (its
    ``bone_lengths()`` the subject's lengths), and ``{"iterations", "rms_mm"}``, the
    keypoints' RMS residual against the posed skeleton at each iteration.
    """
    kp = torch.as_tensor(np.asarray(keypoints), dtype=torch.float64)
    check_shape(kp, ("N", N_KEYPOINTS, 3), "keypoints")
    if len(kp) < MIN_FRAMES:
        raise InputError(f"need at least {MIN_FRAMES} frames to fit a skeleton, got {len(kp)}", "keypoints")
    if valid is None:
        check_finite(kp, "keypoints")
        v = torch.ones(kp.shape[:2], dtype=torch.bool)
    else:
        v = torch.as_tensor(np.asarray(valid), dtype=torch.bool) & torch.isfinite(kp).all(-1)
        check_shape(v, (len(kp), N_KEYPOINTS), "valid")
    if int(iterations) < 1:
        raise InputError(f"expected an integer >= 1, got {iterations!r}", "iterations")
    par = np.asarray(PARENTS)
    levels = tree_levels(par)
    kp_filled = torch.where(v[..., None], kp, torch.zeros_like(kp))
    current = hand.with_bone_lengths(mean_bone_lengths(kp_filled, hand, valid=v.numpy()).numpy())
    base = hand.joint_positions
    # joints without a keypoint (b_r_thumb0): never rotated by the solve, so where they sit
    # moves no keypoint; they keep their place beside the wrist
    placed = {j for j in range(N_JOINTS) if j not in KEYPOINT_TO_JOINT}
    direction = np.zeros_like(base)  # each bone's bind direction (the template's)
    direction[1:] = base[1:] - base[par[1:]]
    direction[1:] /= np.maximum(np.linalg.norm(direction[1:], axis=1, keepdims=True), 1e-12)
    jv = _joint_valid(v)
    rms = []
    for _ in range(int(iterations)):
        solver = PoseSolver(current, dtype=torch.float64, method=method)
        pose = solver(torch.where(v[..., None], kp, torch.full_like(kp, float("nan"))) if method == "fit" else kp,
                      valid=v)
        G = forward_kinematics(pose.rotations, torch.as_tensor(current.bind), PARENTS, pose.root)
        obs = keypoints_to_joints(torch.where(v[..., None], kp, pose.joints[:, list(KEYPOINT_TO_JOINT)]), current)
        rms.append(float(torch.sqrt(((G[:, :, :3, 3] - obs)[jv] ** 2).sum(-1).mean())))
        palm, lengths = {}, {}
        for j in range(1, N_JOINTS):
            q = int(par[j])
            if j in placed:
                continue
            # a palm point's place is measured from the wrist, in the wrist's rest frame
            q = 0 if (q == 0 or q in placed) else q
            ok = (jv[:, j] & jv[:, q]).numpy()
            if ok.sum() < MIN_FRAMES:  # too few observations: the bone as it is
                continue
            d = (obs[ok, j] - obs[ok, q]).numpy()  # (n, 3) world
            rest = np.einsum("ab,ncb,nc->na", hand.bind[q, :3, :3], G[ok, q, :3, :3].numpy(), d)
            if q == 0:
                palm[j] = rest.mean(0)  # from the wrist, in its rest frame
            else:
                lengths[j] = max(float((rest @ direction[j]).mean()), 1e-3)
        current = hand.with_joint_positions(_assemble(current.joint_positions, base, direction, palm, lengths, levels))
    return current, {"iterations": int(iterations), "rms_mm": rms}


def _joint_valid(v: torch.Tensor) -> torch.Tensor:
    """``(N, 22)``: which joints are observed (``b_r_thumb0`` where the wrist and the
    thumb's CMC keypoints both are, as :class:`PoseSolver` places it from them)."""
    out = torch.zeros(len(v), N_JOINTS, dtype=torch.bool)
    for k, j in enumerate(KEYPOINT_TO_JOINT):
        out[:, j] = v[:, k]
    for j in range(N_JOINTS):
        if j not in KEYPOINT_TO_JOINT:  # b_r_thumb0: from the wrist and its child, the CMC
            child = [c for c in range(N_JOINTS) if PARENTS[c] == j]
            out[:, j] = out[:, 0] & out[:, child].all(-1)
    return out


#: the digits' bases that make the hand frame: its axis toward the middle finger's, its
#: breadth from the pinky's to the index's
HAND_FRAME_JOINTS = (DIGITS["middle"][0], DIGITS["pinky"][0], DIGITS["index"][0])


def hand_frame(middle, pinky, index) -> np.ndarray:
    """``(3, 3)`` rotation whose columns are the hand frame of the digits' bases ``middle,
    pinky, index (3,)`` measured from the wrist: the unit axis toward the middle finger's
    base, the breadth (pinky's base to index's) made orthogonal to it, and their normal."""
    u = np.asarray(middle, np.float64)
    u = u / max(np.linalg.norm(u), 1e-12)
    b = np.asarray(index, np.float64) - np.asarray(pinky, np.float64)
    n = np.cross(u, b)
    n = n / max(np.linalg.norm(n), 1e-12)
    return np.stack([u, np.cross(n, u), n], axis=1)


def _turn(palm: dict, base: np.ndarray) -> np.ndarray:
    """``(3, 3)``: the turn about the wrist that takes the fitted palm layout's hand frame
    onto the template's (:func:`hand_frame`); where one of its three bases went unfitted,
    the least-squares turn of the palm points that were (Kabsch)."""
    if all(j in palm for j in HAND_FRAME_JOINTS):
        return hand_frame(*(base[j] - base[0] for j in HAND_FRAME_JOINTS)) @ hand_frame(
            *(palm[j] for j in HAND_FRAME_JOINTS)).T
    points = sorted(palm)
    a = np.stack([palm[j] for j in points])
    b = base[points] - base[0]
    return kabsch_rotation(torch.as_tensor(a.T @ b)).numpy()  # maps a onto b


def _assemble(current, base, direction, palm, lengths, levels) -> np.ndarray:
    """Rest joints from the fitted bones: ``palm {j: (3,)}`` the palm points' offsets from
    the wrist (its children, and a joint whose parent has no keypoint: the thumb's CMC),
    turned about the wrist so that their hand frame is the template's ``base`` layout's
    (:func:`_turn`: the skeleton does not turn as a whole), ``lengths {j: mm}`` the other bones along their bind
    ``direction``; a bone in neither keeps its ``current`` offset (a joint without a
    keypoint, turned with the palm)."""
    par = np.asarray(PARENTS)
    Q = _turn(palm, base)
    new = current.copy()
    new[0] = base[0]
    for level in levels[1:]:
        for j in level:
            q = par[j]
            if j in palm:
                new[j] = new[0] + Q @ palm[j]
            elif j in lengths:
                new[j] = new[q] + direction[j] * lengths[j]
            elif q == 0:
                new[j] = new[0] + Q @ (current[j] - current[0])
            else:
                new[j] = new[q] + (current[j] - current[q])
    return new
