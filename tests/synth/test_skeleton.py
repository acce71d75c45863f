import numpy as np
import pytest
import torch

from dhmlite.errors import InputError
from dhmlite.rig.hand import DIGITS, JOINT_NAMES, PARENTS
from dhmlite.rig.kinematics import forward_kinematics
from dhmlite.rig.skeleton import bind_frames, frame_child
from dhmlite.synth.poses import angles_to_rotations
from dhmlite.synth.skeleton import (
    template_bind,
    template_joints,
    template_palmar,
)


def test_frames_follow_the_contract():
    bind = template_bind()
    p = bind[:, :3, 3]
    child = frame_child(PARENTS)
    pal = template_palmar()
    for j, name in enumerate(JOINT_NAMES):  # slow obvious loop over the 22 joints
        R = bind[j, :3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0
        x, y, z = R[:, 0], R[:, 1], R[:, 2]
        assert np.allclose(np.cross(x, y), z, atol=1e-12)
        if name.endswith("_null"):
            assert np.allclose(R, bind[PARENTS[j], :3, :3]), name
            continue
        c = child[j]
        want = -(p[c] - p[j]) / np.linalg.norm(p[c] - p[j])
        assert np.allclose(x, want, atol=1e-12), name
        assert y @ pal[j] > 0.3, name  # palmar side
    assert child[0] == JOINT_NAMES.index("b_r_middle1")
    assert child[1] == JOINT_NAMES.index("b_r_thumb1")


def test_flexion_moves_fingers_to_the_palm():
    """Flexing every finger joint by 30 degrees moves the tips towards the palm (-z in the
    template's world) and keeps the bone lengths (closed form)."""
    bind = torch.as_tensor(template_bind())
    a = np.zeros((1, 21))
    a[0, [0, 2, 3, 4, 6, 7, 8, 10, 11, 12, 14, 15]] = 30.0
    G = forward_kinematics(angles_to_rotations(a), bind, PARENTS)[0, :, :3, 3].numpy()
    p0 = template_joints()
    for f in ("index", "middle", "ring", "pinky"):
        tip = DIGITS[f][-1]
        assert G[tip, 2] < p0[tip, 2] - 20, f
        bl = np.linalg.norm(np.diff(G[list(DIGITS[f])], axis=0), axis=1)
        assert np.allclose(bl, np.linalg.norm(np.diff(p0[list(DIGITS[f])], axis=0), axis=1))


def test_template_is_hand_sized():
    p = template_joints()
    length = p[JOINT_NAMES.index("b_r_middle_null"), 1] - p[0, 1]
    assert 170 < length < 200  # wrist to middle fingertip, mm


def test_bind_frames_reject_bad_input():
    with pytest.raises(InputError, match="joints"):
        bind_frames(np.zeros((22, 2)), PARENTS, (0, 0, -1))
    with pytest.raises(InputError, match="coincides"):
        bind_frames(np.zeros((22, 3)), PARENTS, (0, 0, -1))
