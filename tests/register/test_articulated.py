"""Articulated registration (dhmlite.register) against independent references: the
template's own posed surface as the scan (the pose is known), finite differences of the
residuals, scipy's least-squares solver on the same fixed problem, and the scans that
must be refused."""

from __future__ import annotations

import logging
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dhmlite.errors import InputError
from dhmlite.io.meshes import save_mesh
from dhmlite.register import (
    ArticulatedModel,
    RegisterSettings,
    RegistrationError,
    register_frames,
    register_scan,
    scan_from_mesh,
)
from dhmlite.register.articulated import (
    _residual_jacobian,
    _Scan,
    beyond_wrist,
    correspondences,
    residual_vector,
    residuals,
    solve_fixed,
)
from dhmlite.rig.kinematics import axis_angle_to_matrix, matrix_to_quaternion, quaternion_to_matrix
from dhmlite.synth import build_template
from dhmlite.synth.template import TemplateConfig

D = torch.float64
#: joints that registration leaves as they are: b_r_thumb0 (fixed) and the tips (no skin)
FIXED = [1, 5, 9, 13, 17, 21]
EXACT = RegisterSettings(prior_rotation=0.0, prior_root=0.0, iterations=20)


@pytest.fixture(scope="module")
def hand():
    """The studio's template at a coarse grid (2.5k vertices, cached after its first
    build): a real hand's shape, whose phalanges are not cylinders (a twist shows)."""
    return build_template(TemplateConfig(grid_mm=1.6, target_verts=2500))


@pytest.fixture(scope="module")
def model(hand):
    return ArticulatedModel(hand)


def flexed(seed: int, flex=(0.1, 0.6)) -> torch.Tensor:
    """``(22, 3, 3)`` a hand-like pose: every joint flexed about its z axis (toward the
    palm), a little spread and twist, the wrist turned."""
    rng = np.random.default_rng(seed)
    rv = rng.normal(0, 0.05, (22, 3))
    rv[:, 2] = -rng.uniform(*flex, 22)
    rv[0] = (0.3, -0.2, 0.5)
    rv[FIXED] = 0
    return axis_angle_to_matrix(torch.as_tensor(rv))


def posed(model, R, root):
    x = torch.zeros(model.n_params, dtype=D)
    return model.verts(R, root, x).numpy(), model.transforms(R, root, x)


def perturbed(R, seed: int, scale: float = 0.06) -> torch.Tensor:
    noise = np.random.default_rng(seed).normal(0, scale, (22, 3))
    noise[FIXED] = 0
    return R @ axis_angle_to_matrix(torch.as_tensor(noise))


def angles_deg(A, B) -> np.ndarray:
    cos = ((A.transpose(-1, -2) @ B).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return np.rad2deg(np.arccos(np.clip(cos.numpy(), -1, 1)))


def test_axis_angle_to_matrix_matches_scipy():
    from scipy.spatial.transform import Rotation

    v = np.random.default_rng(0).normal(0, 1.0, (50, 3))
    v[0] = 0
    v[1] = (1e-6, -2e-6, 0.5e-6)  # the series branch
    got = axis_angle_to_matrix(torch.as_tensor(v)).numpy()
    np.testing.assert_allclose(got, Rotation.from_rotvec(v).as_matrix(), atol=1e-12)
    # at 0 the derivative is the cross-product matrix: d R / d v_x = [[0,0,0],[0,0,-1],[0,1,0]]
    J = torch.autograd.functional.jacobian(axis_angle_to_matrix, torch.zeros(3, dtype=D))
    np.testing.assert_allclose(J[..., 0].numpy(), [[0, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-15)
    assert torch.autograd.gradcheck(axis_angle_to_matrix, torch.tensor([[0.3, -0.2, 0.1], [1e-5, 0, 0]],
                                                                       dtype=D, requires_grad=True))


def test_free_joints_move_skin(hand, model):
    names = [hand.joint_names[j] for j in model.free]
    assert "b_r_thumb0" not in names and not any(n.endswith("_null") for n in names)
    assert len(model.free) == 16 and model.n_params == 51


@pytest.mark.parametrize("seed", [0, 1])
def test_recovers_a_known_pose_from_a_perturbed_start(hand, model, seed):
    """The scan is the template itself, posed by known rotations: registration from a
    perturbed start (about 6 degrees a joint, 2.4 mm at the root) finds them again."""
    R, root = flexed(seed), torch.tensor([5.0, -3.0, 2.0], dtype=D)
    v, G = posed(model, R, root)
    points, normals = scan_from_mesh(v, hand.faces)
    start = perturbed(R, 10 + seed)
    start_root = root + torch.tensor([2.0, 1.0, -1.0], dtype=D)
    assert angles_deg(start, R).max() > 5  # a start that is wrong
    reg = register_scan(hand, matrix_to_quaternion(start), start_root, points, normals, EXACT)
    assert reg.status == "converged"
    assert angles_deg(quaternion_to_matrix(reg.quaternions), R).max() < 1e-3
    assert (reg.joints - G[:, :3, 3]).norm(dim=-1).max() < 1e-4
    assert (reg.root - root).norm() < 1e-4
    assert reg.fit_mm < 1e-3 and reg.inliers == 1.0
    assert reg.residuals[-1] < 1e-9 < reg.residuals[0]


def test_the_forearm_is_left_out(hand, model):
    """A forearm beyond the wrist plane (points of a tube along the wrist's +x axis) does
    not pull the registration: the known pose is still recovered."""
    R, root = flexed(2), torch.zeros(3, dtype=D)
    v, G = posed(model, R, root)
    points, normals = scan_from_mesh(v, hand.faces)
    x, y, z = (G[0, :3, k].numpy() for k in range(3))
    s, th = np.meshgrid(np.linspace(0.5, 80, 60), np.linspace(0, 2 * np.pi, 48, endpoint=False))
    radial = np.cos(th.ravel())[:, None] * y + np.sin(th.ravel())[:, None] * z
    arm = G[0, :3, 3].numpy() + s.ravel()[:, None] * x + 25 * radial
    assert beyond_wrist(arm, G.numpy(), 0.0).all()
    start = matrix_to_quaternion(perturbed(R, 3, 0.03))
    scan = np.concatenate([points, arm]), np.concatenate([normals, radial])
    reg = register_scan(hand, start, root, *scan, EXACT)
    assert angles_deg(quaternion_to_matrix(reg.quaternions), R).max() < 1e-3


def _fixed_problem(hand, model, settings):
    R, root = flexed(4), torch.zeros(3, dtype=D)
    v, G = posed(model, R, root)
    points, normals = scan_from_mesh(v, hand.faces)
    start = perturbed(R, 5, scale=0.03)
    x = torch.zeros(model.n_params, dtype=D)
    with torch.no_grad():
        v0, G0 = model.verts(start, root, x).numpy(), model.transforms(start, root, x).numpy()
    corr, _ = correspondences(v0, G0, model.faces, _Scan(points, normals, settings), settings, sigma=4.0)
    return start, root, corr


def assert_central_differences(model, R0, root0, x, corr, Jr, columns) -> None:
    """Each of ``columns`` of the residual Jacobian ``Jr`` against central differences of
    :func:`residuals` of the model's vertices."""
    eps = 1e-6
    for k in columns:
        e = torch.zeros_like(x)
        e[k] = eps
        fd = (residuals(model.verts(R0, root0, x + e), corr) - residuals(model.verts(R0, root0, x - e), corr)) / (2 * eps)
        assert float((fd - Jr[:, k]).abs().max()) < 1e-6 * max(float(fd.abs().max()), 1e-3), f"column {k}"


def test_residual_jacobian_matches_finite_differences(hand, model):
    settings = RegisterSettings()
    R0, root0, corr = _fixed_problem(hand, model, settings)
    x = torch.as_tensor(np.random.default_rng(6).normal(0, 0.05, model.n_params))
    v, Jv = model.jacobian(R0, root0, x)
    np.testing.assert_allclose(v.numpy(), model.verts(R0, root0, x).numpy(), atol=1e-10)
    Jr = _residual_jacobian(Jv, corr)
    assert_central_differences(model, R0, root0, x, corr, Jr, range(model.n_params))  # every column: cheap
    assert float(Jr.abs().max()) > 1e-3  # the residuals do depend on the pose


@pytest.mark.parametrize("lengths, palm", [(False, False), (True, False), (True, True), (False, True)])
def test_closed_form_residual_jacobian_matches_autodiff_and_finite_differences(hand, lengths, palm):
    """The LBS residual Jacobian in closed form (turns about each joint's origin, the
    bones' lengths along the bones, the palm's width across it) against
    ``torch.func.jacfwd`` through the skinning transforms (:meth:`ArticulatedModel.jacobian`)
    and central differences of the residuals, at a pose away from the start, proportions
    changed."""
    model = ArticulatedModel(hand, lengths=lengths, palm=palm)
    settings = RegisterSettings(lengths=lengths, palm_width=palm)
    R0, root0, corr = _fixed_problem(hand, model, settings)
    x = torch.as_tensor(np.random.default_rng(7).normal(0, 0.05, model.n_params))
    v, Jr = model.residual_jacobian(R0, root0, x, corr)
    np.testing.assert_allclose(v.numpy(), model.verts(R0, root0, x).numpy(), atol=1e-10)
    ref = _residual_jacobian(model.jacobian(R0, root0, x)[1], corr)
    assert Jr.shape == ref.shape == (len(corr.scan_points) + len(corr.model_verts), model.n_params)
    np.testing.assert_allclose(Jr.numpy(), ref.numpy(), atol=1e-10 * float(ref.abs().max()))
    assert_central_differences(model, R0, root0, x, corr, Jr, list(range(0, model.n_params, 5)) + [model.n_params - 1])
    assert float(Jr[:, model.length_slice].abs().max() if lengths or palm else 1.0) > 1e-3


def test_dqs_residual_jacobian_matches_finite_differences(hand):
    """DQS has no closed form here: :meth:`ArticulatedModel.residual_jacobian` goes through
    jacfwd, and matches central differences of the DQS residuals (not LBS's)."""
    model = ArticulatedModel(hand, skinning="dqs")
    R0, root0, corr = _fixed_problem(hand, model, RegisterSettings())
    x = torch.as_tensor(np.random.default_rng(8).normal(0, 0.05, model.n_params))
    _, Jr = model.residual_jacobian(R0, root0, x, corr)
    assert_central_differences(model, R0, root0, x, corr, Jr, range(0, model.n_params, 7))
    _, J_lbs = ArticulatedModel(hand).residual_jacobian(R0, root0, x, corr)
    assert float((J_lbs - Jr).abs().max()) > 1e-3  # the two skinnings differ here


def test_gauss_newton_matches_scipy_least_squares(hand, model):
    """On one fixed problem (correspondences and weights held), the damped Gauss-Newton
    steps reach the minimum that scipy's trust-region solver finds."""
    from scipy.optimize import least_squares

    settings = RegisterSettings(prior_rotation=0.05, prior_root=0.01)
    R0, root0, corr = _fixed_problem(hand, model, settings)
    x0 = torch.zeros(model.n_params, dtype=D)

    def fun(x):
        return residual_vector(model, R0, root0, torch.as_tensor(x), corr, settings).numpy()

    def jac(x):
        xt = torch.as_tensor(x)
        _, Jv = model.jacobian(R0, root0, xt)
        prior = np.full(model.n_params, np.sqrt(settings.prior_rotation))
        prior[-3:] = np.sqrt(settings.prior_root)
        return np.concatenate([_residual_jacobian(Jv, corr).numpy(), np.diag(prior)])

    ref = least_squares(fun, x0.numpy(), jac=jac, method="trf", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    x, _, E = solve_fixed(model, R0, root0, x0, corr, settings, steps=30, damping=1e-3)
    assert abs(E - 2 * ref.cost) < 1e-9 * max(1.0, E)
    np.testing.assert_allclose(x.numpy(), ref.x, atol=1e-6)
    assert float(np.abs(ref.x).max()) > 1e-2  # the minimum is away from the start


def test_an_empty_scan_is_refused(hand):
    q = matrix_to_quaternion(flexed(0))
    with pytest.raises(RegistrationError, match="empty"):
        register_scan(hand, q, torch.zeros(3, dtype=D), np.zeros((0, 3)), np.zeros((0, 3)), where="s.ply")


def test_a_scan_of_the_forearm_only_is_refused(hand, model):
    R, root = flexed(0), torch.zeros(3, dtype=D)
    _, G = posed(model, R, root)
    x = G[0, :3, 0].numpy()
    arm = G[0, :3, 3].numpy() + np.linspace(5, 80, 200)[:, None] * x
    with pytest.raises(RegistrationError, match="hand's side"):
        register_scan(hand, matrix_to_quaternion(R), root, arm, np.tile(G[0, :3, 1].numpy(), (200, 1)))


def test_a_scan_of_another_pose_is_refused(hand, model):
    """A fist's scan registered from an open hand's pose: no nearby pose fits, and the
    registration says so instead of returning a pose."""
    fist, root = flexed(7, flex=(1.0, 1.3)), torch.zeros(3, dtype=D)
    v, _ = posed(model, fist, root)
    points, normals = scan_from_mesh(v, hand.faces)
    open_hand = flexed(8, flex=(0.0, 0.05))
    with pytest.raises(RegistrationError, match="does not fit the scan"):
        register_scan(hand, matrix_to_quaternion(open_hand), root, points, normals)


def test_settings_are_checked(hand):
    with pytest.raises(InputError, match="sigma"):
        RegisterSettings(sigma=0)
    with pytest.raises(InputError, match="iterations"):
        RegisterSettings(iterations=0)
    with pytest.raises(InputError, match="fixed"):
        ArticulatedModel(hand, fixed=("b_r_nothing",))


def test_register_frames_skips_a_wrong_scan_loudly(hand, model, tmp_path, caplog):
    """Frames of a subject: the right scan registers, a wrong one keeps its initial pose,
    is marked skipped and logged with its reason."""
    R, root = flexed(0), torch.zeros(3, dtype=D)
    fist = flexed(7, flex=(1.0, 1.3))
    (tmp_path / "scans" / "clean").mkdir(parents=True)
    save_mesh(tmp_path / "scans" / "clean" / "a.ply", posed(model, R, root)[0], hand.faces)
    save_mesh(tmp_path / "scans" / "clean" / "b.ply", posed(model, fist, root)[0], hand.faces)
    subject = SimpleNamespace(root=tmp_path)
    start = matrix_to_quaternion(torch.stack([perturbed(R, 1, 0.03), R]))
    with caplog.at_level(logging.WARNING, logger="dhmlite.register.frames"):
        out = register_frames(subject, ["a", "b"], hand, start, torch.zeros(2, 3, dtype=D), EXACT)
    assert out.status[0] == "converged" and out.status[1] == "skipped" and out.skipped == ["b"]
    assert angles_deg(quaternion_to_matrix(out.quaternions[0]), R).max() < 1e-2
    torch.testing.assert_close(out.quaternions[1], start[1])
    assert "skipping b" in caplog.text and "does not fit" in out.reports["b"]["error"]
    with pytest.raises(InputError, match="curate clean"):
        register_frames(subject, ["c"], hand, start[:1], torch.zeros(1, 3, dtype=D))


def test_length_unknowns_match_with_bone_lengths_and_finite_differences(hand):
    """With ``lengths=True`` the rest skeleton and mesh at the length unknowns are
    ``HandModel.with_bone_lengths`` of those lengths (the decoder's re-proportioning), and
    the vertices' Jacobian in every unknown matches central differences."""
    model = ArticulatedModel(hand, lengths=True)
    assert len(model.length_bones) == 16  # 21 bones below the wrist less the five fingertips'
    rng = np.random.default_rng(11)
    x = torch.as_tensor(rng.normal(0, 0.05, model.n_params))
    lengths = model.bone_lengths(x).numpy()
    ref = hand.with_bone_lengths(np.where(hand.parents >= 0, lengths, 1.0))
    # the fingertips' bones are not unknowns: they keep the template's length
    tips = [5, 9, 13, 17, 21]
    np.testing.assert_allclose(lengths[tips], hand.bone_lengths()[tips], rtol=1e-12)
    np.testing.assert_allclose(model.rest_joints(x).numpy(), ref.joint_positions, atol=1e-9)
    np.testing.assert_allclose(model.rest_verts(x).numpy(), ref.verts, atol=1e-9)
    R0 = flexed(3)
    root0 = torch.tensor([1.0, 2.0, 3.0], dtype=D)
    v, Jv = model.jacobian(R0, root0, x)
    np.testing.assert_allclose(v.numpy(), model.verts(R0, root0, x).numpy(), atol=1e-10)
    eps = 1e-6
    for k in list(range(model.length_slice.start, model.n_params)) + [0, model.root_slice.start]:
        e = torch.zeros_like(x)
        e[k] = eps
        fd = (model.verts(R0, root0, x + e) - model.verts(R0, root0, x - e)) / (2 * eps)
        scale = max(float(fd.abs().max()), 1e-3)
        assert float((fd - Jv[:, :, k]).abs().max()) < 1e-6 * scale, f"column {k}"


def test_dqs_model_matches_dqs_and_finite_differences(hand):
    """``skinning="dqs"`` poses as :func:`dhmlite.rig.kinematics.dqs` does (the decoder's
    skinning), and its Jacobian in every unknown, lengths included, matches central
    differences of those vertices."""
    from dhmlite.rig.kinematics import dqs, forward_kinematics, skinning_transforms

    model = ArticulatedModel(hand, lengths=True, skinning="dqs")
    rng = np.random.default_rng(12)
    x = torch.as_tensor(rng.normal(0, 0.05, model.n_params))
    R0 = flexed(4, flex=(0.4, 1.2))  # bent far enough that DQS and LBS differ
    root0 = torch.tensor([1.0, -2.0, 0.5], dtype=D)
    ref_hand = hand.with_bone_lengths(np.where(hand.parents >= 0, model.bone_lengths(x).numpy(), 1.0))
    bind = torch.as_tensor(ref_hand.bind)
    G = forward_kinematics(model.rotations(R0, x)[None], bind, hand.parents, (root0 + x[model.root_slice])[None])
    ref = dqs(torch.as_tensor(ref_hand.verts), torch.as_tensor(hand.weights),
              skinning_transforms(G, bind, torch.linalg.inv(bind)))[0]
    v, Jv = model.jacobian(R0, root0, x)
    np.testing.assert_allclose(model.verts(R0, root0, x).numpy(), ref.numpy(), atol=1e-8)
    np.testing.assert_allclose(v.numpy(), ref.numpy(), atol=1e-8)
    lbs_v = ArticulatedModel(hand, lengths=True).verts(R0, root0, x)
    assert float((lbs_v - ref).norm(dim=-1).max()) > 0.5  # the test poses where the two differ
    eps = 1e-6
    for k in range(model.n_params):
        e = torch.zeros_like(x)
        e[k] = eps
        fd = (model.verts(R0, root0, x + e) - model.verts(R0, root0, x - e)) / (2 * eps)
        scale = max(float(fd.abs().max()), 1e-3)
        assert float((fd - Jv[:, :, k]).abs().max()) < 1e-6 * scale, f"column {k}"


def _scan_of(subject, R, root):
    """``(points, normals, joints (22, 3))``: ``subject`` posed at ``R``, ``root`` (LBS) as a
    scan, and its posed joints."""
    truth = ArticulatedModel(subject)
    x0 = torch.zeros(truth.n_params, dtype=D)
    with torch.no_grad():
        v = truth.verts(R, root, x0).numpy()
        joints = truth.transforms(R, root, x0)[:, :3, 3].numpy()
    points, normals = scan_from_mesh(v, subject.faces)
    return points, normals, joints


def test_registration_recovers_known_bone_lengths(hand):
    """A scan of the template re-proportioned (bones 6% longer or shorter) and posed:
    registering the unchanged template with ``lengths=True`` finds the lengths and the joints."""
    rng = np.random.default_rng(4)
    true_l = hand.bone_lengths() * np.where(rng.random(22) < 0.5, 0.94, 1.06)
    tips = [5, 9, 13, 17, 21]
    true_l[tips] = hand.bone_lengths()[tips]
    subject = hand.with_bone_lengths(np.where(hand.parents >= 0, true_l, 1.0))
    R = flexed(5)
    root = torch.tensor([3.0, -2.0, 1.0], dtype=D)
    points, normals, joints = _scan_of(subject, R, root)
    settings = RegisterSettings(lengths=True, prior_rotation=0.0, prior_root=0.0, prior_length=0.0,
                                iterations=25, max_points=20000)
    reg = register_scan(hand, matrix_to_quaternion(R), root, points, normals, settings)
    moving = np.flatnonzero(hand.parents >= 0)
    moving = np.setdiff1d(moving, tips)
    err_l = np.abs(reg.bone_lengths.numpy()[moving] - true_l[moving])
    assert np.median(err_l) < 0.3, err_l
    err_j = np.linalg.norm(reg.joints.numpy() - joints, axis=1)
    assert err_j.mean() < 0.5, err_j
    # the template's own lengths, unregistered, are off by about 6% per bone
    assert np.abs(hand.bone_lengths()[moving] - true_l[moving]).mean() > 1.0


def test_anatomy_rows_jacobian_matches_finite_differences(hand):
    """The anatomy rows (hinges, twist, soft limits) against central differences, at a pose
    with joints beyond their limits so that the limit rows are active."""
    from dhmlite.register.articulated import anatomy_rows

    model = ArticulatedModel(hand)
    settings = RegisterSettings(anatomy=0.01)
    R0 = flexed(8, flex=(0.2, 1.9))  # past 95 degrees: DIP and thumb IP limits act
    x = torch.as_tensor(np.random.default_rng(2).normal(0, 0.1, model.n_params))
    r, J = anatomy_rows(model, R0, x, settings)
    assert float((r != 0).sum()) > 20
    eps = 1e-6
    for k in range(model.n_rot):
        e = torch.zeros_like(x)
        e[k] = eps
        fd = (anatomy_rows(model, R0, x + e, settings, jacobian=False)[0]
              - anatomy_rows(model, R0, x - e, settings, jacobian=False)[0]) / (2 * eps)
        assert float((fd - J[:, k]).abs().max()) < 1e-5 * max(float(fd.abs().max()), 1.0), f"column {k}"
    assert anatomy_rows(model, R0, x, RegisterSettings())[0].numel() == 0  # off by default


def test_palm_width_unknown_matches_with_palm_width_and_finite_differences(hand):
    """With ``palm=True`` the last unknown widens the palm: alone, the rest skeleton and
    mesh are ``HandModel.with_palm_width`` of it; the DQS vertices' Jacobian in it matches
    central differences."""
    model = ArticulatedModel(hand, lengths=True, palm=True, skinning="dqs")
    assert model.n_shape == 17
    x = torch.zeros(model.n_params, dtype=D)
    x[-1] = 0.08
    ref = hand.with_palm_width(1.08)
    assert model.palm_width(x) == pytest.approx(1.08)
    np.testing.assert_allclose(model.rest_joints(x).numpy(), ref.joint_positions, atol=1e-9)
    np.testing.assert_allclose(model.rest_verts(x).numpy(), ref.verts, atol=1e-9)
    # the digits' bases spread: the index's and the pinky's 8% farther apart across the palm
    u = hand.palm_axis()
    gap = lambda h: float((h.joint_positions[6] - h.joint_positions[18]) @ u)  # noqa: E731
    assert gap(ref) == pytest.approx(1.08 * gap(hand), rel=1e-9)
    x = torch.as_tensor(np.random.default_rng(13).normal(0, 0.05, model.n_params))
    R0, root0 = flexed(2), torch.tensor([0.5, 1.0, -1.0], dtype=D)
    _, Jv = model.jacobian(R0, root0, x)
    eps = 1e-6
    for k in (model.n_params - 1, model.n_params - 2, 0):
        e = torch.zeros_like(x)
        e[k] = eps
        fd = (model.verts(R0, root0, x + e) - model.verts(R0, root0, x - e)) / (2 * eps)
        assert float((fd - Jv[:, :, k]).abs().max()) < 1e-6 * max(float(fd.abs().max()), 1e-3), f"column {k}"


def test_registration_recovers_a_known_palm_width(hand):
    """A scan of the template with a palm 7% wider and bones re-proportioned, posed:
    registering the unchanged template with lengths and palm free finds the width and
    the joints; with the lengths alone the joints come out farther off."""
    rng = np.random.default_rng(5)
    tips = [5, 9, 13, 17, 21]
    true_l = hand.bone_lengths() * np.where(rng.random(22) < 0.5, 0.96, 1.04)
    true_l[tips] = hand.bone_lengths()[tips]
    subject = hand.with_palm_width(1.07).with_bone_lengths(np.where(hand.parents >= 0, true_l, 1.0))
    R, root = flexed(6), torch.tensor([1.0, 0.0, -2.0], dtype=D)
    points, normals, joints = _scan_of(subject, R, root)
    errs = {}
    for palm in (True, False):
        settings = RegisterSettings(lengths=True, palm_width=palm, prior_rotation=0.0, prior_root=0.0,
                                    prior_length=0.0, iterations=25, max_points=20000)
        reg = register_scan(hand, matrix_to_quaternion(R), root, points, normals, settings)
        errs[palm] = np.linalg.norm(reg.joints.numpy() - joints, axis=1)
        if palm:
            assert reg.palm_width == pytest.approx(1.07, abs=0.01)
        else:
            assert reg.palm_width == 1.0
    assert errs[True].mean() < 0.3, errs[True]
    assert errs[False].mean() > 1.5 * errs[True].mean()


def test_register_frames_regrid_finds_a_curled_finger_again(hand, model, tmp_path):
    """A ring finger curled as in a fist, started straight (a keypoint solve of a fist can
    put a digit there): the registration alone leaves it far from its scan (every scan
    point of it is beyond the pairing distance), the digits' grid search (``regrid``)
    finds it; the rest of the hand stays registered either way, and the report names the
    digit."""
    ring = [14, 15, 16]
    R, root = flexed(3), torch.zeros(3, dtype=D)
    rv = np.zeros((22, 3))
    rv[ring, 2] = -1.35  # each ring joint flexed 77 degrees toward the palm
    R_fist = R.clone()
    R_fist[ring] = axis_angle_to_matrix(torch.as_tensor(rv[ring]))
    start = R.clone()
    start[ring] = axis_angle_to_matrix(torch.as_tensor(np.tile([0.0, 0.0, -0.1], (3, 1))))
    (tmp_path / "scans" / "clean").mkdir(parents=True)
    scan = posed(model, R_fist, root)[0]
    save_mesh(tmp_path / "scans" / "clean" / "a.ply", scan, hand.faces)
    subject = SimpleNamespace(root=tmp_path)
    q0 = matrix_to_quaternion(start)[None]
    settings = RegisterSettings()
    plain = register_frames(subject, ["a"], hand, q0, root[None], settings)
    again = register_frames(subject, ["a"], hand, q0, root[None], settings, regrid=True)
    err = {k: angles_deg(quaternion_to_matrix(out.quaternions[0]), R_fist)
           for k, out in (("plain", plain), ("regrid", again))}  # fmt: skip
    others = [j for j in range(22) if j not in ring and j not in FIXED]
    assert err["plain"][ring].max() > 30  # the premise: alone it stays in the wrong minimum
    # the proximal and middle joints found to a few degrees; the fingertip's short segment
    # is held loosely by its small skin
    assert err["regrid"][ring[:2]].max() < 8 and err["regrid"][ring[2]] < 25, err["regrid"][ring]
    assert err["regrid"][others].max() < 3 and err["plain"][others].max() < 5
    assert again.reports["a"]["regrid"]["digits"] == ["ring"]
    assert again.reports["a"]["fit_mm"] < again.reports["a"]["regrid"]["fit_mm_before"]
    # the surface agrees: the regridded pose lies on the scan
    got = model.verts(quaternion_to_matrix(again.quaternions[0]), again.root[0],
                      torch.zeros(model.n_params, dtype=D)).numpy()  # fmt: skip
    owner = np.asarray(hand.weights).argmax(1)
    on_ring = np.isin(owner, ring)
    before = model.verts(quaternion_to_matrix(plain.quaternions[0]), plain.root[0],
                         torch.zeros(model.n_params, dtype=D)).numpy()  # fmt: skip
    d, d0 = np.linalg.norm(got - scan, axis=1), np.linalg.norm(before - scan, axis=1)
    assert d[on_ring].mean() < 1.5 and d0[on_ring].mean() > 10 and d.mean() < 0.3
