"""The fused pose path (PoseSolver._solve: one product for everything linear in the
keypoints, Horn's palm fit by matrix squaring, batched frames) against the step-by-step
reference (_solve_reference: SVD Kabsch, digit_frames, per-piece products), and the
SVD-free palm fit (horn_outer, composed below as the fused path does) against the SVD
Kabsch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dhmlite.pose.solver import (
    PoseSolver,
    _horn_map,
    _outer_to_rotation,
    bone_lengths_of,
    horn_outer,
    horn_power,
)
from dhmlite.rig.kinematics import kabsch_rotation, quaternion_to_matrix
from tests.pose.test_solver import contract_bind, skeleton_joints  # noqa: F401  (the test hand)


@pytest.fixture(scope="module")
def hands():
    from dhmlite.rig.hand import JOINT_NAMES, PARENTS, HandModel
    from dhmlite.runtime.fast import stand_in_hand

    p = skeleton_joints()
    contract = HandModel(np.zeros((0, 3)), np.zeros((0, 3), int), JOINT_NAMES, PARENTS, contract_bind(p),
                         np.zeros((0, 22)))  # fmt: skip
    return {"contract": contract, "stand-in": stand_in_hand(500)}  # calibrated and not


def kabsch(source, target):
    """The SVD fit of two centred point sets (the library's kabsch_rotation)."""
    s = source - source.mean(-2, keepdim=True)
    t = target - target.mean(-2, keepdim=True)
    return kabsch_rotation(s.transpose(-1, -2) @ t)


def horn_kabsch(H: torch.Tensor, power: tuple[int, ...] | None = None) -> torch.Tensor:
    """The rotation ``Q (B, 3, 3)`` maximising ``tr(Q H)`` for ``H (B, 3, 3) = sum_i b_i
    x_i^T`` (both point sets centred; Q maps the b_i onto the x_i, det Q = +1): what
    :func:`kabsch` returns, by a fixed number of 4 x 4 matrix products (:func:`horn_outer`,
    no SVD, exports to ONNX), the rotation read off ``u u^T`` linearly (no sign to choose).
    ``power`` defaults to :func:`horn_power` of the dtype."""
    power = horn_power(H.dtype) if power is None else power
    to_n = torch.as_tensor(_horn_map(), dtype=H.dtype, device=H.device)
    to_r = torch.as_tensor(_outer_to_rotation(), dtype=H.dtype, device=H.device)
    P = horn_outer((H.reshape(-1, 9) @ to_n).view(-1, 4, 4), power).reshape(-1, 16)
    tr = P[:, [0, 5, 10, 15]].sum(-1, keepdim=True)
    return ((P @ to_r) / tr).view(*H.shape[:-2], 3, 3)


def _keypoints(hand, n, dtype, seed, noise=6.0):
    from dhmlite.rig.hand import KEYPOINT_TO_JOINT

    g = torch.Generator().manual_seed(seed)
    rest = torch.as_tensor(np.asarray(hand.joint_positions)[list(KEYPOINT_TO_JOINT)], dtype=dtype)
    turn = quaternion_to_matrix(torch.randn(n, 4, generator=g, dtype=dtype))
    return (rest + torch.randn(n, 21, 3, generator=g, dtype=dtype) * noise) @ turn.transpose(-1, -2) * 1.3 + 40


@pytest.mark.parametrize("name", ["contract", "stand-in"])
def test_fused_solve_matches_the_reference(hands, name):
    hand = hands[name]
    for dtype, tol_r, tol_j in ((torch.float64, 1e-10, 1e-9), (torch.float32, 1e-4, 1e-3)):
        solver = PoseSolver(hand, dtype=dtype)
        kp = _keypoints(hand, 300, dtype, 0)
        L = bone_lengths_of(torch.as_tensor(np.asarray(hand.joint_positions), dtype=dtype)[None])[0] * 0.9
        with torch.no_grad():
            for lengths in (None, L, L.expand(300, -1)):
                got = solver._solve(kp, lengths, False)
                ref = solver._solve_reference(kp, lengths, False)
                dr = (got.rotations - ref.rotations).abs().max()
                dq = (got.quaternions - ref.quaternions).abs().max()
                dj = (got.joints - ref.joints).abs().max()
                assert dr < tol_r and dq < tol_r, (name, dtype, float(dr), float(dq))
                assert dj < tol_j, (name, dtype, float(dj))
                assert torch.equal(got.root, got.joints[:, 0])


def test_fused_solve_float32_is_as_close_to_float64_as_the_reference(hands):
    hand = hands["contract"]
    kp = _keypoints(hand, 1000, torch.float64, 1)
    s32, s64 = PoseSolver(hand), PoseSolver(hand, dtype=torch.float64)
    with torch.no_grad():
        truth = s64._solve_reference(kp.float().double(), None, False).rotations
        new = (s32._solve(kp.float(), None, False).rotations.double() - truth).abs()
        old = (s32._solve_reference(kp.float(), None, False).rotations.double() - truth).abs()
    assert new.mean() < 1.5 * old.mean() and new.max() < 2 * old.max() + 1e-6


def test_fused_solve_gradients_flow(hands):
    solver = PoseSolver(hands["contract"], dtype=torch.float64)
    kp = _keypoints(hands["contract"], 2, torch.float64, 2).requires_grad_()
    # the fused path's Jacobian (solver(kp) with a gradient) against central differences
    lengths = bone_lengths_of(solver._solve_reference(kp.detach(), None, False).joints) * 1.1

    def pose(k):
        p = solver(k)
        q = solver(k, bone_lengths=lengths)
        return p.quaternions, p.joints, q.joints

    assert torch.autograd.gradcheck(pose, (kp,), eps=1e-6, atol=1e-6, fast_mode=True)


def test_horn_kabsch_matches_the_svd_kabsch():
    g = torch.Generator().manual_seed(3)
    B = 500
    Q = quaternion_to_matrix(torch.randn(B, 4, generator=g, dtype=torch.float64))
    # palm-like point sets: two large spreads, one small; also a near-flat set and reflections
    src = torch.randn(B, 6, 3, generator=g, dtype=torch.float64) * torch.tensor([40.0, 30, 8])
    src[: B // 4, :, 2] *= 0.01
    dst = src @ Q.transpose(-1, -2) + torch.randn(B, 6, 3, generator=g, dtype=torch.float64) * 2
    dst[-10:] = dst[-10:] * torch.tensor([1.0, 1, -1])  # mirrored targets: det(H) < 0
    s, t = src - src.mean(1, keepdim=True), dst - dst.mean(1, keepdim=True)
    H = s.transpose(-1, -2) @ t
    ref = kabsch(src, dst)
    got = horn_kabsch(H)
    assert (got - ref).abs().max() < 1e-9
    assert (horn_kabsch(H.float()).double() - ref).abs().max() < 1e-4  # includes near-collinear sets
    eye = torch.eye(3, dtype=torch.float64)
    assert (got.transpose(-1, -2) @ got - eye).abs().max() < 1e-12
    assert (torch.linalg.det(got) - 1).abs().max() < 1e-12


def test_fused_solver_palm_fit_matches_the_svd_on_the_template(hands):
    hand = hands["contract"]
    solver = PoseSolver(hand, dtype=torch.float64)
    kp = _keypoints(hand, 200, torch.float64, 4, noise=3.0)
    with torch.no_grad():
        Q = solver.palm_rotation(kp)
        H = solver.kabsch_m @ kp
        assert (horn_kabsch(H) - Q).abs().max() < 1e-6 * 1e-3  # 1e-9
        assert (horn_kabsch(H.float()).double() - Q).abs().max() < 1e-6 * 10
