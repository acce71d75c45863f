"""WebXR / Leap joint orders -> DeepHandMesh keypoints, and the pose solver on real captured
keypoints (../shared/data/real; those tests skip when it is absent)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dhmlite.errors import InputError
from dhmlite.io.realdata import (
    LEAP_JOINT_NAMES,
    LEAP_TO_KEYPOINT,
    WEBXR_JOINT_NAMES,
    WEBXR_TO_KEYPOINT,
    estimate_wrist,
    leap_to_keypoints,
    load_real_keypoints,
    webxr_to_keypoints,
)
from dhmlite.pose.solver import DIGIT_JOINTS, PoseSolver, bone_direction_errors, mean_bone_lengths
from dhmlite.rig.hand import JOINT_NAMES, KEYPOINT_NAMES, PARENTS, HandModel

# the tables written out by hand, from the README's mapping (independent of the code's)
WEBXR_EXPECTED = {
    "b_r_wrist": "wrist", "b_r_thumb1": "thumb-metacarpal", "b_r_thumb2": "thumb-phalanx-proximal",
    "b_r_thumb3": "thumb-phalanx-distal", "b_r_thumb_null": "thumb-tip",
    "b_r_index1": "index-finger-phalanx-proximal", "b_r_index2": "index-finger-phalanx-intermediate",
    "b_r_index3": "index-finger-phalanx-distal", "b_r_index_null": "index-finger-tip",
    "b_r_middle1": "middle-finger-phalanx-proximal", "b_r_middle2": "middle-finger-phalanx-intermediate",
    "b_r_middle3": "middle-finger-phalanx-distal", "b_r_middle_null": "middle-finger-tip",
    "b_r_ring1": "ring-finger-phalanx-proximal", "b_r_ring2": "ring-finger-phalanx-intermediate",
    "b_r_ring3": "ring-finger-phalanx-distal", "b_r_ring_null": "ring-finger-tip",
    "b_r_pinky1": "pinky-finger-phalanx-proximal", "b_r_pinky2": "pinky-finger-phalanx-intermediate",
    "b_r_pinky3": "pinky-finger-phalanx-distal", "b_r_pinky_null": "pinky-finger-tip",
}  # fmt: skip
LEAP_EXPECTED = {"b_r_thumb1": "thumb_mcp", "b_r_thumb2": "thumb_pip", "b_r_thumb3": "thumb_dip",
                 "b_r_thumb_null": "thumb_tip", "b_r_index1": "index_mcp", "b_r_index_null": "index_tip",
                 "b_r_middle2": "middle_pip", "b_r_ring3": "ring_dip", "b_r_pinky1": "pinky_mcp"}  # fmt: skip


def test_mapping_tables():
    assert len(WEBXR_JOINT_NAMES) == 25 and len(LEAP_JOINT_NAMES) == 21
    for dhm, webxr in WEBXR_EXPECTED.items():
        assert WEBXR_JOINT_NAMES[WEBXR_TO_KEYPOINT[KEYPOINT_NAMES.index(dhm)]] == webxr
    for dhm, leap in LEAP_EXPECTED.items():
        assert LEAP_JOINT_NAMES[LEAP_TO_KEYPOINT[KEYPOINT_NAMES.index(dhm)]] == leap
    assert LEAP_TO_KEYPOINT[KEYPOINT_NAMES.index("b_r_wrist")] == -1
    assert len(set(WEBXR_TO_KEYPOINT)) == 21
    assert not {WEBXR_JOINT_NAMES.index(f"{f}-finger-metacarpal") for f in ("index", "middle", "ring", "pinky")} & set(
        WEBXR_TO_KEYPOINT
    )


def test_webxr_and_leap_conversion_pick_rows():
    x = np.arange(2 * 25 * 3, dtype=float).reshape(2, 25, 3)
    kp = webxr_to_keypoints(x)
    assert kp.shape == (2, 21, 3)
    assert np.array_equal(kp[:, KEYPOINT_NAMES.index("b_r_index2")], x[:, WEBXR_JOINT_NAMES.index("index-finger-phalanx-intermediate")])
    with pytest.raises(InputError, match="joints"):
        webxr_to_keypoints(np.zeros((21, 3)))
    with pytest.raises(InputError, match="NaN"):
        leap_to_keypoints(np.full((21, 3), np.nan))


def test_estimate_wrist_in_a_known_palm_frame():
    """A palm built in a frame where the formula is plain: MCPs on the x axis, the thumb CMC
    proximal, normal +z; the estimate is the fixed offset scaled by the knuckle width,
    and it moves rigidly with the hand."""
    width = 60.0
    kp = np.zeros((21, 3))
    for k, f in enumerate(("index", "middle", "ring", "pinky")):
        kp[KEYPOINT_NAMES.index(f"b_r_{f}1")] = (width / 2 - k * width / 3, 0.0, 0.0)  # index at +x
    kp[KEYPOINT_NAMES.index("b_r_thumb1")] = (40.0, -50.0, 0.0)
    M = kp[KEYPOINT_NAMES.index("b_r_middle1")]
    n = np.cross(M - kp[KEYPOINT_NAMES.index("b_r_thumb1")], [1, 0, 0])
    n /= np.linalg.norm(n)
    u = np.cross([1, 0, 0], n)
    c = kp[[KEYPOINT_NAMES.index(f"b_r_{f}1") for f in ("index", "middle", "ring", "pinky")]].mean(0)
    expected = c + width * (-0.3056 * np.array([1.0, 0, 0]) - 1.3146 * u + 0.5311 * n)
    assert np.allclose(estimate_wrist(kp), expected, atol=1e-3)
    from scipy.spatial.transform import Rotation

    M3 = Rotation.from_rotvec([0.4, -0.2, 1.0]).as_matrix()
    assert np.allclose(estimate_wrist(kp @ M3.T + 5), estimate_wrist(kp) @ M3.T + 5, atol=1e-9)


def test_load_rejects_unknown_orders(tmp_path):
    p = tmp_path / "x.npz"
    np.savez(p, joints_mm=np.zeros((1, 21, 3)), joint_names=np.array([f"j{i}" for i in range(21)]))
    with pytest.raises(InputError, match="neither"):
        load_real_keypoints(p)
    np.savez(p, something=np.zeros(3))
    with pytest.raises(InputError, match="joints_mm"):
        load_real_keypoints(p)
    with pytest.raises(InputError, match="not found"):
        load_real_keypoints(tmp_path / "missing.npz")


# --------------------------------------------------------------------------- real data
def _template() -> HandModel:
    from dhmlite.synth.skeleton import template_bind

    return HandModel(np.zeros((0, 3)), np.zeros((0, 3), int), JOINT_NAMES, PARENTS, template_bind(), np.zeros((0, 22)))


def _geodesic(A, B):
    M = A.transpose(-1, -2) @ B
    c = ((M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    s = torch.linalg.vector_norm(M - M.transpose(-1, -2), dim=(-2, -1)) / (2 * np.sqrt(2))
    return torch.rad2deg(torch.atan2(s, c))


def test_handyjs_estimate_of_the_wrist(real_data):
    """On the Handy.js poses (which measure the wrist) the estimate is within a few mm."""
    data = load_real_keypoints(real_data / "keypoints" / "handyjs_poses_right_25.npz")
    assert data.source == "webxr" and data.keypoints.shape == (55, 21, 3)
    err = np.linalg.norm(estimate_wrist(data.keypoints) - data.keypoints[:, KEYPOINT_NAMES.index("b_r_wrist")], axis=1)
    assert np.median(err) < 8 and err.max() < 20


@pytest.mark.parametrize("name", ["handyjs_poses_right_25", "leap_grab_right21", "leap_pinch_right21",
                                  "leap_wave_right21", "leap_three-claps_right21", "leap_HandSplay-110fps_right21"])  # fmt: skip
def test_real_keypoints_give_finite_orthonormal_smooth_rotations(real_data, name):
    data = load_real_keypoints(real_data / "keypoints" / f"{name}.npz")
    hand = _template()
    solver = PoseSolver(hand, dtype=torch.float64)
    kp = torch.as_tensor(data.keypoints)
    L = mean_bone_lengths(kp, solver)
    pose = solver(kp, bone_lengths=L)
    R = pose.rotations
    assert torch.isfinite(R).all()
    eye = torch.eye(3, dtype=R.dtype)
    assert (R.transpose(-1, -2) @ R - eye).abs().max() < 1e-9
    assert (torch.linalg.det(R) - 1).abs().max() < 1e-9
    assert (pose.quaternions[..., 0] >= 0).all()
    # FK reproduces the (normalised) digit bones; the palm bones come from the rigid fit
    err = bone_direction_errors(pose, hand, pose.joints, L)
    digit_bones = [j - 1 for d in DIGIT_JOINTS for j in (d[1], d[2], d[2] + 1)]
    assert err[:, digit_bones].max() < 1e-5
    assert err.mean() < 5
    if data.timestamp_us is not None:  # a recorded sequence: no flips between frames
        step = _geodesic(R[:-1], R[1:])
        assert step.max() < 30, f"a joint turns by {step.max():.1f} deg between two frames"
