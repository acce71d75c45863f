"""``curate template`` on the real artist-made hands (../shared/data/real/templates): a
valid, watertight, correctly skinned template; checked against the artist's own skinning
and against forward kinematics."""

import subprocess
import sys

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from dhmlite.curate.gltf import dhm_joint_for, load_skinned_gltf
from dhmlite.curate.template import TemplateSettings, build_template, read_template_inputs
from dhmlite.errors import InputError
from dhmlite.io import load_hand_model, save_keypoints
from dhmlite.rig.hand import JOINT_NAMES, PARENTS
from dhmlite.rig.kinematics import forward_kinematics, pose_mesh

FILES = ("godot_xr_hand_r.gltf", "webxr_generic_hand_right.glb")
J = {n: i for i, n in enumerate(JOINT_NAMES)}


@pytest.fixture(scope="module", params=FILES)
def built(request):
    from tests.conftest import REAL_DATA

    path = REAL_DATA / "templates" / request.param
    if not path.exists():
        pytest.skip(f"real data not found at {path}")
    with pytest.warns(UserWarning, match="converted to mm"):
        verts, faces, kp = read_template_inputs(path, path)
    return path, verts, faces, kp, build_template(verts, faces, kp)


def test_joint_names_map():
    assert dhm_joint_for("Thumb_Metacarpal_R") == "b_r_thumb1"
    assert dhm_joint_for("Little_Tip_R") == "b_r_pinky_null"
    assert dhm_joint_for("index-finger-phalanx-proximal") == "b_r_index1"
    assert dhm_joint_for("thumb-phalanx-distal") == "b_r_thumb3"
    assert dhm_joint_for("index-finger-metacarpal") is None
    assert dhm_joint_for("Palm_R") is None


def test_valid_watertight_template(built):
    _, verts, _, kp, hand = built
    hand.validate()
    assert abs(hand.n_verts - 12500) < 0.05 * 12500
    m = trimesh.Trimesh(hand.verts, hand.faces, process=False)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    assert len(m.split(only_watertight=False)) == 1
    assert ((hand.weights > 0).sum(1) <= 4).all()
    # the remesh stays on the artist's surface (coarse facets smoothed by the subdivision)
    d = cKDTree(trimesh.sample.sample_surface_even(trimesh.Trimesh(verts, built[2]), 200000, seed=0)[0]).query(hand.verts)[0]
    assert np.median(d) < 1.0 and d.max() < 4.0
    # the skeleton is the keypoints; thumb0 between wrist and thumb CMC
    from dhmlite.rig.hand import KEYPOINT_TO_JOINT

    np.testing.assert_allclose(hand.joint_positions[list(KEYPOINT_TO_JOINT)], kp, atol=1e-9)
    np.testing.assert_allclose(hand.joint_positions[J["b_r_thumb0"]], 0.5 * (kp[-1] + kp[3]), atol=1e-9)


def test_bind_frames_follow_the_contract(built):
    _, _, _, _, hand = built
    R = hand.bind[:, :3, :3]
    np.testing.assert_allclose(R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    p = hand.joint_positions
    for j, name in enumerate(JOINT_NAMES):
        if name.endswith("_null"):
            continue
        c = J["b_r_middle1"] if j == 0 else next(k for k in range(22) if PARENTS[k] == j)
        bone = (p[c] - p[j]) / np.linalg.norm(p[c] - p[j])
        np.testing.assert_allclose(-R[j, :, 0], bone, atol=1e-9)


def test_skinning_agrees_with_the_artists(built):
    path, *_, hand = built
    sk = load_skinned_gltf(path)
    art = sk.dhm_weights()[cKDTree(sk.verts * 1000).query(hand.verts)[1]]
    ours = hand.weights.copy()
    for w in (ours, art):  # the artists have no thumb0: count it with the palm
        w[:, 0] += w[:, J["b_r_thumb0"]]
        w[:, J["b_r_thumb0"]] = 0
    agree = (ours.argmax(1) == art.argmax(1)).mean()
    assert agree > 0.8, f"dominant joint agrees with the artist's on only {agree:.0%} of vertices"


def test_flexing_moves_the_finger_to_the_palm_and_nothing_else(built):
    *_, hand = built
    t = {k: torch.as_tensor(v) for k, v in hand.tensors(dtype=torch.float64).items()}
    R = torch.eye(3, dtype=torch.float64).repeat(1, 22, 1, 1)
    a = np.radians(-60.0)  # negative about z: towards the palm (docs/contracts.md frames)
    R[0, J["b_r_index1"]] = torch.tensor([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    posed = pose_mesh(t, R)[0].numpy()
    G = forward_kinematics(R, t["bind"], t["parents"])[0].numpy()
    tip_rest, tip_posed = hand.joint_positions[J["b_r_index_null"]], G[J["b_r_index_null"], :3, 3]
    palmar = hand.bind[0, :3, 1]
    assert (tip_posed - tip_rest) @ palmar > 20  # the tip went palmar, by centimetres
    near_tip = np.linalg.norm(hand.verts - tip_rest, axis=1) < 8
    moved = posed[near_tip] - hand.verts[near_tip]
    np.testing.assert_allclose(moved.mean(0), tip_posed - tip_rest, atol=3.0)
    index = [J[f"b_r_index{k}"] for k in "123"]
    still = hand.weights[:, index].sum(1) == 0  # no weight on the index finger
    assert still[hand.weights[:, J["b_r_pinky2"]] > 0.5].all()  # the pinky among them
    np.testing.assert_allclose(posed[still], hand.verts[still], atol=1e-9)


def test_cli_writes_a_hand_model(real_data, tmp_path):
    path = real_data / "templates" / FILES[1]
    out = tmp_path / "hand_model"
    r = subprocess.run([sys.executable, "-m", "dhmlite", "-q", "curate", "template", str(path), str(path),
                        "--out", str(out), "--verts", "6000"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    hand = load_hand_model(out)
    assert abs(hand.n_verts - 6000) < 300 and hand.joint_names == list(JOINT_NAMES)
    r = subprocess.run([sys.executable, "-m", "dhmlite", "curate", "template", str(path), str(path),
                        "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "already exists" in r.stderr


def test_bad_inputs(real_data, tmp_path):
    path = real_data / "templates" / FILES[1]
    kp = tmp_path / "kp.npy"
    bad = np.zeros((21, 3))
    bad[4, 1] = np.nan
    np.save(kp, bad)
    with pytest.raises(InputError, match="NaN"):
        read_template_inputs(path, kp)
    with pytest.warns(UserWarning):
        verts, faces, good = read_template_inputs(path, path)
    far = tmp_path / "far.json"
    save_keypoints(far, good + 1000.0)
    with pytest.warns(UserWarning):
        v, f, k = read_template_inputs(path, far)
    with pytest.raises(InputError, match="outside the scan"):
        build_template(v, f, k, TemplateSettings(target_verts=2000))
