"""fit_skeleton (dhmlite.pose.skeleton): a known skeleton recovered from its keypoints
(exactly without noise; with 2 mm noise far closer than the paper's mean bone lengths,
whose bias toward longer bones it does not share), input errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dhmlite.errors import InputError
from dhmlite.pose.skeleton import fit_skeleton
from dhmlite.pose.solver import mean_bone_lengths
from dhmlite.rig.hand import DIGITS, KEYPOINT_TO_JOINT, PARENTS
from tests.pose.test_fit import anatomical_pose
from tests.pose.test_solver import make_hand, pose_keypoints

OBSERVED = list(KEYPOINT_TO_JOINT)  # b_r_thumb0 has no keypoint: it is placed, not observed


def subject_of(template, seed: int = 0):
    """A different skeleton with the template's joint frames: every bone 0.92-1.08x as long,
    and the digits' bases (the wrist's children) moved by up to 2 mm across the palm."""
    rng = np.random.default_rng(seed)
    par = np.asarray(PARENTS)
    hand = template.with_bone_lengths(template.bone_lengths() * rng.uniform(0.92, 1.08, len(par)))
    p = hand.joint_positions.copy()
    kids = np.flatnonzero(par == 0)
    shift = np.zeros_like(p)
    shift[kids] = rng.uniform(-2, 2, (len(kids), 3)) * np.array([1.0, 0.2, 1.0])
    for j in range(1, len(par)):  # a base carries its digit with it
        k = j
        while par[k] != 0:
            k = par[k]
        p[j] += shift[k]
    # the palm's layout is known up to a turn about the wrist (the wrist's orientation is
    # read from it): take the one whose hand frame (the axis to the middle finger's base, the
    # palm's plane) is the template's, as fit_skeleton does
    palm = [j for j in np.flatnonzero(par == 0) if j in KEYPOINT_TO_JOINT] + [int(np.flatnonzero(par == 1)[0])]
    Q = _frame(template.joint_positions) @ _frame(p).T
    move = (p[0] + (p[palm] - p[0]) @ Q.T) - p[palm]
    for i, j in enumerate(palm):  # each palm point carries its digit
        sub = [c for c in range(len(par)) if _below(c, j)]
        p[sub] += move[i]
    return hand.with_joint_positions(p)


def _frame(p: np.ndarray) -> np.ndarray:
    """The hand frame of rest joints ``p (22, 3)``, written out here as the reference."""
    middle, pinky, index = (p[DIGITS[d][0]] - p[0] for d in ("middle", "pinky", "index"))
    u = middle / np.linalg.norm(middle)
    n = np.cross(u, index - pinky)
    n /= np.linalg.norm(n)
    return np.column_stack([u, np.cross(n, u), n])


def _below(c: int, j: int) -> bool:
    while c > 0:
        if c == j:
            return True
        c = PARENTS[c]
    return False


@pytest.fixture(scope="module")
def template():
    return make_hand()


def joint_error(a, b) -> float:
    return float(np.linalg.norm(a.joint_positions[OBSERVED] - b.joint_positions[OBSERVED], axis=1).mean())


def test_exact_keypoints_give_the_skeleton(template):
    truth = subject_of(template)
    R, root = anatomical_pose(40, seed=1)
    kp, _ = pose_keypoints(truth, R, root)
    fitted, report = fit_skeleton(kp.numpy(), template, iterations=6)
    assert joint_error(fitted, truth) < 0.05, joint_error(fitted, truth)
    assert report["rms_mm"][-1] < 0.05
    start = template.with_bone_lengths(mean_bone_lengths(kp, template).numpy())
    assert joint_error(start, truth) > 0.5  # the lengths alone do not place the bases


def test_a_subject_drawn_as_the_studio_draws_comes_back_unturned(template):
    """Bones 0.92-1.08x as long and a palm 0.9-1.1x as wide, the joint frames kept (the
    studio's subjects): its hand frame is the template's, so exact keypoints give its joints
    back. A least-squares turn of the palm points' positions (Kabsch, the reference written
    out here) reads the uneven changes as a turn that moves them."""
    par = np.asarray(PARENTS)
    palm = [j for j in np.flatnonzero(par == 0) if j in KEYPOINT_TO_JOINT] + [int(np.flatnonzero(par == 1)[0])]
    moved = []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        scale = np.ones(len(PARENTS))
        scale[1:] = rng.uniform(0.92, 1.08, len(PARENTS) - 1)
        truth = template.with_bone_lengths(template.bone_lengths() * scale).with_palm_width(rng.uniform(0.9, 1.1))
        R, root = anatomical_pose(40, seed=seed + 10)
        kp, _ = pose_keypoints(truth, R, root)
        fitted, _ = fit_skeleton(kp.numpy(), template, iterations=6)
        assert joint_error(fitted, truth) < 0.1, (seed, joint_error(fitted, truth))
        a = truth.joint_positions[palm] - truth.joint_positions[0]
        b = template.joint_positions[palm] - template.joint_positions[0]
        U, _, Vt = np.linalg.svd(a.T @ b)
        Q = Vt.T @ np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))]) @ U.T
        moved.append(np.linalg.norm(a @ Q.T - a, axis=1).max())
    assert max(moved) > 0.1, moved  # what a positional fit would have turned them by, mm


def test_noisy_keypoints_beat_mean_bone_lengths(template):
    """2 mm of noise per coordinate: the mean of a noisy length is too long (E|d + n|^2 =
    L^2 + 6 sigma^2); the fit's lengths are not, and it places the digits' bases."""
    truth = subject_of(template, seed=2)
    R, root = anatomical_pose(150, seed=3)
    kp, _ = pose_keypoints(truth, R, root)
    noisy = kp.numpy() + np.random.default_rng(4).normal(0, 2.0, kp.shape)
    fitted, _ = fit_skeleton(noisy, template)
    mean = template.with_bone_lengths(mean_bone_lengths(torch.as_tensor(noisy), template).numpy())
    tips = [j for j in range(len(PARENTS)) if j not in PARENTS]
    long_by = (mean.bone_lengths() - truth.bone_lengths())[tips].mean()
    fit_by = (fitted.bone_lengths() - truth.bone_lengths())[tips].mean()
    assert long_by > 0.3 and abs(fit_by) < 0.75 * long_by, (long_by, fit_by)  # a hinge still follows its tip's noise in its plane
    assert joint_error(fitted, truth) < 0.5 * joint_error(mean, truth), (joint_error(fitted, truth),
                                                                        joint_error(mean, truth))
    assert np.allclose(fitted.joint_positions[0], template.joint_positions[0])  # the wrist stays


def test_missing_keypoints_are_left_out(template):
    truth = subject_of(template, seed=5)
    R, root = anatomical_pose(40, seed=6)
    kp, _ = pose_keypoints(truth, R, root)
    kp = kp.numpy().copy()
    valid = np.ones(kp.shape[:2], bool)
    valid[::3, 8] = False
    kp[~valid] = 1e6  # garbage where invalid: must not be read
    fitted, _ = fit_skeleton(kp, template, valid=valid, iterations=6)
    assert joint_error(fitted, truth) < 0.05


def test_bad_input(template):
    R, root = anatomical_pose(4)
    kp, _ = pose_keypoints(template, R, root)
    with pytest.raises(InputError, match="at least 5 frames"):
        fit_skeleton(kp.numpy(), template)
    R, root = anatomical_pose(8)
    kp, _ = pose_keypoints(template, R, root)
    with pytest.raises(InputError, match="iterations"):
        fit_skeleton(kp.numpy(), template, iterations=0)
    with pytest.raises(InputError):
        fit_skeleton(kp.numpy()[:, :20], template)
