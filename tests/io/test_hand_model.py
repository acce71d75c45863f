"""DeepHandMesh hand_model/ reader and writer: the exact line formats, round trips, bad input."""

import shutil

import numpy as np
import pytest

from dhmlite.errors import InputError
from dhmlite.io import load_hand_model, save_hand_model
from dhmlite.rig.hand import JOINT_NAMES, PARENTS, HandModel


def test_toy_fixture_parses_to_expected_arrays(toy_hand_folder):
    hand = load_hand_model(toy_hand_folder)
    # hand.obj is in cm; loaded into mm (x10), as DeepHandMesh's loader does
    np.testing.assert_array_equal(hand.verts, [[0, 0, 0], [10, 0, 0], [10, 20, 0], [0, 20, 5]])
    np.testing.assert_array_equal(hand.faces, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(hand.uv, [[0, 0], [1, 0], [1, 1], [0, 1]])
    np.testing.assert_array_equal(hand.face_uv, [[0, 1, 2], [0, 2, 3]])
    assert hand.joint_names == ["root", "mid", "tip"]
    np.testing.assert_array_equal(hand.parents, [-1, 0, 1])
    np.testing.assert_array_equal(
        hand.weights, [[1, 0, 0], [0.25, 0.75, 0], [0, 0.5, 0.5], [0, 0, 1]]
    )
    # tip: 90 degrees about z, at (1, 2, 0) cm = (10, 20, 0) mm
    np.testing.assert_array_equal(
        hand.bind[2], [[0, -1, 0, 10], [1, 0, 0, 20], [0, 0, 1, 0], [0, 0, 0, 1]]
    )
    # local pose of tip relative to mid, from the file, in mm: a 20 mm step along mid's x
    np.testing.assert_allclose(hand.local_bind()[2], np.array(
        [[1, 0, 0, 20], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]), atol=1e-12)
    np.testing.assert_allclose(hand.bone_lengths(), [0, 10, 20])


def _random_hand(rng, n_verts=40):
    J = len(JOINT_NAMES)
    bind = np.tile(np.eye(4), (J, 1, 1))
    for j in range(J):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        bind[j, :3, :3] = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
        bind[j, :3, 3] = rng.normal(size=3) * 40
    w = rng.random((n_verts, J)) * (rng.random((n_verts, J)) < 0.2)
    w[:, 0] += 1e-3
    w /= w.sum(1, keepdims=True)
    faces = rng.integers(0, n_verts, size=(60, 3))
    uv = rng.random((n_verts, 2))
    return HandModel(rng.normal(size=(n_verts, 3)) * 50, faces, list(JOINT_NAMES), np.array(PARENTS),
                     bind, w, uv, faces.copy())


def test_round_trip(tmp_path):
    hand = _random_hand(np.random.default_rng(0))
    save_hand_model(hand, tmp_path / "hand_model")
    back = load_hand_model(tmp_path / "hand_model", n_joints=22)
    # mm -> cm -> mm is exact up to float64 rounding of the /10 and x10
    np.testing.assert_allclose(back.verts, hand.verts, rtol=1e-15, atol=1e-12)
    np.testing.assert_array_equal(back.faces, hand.faces)
    np.testing.assert_allclose(back.bind, hand.bind, rtol=1e-15, atol=1e-12)
    np.testing.assert_array_equal(back.weights, hand.weights)  # written with repr: exact
    np.testing.assert_array_equal(back.uv, hand.uv)
    np.testing.assert_array_equal(back.face_uv, hand.face_uv)
    assert back.joint_names == hand.joint_names
    np.testing.assert_array_equal(back.parents, hand.parents)


def test_save_replaces_whole_folder_atomically(tmp_path):
    hand = _random_hand(np.random.default_rng(1))
    out = tmp_path / "hand_model"
    save_hand_model(hand, out)
    bad = hand.copy()
    bad.weights[0] *= 2  # invalid: does not sum to 1
    with pytest.raises(InputError, match="sum to 1"):
        save_hand_model(bad, out)
    # the good folder is still there, untouched, and no temporary folder is left
    np.testing.assert_array_equal(load_hand_model(out).weights, hand.weights)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hand_model"]


@pytest.fixture
def toy_copy(tmp_path, toy_hand_folder):
    dst = tmp_path / "hand_model"
    shutil.copytree(toy_hand_folder, dst)
    return dst


def _edit(path, old, new):
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))


def test_truncated_obj(toy_copy):
    text = (toy_copy / "hand.obj").read_text()
    (toy_copy / "hand.obj").write_text(text[: text.index("v 1.0 2.0")])  # cut mid-file
    with pytest.raises(InputError, match=r"hand\.obj: no faces"):
        load_hand_model(toy_copy)


def test_truncated_obj_faces_past_vertices(toy_copy):
    lines = (toy_copy / "hand.obj").read_text().splitlines()
    (toy_copy / "hand.obj").write_text("\n".join(x for x in lines if not x.startswith("v 0.0 2.0")))
    with pytest.raises(InputError, match="only 3 vertices"):
        load_hand_model(toy_copy)


def test_skeleton_unknown_parent(toy_copy):
    _edit(toy_copy / "skeleton.txt", "tip 2 1", "tip 2 7")
    with pytest.raises(InputError, match=r"skeleton\.txt: line 4: joint 'tip' names unknown parent id 7"):
        load_hand_model(toy_copy)


def test_skeleton_wrong_joint_count(toy_copy):
    with pytest.raises(InputError, match="has 3 joints, expected 22"):
        load_hand_model(toy_copy, n_joints=22)
    _edit(toy_copy / "skeleton.txt", "tip 2 1\n", "")
    # weights and pose files still name 'tip': the skeleton is short by one joint
    with pytest.raises(InputError, match="unknown joint 'tip'"):
        load_hand_model(toy_copy)


def test_weights_unknown_joint(toy_copy):
    _edit(toy_copy / "skinning_weight.txt", "3 tip 1.0", "3 thumb 1.0")
    with pytest.raises(InputError, match=r"skinning_weight\.txt: line 4: unknown joint 'thumb'"):
        load_hand_model(toy_copy)


def test_weights_not_summing_to_one(toy_copy):
    _edit(toy_copy / "skinning_weight.txt", "mid 0.5 tip 0.5", "mid 0.5 tip 0.4")
    with pytest.raises(InputError, match="vertex 2 sums to 0.9"):
        load_hand_model(toy_copy)


def test_inconsistent_pose_files(toy_copy):
    _edit(toy_copy / "local_pose.txt", "tip 1 0 0 2", "tip 1 0 0 3")
    with pytest.raises(InputError, match="disagree at joint 'tip'"):
        load_hand_model(toy_copy)


def test_not_a_folder(tmp_path):
    with pytest.raises(InputError, match="not a folder"):
        load_hand_model(tmp_path / "nope")


def _scale_pose_line(path, joint, s):
    """Scale the rotation part of ``joint``'s matrix in a ``*_pose.txt`` file by ``s``."""
    lines = []
    for line in path.read_text().splitlines():
        tok = line.split()
        if tok and tok[0] == joint:
            m = np.array([float(t) for t in tok[1:]]).reshape(4, 4)
            m[:3, :3] *= s
            line = joint + " " + " ".join(repr(float(x)) for x in m.reshape(-1))
        lines.append(line)
    path.write_text("\n".join(lines) + "\n")


def test_non_rigid_bind_frame_is_rejected_on_load(tmp_path):
    hand = _random_hand(np.random.default_rng(2))
    save_hand_model(hand, tmp_path / "hand_model")
    _scale_pose_line(tmp_path / "hand_model" / "global_pose.txt", "b_r_ring2", 1.02)
    with pytest.raises(InputError, match=r"hand_model: bind: joint 'b_r_ring2' .*not a rotation"):
        load_hand_model(tmp_path / "hand_model", check_poses=False)


def test_pose_files_with_limited_decimals_load(tmp_path):
    """DeepHandMesh's pose files are text with a few decimals: their frames are rotations
    only to about 1e-4, and load."""
    hand = _random_hand(np.random.default_rng(3))
    save_hand_model(hand, tmp_path / "hand_model")
    for name in ("local_pose.txt", "global_pose.txt", "global_pose_inv.txt"):
        path = tmp_path / "hand_model" / name
        path.write_text("".join(
            tok[0] + " " + " ".join(f"{float(t):.4f}" for t in tok[1:]) + "\n"
            for tok in (line.split() for line in path.read_text().splitlines())))  # fmt: skip
    back = load_hand_model(tmp_path / "hand_model")
    R = back.bind[:, :3, :3]
    assert 1e-6 < np.abs(R.transpose(0, 2, 1) @ R - np.eye(3)).max() < 1e-3
