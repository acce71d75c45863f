"""keypoints_to_pose / PoseSolver: recovery of known rotations on a hand skeleton built
here (joint positions of a plausible right hand, bind frames per docs/contracts.md, forward
kinematics of anatomical rotations), invariances, bone-length normalisation, mirroring,
fallbacks, input errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dhmlite.errors import InputError
from dhmlite.pose.solver import (
    DIGIT_JOINTS,
    PoseSolver,
    bone_lengths_of,
    digit_frames,
    flexion_angles,
    keypoints_to_joints,
    keypoints_to_pose,
    mean_bone_lengths,
    mirror_points,
    normalize_bone_lengths,
)
from dhmlite.rig.hand import DIGITS, JOINT_NAMES, KEYPOINT_TO_JOINT, PARENTS, HandModel
from dhmlite.rig.kinematics import forward_kinematics, quaternion_to_matrix

# --------------------------------------------------------------------------- skeleton
# Right hand at rest, mm: x ulnar (towards the pinky), y distal, z dorsal; palm faces -z.
_BASES = {"index": (-24.0, 88.0, 0.0), "middle": (-4.0, 92.0, 0.0), "ring": (14.0, 87.0, -1.0),
          "pinky": (30.0, 78.0, -3.0)}  # fmt: skip
_FAN = {"index": -7.0, "middle": -1.0, "ring": 6.0, "pinky": 12.0}
_LENGTHS = {"index": (41.0, 25.0, 20.0), "middle": (45.0, 28.0, 21.0), "ring": (42.0, 27.0, 20.0),
            "pinky": (33.0, 20.0, 18.0), "thumb": (43.0, 32.0, 26.0)}  # fmt: skip
_CURL = 4.0  # degrees of palmar bend at each finger joint at rest (not collinear)


def skeleton_joints() -> np.ndarray:
    p = np.zeros((22, 3))
    for d, base in _BASES.items():
        idx = DIGITS[d]
        p[idx[0]] = base
        a = np.deg2rad(_FAN[d])
        for k, L in enumerate(_LENGTHS[d]):
            c = np.deg2rad(_CURL * (k + 1))
            direction = np.array([np.sin(a) * np.cos(c), np.cos(a) * np.cos(c), -np.sin(c)])
            p[idx[k + 1]] = p[idx[k]] + L * direction
    t = DIGITS["thumb"]
    p[t[0]] = (-12.0, 14.0, -8.0)
    p[t[1]] = (-23.0, 26.0, -10.0)
    d = np.array([-0.58, 0.76, -0.29])
    d /= np.linalg.norm(d)
    for k, L in enumerate(_LENGTHS["thumb"]):
        p[t[k + 2]] = p[t[k + 1]] + L * d
    return p


def contract_bind(p: np.ndarray) -> np.ndarray:
    """Bind frames per docs/contracts.md, built independently of the solver: x = -(child -
    joint), y = the palmar direction made orthogonal, z = x cross y, tips as parents."""
    child = {0: JOINT_NAMES.index("b_r_middle1")}
    for j in range(1, 22):
        if PARENTS[j] >= 1 and PARENTS[j] not in child:
            child[PARENTS[j]] = j
    palmar = {j: np.array([0.0, 0.0, -1.0]) for j in range(22)}
    for j in DIGITS["thumb"]:
        palmar[j] = np.array([0.5, 0.0, -0.866])
    bind = np.tile(np.eye(4), (22, 1, 1))
    for j in range(22):
        if j in child:
            x = -(p[child[j]] - p[j])
            x /= np.linalg.norm(x)
            y = palmar[j] - palmar[j] @ x * x
            y /= np.linalg.norm(y)
            bind[j, :3, :3] = np.stack([x, y, np.cross(x, y)], 1)
        else:
            bind[j, :3, :3] = bind[PARENTS[j], :3, :3]
        bind[j, :3, 3] = p[j]
    return bind


def make_hand(bind=None) -> HandModel:
    bind = contract_bind(skeleton_joints()) if bind is None else bind
    return HandModel(np.zeros((0, 3)), np.zeros((0, 3), int), JOINT_NAMES, PARENTS, bind, np.zeros((0, 22)))


def rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def anatomical_rotations(n: int, seed: int = 0, flex=(-0.2, 1.4), abd=0.3) -> np.ndarray:
    """``(n, 22, 3, 3)``: random wrist rotation; base joints abduction about y then flexion
    about the new z (negative = palmar); middle/distal joints hinges about z."""
    rng = np.random.default_rng(seed)
    R = np.tile(np.eye(3), (n, 22, 1, 1))
    R[:, 0] = Rotation.random(n, random_state=seed).as_matrix()
    for digit in DIGIT_JOINTS:
        for i in range(n):
            R[i, digit[0]] = ry(rng.uniform(-abd, abd)) @ rz(-rng.uniform(*flex))
            for j in digit[1:]:
                R[i, j] = rz(-rng.uniform(*flex))
    return R


def pose_keypoints(hand: HandModel, R: np.ndarray, root=None):
    R = torch.as_tensor(R)
    root = torch.zeros(len(R), 3, dtype=R.dtype) if root is None else torch.as_tensor(root)
    G = forward_kinematics(R, torch.as_tensor(hand.bind), hand.parents, root)
    joints = G[:, :, :3, 3]
    return joints[:, list(KEYPOINT_TO_JOINT)], joints


def rotation_angle(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """Angle (degrees) of A^T B, via the quaternion (well conditioned near 0)."""
    q = torch.as_tensor(Rotation.from_matrix((A.transpose(-1, -2) @ B).reshape(-1, 3, 3).numpy()).as_quat())
    return torch.rad2deg(2 * torch.atan2(q[:, :3].norm(dim=-1), q[:, 3].abs())).reshape(A.shape[:-2])


def bone_angles(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    par = list(PARENTS[1:])
    da, db = a[:, 1:] - a[:, par], b[:, 1:] - b[:, par]
    cross = torch.linalg.vector_norm(torch.cross(da, db, dim=-1), dim=-1)
    return torch.rad2deg(torch.atan2(cross, (da * db).sum(-1)))


@pytest.fixture(scope="module")
def hand():
    return make_hand()


@pytest.fixture(scope="module")
def solver(hand):
    return PoseSolver(hand, dtype=torch.float64)


# --------------------------------------------------------------------------- recovery
def test_bind_keypoints_give_identity(hand, solver):
    kp = torch.as_tensor(hand.joint_positions[list(KEYPOINT_TO_JOINT)])
    pose = solver(kp)
    assert (pose.rotations[0] - torch.eye(3, dtype=torch.float64)).abs().max() < 1e-9
    assert torch.allclose(pose.quaternions[0], torch.tensor([1.0, 0, 0, 0], dtype=torch.float64), atol=1e-9)
    assert torch.allclose(pose.root[0], torch.as_tensor(hand.joint_positions[0]))
    assert torch.allclose(pose.joints[0], torch.as_tensor(hand.joint_positions), atol=1e-9)


def test_recovers_anatomical_rotations(hand, solver):
    R = anatomical_rotations(64, flex=(-0.2, 1.2))
    root = np.random.default_rng(1).normal(size=(64, 3)) * 200
    kp, joints = pose_keypoints(hand, R, root)
    pose = solver(kp)
    err = rotation_angle(pose.rotations, torch.as_tensor(R))  # (64, 22)
    assert err.max() < 0.05, f"max rotation error {err.max():.3g} deg at joint {int(err.max(0).values.argmax())}"
    assert torch.allclose(pose.root, torch.as_tensor(root))
    assert torch.allclose(pose.joints, joints, atol=1e-9)
    # quaternions are the rotations, canonical
    assert (pose.quaternions[..., 0] >= 0).all()
    assert torch.allclose(quaternion_to_matrix(pose.quaternions), pose.rotations, atol=1e-9)


def test_fk_reproduces_every_digit_bone_direction(hand, solver):
    """Exact for the digit bones even where flexion nears 90 degrees at the MCP (there
    the fallback decides the twist, which does not move the bone)."""
    R = anatomical_rotations(64, seed=3, flex=(-0.3, 1.65), abd=0.4)
    kp, joints = pose_keypoints(hand, R)
    pose = solver(kp)
    G = forward_kinematics(pose.rotations, torch.as_tensor(hand.bind), hand.parents, pose.root)
    ang = bone_angles(G[:, :, :3, 3], joints)
    assert ang.max() < 1e-5


def test_flexion_angles_of_hinges():
    R = torch.as_tensor(np.stack([rz(a) for a in (-1.2, -0.3, 0.0, 0.7)]))
    assert torch.allclose(flexion_angles(R), torch.tensor([-1.2, -0.3, 0.0, 0.7], dtype=torch.float64))


def test_hyperextension_is_a_negative_flexion_not_a_flip(hand, solver):
    R = np.tile(np.eye(3), (1, 22, 1, 1))
    R[0, 7] = rz(0.4)  # index PIP bent dorsally by 23 degrees
    R[0, 8] = rz(-0.6)  # DIP flexed
    kp, _ = pose_keypoints(hand, R)
    pose = solver(kp)
    assert rotation_angle(pose.rotations, torch.as_tensor(R)).max() < 1e-4
    assert flexion_angles(pose.rotations)[0, 7] == pytest.approx(0.4, abs=1e-6)


def test_three_point_plane_equals_svd_normal():
    """The closed-form three-point normal is the third left singular vector of the centred
    (parent, joint, child) points."""
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(50, 3, 3)) * 30
    centred = pts - pts.mean(1, keepdims=True)
    U, _, _ = np.linalg.svd(np.swapaxes(centred, 1, 2))
    normal = U[:, :, 2]
    u0 = pts[:, 1] - pts[:, 0]
    u1 = pts[:, 2] - pts[:, 1]
    cross = np.cross(u0, u1)
    cross /= np.linalg.norm(cross, axis=1, keepdims=True)
    assert np.allclose(np.abs((cross * normal).sum(1)), 1, atol=1e-9)


def test_digit_frames_plane_switch_is_continuous():
    """Straightening a finger slowly through the bend threshold never jumps the frame."""
    bones = torch.zeros(181, 5, 3, 3, dtype=torch.float64)
    bones[..., 0, :] = torch.tensor([0, 1.0, 0])
    bones[..., 1, :] = torch.tensor([0, 1.0, 0])
    ang = torch.deg2rad(torch.linspace(0, 45, 181, dtype=torch.float64))
    # distal bone bends in a plane tilted by 40 degrees from the base plane
    tilt = np.deg2rad(40)
    d = torch.stack([torch.sin(ang) * np.sin(tilt), torch.cos(ang), -torch.sin(ang) * np.cos(tilt)], -1)
    bones[..., 2, :] = d[:, None]
    second = torch.tensor([0, 0, -1.0], dtype=torch.float64).expand(181, 5, 3)
    A = digit_frames(bones, second, cos_range=(float(np.cos(np.deg2rad(10))), float(np.cos(np.deg2rad(20)))))
    step = rotation_angle(A[:-1, 0, 2], A[1:, 0, 2])
    # 0.25-degree input steps; the 40-degree plane change spreads over the 10-20 degree band
    assert step.max() < 2.5, f"frame jumps by {step.max():.3g} deg in one step"
    assert torch.isfinite(A).all()


def test_flat_hand_falls_back_without_nan(hand, solver):
    """Collinear fingers (a flat, fully straight hand) and even an MCP bent exactly onto
    the second vector stay finite and orthonormal."""
    p = hand.joint_positions.copy()
    for d in ("index", "middle", "ring", "pinky"):
        idx = DIGITS[d]
        direction = p[idx[1]] - p[idx[0]]
        direction /= np.linalg.norm(direction)
        for k in range(1, 4):
            p[idx[k]] = p[idx[0]] + direction * 25 * k
    flat = HandModel(hand.verts, hand.faces, hand.joint_names, hand.parents, contract_bind(p), hand.weights)
    s = PoseSolver(flat, dtype=torch.float64)
    kp = torch.as_tensor(p[list(KEYPOINT_TO_JOINT)])[None]
    R90 = np.tile(np.eye(3), (1, 22, 1, 1))
    R90[0, 10] = rz(-np.pi / 2)  # middle MCP flexed by exactly 90 degrees
    kp90, _ = pose_keypoints(flat, R90)
    for k in (kp, kp90):
        R = s(k).rotations
        assert torch.isfinite(R).all()
        eye = torch.eye(3, dtype=R.dtype)
        assert (R.transpose(-1, -2) @ R - eye).abs().max() < 1e-9
        assert (torch.linalg.det(R) - 1).abs().max() < 1e-9
    assert (s(kp).rotations - torch.eye(3, dtype=torch.float64)).abs().max() < 1e-9


# --------------------------------------------------------------------------- invariances
def test_rigid_motion_moves_the_result_rigidly(hand, solver):
    R = anatomical_rotations(16, seed=7)
    kp, _ = pose_keypoints(hand, R)
    M = torch.as_tensor(Rotation.random(random_state=2).as_matrix())
    t = torch.tensor([30.0, -400.0, 120.0], dtype=torch.float64)
    a, b = solver(kp), solver(kp @ M.T + t)
    # the wrist turns by M, every other local rotation is unchanged
    B0 = torch.as_tensor(hand.bind[0, :3, :3])
    assert torch.allclose(b.rotations[:, 0], B0.T @ M @ B0 @ a.rotations[:, 0], atol=1e-9)
    assert torch.allclose(b.rotations[:, 1:], a.rotations[:, 1:], atol=1e-9)
    assert torch.allclose(b.joints, a.joints @ M.T + t, atol=1e-9)


def test_palm_root_is_the_wrist_on_exact_keypoints(hand, solver):
    """Closed form: keypoints of a posed, moved skeleton put the palm fit's wrist exactly
    on the true wrist, as the wrist keypoint does."""
    R = anatomical_rotations(8, seed=21)
    root = np.random.default_rng(21).uniform(-300, 300, size=(8, 3))
    kp, joints = pose_keypoints(hand, R, root)
    wrist = PoseSolver(hand, dtype=torch.float64, root="wrist")
    for s in (solver, wrist):
        for path in (s, lambda k, s=s: s._solve_reference(k, None, False)):
            assert torch.allclose(path(kp).root, joints[:, 0], atol=1e-9)


def test_palm_root_against_an_independent_kabsch(hand, solver):
    """On noisy keypoints the root is the translation of the least-squares rigid fit of
    the bind palm onto its six keypoints (scipy's Kabsch, then the mean residual), and on
    average nearer the true wrist than the wrist keypoint."""
    from dhmlite.pose.solver import PALM_JOINTS

    rng = np.random.default_rng(5)
    R = anatomical_rotations(200, seed=5)
    kp, joints = pose_keypoints(hand, R, rng.uniform(-100, 100, size=(200, 3)))
    noisy = kp + torch.as_tensor(rng.normal(0, 2.0, size=kp.shape))
    got = solver(noisy)
    palm_kp = [KEYPOINT_TO_JOINT.index(j) for j in PALM_JOINTS]
    b = hand.bind[list(PALM_JOINTS), :3, 3]
    ref = np.zeros((200, 3))
    for i in range(200):
        x = noisy[i, palm_kp].numpy()
        rot, _ = Rotation.align_vectors(x - x.mean(0), b - b.mean(0))
        ref[i] = (x - rot.apply(b - hand.bind[0, :3, 3])).mean(0)
    assert np.allclose(got.root.numpy(), ref, atol=1e-8)
    assert torch.allclose(got.joints[:, 0], got.root)
    w = PoseSolver(hand, dtype=torch.float64, root="wrist")(noisy)
    assert torch.allclose(w.root, noisy[:, KEYPOINT_TO_JOINT.index(0)])
    assert torch.allclose(w.rotations, got.rotations)  # the root mode moves, never turns
    assert torch.allclose(got.joints - got.root[:, None], w.joints - w.root[:, None], atol=1e-9)
    err_palm = torch.linalg.vector_norm(got.root - joints[:, 0], dim=-1).mean()
    err_wrist = torch.linalg.vector_norm(w.root - joints[:, 0], dim=-1).mean()
    assert err_palm < 0.8 * err_wrist, (err_palm, err_wrist)


def test_scale_changes_nothing_but_the_normalisation(hand, solver):
    R = anatomical_rotations(8, seed=9)
    kp, _ = pose_keypoints(hand, R)
    L = torch.as_tensor(hand.bone_lengths())
    a = solver(kp, bone_lengths=L)
    b = solver(kp * 1.37, bone_lengths=L)
    assert torch.allclose(a.rotations, b.rotations, atol=1e-9)
    assert torch.allclose(b.joints - b.root[:, None], a.joints - a.root[:, None], atol=1e-9)
    assert torch.allclose(bone_lengths_of(b.joints), L.expand(8, 22), atol=1e-9)


def test_bone_length_normalisation_against_a_loop(hand):
    rng = np.random.default_rng(11)
    joints = torch.as_tensor(hand.joint_positions + rng.normal(size=(4, 22, 3)) * 3)
    L = torch.as_tensor(rng.uniform(10, 50, 22))
    out = normalize_bone_lengths(joints, L).numpy()
    ref = joints.numpy().copy()
    for b in range(4):  # slow obvious version: walk the tree from the root
        for j in range(1, 22):  # parents come before their children in JOINT_NAMES
            p = PARENTS[j]
            d = joints[b, j].numpy() - joints[b, p].numpy()
            ref[b, j] = ref[b, p] + d / np.linalg.norm(d) * L[j].item()
    assert np.allclose(out, ref, atol=1e-9)


def test_mean_bone_lengths(hand):
    R = anatomical_rotations(10, seed=13)
    kp, joints = pose_keypoints(hand, R)
    L = mean_bone_lengths(kp, hand)
    assert torch.allclose(L, torch.as_tensor(hand.bone_lengths()), atol=1e-9)
    # valid masks: a bone counts only where both ends are valid
    kp2 = kp.clone()
    valid = torch.ones(10, 21, dtype=torch.bool)
    kp2[0, 0] = 1e4  # thumb tip garbage in pose 0 ...
    valid[0, 0] = False  # ... but marked invalid
    assert torch.allclose(mean_bone_lengths(kp2, hand, valid=valid), L, atol=1e-9)
    # without a template, thumb0 sits at the wrist-CMC midpoint
    L0 = mean_bone_lengths(kp)
    half = torch.linalg.vector_norm(joints[:, 2] - joints[:, 0], dim=-1).mean() / 2
    assert L0[1] == pytest.approx(float(half)) and torch.allclose(L0[3:], L[3:])


def test_left_hand_is_mirrored(hand, solver):
    R = anatomical_rotations(6, seed=17)
    kp, _ = pose_keypoints(hand, R, np.full((6, 3), 50.0))
    right = solver(kp)
    left = solver(mirror_points(kp), side="left")
    assert left.mirrored and not right.mirrored
    assert torch.allclose(left.rotations, right.rotations, atol=1e-9)
    assert torch.allclose(mirror_points(left.joints), mirror_points(right.joints), atol=1e-9)
    assert torch.allclose(mirror_points(mirror_points(kp)), kp)


def _orthogonal_procrustes_det(hand, kp: torch.Tensor) -> np.ndarray:
    """Independent reference: the sign of det of the best orthogonal map (reflections
    allowed) from the template's six palm points onto the keypoints' (NumPy SVD)."""
    from dhmlite.pose.solver import PALM_JOINTS

    palm_kp = [KEYPOINT_TO_JOINT.index(j) for j in PALM_JOINTS]
    b = hand.joint_positions[list(PALM_JOINTS)]
    b = b - b.mean(0)
    out = []
    for x in kp.numpy()[:, palm_kp]:
        U, _, Vt = np.linalg.svd(b.T @ (x - x.mean(0)))
        out.append(np.sign(np.linalg.det(U @ Vt)))
    return np.asarray(out)


def test_palm_handedness_closed_form(hand, solver):
    """A rotated, scaled, moved copy of the template's palm has handedness +1 exactly, its
    mirror image -1; the sign agrees with an orthogonal Procrustes fit that may reflect."""
    kp0 = torch.as_tensor(hand.joint_positions[list(KEYPOINT_TO_JOINT)])
    Q = torch.as_tensor(Rotation.random(8, random_state=3).as_matrix())
    scale = torch.linspace(0.001, 3.0, 8, dtype=torch.float64)[:, None, None]  # metres to a giant
    kp = scale * kp0 @ Q.transpose(1, 2) + torch.randn(8, 1, 3, dtype=torch.float64) * 100
    assert torch.allclose(solver.handedness(kp), torch.ones(8, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(solver.handedness(mirror_points(kp)), -torch.ones(8, dtype=torch.float64), atol=1e-9)
    R = anatomical_rotations(64, seed=5)
    kp, _ = pose_keypoints(hand, R)
    noisy = kp + torch.randn(kp.shape, generator=torch.Generator().manual_seed(0), dtype=kp.dtype) * 2.0
    for k in (kp, noisy, mirror_points(noisy)):
        assert (np.sign(solver.handedness(k).numpy()) == _orthogonal_procrustes_det(hand, k)).all()


def test_left_keypoints_as_right_are_refused(hand, solver):
    """Mirrored (left) keypoints given as a right hand, or right ones given as left, raise an
    InputError naming the frames and the side to pass; noisy right hands never do."""
    R = anatomical_rotations(6, seed=31)
    kp, _ = pose_keypoints(hand, R, np.full((6, 3), 40.0))
    left = mirror_points(kp)
    mixed = torch.cat([kp[:3], left[3:4], kp[4:]])
    with pytest.raises(InputError, match=r'keypoints: frame\(s\) 3 .*left hand.*side="left"'):
        solver(mixed)
    with pytest.raises(InputError, match='right hand.*side="right"'):
        keypoints_to_pose(kp, solver=solver, side="left")
    with pytest.raises(InputError, match='side="left"'):
        PoseSolver(hand)(left[0].float())
    assert solver(left, side="left").mirrored  # the same frames, declared left: fine
    # 2 mm of noise per axis (the studio's) on 2000 right hands in every pose: never refused
    R = anatomical_rotations(2000, seed=37, flex=(-0.3, 1.5), abd=0.4)
    kp, _ = pose_keypoints(hand, R)
    noisy = kp + torch.randn(kp.shape, generator=torch.Generator().manual_seed(1), dtype=kp.dtype) * 2.0
    h = solver.handedness(noisy)
    assert h.min() > 0.0, f"a noisy right hand came within {float(h.min()):.2f} of the mirrored side"
    solver(noisy)


def test_flat_palm_template_has_no_handedness():
    """A template whose palm points are coplanar (no arch) cannot tell left from right by
    the palm: handedness 0, nothing refused."""
    p = skeleton_joints()
    p[:, 2] = 0.0
    flat = make_hand(contract_bind(p))
    s = PoseSolver(flat, dtype=torch.float64)
    kp, _ = pose_keypoints(flat, anatomical_rotations(4, seed=41))
    assert s.handedness(kp).abs().max() == 0.0 and s.handedness(mirror_points(kp)).abs().max() == 0.0
    s(mirror_points(kp))


def test_template_off_contract_is_calibrated(hand):
    """A template whose frames are twisted about their bones (and tilted) still gives the
    bind identity and FK that reproduces every bone."""
    bind = hand.bind.copy()
    rng = np.random.default_rng(19)
    for j in range(22):
        bind[j, :3, :3] = bind[j, :3, :3] @ Rotation.from_rotvec(rng.normal(size=3) * 0.1).as_matrix()
    odd = make_hand(bind)
    s = PoseSolver(odd, dtype=torch.float64)
    assert s.calibrated
    kp0 = torch.as_tensor(odd.joint_positions[list(KEYPOINT_TO_JOINT)])
    assert (s(kp0).rotations - torch.eye(3, dtype=torch.float64)).abs().max() < 1e-9
    R = anatomical_rotations(16, seed=21)
    kp, joints = pose_keypoints(hand, R)  # poses of the contract hand
    pose = s(kp)
    G = forward_kinematics(pose.rotations, torch.as_tensor(odd.bind), odd.parents, pose.root)
    digit = [j for d in DIGIT_JOINTS for j in d]
    assert bone_angles(G[:, :, :3, 3], joints)[:, [j for j in digit]].max() < 1e-5


def test_float32_solver_and_keypoints_to_pose(hand, solver):
    R = anatomical_rotations(8, seed=23)
    kp, _ = pose_keypoints(hand, R)
    ref = solver(kp)
    p32 = keypoints_to_pose(kp.float(), hand=hand)
    assert p32.rotations.dtype == torch.float32
    assert (p32.rotations.double() - ref.rotations).abs().max() < 1e-4
    s32 = PoseSolver(hand)
    assert s32(kp).rotations.dtype == torch.float64  # converted copy follows the input
    assert torch.allclose(keypoints_to_joints(kp, hand), ref.joints, atol=1e-9)
    assert ref.pose_vector.shape == (8, 88)


def test_gradients_flow_when_keypoints_require_grad(hand, solver):
    R = anatomical_rotations(2, seed=29, flex=(0.4, 0.9))
    kp, _ = pose_keypoints(hand, R)
    kp = kp.clone().requires_grad_(True)
    assert solver(kp).quaternions.requires_grad
    # the Jacobian against central differences in float64 (fast mode: random projections
    # u^T J v, so a missing or wrong entry anywhere shows)
    for lengths in (None, mean_bone_lengths(kp.detach(), solver)):
        def pose(k, lengths=lengths):
            p = solver(k, bone_lengths=lengths)
            return p.quaternions, p.joints

        assert torch.autograd.gradcheck(pose, (kp,), eps=1e-6, atol=1e-6, fast_mode=True)


def test_input_errors(hand, solver):
    with pytest.raises(InputError, match="keypoints"):
        solver(torch.zeros(2, 20, 3))
    bad = torch.zeros(1, 21, 3)
    bad[0, 3, 1] = float("nan")
    with pytest.raises(InputError, match="keypoints.*non-finite"):
        solver(bad)
    with pytest.raises(InputError, match="side"):
        solver(torch.zeros(1, 21, 3), side="middle")
    with pytest.raises(InputError, match="bone_lengths"):
        solver(torch.zeros(1, 21, 3), bone_lengths=torch.ones(21))
    with pytest.raises(InputError, match="hand="):
        keypoints_to_pose(torch.zeros(1, 21, 3))
    with pytest.raises(InputError, match="bend_range"):
        PoseSolver(hand, bend_range=(20, 10))
    with pytest.raises(InputError, match="root"):
        PoseSolver(hand, root="centroid")


# --------------------------------------------------------------------------- studio truth
@pytest.mark.slow
def test_studio_truth_noise_free(tmp_path_factory):
    """On `dhmlite synth --quick` truth (noise-free keypoints = the true joints): FK of the
    recovered rotations with the normalised bones reproduces the true bone directions
    within 1 degree on average, the flexion angles within 2 degrees on average."""
    import subprocess
    import sys

    from dhmlite.io import load_hand_model
    from dhmlite.pose.solver import bone_direction_errors

    folder = tmp_path_factory.mktemp("studio") / "s"
    subprocess.run([sys.executable, "-m", "dhmlite", "-q", "synth", str(folder), "--quick"], check=True)
    hand = load_hand_model(folder / "hand_model")
    truth = np.load(folder / "truth" / "poses.npz")
    J = torch.as_tensor(truth["joints"])
    kp = J[:, list(KEYPOINT_TO_JOINT)]
    solver = PoseSolver(hand, dtype=torch.float64)
    L = mean_bone_lengths(kp, solver)
    pose = solver(kp, bone_lengths=L)
    bone = bone_direction_errors(pose, hand, J, L)
    digit = [j for d in DIGIT_JOINTS for j in d]
    flex = torch.rad2deg(flexion_angles(pose.rotations[:, digit]) - flexion_angles(torch.as_tensor(truth["rotations"])[:, digit]))
    assert bone.mean() < 1.0, f"bone directions off by {bone.mean():.3f} deg on average"
    assert flex.abs().mean() < 2.0, f"flexion off by {flex.abs().mean():.3f} deg on average"
    # the studio's keypoints (2 mm noise per axis): right hands, well clear of the margin
    from dhmlite.io import load_subject

    noisy = torch.as_tensor(np.stack([f.keypoints for f in load_subject(folder).frames]))
    assert torch.allclose(solver.handedness(kp), torch.ones(len(kp), dtype=kp.dtype), atol=0.1)
    assert solver.handedness(noisy).min() > 0.0 and solver.handedness(mirror_points(noisy)).max() < 0.0
