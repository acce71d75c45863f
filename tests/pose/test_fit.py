"""PoseSolver(method="fit") (dhmlite.pose.fit): the optimum against scipy's
least_squares on the same objective, recovery of a known anatomical pose from its exact
keypoints, dropped and NaN keypoints, the exponential map's helpers, input errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from dhmlite.errors import InputError
from dhmlite.pose.fit import FREE_JOINTS, FitSettings, fill_missing, fit_residuals
from dhmlite.pose.solver import PoseSolver
from dhmlite.rig.hand import KEYPOINT_NAMES, KEYPOINT_TO_JOINT
from dhmlite.rig.kinematics import axis_angle_right_jacobian, axis_angle_to_matrix
from dhmlite.synth.poses import LIMITS, N_ANGLES, angles_to_rotations
from tests.pose.test_solver import make_hand, pose_keypoints, rotation_angle

F64 = torch.float64


@pytest.fixture(scope="module")
def hand():
    return make_hand()


def anatomical_pose(n: int, seed: int = 0, root_scale: float = 100.0):
    """``R (n, 22, 3, 3)``, ``root (n, 3)``: joint angles drawn inside 80% of the studio's
    limits (MCP swings without twist, hinges, the thumb's CMC without twist), a random
    wrist rotation; the zero of every anatomical term of the fit."""
    rng = np.random.default_rng(seed)
    mid, half = LIMITS.mean(1), 0.4 * (LIMITS[:, 1] - LIMITS[:, 0])
    angles = mid + rng.uniform(-1, 1, size=(n, N_ANGLES)) * half
    R = angles_to_rotations(angles, thumb_twist=0.0).numpy()
    R[:, 0] = Rotation.random(n, random_state=seed).as_matrix()
    return R, rng.normal(size=(n, 3)) * root_scale


def test_exact_keypoints_of_an_anatomical_pose_give_that_pose(hand):
    """Every term but the prior is zero at the true pose. With a negligible prior the fit,
    run to convergence, returns it; with the default prior (1 rad) it stays a little on the closed form's side
    where the closed form is off: the MCPs' and the thumb's twist (the closed form puts
    abduction before flexion, the pose is a twist-free swing), by far less than the closed
    form."""
    R, root = anatomical_pose(16)
    kp, joints = pose_keypoints(hand, R, root)
    # converged (10 steps; the default 3 stop within 0.02 degrees of it)
    pose = PoseSolver(hand, dtype=F64, method="fit", fit=FitSettings(prior_sigma=100.0, iterations=10))(kp)
    err = rotation_angle(pose.rotations, torch.as_tensor(R))
    assert err.max() < 1e-3, f"max rotation error {err.max():.3g} deg at joint {int(err.max(0).values.argmax())}"
    assert (pose.joints - joints).norm(dim=-1).max() < 1e-4
    assert (pose.root - torch.as_tensor(root)).norm(dim=-1).max() < 1e-4
    default = rotation_angle(PoseSolver(hand, dtype=F64, method="fit")(kp).rotations, torch.as_tensor(R))
    closed = rotation_angle(PoseSolver(hand, dtype=F64)(kp).rotations, torch.as_tensor(R))
    assert closed.max() > 5.0 and default.max() < 0.25 * closed.max(), (float(default.max()), float(closed.max()))


def test_fit_reaches_scipy_least_squares_optimum(hand):
    """The fit's LM (analytic Jacobians, 30 steps) and scipy's trust-region reflective
    solver (finite differences) on :func:`fit_residuals`, the same objective, from the same
    closed-form start, reach the same optimum: noisy keypoints, one of them left out."""
    R, root = anatomical_pose(3, seed=4)
    kp, _ = pose_keypoints(hand, R, root)
    kp = kp + torch.as_tensor(np.random.default_rng(2).normal(size=kp.shape)) * 2.0
    valid = torch.ones(3, 21, dtype=torch.bool)
    valid[1, KEYPOINT_NAMES.index("b_r_index2")] = False
    settings = FitSettings(iterations=30)
    solver = PoseSolver(hand, dtype=F64, method="fit", fit=settings)
    fitted = solver(kp, valid=valid)
    closed = PoseSolver(hand, dtype=F64)(kp, valid=valid)  # the fit's start: the filled closed form
    buf, L = solver.fit_buffers(), solver.fit_lengths
    free = list(FREE_JOINTS)
    for b in range(3):
        R0f = closed.rotations[b:b + 1, free]

        def fun(x, b=b, R0f=R0f):
            x = torch.as_tensor(x)[None]
            return fit_residuals(buf, R0f, x, kp[b:b + 1], valid[b:b + 1], L, settings)[0].numpy()

        x0 = np.concatenate([closed.root[b].numpy(), np.zeros(3 * len(free))])
        ref = least_squares(fun, x0, method="trf", xtol=1e-12, ftol=1e-12, gtol=1e-12)
        t, w = torch.as_tensor(ref.x[:3]), torch.as_tensor(ref.x[3:]).view(-1, 3)
        R_ref = R0f[0] @ axis_angle_to_matrix(w)
        x_fit = np.concatenate([fitted.root[b].numpy(), np.zeros(3 * len(free))])
        w_fit = Rotation.from_matrix((R0f[0].transpose(-1, -2) @ fitted.rotations[b, free]).numpy()).as_rotvec()
        x_fit[3:] = w_fit.reshape(-1)
        assert 0.5 * (fun(x_fit) ** 2).sum() == pytest.approx(ref.cost, rel=1e-6)
        err = rotation_angle(fitted.rotations[b, free], R_ref)
        assert err.max() < 1e-3, f"frame {b}: {err.max():.3g} deg from scipy's optimum at joint {free[int(err.argmax())]}"
        assert (fitted.root[b] - t).norm() < 1e-4


def test_fit_improves_on_noisy_keypoints(hand):
    """2 mm noise per axis: the fitted joints are closer to the true ones than the
    keypoints are, and closer than the closed form's."""
    R, root = anatomical_pose(64, seed=7)
    kp, joints = pose_keypoints(hand, R, root)
    noisy = kp + torch.as_tensor(np.random.default_rng(3).normal(size=kp.shape)) * 2.0
    fit = PoseSolver(hand, dtype=F64, method="fit")(noisy)
    closed = PoseSolver(hand, dtype=F64)(noisy)
    kp_joints = joints[:, list(KEYPOINT_TO_JOINT)]
    e_fit = (fit.joints[:, list(KEYPOINT_TO_JOINT)] - kp_joints).norm(dim=-1).mean()
    e_closed = (closed.joints[:, list(KEYPOINT_TO_JOINT)] - kp_joints).norm(dim=-1).mean()
    e_input = (noisy - kp_joints).norm(dim=-1).mean()
    assert e_fit < 0.8 * e_input and e_fit < e_closed, (float(e_fit), float(e_closed), float(e_input))


@pytest.mark.parametrize("names", [("b_r_index2",), ("b_r_wrist", "b_r_middle1", "b_r_ring3"),
                                   ("b_r_thumb1", "b_r_pinky2", "b_r_index1")])  # fmt: skip
def test_dropped_keypoints_are_fitted_from_the_others(hand, names):
    """Exact keypoints with some left out (as a mask, and as NaN rows): where the others
    determine the pose (a missing wrist, MCP or thumb CMC rides on the palm, a missing PIP
    between its MCP and DIP), the fit recovers it. (Not so a missing thumb MCP or IP: the
    thumb's chain, 3 + 2 + 1 degrees of freedom, is then held by the weak CMC-twist term
    and the prior too.)"""
    R, root = anatomical_pose(8, seed=11)
    kp, joints = pose_keypoints(hand, R, root)
    valid = torch.ones(8, 21, dtype=torch.bool)
    for n in names:
        valid[:, KEYPOINT_NAMES.index(n)] = False
    solver = PoseSolver(hand, dtype=F64, method="fit", fit=FitSettings(iterations=10))
    pose = solver(kp, valid=valid)
    nan = kp.clone()
    nan[~valid] = float("nan")
    pose_nan = solver(nan)
    assert torch.equal(pose.rotations, pose_nan.rotations)
    err = (pose.joints - joints).norm(dim=-1)
    assert err.max() < 0.1, f"{err.max():.3g} mm at joint {int(err.max(0).values.argmax())}"


def test_dropped_tip_keeps_a_continued_bend(hand):
    """A missing fingertip: nothing observes its DIP; the fill continues the digit's bend
    (the DIP bent like the PIP), which lands the tip nearer than a straight DIP would, even
    on these poses whose DIP and PIP angles are drawn independently; everything else is fitted as with the tip."""
    R, root = anatomical_pose(32, seed=5)
    kp, joints = pose_keypoints(hand, R, root)
    valid = torch.ones(32, 21, dtype=torch.bool)
    k = KEYPOINT_NAMES.index("b_r_middle_null")
    tip, dip = KEYPOINT_TO_JOINT[k], KEYPOINT_TO_JOINT[k] - 1
    valid[:, k] = False
    pose = PoseSolver(hand, dtype=F64, method="fit")(kp, valid=valid)
    assert torch.isfinite(pose.rotations).all()
    others = [j for j in range(22) if j != tip]
    assert (pose.joints[:, others] - joints[:, others]).norm(dim=-1).max() < 0.1
    straight = torch.as_tensor(R).clone()
    straight[:, dip] = torch.eye(3, dtype=F64)
    _, straight_joints = pose_keypoints(hand, straight.numpy(), root)
    e_fit = (pose.joints[:, tip] - joints[:, tip]).norm(dim=-1).mean()
    e_straight = (straight_joints[:, tip] - joints[:, tip]).norm(dim=-1).mean()
    assert e_fit < e_straight, (float(e_fit), float(e_straight))


def test_fill_keeps_valid_rows_and_places_missing_ones(hand):
    """Valid rows untouched; a missing MCP where the rigid palm puts it (exact keypoints:
    within the digits' tiny weight in the palm fit); a missing PIP between its MCP and DIP
    at both bone lengths, on the knuckle's (dorsal) side of the chord."""
    R, root = anatomical_pose(8, seed=2)
    kp, _ = pose_keypoints(hand, R, root)
    solver = PoseSolver(hand, dtype=F64)
    mcp, pip, dip = (KEYPOINT_NAMES.index(n) for n in ("b_r_pinky1", "b_r_ring2", "b_r_ring3"))
    ring1 = KEYPOINT_NAMES.index("b_r_ring1")
    valid = torch.ones(8, 21, dtype=torch.bool)
    valid[:, [mcp, pip]] = False
    L = solver.fit_lengths
    filled = fill_missing(solver.fit_buffers(), kp.masked_fill(~valid[..., None], float("nan")), valid, L)
    assert torch.equal(filled[valid], kp[valid])
    assert (filled[:, mcp] - kp[:, mcp]).norm(dim=-1).max() < 0.1
    j_pip, j_dip = KEYPOINT_TO_JOINT[pip], KEYPOINT_TO_JOINT[dip]
    assert torch.allclose((filled[:, pip] - kp[:, ring1]).norm(dim=-1), L[j_pip].expand(8))
    assert torch.allclose((filled[:, dip] - filled[:, pip]).norm(dim=-1), L[j_dip].expand(8))
    e = kp[:, dip] - kp[:, ring1]
    e = e / e.norm(dim=-1, keepdim=True)

    def off(x):
        d = x - kp[:, ring1]
        return d - (d * e).sum(-1, keepdim=True) * e

    assert ((off(filled[:, pip]) * off(kp[:, pip])).sum(-1) > 0).all()


def test_closed_form_with_a_mask_fills_and_without_refuses_nan(hand):
    R, root = anatomical_pose(2, seed=3)
    kp, _ = pose_keypoints(hand, R, root)
    bad = kp.clone()
    bad[0, 3] = float("nan")
    with pytest.raises(InputError, match="keypoints"):
        PoseSolver(hand, dtype=F64)(bad)
    valid = torch.isfinite(bad).all(-1)
    pose = PoseSolver(hand, dtype=F64)(bad, valid=valid)
    assert torch.isfinite(pose.rotations).all()


def test_left_hand_fit_is_the_mirrored_right(hand):
    from dhmlite.pose.solver import mirror_points

    R, root = anatomical_pose(4, seed=8)
    kp, _ = pose_keypoints(hand, R, root)
    noisy = kp + torch.as_tensor(np.random.default_rng(0).normal(size=kp.shape))
    solver = PoseSolver(hand, dtype=F64, method="fit")
    right, left = solver(noisy), solver(mirror_points(noisy), side="left")
    assert left.mirrored and torch.allclose(left.rotations, right.rotations, atol=1e-9)


def test_input_errors(hand):
    with pytest.raises(InputError, match="method"):
        PoseSolver(hand, method="newton")
    with pytest.raises(InputError, match="fit.iterations"):
        FitSettings(iterations=-1)
    with pytest.raises(InputError, match="fit.hinge_sigma"):
        FitSettings(hinge_sigma=0.0)
    solver = PoseSolver(hand, dtype=F64, method="fit")
    kp = torch.as_tensor(hand.joint_positions[list(KEYPOINT_TO_JOINT)])[None]
    with pytest.raises(InputError, match="valid"):
        solver(kp, valid=torch.ones(1, 20, dtype=torch.bool))
    with pytest.raises(InputError, match="valid"):
        solver(kp, valid=torch.ones(1, 21))  # not a bool mask
    few = torch.zeros(1, 21, dtype=torch.bool)
    few[0, :3] = True
    with pytest.raises(InputError, match="fewer than 4"):
        solver(kp, valid=few)
    with pytest.raises(InputError, match="bone_lengths"):
        solver(kp, torch.ones(2, 22) * 20)


def test_exponential_map_helpers():
    """``axis_angle_to_matrix`` against scipy; its right Jacobian against finite
    differences: exp(v + e dv) = exp(v) exp(e J_r dv) to first order."""
    rng = np.random.default_rng(0)
    v = torch.as_tensor(rng.normal(size=(32, 3)) * 1.2)
    v[0] = 0
    v[1] = 1e-6
    R = axis_angle_to_matrix(v)
    assert torch.allclose(R, torch.as_tensor(Rotation.from_rotvec(v.numpy()).as_matrix()), atol=1e-12)
    Jr = axis_angle_right_jacobian(v)
    dv = torch.as_tensor(rng.normal(size=(32, 3)))
    eps = 1e-6
    lhs = axis_angle_to_matrix(v + eps * dv)
    rhs = R @ axis_angle_to_matrix(eps * (Jr @ dv[..., None])[..., 0])
    assert (lhs - rhs).abs().max() < 1e-10
    # and without the Jacobian the difference is first order (the check can fail)
    assert (lhs - R @ axis_angle_to_matrix(eps * dv)).abs().max() > 1e-8


@pytest.mark.parametrize("k", [1, 7, 30])
def test_library_fill_against_a_loop(hand, k):
    """``library_fill``: each library pose moved onto the frame's valid keypoints by SciPy's
    Kabsch (``Rotation.align_vectors`` on the centred points); the k poses whose moved
    keypoints are nearest on the valid keypoints give a mean and a covariance, and the
    missing coordinates are the conditional mean, written out with NumPy on the index
    sets: ``mu_m + C_mo (C_oo + ridge I)^-1 (x_o - mu_o)`` (k = 1: the nearest pose itself);
    valid rows untouched. Noisy keypoints, so that the solve is exercised off the library."""
    from dhmlite.pose.fit import library_fill

    R, root = anatomical_pose(40, seed=3)
    library, _ = pose_keypoints(hand, R, root)
    Rq, rootq = anatomical_pose(4, seed=4)
    kp, _ = pose_keypoints(hand, Rq, rootq)
    rng = np.random.default_rng(0)
    kp = kp + torch.as_tensor(rng.normal(scale=2.0, size=kp.shape))
    valid = torch.ones(4, 21, dtype=torch.bool)
    for b in range(4):
        valid[b, rng.choice(21, 4, replace=False)] = False
    ridge = 5.0
    got = library_fill(kp, valid, library, k=k, ridge=ridge, chunk=3)
    for b in range(4):
        v = valid[b].numpy()
        x = kp[b].numpy()
        dst = x[v]
        moved = []
        for src in library.numpy():
            rot, _ = Rotation.align_vectors(dst - dst.mean(0), src[v] - src[v].mean(0))
            moved.append(rot.apply(src - src[v].mean(0)) + dst.mean(0))
        moved = np.asarray(moved)  # (N, 21, 3)
        score = (((moved - x) ** 2).sum(-1) * v).sum(1)
        X = moved[np.argsort(score)[:k]].reshape(k, 63)
        mu = X.mean(0)
        C = np.cov(X, rowvar=False) if k > 1 else np.zeros((63, 63))
        o = np.repeat(v, 3)
        m = ~o
        want = mu[m] + C[np.ix_(m, o)] @ np.linalg.solve(C[np.ix_(o, o)] + ridge * np.eye(o.sum()), x.reshape(63)[o] - mu[o])
        np.testing.assert_allclose(got[b].numpy().reshape(63)[m], want, atol=1e-6)
        np.testing.assert_array_equal(got[b].numpy()[v], x[v])


def test_side_check_reads_the_valid_keypoints_not_the_library_fills(hand):
    """With the wrist and the thumb's CMC missing, a library of left hands (the frames'
    own poses mirrored) fills palms that look left; the side check judges a frame by its
    valid keypoints (the rest palm moved onto them), so these right hands pass. A left
    hand with a tip missing is still refused."""
    from dhmlite.pose.fit import library_fill
    from dhmlite.pose.solver import mirror_points

    R, root = anatomical_pose(6, seed=32)
    kp, _ = pose_keypoints(hand, R, root)
    library = mirror_points(kp)
    valid = torch.ones(6, 21, dtype=torch.bool)
    for n in ("b_r_wrist", "b_r_thumb1"):
        valid[:, KEYPOINT_NAMES.index(n)] = False
    solver = PoseSolver(hand, dtype=F64, method="fit", library=library)
    filled = library_fill(kp, valid, library, k=5)
    assert (solver.handedness(filled) < -0.5).any()  # the fills alone would be refused
    pose = solver(kp, valid=valid)
    assert torch.isfinite(pose.rotations).all()
    tip = torch.ones(6, 21, dtype=torch.bool)
    tip[:, KEYPOINT_NAMES.index("b_r_index_null")] = False
    with pytest.raises(InputError, match="left hand"):
        solver(mirror_points(kp), valid=tip)


def test_a_pose_library_recovers_what_the_keypoints_leave_unobserved(hand):
    """Exact keypoints with a tip, a thumb MCP and a PIP missing: alone, nothing observes
    the tip's DIP or the thumb MCP's place (the bend rule guesses them); with a library
    that holds the same poses (moved elsewhere, among others), the fill and then the fit
    find them. The closed form keeps
    the bend rule whatever the library."""
    R, root = anatomical_pose(8, seed=21)
    kp, joints = pose_keypoints(hand, R, root)
    valid = torch.ones(8, 21, dtype=torch.bool)
    for n in ("b_r_index_null", "b_r_thumb2", "b_r_ring2"):  # a tip, the thumb MCP, a PIP
        valid[:, KEYPOINT_NAMES.index(n)] = False
    Rl, rootl = anatomical_pose(20, seed=22)
    other, _ = pose_keypoints(hand, Rl, rootl)
    shift = torch.as_tensor(Rotation.random(random_state=5).as_matrix())
    library = torch.cat([other, kp @ shift.T + 30.0], 0)
    fit = FitSettings(iterations=10, library_k=1)
    alone = PoseSolver(hand, dtype=F64, method="fit", fit=fit)(kp, valid=valid)
    with_lib = PoseSolver(hand, dtype=F64, method="fit", fit=fit, library=library)(kp, valid=valid)
    e_alone = (alone.joints - joints).norm(dim=-1)
    e_lib = (with_lib.joints - joints).norm(dim=-1)
    # (the default 1 rad prior keeps the fit a little on the closed form's side, as above)
    assert e_lib.max() < 0.25 and e_lib.max() < 0.1 * e_alone.max(), (float(e_lib.max()), float(e_alone.max()))
    closed = PoseSolver(hand, dtype=F64, library=library)(kp, valid=valid)
    ref = PoseSolver(hand, dtype=F64)(kp, valid=valid)
    assert torch.equal(closed.rotations, ref.rotations)
    with pytest.raises(InputError, match="library"):
        PoseSolver(hand, method="fit", library=np.zeros((3, 20, 3)))


def dense_fit_pose(buf, R0, root0, keypoints, valid, lengths, settings, iterations):
    """The fit's Levenberg-Marquardt step written plainly: every keypoint's Jacobian with
    respect to all 51 unknowns, one dense ``51 x 51`` normal-equation solve per step, FK
    by :func:`dhmlite.rig.kinematics.forward_kinematics`, the anatomy rows by
    :func:`joint_terms`. The reference of :func:`dhmlite.pose.fit.fit_pose`'s block solve."""
    from dhmlite.pose.fit import _bind_local, _forward, joint_terms
    from dhmlite.rig.hand import N_KEYPOINTS, PARENTS

    B, dt = keypoints.shape[0], keypoints.dtype
    F = len(FREE_JOINTS)
    bl = _bind_local(buf, lengths)
    free, kp_index = list(FREE_JOINTS), list(KEYPOINT_TO_JOINT)
    R0f = R0[:, free]
    t, w = root0, torch.zeros(B, F, 3, dtype=dt)
    vk = valid.to(dt)[..., None, None] / settings.keypoint_sigma
    desc = torch.zeros(N_KEYPOINTS, F, dtype=dt)  # keypoint k at or below free joint f
    for k, j in enumerate(KEYPOINT_TO_JOINT):
        while j >= 0:
            if j in FREE_JOINTS:
                desc[k, FREE_JOINTS.index(j)] = 1.0
            j = PARENTS[j]
    desc = desc[None, :, :, None, None]
    eye3 = torch.eye(3, dtype=dt)
    prior = 1.0 / settings.prior_sigma**2
    Rf, G = _forward(buf, R0f, t, w, bl)
    for _ in range(iterations):
        p = G[..., :3, 3]
        pk, pf, axes = p[:, kp_index], p[:, free], G[:, free, :3, :3]
        r_kp = (pk - keypoints) * vk[..., 0]
        diff = (pk[:, :, None] - pf[:, None])[:, :, :, None, :]
        a = axes.transpose(-1, -2)[:, None]
        Jd = torch.linalg.cross(a.expand(-1, N_KEYPOINTS, -1, -1, -1), diff.expand(-1, -1, -1, 3, -1), dim=-1)
        Jr = axis_angle_right_jacobian(w)
        Jw = torch.einsum("bkfic,bfij->bkcfj", Jd * desc * vk[..., None], Jr).reshape(B, 3 * N_KEYPOINTS, 3 * F)
        Jt = (vk * eye3).expand(B, N_KEYPOINTS, 3, 3).reshape(B, 3 * N_KEYPOINTS, 3)
        J = torch.cat([Jt, Jw], 2)
        H = J.transpose(1, 2) @ J
        g = (J.transpose(1, 2) @ r_kp.reshape(B, -1, 1))[..., 0]
        r_j, dr_j = joint_terms(Rf, buf["fit_weights"], buf["fit_lo"], buf["fit_hi"])
        Jj = dr_j @ Jr
        Hj = Jj.transpose(-1, -2) @ Jj + prior * eye3
        gj = (Jj.transpose(-1, -2) @ r_j[..., None])[..., 0] + prior * w
        for f in range(F):
            H[:, 3 + 3 * f:6 + 3 * f, 3 + 3 * f:6 + 3 * f] += Hj[:, f]
        g[:, 3:] += gj.reshape(B, -1)
        H = H + torch.diag_embed(H.diagonal(dim1=-2, dim2=-1) * settings.damping)
        step = torch.linalg.solve(H, -g)
        t = t + step[:, :3]
        w = w + step[:, 3:].reshape(B, F, 3)
        Rf, G = _forward(buf, R0f, t, w, bl)
    return Rf, G


@pytest.mark.parametrize("iterations", [1, 3, 5])
def test_block_solve_equals_the_dense_step(hand, iterations):
    """fit_pose's arrow-structured solve (digit blocks, the root's Schur complement) and
    tree-level FK give the dense step's iterates: noisy keypoints, a keypoint left out and
    one weighted down, the anatomy's limits active on some joints."""
    from dhmlite.pose.fit import fit_pose

    R, root = anatomical_pose(6, seed=11)
    kp, _ = pose_keypoints(hand, R, root)
    kp = kp + torch.as_tensor(np.random.default_rng(5).normal(size=kp.shape)) * 3.0
    weight = torch.ones(6, 21, dtype=F64)
    weight[0, KEYPOINT_NAMES.index("b_r_index2")] = 0.0
    weight[2, KEYPOINT_NAMES.index("b_r_thumb3")] = 0.3
    settings = FitSettings(iterations=iterations)
    solver = PoseSolver(hand, dtype=F64, method="fit", fit=settings)
    closed = PoseSolver(hand, dtype=F64)(kp)
    buf, L = solver.fit_buffers(), solver.fit_lengths
    R_new, G_new = fit_pose(buf, closed.rotations, closed.root, kp, weight, L, settings)
    Rf_ref, G_ref = dense_fit_pose(buf, closed.rotations, closed.root, kp, weight, L, settings, iterations)
    assert torch.allclose(R_new[:, list(FREE_JOINTS)], Rf_ref, atol=1e-10)
    assert torch.allclose(G_new, G_ref, atol=1e-8)
    # the step moved the pose (the comparison is not of two starts)
    assert (G_ref[..., :3, 3] - closed.joints).norm(dim=-1).max() > 0.5


def test_joint_terms_fast_against_joint_terms():
    """The anatomy rows as one product (``_joint_terms_fast``) against :func:`joint_terms`:
    values and derivatives, on rotations that put joints beyond their limits."""
    from dhmlite.pose.fit import (
        _HINGE_ZERO,
        _JOINT_MAPS,
        _joint_terms_fast,
        _joint_weights,
        joint_terms,
    )

    R = torch.as_tensor(Rotation.random(4 * 16, random_state=1).as_matrix()).view(4, 16, 3, 3)
    w, lo, hi = (torch.as_tensor(a) for a in _joint_weights(FitSettings()))
    r_ref, dr_ref = joint_terms(R, w, lo, hi)
    r, dr = _joint_terms_fast(R, _JOINT_MAPS.to(F64), w, w[..., None], lo, hi, _HINGE_ZERO.to(F64))
    assert (r_ref[..., 4:] != 0).float().mean() > 0.2  # limits active on many joints
    assert torch.allclose(r, r_ref, atol=1e-12) and torch.allclose(dr, dr_ref, atol=1e-9)


def test_exp_and_right_jacobian_against_the_kinematics_functions():
    """``_exp_and_right_jacobian`` against ``axis_angle_to_matrix`` and
    ``axis_angle_right_jacobian``, at zero, tiny and ordinary angles."""
    from dhmlite.pose.fit import _exp_and_right_jacobian

    v = torch.as_tensor(np.random.default_rng(2).normal(size=(64, 3)) * 1.3)
    v[0], v[1], v[2] = 0.0, 1e-6, 3e-4
    R, Jr = _exp_and_right_jacobian(v)
    assert torch.allclose(R, axis_angle_to_matrix(v), atol=1e-13)
    assert torch.allclose(Jr, axis_angle_right_jacobian(v), atol=1e-11)
    R32, Jr32 = _exp_and_right_jacobian(v.float())
    assert torch.allclose(R32.double(), R, atol=1e-6) and torch.allclose(Jr32.double(), Jr, atol=1e-5)
