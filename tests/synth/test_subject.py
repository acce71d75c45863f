import numpy as np
import pytest
import torch

from dhmlite.rig.hand import DIGITS, PARENTS
from dhmlite.rig.kinematics import forward_kinematics, lbs, skinning_transforms
from dhmlite.synth import load_config
from dhmlite.synth import poses as P

CFG = load_config().subject


def test_bone_lengths_differ_by_the_configured_amount(template, subject):
    ratio = subject.bone_lengths()[1:] / template.bone_lengths()[1:]
    assert np.abs(ratio - 1).max() <= CFG.bone_length + 1e-9
    assert np.abs(ratio - 1).max() > 0.5 * CFG.bone_length  # really drawn, not all ~1
    # inside the digits the palm-width shift moves joints rigidly: ratio = the drawn scale
    scale = np.array(subject.params["bone_scale"])
    for f in P.FINGERS:
        for j in DIGITS[f][1:]:
            assert np.isclose(ratio[j - 1], scale[j], atol=1e-9)


def test_palm_width_and_thickness_differ_by_the_drawn_amounts(template, subject):
    pw = subject.params["palm_width_scale"]
    assert abs(pw - 1) <= CFG.palm_width
    # the knuckles spread apart by the palm-width factor (lateral distance index-pinky)
    step1 = template.with_bone_lengths(template.bone_lengths() * np.array(subject.params["bone_scale"]))
    jt, js = step1.joint_positions, subject.joints
    i, p = DIGITS["index"][0], DIGITS["pinky"][0]
    assert np.isclose((js[p, 0] - js[i, 0]) / (jt[p, 0] - jt[i, 0]), pw, rtol=1e-9)
    hand_bl = template.with_bone_lengths(subject.bone_lengths())
    w = template.weights
    for name, t in subject.params["digit_thickness_scale"].items():
        assert abs(t - 1) <= CFG.finger_thickness
        k = 2 if name == "thumb" else 1  # a middle phalanx: mean distance of its skin to its axis
        j, c = DIGITS[name][k], DIGITS[name][k + 1]
        own = w[:, j] > 0.9
        assert own.sum() > 50

        def radial(v, joints, j=j, c=c, own=own):
            a, b = joints[j], joints[c]
            u = (b - a) / np.linalg.norm(b - a)
            d = v[own] - a
            return np.linalg.norm(d - (d @ u)[:, None] * u, axis=1).mean()
        got = radial(subject.rest, subject.joints) / radial(hand_bl.verts, hand_bl.joint_positions)
        assert abs(got - t) < 0.03 + CFG.local_shape_mm / 7.0, name


def test_truth_at_rest_is_the_rest_shape_and_rigid_under_a_wrist_turn(subject):
    R = torch.eye(3, dtype=torch.float64).repeat(1, 22, 1, 1)
    v, _ = subject.pose(R)
    assert np.allclose(v[0].numpy(), subject.rest, atol=1e-9)
    W = torch.as_tensor(P.random_rotations(np.random.default_rng(0), 1, 60.0))
    v, _ = subject.pose(P.with_wrist(R, W.numpy(), subject.bind))
    c = subject.bind[0, :3, 3]
    assert np.allclose(v[0].numpy(), (subject.rest - c) @ W[0].numpy().T + c, atol=1e-9)


def test_pose_effects_have_the_configured_amplitudes(subject):
    a = np.zeros((2, 21))
    a[1, [P._A[f"{f}_mcp_flex"] for f in P.FINGERS]] = 90.0
    R = P.angles_to_rotations(a)
    off = subject.pose_offsets(R).numpy()
    assert np.abs(off[0]).max() == 0.0  # nothing at rest
    # the dorsal knuckle of a 90-degree MCP moves out by about knuckle_mm
    j = DIGITS["middle"][0]
    Rj, pj = subject.bind[j, :3, :3], subject.bind[j, :3, 3]
    loc = (subject.rest - pj) @ Rj
    dorsal = np.argmin(loc[:, 1] + 10 * np.abs(loc[:, 0]) + 10 * np.abs(loc[:, 2]))
    out = -(off[1, dorsal] @ Rj[:, 1])
    assert 0.6 * CFG.knuckle_mm < out <= CFG.knuckle_mm + 1e-9
    assert np.linalg.norm(off[1], axis=1).max() <= CFG.knuckle_mm + 2 * CFG.bulge_mm


def test_dqs_truth_keeps_volume_where_lbs_loses_it(subject):
    """A 100-degree PIP: the truth (DQS, no effects) keeps the finger's volume better than
    LBS of the same rest shape (slow reference: divergence theorem on the posed mesh)."""
    import trimesh

    a = np.zeros((1, 21))
    a[0, P._A["index_pip"]] = 100.0
    a[0, P._A["middle_pip"]] = 100.0
    R = P.angles_to_rotations(a)
    v_dqs, _ = subject.pose(R, effects=False)
    bind = torch.as_tensor(subject.bind)
    A = skinning_transforms(forward_kinematics(R, bind, PARENTS), bind)
    v_lbs = lbs(torch.as_tensor(subject.rest), torch.as_tensor(subject.weights), A)
    vol = [trimesh.Trimesh(v, subject.faces, process=False).volume
           for v in (subject.rest, v_dqs[0].numpy(), v_lbs[0].numpy())]
    assert abs(vol[1] - vol[0]) < abs(vol[2] - vol[0])
    assert vol[2] < vol[0]  # LBS collapses the bend


def test_with_palm_width_is_the_studios_palm_width(template):
    """``HandModel.with_palm_width`` across the template's x is the studio subject's palm
    step: a subject drawn with every other difference off is the template widened by its
    drawn palm scale (joints and rest mesh); the derived palm axis is x to within 5 deg."""
    from dataclasses import replace

    from dhmlite.synth.subject import make_subject

    cfg = replace(CFG, bone_length=0.0, finger_thickness=0.0, local_shape_mm=0.0)
    subj = make_subject(template, cfg, np.random.default_rng(3))
    pw = subj.params["palm_width_scale"]
    assert abs(pw - 1) > 0.01
    ref = template.with_palm_width(pw, axis=(1.0, 0.0, 0.0))
    np.testing.assert_allclose(ref.joint_positions, subj.joints, atol=1e-9)
    np.testing.assert_allclose(ref.verts, subj.rest, atol=1e-9)
    assert abs(template.palm_axis() @ np.array([1.0, 0.0, 0.0])) > np.cos(np.radians(5))  # its sign does not matter
    # palm_width_of reads the width back from the joints, along either axis
    assert template.palm_width_of(subj.joints, axis=(1.0, 0.0, 0.0)) == pytest.approx(pw, rel=1e-9)
    assert template.palm_width_of(template.with_palm_width(1.07).joint_positions) == pytest.approx(1.07, rel=1e-9)
