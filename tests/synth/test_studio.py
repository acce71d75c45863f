import hashlib
import json

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from scipy.sparse.csgraph import connected_components

from dhmlite.cli import main
from dhmlite.io import load_hand_model, load_keypoints, load_mesh, load_subject, read_pts
from dhmlite.rig.hand import DIGITS, KEYPOINT_TO_JOINT, PARENTS
from dhmlite.synth import lbs_gap, load_config, make_studio
from dhmlite.synth import poses as P
from dhmlite.synth.gap import pose_effects


def test_folder_layout_and_manifest(quick_studio, quick_cfg, template):
    s = load_subject(quick_studio)
    train, test = s.split("train"), s.split("test")
    assert len(train) == quick_cfg.poses.n_train
    assert [f.id for f in train][:2] == ["train_0000", "train_0001"]
    assert len({f.sequence for f in test}) == quick_cfg.poses.n_test_sequences
    assert all(f.id.startswith("test_") for f in test)
    assert np.allclose(s.hand.verts, template.verts, atol=1e-9)  # hand_model/ is the template
    for f in s.frames[::17]:
        v, faces = load_mesh(f.truth)
        assert np.array_equal(faces, s.hand.faces) and v.shape == s.hand.verts.shape
        assert f.scan.exists()


def test_test_sequences_go_rest_target_rest(quick_studio):
    z = np.load(quick_studio / "truth" / "poses.npz")
    ids = [str(i) for i in z["ids"]]
    ang = z["angles"]
    train = np.array([i.startswith("train") for i in ids])
    seqs = sorted({i[: len(p) + 3] for i in ids for p in ("test", "val") if i.startswith(p + "_")})
    assert any(sq.startswith("val_") for sq in seqs) and any(sq.startswith("test_") for sq in seqs)
    for sq in seqs:
        k = np.array([i.startswith(sq) for i in ids])
        a = ang[k]
        assert np.abs(a[0]).max() < 1e-9  # starts at rest
        assert np.abs(a[-1]).max() < 0.15 * np.abs(a).max()  # ends near rest
        frame_no = [int(i.split("_")[-1]) for i in np.array(ids)[k]]
        assert np.all(np.diff(frame_no) == 6)  # every 6th frame kept
        target = a[np.abs(a).sum(1).argmax()]
        rms = np.sqrt(((ang[train] - target) ** 2).mean(1)).min()
        assert rms > 3.0  # the target is not in the training library


def test_val_split_is_its_own(quick_studio, quick_cfg):
    """The studio writes a validation split of its own sequences: disjoint from train and
    test in frames, sequences and poses; rendered by `curate render` beside the test frames."""
    from dhmlite.render.subject import frames_to_render

    s = load_subject(quick_studio)
    val, test, train = s.split("val"), s.split("test"), s.split("train")
    assert len(val) + len(test) + len(train) == len(s.frames)
    assert len({f.sequence for f in val}) == quick_cfg.poses.n_val_sequences >= 1
    assert all(f.id.startswith("val_") for f in val) and len(val) >= 10
    ids = [{f.id for f in x} for x in (train, val, test)]
    seqs = [{f.sequence for f in x} for x in (train, val, test)]
    for a, b in ((0, 1), (1, 2), (0, 2)):
        assert not ids[a] & ids[b] and not seqs[a] & seqs[b]
    kp = {n: np.stack([f.keypoints for f in x]) for n, x in (("val", val), ("test", test))}
    assert np.abs(kp["val"][:, None] - kp["test"][None]).max(-1).max(-1).min() > 1.0  # no shared pose
    assert {f.id for f in val} | {f.id for f in test} <= set(frames_to_render(s, with_test=True))
    from dhmlite.model.data import VAL_SPLIT, validation_ids

    assert validation_ids(s, 0, [f.id for f in train][:24]) == ([f.id for f in val], VAL_SPLIT)


def test_truth_skeleton_and_rotations(quick_studio):
    z = np.load(quick_studio / "truth" / "poses.npz")
    bl = np.load(quick_studio / "truth" / "bone_lengths.npy")
    J = z["joints"]
    par = np.array(PARENTS)
    got = np.linalg.norm(J[:, 1:] - J[:, par[1:]], axis=-1)
    assert np.allclose(got, bl[None, 1:], atol=1e-6)  # rigid bones in every frame
    assert np.allclose(J[:, 0], z["root"])
    R = z["rotations"]
    assert np.allclose(R @ R.transpose(0, 1, 3, 2), np.eye(3), atol=1e-9)
    for f in P.FINGERS:
        assert np.allclose(R[:, DIGITS[f][1], 2], [0, 0, 1], atol=1e-9)  # PIPs: about z only


def test_keypoints_round_trip_through_the_dhm_reader(quick_studio, quick_cfg):
    s = load_subject(quick_studio)
    z = np.load(quick_studio / "truth" / "poses.npz")
    index = {str(i): k for k, i in enumerate(z["ids"])}
    res = []
    for f in s.frames:
        kp, valid, score = read_pts(f.keypoints_path)
        kp2, valid2 = load_keypoints(f.keypoints_path)
        assert valid.all() and valid2.all() and np.array_equal(kp, kp2)
        res.append(kp - z["joints"][index[f.id]][list(KEYPOINT_TO_JOINT)])
    res = np.stack(res)
    assert abs(res.std() - quick_cfg.keypoints.noise_mm) < 0.1 * quick_cfg.keypoints.noise_mm
    assert abs(res.mean()) < 0.1


def _distance(points, verts, faces):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def test_scans_carry_forearm_fragments_and_bad_faces(quick_studio, quick_cfg):
    sc = quick_cfg.scans
    stats = json.loads((quick_studio / "truth" / "scans.json").read_text())
    s = load_subject(quick_studio)
    for f in s.frames[::9]:
        st = stats[f.id]
        v, faces = load_mesh(f.scan)
        # floating fragments: extra connected components (vertex connectivity)
        n = len(v)
        e = faces[:, [0, 1, 1, 2]].reshape(-1, 2)
        n_parts, label = connected_components(sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), (n, n)))
        big = np.bincount(label).argmax()
        off = _distance(v[label != big], v[label == big], faces[label[faces[:, 0]] == big])
        assert np.abs(off).min() > 2.0  # lifted off the surface
        assert n_parts - 1 == st["fragments"] and sc.fragments[0] <= st["fragments"] <= sc.fragments[1]
        # forearm: the scan reaches forearm_mm beyond the wrist along the forearm axis
        t = (v - np.array(st["wrist"])) @ np.array(st["forearm_axis"])
        assert sc.forearm_mm[0] <= st["forearm_mm"] <= sc.forearm_mm[1]
        assert abs(np.sort(t)[-10] - st["forearm_mm"]) < 2 * sc.spacing_mm
        # duplicate and degenerate faces
        srt = np.sort(faces, axis=1)
        n_dup = len(srt) - len(np.unique(srt, axis=0))
        n_deg = int((srt[:, 0] == srt[:, 1]).sum() + (srt[:, 1] == srt[:, 2]).sum())
        assert n_dup >= st["duplicate_faces"] and n_deg >= st["degenerate_faces"] > 0
        assert sc.holes[0] - 0.003 <= st["hole_fraction"] <= sc.holes[1] + 0.003


def test_scan_noise_and_holes_at_1mm(subject, template):
    """One scan at 1 mm: the noise along the normal has the drawn sigma (robust spread of
    the signed distance to the truth), and the truth has uncovered patches (holes)."""
    from dhmlite.rig.kinematics import forward_kinematics
    from dhmlite.synth.config import ScanConfig
    from dhmlite.synth.scans import make_scan

    a = P.GRASPS["relaxed"][0][None]
    R = P.angles_to_rotations(a)
    v, _ = subject.pose(R)
    G = forward_kinematics(R, torch.as_tensor(subject.bind), PARENTS)[0, 0].numpy()
    cfg = ScanConfig(spacing_mm=1.0, noise_mm=(0.4, 0.4), holes=(0.05, 0.05))
    sv, sf, st = make_scan(v[0].numpy(), subject.faces, G, np.random.default_rng(0), cfg)
    t = (sv - G[:3, 3]) @ G[:3, 0]
    d = _distance(sv[t < -15], v[0].numpy(), subject.faces)  # the hand, away from the wrist blend
    d = d[np.abs(d) < 3]  # not the fragments and spikes
    robust = 1.4826 * np.median(np.abs(d - np.median(d)))
    assert 0.8 * 0.4 < robust < 1.25 * np.hypot(0.4, 0.1)
    # holes: truth vertices with no scan vertex within 2 mm
    from scipy.spatial import cKDTree

    gap, _ = cKDTree(sv).query(v[0].numpy())
    uncovered = (gap > 2.0).mean()
    assert 0.01 < uncovered < 0.15
    assert abs(st["hole_fraction"] - 0.05) < 0.005


def test_truth_train_meshes_do_not_interpenetrate(quick_studio, quick_cfg, template):
    """Mesh-level check, independent of the capsules used when sampling: no vertex of one
    finger lies deeper than a few mm behind the surface of another (nearest vertex and
    its normal)."""
    from scipy.spatial import cKDTree

    from dhmlite.synth.subject import vertex_normals

    owner = template.weights.argmax(1)
    digit = np.full(len(owner), -1)
    for d, f in enumerate(P.FINGERS):
        digit[np.isin(owner, DIGITS[f][1:3])] = d  # middle and distal phalanges
    s = load_subject(quick_studio)
    worst = 0.0
    for f in s.split("train"):
        v, faces = load_mesh(f.truth)
        n = vertex_normals(v, faces)
        for d in range(3):
            a, b = np.flatnonzero(digit == d), np.flatnonzero(digit == d + 1)
            dist, k = cKDTree(v[b]).query(v[a])
            depth = -((v[a] - v[b][k]) * n[b][k]).sum(1)
            worst = max(worst, float(depth[dist < 4].max(initial=0.0)))
    assert worst < quick_cfg.poses.penetration_tol_mm + 2.5


def test_lbs_gap_against_a_slow_reference(quick_studio):
    gap = lbs_gap(quick_studio)
    assert gap["frames"] == len(load_subject(quick_studio).split("test"))
    assert gap["pose"]["max_mm"] > 1.0 and gap["identity"]["mean_mm"] > 0.2
    # one frame by hand: LBS as a loop over joints (the slow obvious way)
    s = load_subject(quick_studio)
    f = s.split("test")[len(s.split("test")) // 2]
    z = np.load(quick_studio / "truth" / "poses.npz")
    k = [str(i) for i in z["ids"]].index(f.id)
    hand = load_hand_model(quick_studio / "hand_model").with_bone_lengths(np.load(quick_studio / "truth" / "bone_lengths.npy"))
    G = np.zeros((22, 4, 4))
    for j in range(22):  # parents come before their children in JOINT_NAMES
        Rj = np.eye(4)
        Rj[:3, :3] = z["rotations"][k, j]
        if PARENTS[j] < 0:
            G[j] = hand.bind[j] @ Rj
            G[j][:3, 3] = z["root"][k]
        else:
            G[j] = G[PARENTS[j]] @ np.linalg.inv(hand.bind[PARENTS[j]]) @ hand.bind[j] @ Rj
    def slow_lbs(verts):
        vh = np.c_[verts, np.ones(len(verts))]
        posed = np.zeros_like(verts)
        for j in range(22):
            posed += hand.weights[:, j:j + 1] * (vh @ (G[j] @ np.linalg.inv(hand.bind[j])).T)[:, :3]
        return posed

    truth, _ = load_mesh(f.truth)
    err = np.linalg.norm(slow_lbs(hand.verts) - truth, axis=1)
    assert err.max() <= gap["total"]["max_mm"] + 1e-6
    assert err.mean() > 0.2
    # the pose effects: the true rest shape skinned the same slow way, against the truth
    rest_true, _ = load_mesh(quick_studio / "truth" / "rest.ply")
    want = np.linalg.norm(slow_lbs(rest_true) - truth, axis=1)
    got = pose_effects(quick_studio, [f.id for f in s.split("test")])
    assert got.shape == (len(s.split("test")), len(truth))
    np.testing.assert_allclose(got[len(s.split("test")) // 2], want, atol=1e-6)
    assert want.max() > 1.0 and want.max() <= gap["pose"]["max_mm"] + 1e-6
    assert pose_effects(quick_studio.parent / "nowhere", [f.id]) is None


def _digest(folder):
    h = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h[str(p.relative_to(folder))] = hashlib.sha1(p.read_bytes()).hexdigest()
    return h


def test_same_seed_same_files(tmp_path):
    cfg = load_config(quick=True)
    cfg.poses.n_train, cfg.poses.n_test_sequences, cfg.poses.sequence_frames = 4, 1, (7, 7)
    cfg.scans.spacing_mm = 4.0
    make_studio(tmp_path / "a", cfg, progress=False)
    make_studio(tmp_path / "b", cfg, progress=False)
    a, b = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    assert a.keys() == b.keys() and len(a) > 20
    assert a == b
    cfg.seed = 1
    make_studio(tmp_path / "c", cfg, progress=False)
    c = _digest(tmp_path / "c")
    assert c["keypoints/train_0000.pts"] != a["keypoints/train_0000.pts"]


def test_cli_help_and_bad_config(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["synth", "--help"])
    assert "--quick" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text("[poses]\nn_trian = 3\n")
    assert main(["synth", str(tmp_path / "x"), "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "n_trian" in err and len(err.strip().splitlines()) == 1
    bad.write_text("[scans]\nenabled = 3\n")
    assert main(["synth", str(tmp_path / "x"), "--config", str(bad)]) == 2
    assert "true or false" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert main(["synth", str(tmp_path / "file"), "--quick"]) == 2
    assert "not a folder" in capsys.readouterr().err
