"""Continuity of the closed-form solve (issue 22, item 1): no local rotation turns by more
than 30 degrees between consecutive frames whose keypoints move less than 10 mm, on
synthetic sequences that pass every digit (the thumb included) through straight and 20
degrees of hyperextension, with and without noise, on a digit whose three-point plane
turns through the perpendicular of its base plane, and on the real captures in
../shared/data/real (skipped where absent)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dhmlite.pose.solver import DIGIT_JOINTS, PoseSolver, digit_frames
from dhmlite.rig.hand import JOINT_NAMES, PARENTS, HandModel
from tests.pose.test_solver import make_hand, pose_keypoints, rotation_angle, ry, rz

MAX_TURN_DEG = 30.0
STILL_MM = 10.0


def rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def jumps(rotations: torch.Tensor, keypoints: torch.Tensor) -> tuple[int, float]:
    """Consecutive-frame pairs where some local rotation turns by > 30 degrees while no
    keypoint moves 10 mm, and the largest such turn (scipy's rotation angle)."""
    turn = rotation_angle(rotations[:-1], rotations[1:])  # (T - 1, 22) degrees
    move = torch.linalg.vector_norm(keypoints[1:] - keypoints[:-1], dim=-1).amax(-1)
    still = turn[move < STILL_MM]
    return int((still > MAX_TURN_DEG).any(-1).sum()), float(still.max()) if len(still) else 0.0


def digit_sweep(digit: int, abduction: float, roll: float, seed: int, n: int = 241) -> np.ndarray:
    """``(n, 22, 3, 3)``: one digit's joints flex from 80 degrees through straight to 20
    degrees of hyperextension and back, 1 degree a frame (its base abducted and turned about
    its bone by ``roll``); the other digits hold random flexions, the wrist a random turn."""
    rng = np.random.default_rng(seed)
    R = np.tile(np.eye(3), (n, 22, 1, 1))
    R[:, 0] = rx(rng.uniform(-1, 1)) @ ry(rng.uniform(-1, 1))
    for e, joints in enumerate(DIGIT_JOINTS):
        if e != digit:
            R[:, joints[0]] = ry(rng.uniform(-0.2, 0.2)) @ rz(-rng.uniform(0, 1.2))
            for j in joints[1:]:
                R[:, j] = rz(-rng.uniform(0, 1.2))
    half = np.linspace(-80, 20, n // 2 + 1)
    flex = np.deg2rad(np.concatenate([half, half[::-1][1:]]))[:n]
    joints = DIGIT_JOINTS[digit]
    for t, a in enumerate(flex):
        R[t, joints[0]] = ry(abduction) @ rz(a) @ rx(roll)
        R[t, joints[1]] = R[t, joints[2]] = rz(a)
    return R


@pytest.fixture(scope="module")
def hands():
    from dhmlite.synth.skeleton import template_bind

    synth = HandModel(np.zeros((0, 3)), np.zeros((0, 3), int), JOINT_NAMES, PARENTS, template_bind(),
                      np.zeros((0, 22)))  # fmt: skip
    return {"test": make_hand(), "synth": synth}


@pytest.mark.parametrize("method", ["closed", "fit"])
@pytest.mark.parametrize("noise", [0.0, 0.3])
@pytest.mark.parametrize("digit", range(5), ids=["thumb", "index", "middle", "ring", "pinky"])
def test_digit_through_straight_and_hyperextension_never_jumps(hands, digit, noise, method):
    """The paper's closed form and the fit (``decode``'s default)."""
    g = torch.Generator().manual_seed(digit)
    for name, hand in hands.items():
        solver = PoseSolver(hand, dtype=torch.float64, method=method)
        for k, (abduction, roll) in enumerate([(0.0, 0.0), (0.3, 0.2), (-0.3, 0.5)]):
            R = digit_sweep(digit, abduction, roll, seed=10 * digit + k)
            kp, _ = pose_keypoints(hand, R)
            kp = kp + noise * torch.randn(kp.shape, generator=g, dtype=kp.dtype)
            bad, worst = jumps(solver(kp).rotations, kp)
            assert bad == 0, f"{name} hand, abduction {abduction}, roll {roll}: {bad} jumps, up to {worst:.1f} deg"
            if noise == 0:  # and where it is exact, it stays exact: hinges are recovered
                assert worst < 10


def test_three_point_plane_through_the_perpendicular_does_not_flip():
    """A joint bent by 50 degrees whose bend plane turns, 0.2 degrees a step, through the
    perpendicular of its base plane, where flexion and hyperextension look alike: the
    frame hands over through the parent's plane instead of turning inside out (this
    flipped by 180 degrees before)."""
    n = 301
    tilt = torch.deg2rad(torch.linspace(60, 120, n, dtype=torch.float64))
    bend = np.deg2rad(50)
    bones = torch.zeros(n, 5, 3, 3, dtype=torch.float64)
    bones[..., 0, :] = torch.tensor([0, 1.0, 0])  # base bone along y; its plane normal is x
    d = torch.stack([np.sin(bend) * torch.sin(tilt), torch.full_like(tilt, np.cos(bend)), np.sin(bend) * torch.cos(tilt)], -1)
    bones[..., 1, :] = bones[..., 2, :] = d[:, None]
    second = torch.tensor([0, 0, -1.0], dtype=torch.float64).expand(n, 5, 3)
    A = digit_frames(bones, second)
    assert torch.allclose(A[:, 0, 0, :, 2], torch.tensor([1.0, 0, 0], dtype=torch.float64))
    step = rotation_angle(A[:-1, :, 1], A[1:, :, 1])
    assert step.max() < 5, f"the middle frame turns by {step.max():.1f} deg in one step"
    # away from the perpendicular the three-point plane is taken as it is (signed like the base)
    z = A[:, 0, 1, :, 2]
    far = (tilt - np.pi / 2).abs() > np.deg2rad(10)
    c = torch.cross(bones[:, 0, 0], bones[:, 0, 1], dim=-1)
    c = c / c.norm(dim=-1, keepdim=True) * torch.sign(c[:, :1])
    assert torch.allclose(z[far], c[far], atol=1e-9)


def test_fused_and_reference_agree_on_the_sweeps(hands):
    hand = hands["test"]
    solver = PoseSolver(hand, dtype=torch.float64)
    R = np.concatenate([digit_sweep(d, 0.2, 0.5, seed=d, n=61) for d in range(5)])
    kp, _ = pose_keypoints(hand, R)
    kp = kp + 0.3 * torch.randn(kp.shape, generator=torch.Generator().manual_seed(3), dtype=kp.dtype)
    fused, ref = solver._solve(kp, None, False), solver._solve_reference(kp, None, False)
    assert (fused.rotations - ref.rotations).abs().max() < 1e-9


def _captures():
    from dhmlite.io.realdata import real_data_dir

    real = real_data_dir()
    folder = None if real is None else real / "keypoints"
    return sorted(folder.glob("*.npz")) if folder is not None and folder.is_dir() else []


@pytest.mark.parametrize("method", ["closed", "fit"])
@pytest.mark.parametrize("path", _captures() or [None], ids=lambda p: "none" if p is None else p.stem)
def test_real_captures_never_jump(hands, path, method):
    if path is None:
        pytest.skip("../shared/data/real/keypoints is absent")
    from dhmlite.io.realdata import load_real_keypoints

    kp = torch.as_tensor(load_real_keypoints(path).keypoints, dtype=torch.float64)
    for name, hand in hands.items():
        bad, worst = jumps(PoseSolver(hand, dtype=torch.float64, method=method)(kp).rotations, kp)
        assert bad == 0, f"{path.stem} on the {name} hand: {bad} jumps, up to {worst:.1f} deg"
