"""``train`` end to end on a small subject made here: the toy hand as template, a "true"
subject whose fingers are thicker (an identity effect LBS cannot make), posed by skinning
with known rotations; its depth view bank ray-cast with Open3D. Checked: ``train --quick``
beats LBS alone on the held-out frames (depth loss and vertex error to the truth), the
run folder, ``load_run``, the curve, ``--resume`` and the bad-input errors."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dhmlite.cli import main
from dhmlite.io import save_hand_model, save_keypoints, save_manifest, save_mesh
from dhmlite.model import load_run, open_run
from dhmlite.rig.hand import KEYPOINT_TO_JOINT
from dhmlite.rig.kinematics import forward_kinematics, pose_mesh
from tests.model.test_decoder import toy_hand

RINGS, SIDES = 4, 8


def _outward(hand):
    """Orient the toy tubes' faces counter-clockwise seen from outside."""
    v, f = hand.verts, hand.faces.copy()
    ring_centre = v.reshape(-1, SIDES, 3).mean(1).repeat(SIDES, 0)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    out = (v[f].mean(1) - ring_centre[f[:, 0]])
    flip = (n * out).sum(1) < 0
    f[flip] = f[flip][:, ::-1]
    hand.faces = f
    return hand, v - ring_centre


def flexion_rotations(rng, n, J=22, max_deg=50.0):
    """``(n, J, 3, 3)``: each joint flexed about its z-axis, the wrist turned a little."""
    ang = np.deg2rad(rng.uniform(0, max_deg, (n, J)))
    c, s = np.cos(ang), np.sin(ang)
    R = np.tile(np.eye(3), (n, J, 1, 1))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1] = c, -s, s, c
    wrist = rng.normal(0, 0.15, (n, 3))
    from scipy.spatial.transform import Rotation

    R[:, 0] = Rotation.from_rotvec(wrist).as_matrix()
    return R


def make_subject(root: Path, n_train=12, n_test=6, views=12, size=48, seed=0, n_val=0) -> Path:
    """The toy subject: ``n_train`` training frames (the first 8 selected), then ``n_test``
    test frames and ``n_val`` frames of a 'val' split (those two with fixed views only)."""
    from dhmlite.render import ViewBank, hand_cameras, raycast_depth, save_views

    rng = np.random.default_rng(seed)
    hand, radial = _outward(toy_hand(rings=RINGS, sides=SIDES))
    save_hand_model(hand, root / "hand_model")
    true_rest = hand.verts + 0.5 * radial  # thicker fingers: 2 mm on a 4 mm radius
    n = n_train + n_test + n_val
    R = torch.as_tensor(flexion_rotations(rng, n))
    root_pos = torch.as_tensor(rng.normal(0, 10, (n, 3)))
    splits = ["train"] * n_train + ["test"] * n_test + ["val"] * n_val
    T = hand.tensors(dtype=torch.float64)
    verts = pose_mesh(T, R, root_pos, verts=torch.as_tensor(true_rest)).numpy()
    joints = forward_kinematics(R, T["bind"], T["parents"], root_pos)[..., :3, 3].numpy()
    frames = []
    for i in range(n):
        fid = f"{splits[i]}_{i:04d}"
        kp = joints[i, list(KEYPOINT_TO_JOINT)]
        save_keypoints(root / "keypoints" / f"{fid}.pts", kp)
        save_mesh(root / "truth" / "meshes" / f"{fid}.ply", verts[i], hand.faces)
        cams, fixed = hand_cameras(kp, views if i < n_train else 0, size, seed=i)
        depth = raycast_depth(verts[i], hand.faces, cams)
        save_views(root / "views" / f"{fid}.npz", ViewBank(fid, depth, cams, fixed))
        frames.append({"id": fid, "sequence": "toy", "split": splits[i],
                       "keypoints": f"keypoints/{fid}.pts", "scan": None,
                       "truth": f"truth/meshes/{fid}.ply"})  # fmt: skip
    save_manifest(root, frames, name="toy")
    np.savez(root / "truth" / "poses.npz", ids=np.array([f["id"] for f in frames]), rotations=R.numpy(),
             root=root_pos.numpy())
    (root / "selection.json").write_text(json.dumps({"frames": [f["id"] for f in frames[:8]], "method": "test"}))
    return root


@pytest.fixture(scope="module")
def subject(tmp_path_factory):
    return make_subject(tmp_path_factory.mktemp("toy") / "subject")


# the toy subject has view banks and no scans: training poses from the keypoints, no scan term
# the toy subject has no scans: the keypoint poses, and the silhouette-aware L_DM (its
# fingers are 2 mm thicker than the template's, beyond the 'agree' mask's reach)
QUICK = ["--quick", "--set", "stride=1", "--set", "views=4", "--set", "repeats=3", "--set", "lr=3e-3",
         "--set", "hidden=64", "--set", "val_frames=0", "--pose-init", "keypoints", "--w-scan", "0", "--w-scan-reverse", "0",
         "--depth-mask", "union", "--w-depth", "1"]


def _train(argv, quiet=True):
    return main((["-q"] if quiet else []) + ["train", *argv])


@pytest.fixture(scope="module")
def trained(subject, tmp_path_factory):
    """A quick run on the toy subject: 2 epochs, then --resume to 4 (3 steps an epoch)."""
    run = tmp_path_factory.mktemp("runs") / "run"
    assert _train([str(subject), "--out", str(run), *QUICK, "--epochs", "2"]) == 0
    first = list(csv.DictReader(open(run / "log.csv")))
    assert _train([str(subject), "--out", str(run), *QUICK, "--epochs", "4", "--resume"]) == 0
    return run, first


def test_quick_beats_lbs_on_held_out_frames(trained):
    run, _ = trained
    rows = list(csv.DictReader(open(run / "val.csv")))
    last = rows[-1]
    assert float(last["val_depth"]) < 0.8 * float(last["baseline_lbs_depth"])
    # the vertex error to the truth falls too (the truth's fingers are 2 mm thicker)
    assert float(last["val_vertex_mm"]) < 0.9 * float(last["baseline_lbs_vertex_mm"])


def test_validation_at_the_true_poses(trained):
    """A studio's validation also reports the vertex error at the val frames' true poses
    (``val_vertex_true_mm``): the last checkpoint decoded at truth/poses.npz against the
    true meshes, by another road (load_run, the true rotations as quaternions)."""
    from dhmlite.io import load_mesh, load_subject
    from dhmlite.rig.kinematics import matrix_to_quaternion

    run, _ = trained
    rows = list(csv.DictReader(open(run / "val.csv")))
    meta = json.loads((run / "run.json").read_text())
    subj = load_subject(Path(meta["subject"]))
    dec = load_run(run, "last")
    z = np.load(subj.root / "truth" / "poses.npz")
    index = {str(i): k for k, i in enumerate(z["ids"])}
    k = [index[i] for i in meta["val_frames"]]
    q = matrix_to_quaternion(torch.as_tensor(z["rotations"][k])).float()
    with torch.no_grad():
        v = dec(q, torch.as_tensor(z["root"][k]).float()).numpy()
    truth = np.stack([load_mesh(subj.frame(i).truth)[0] for i in meta["val_frames"]])
    want = np.linalg.norm(v - truth, axis=-1).mean()
    assert float(rows[-1]["val_vertex_true_mm"]) == pytest.approx(want, rel=1e-4)
    assert float(rows[-1]["val_vertex_true_mm"]) < float(rows[-1]["baseline_lbs_vertex_true_mm"])


def test_run_folder_and_resume(trained):
    run, first = trained
    rows = list(csv.DictReader(open(run / "val.csv")))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4]
    steps = list(csv.DictReader(open(run / "log.csv")))
    assert [int(r["step"]) for r in steps] == list(range(1, 13))  # nothing lost or repeated
    assert steps[:6] == first  # the resumed run kept the first run's rows as they were
    assert {"depth", "penetration", "laplacian", "loss"} <= set(steps[0])
    meta = json.loads((run / "run.json").read_text())
    assert meta["code"]["dhmlite"] and meta["config"]["views"] == 4 and meta["train_frames"][0] == "train_0000"
    assert meta["progress"]["epoch"] == 4 and len(meta["progress"]["seconds_per_epoch"]) == 4
    assert "git_commit" in (run / "config.toml").read_text()
    assert (run / "val_curve.png").stat().st_size > 5000 and (run / "template" / "hand.obj").exists()
    r = open_run(run)
    assert r.epoch == int(min(rows, key=lambda x: float(x["val_depth"]))["epoch"])
    np.testing.assert_allclose(r.bone_lengths, np.load(run / "bone_lengths.npy"), rtol=1e-6)
    # the pose library: the keypoints of every training frame (the subject's own poses)
    from dhmlite.io import load_subject
    from dhmlite.runtime.commands import run_pose_library

    train = load_subject(Path(meta["subject"])).split("train")
    np.testing.assert_allclose(r.pose_library, np.stack([f.keypoints for f in train]), atol=1e-4)
    np.testing.assert_array_equal(run_pose_library(run / "checkpoints" / "best.pt"), r.pose_library)
    dec = load_run(run)
    q = torch.zeros(1, 22, 4)
    q[..., 0] = 1
    with torch.no_grad():
        assert dec(q).shape == (1, dec.n_verts, 3)
    # an existing run is not overwritten by accident
    assert _train([str(Path(meta["subject"])), "--out", str(run), *QUICK]) == 2


def test_bad_input(tmp_path, subject, trained, capsys):
    import shutil

    bare = tmp_path / "bare"
    shutil.copytree(subject, bare, ignore=shutil.ignore_patterns("views", "selection.json"))
    assert _train([str(bare), "--out", str(tmp_path / "r1"), *QUICK]) == 2
    assert "no view bank" in capsys.readouterr().err
    (bare / "views").mkdir()
    assert _train([str(bare), "--out", str(tmp_path / "r1"), *QUICK]) == 2
    assert "no selection.json" in capsys.readouterr().err
    (bare / "selection.json").write_text('{"frames": ["train_0000", "nope"]}')
    assert _train([str(bare), "--out", str(tmp_path / "r1"), *QUICK]) == 2
    assert "nope" in capsys.readouterr().err
    (bare / "selection.json").write_text('{"frames": ["train_0000"]}')
    assert _train([str(bare), "--out", str(tmp_path / "r1"), *QUICK]) == 2
    assert "curate render" in capsys.readouterr().err  # views/ empty: names the command
    # a corrupt last checkpoint: one clear line, and the file is left as it was
    run = tmp_path / "copy"
    shutil.copytree(trained[0], run)
    last = run / "checkpoints" / "last.pt"
    last.write_bytes(last.read_bytes()[:1000])
    assert _train([str(subject), "--out", str(run), *QUICK, "--epochs", "6", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "last.pt" in err and "corrupt" in err and "best.pt" in err and len(err.strip().splitlines()) == 1
    assert len(last.read_bytes()) == 1000


def test_validation_never_on_test_frames(subject, trained, tmp_path, caplog):
    """Validation frames: the 'val' split where there is one; else the training frames
    outside the selection that have a view bank; else none (said so, and training goes on
    without). Never a test frame."""
    import logging
    import shutil

    from dhmlite.io import load_subject
    from dhmlite.model.config import TrainConfig
    from dhmlite.model.data import VAL_NONE, VAL_SPLIT, VAL_UNSELECTED, prepare, validation_ids

    s = load_subject(subject)
    test = {f.id for f in s.split("test")}
    selected = [f.id for f in s.split("train")][:8]
    # the fallback: this subject has no 'val' split; train_0008..11 are not selected
    ids, src = validation_ids(s, 0, selected)
    assert src == VAL_UNSELECTED and ids == [f"train_{i:04d}" for i in range(8, 12)]
    assert validation_ids(s, 2, selected) == (["train_0008", "train_0011"], VAL_UNSELECTED)
    meta = json.loads((trained[0] / "run.json").read_text())  # what `train` did with it
    assert meta["val_frames"] == ids and meta["views_source"]["val_source"] == VAL_UNSELECTED
    assert not set(meta["val_frames"]) & (test | set(meta["train_frames"]))
    # only frames with a view bank: one removed is left out
    bare = tmp_path / "bare"
    shutil.copytree(subject, bare)
    (bare / "views" / "train_0009.npz").unlink()
    assert validation_ids(load_subject(bare), 0, selected)[0] == ["train_0008", "train_0010", "train_0011"]
    # every training frame trained on: nothing left, and training goes on without validation
    cfg = TrainConfig(frames="all", views=4, stride=1, hidden=16, pose_init="keypoints", w_scan=0.0, w_scan_reverse=0.0)
    with caplog.at_level(logging.WARNING, logger="dhmlite.model.data"):
        setup = prepare(subject, cfg, quiet=True)
    assert setup.val_ids == [] and setup.val_source is None and setup.notes["val_source"] == VAL_NONE
    assert "training without validation" in caplog.text
    run = tmp_path / "no_val"
    assert _train([str(subject), "--out", str(run), *QUICK, "--epochs", "1", "--set", "frames=all"]) == 0
    meta = json.loads((run / "run.json").read_text())
    assert meta["val_frames"] == [] and meta["views_source"]["val_source"] == VAL_NONE
    assert (run / "checkpoints" / "best.pt").exists()
    # a subject with a 'val' split validates on it, whatever else is there
    with_val = make_subject(tmp_path / "with_val", n_train=10, n_test=3, n_val=4, views=4, size=32)
    sv = load_subject(with_val)
    setup = prepare(with_val, cfg.replace(frames="selection"), quiet=True)
    assert setup.val_ids == [f.id for f in sv.split("val")] and len(setup.val_ids) == 4
    assert setup.notes["val_source"] == VAL_SPLIT and setup.val_source.n_frames == 4
    assert not set(setup.val_ids) & {f.id for f in sv.split("test")}
    assert setup.val_source.truth is not None  # the vertex error is validated too


def test_compare_runs_held_out(subject, trained):
    from dhmlite.io import load_mesh, load_subject
    from dhmlite.model.train import compare_runs, comparison_table
    from dhmlite.pose.solver import keypoints_to_pose

    run, _ = trained
    res = compare_runs(subject, {"ours": run})
    assert set(res) == {"ours", "lbs"} and res["ours"]["n_frames"] == 6
    assert res["ours"]["depth"] < res["lbs"]["depth"] and res["ours"]["vertex_mm"] < res["lbs"]["vertex_mm"]
    # the LBS row by another road: keypoints -> pose -> kinematics.pose_mesh, against the truth files
    r = open_run(run)
    s = load_subject(subject)
    tests = s.split("test")
    kp = torch.as_tensor(np.stack([f.keypoints for f in tests]))
    pose = keypoints_to_pose(kp, hand=r.hand)
    posed = pose_mesh(r.hand.tensors(dtype=torch.float64), pose.rotations, pose.root)
    truth = torch.as_tensor(np.stack([load_mesh(f.truth)[0] for f in tests]))
    err = (posed - truth).norm(dim=-1).mean(-1)
    assert res["lbs"]["vertex_mm"] == pytest.approx(float(err.mean()), rel=1e-3)
    assert res["lbs"]["vertex_mm_max"] == pytest.approx(float(err.max()), rel=1e-3)
    assert "| ours |" in comparison_table(res)


def test_forearm_cone_leaves_out_views_up_the_arm(subject):
    from dhmlite.io import load_subject
    from dhmlite.model.data import ViewBankSource
    from dhmlite.render import load_views

    s = load_subject(subject)
    q, root = torch.zeros(1, 22, 4), torch.zeros(1, 3)
    all_views = ViewBankSource(s, ["train_0003"], q, root)
    cone = ViewBankSource(s, ["train_0003"], q, root, forearm_cone=60.0)
    bank = load_views(subject / "views" / "train_0003.npz")
    kp = s.frame("train_0003").keypoints
    arm = kp[20] - kp[11]  # wrist minus middle-finger base (keypoint rows 20, 11)
    d = bank.cameras.centers[bank.random] - kp.mean(0)
    angle = np.degrees(np.arccos(d @ arm / np.linalg.norm(d, axis=1) / np.linalg.norm(arm)))
    assert all_views.n_views(0) == len(bank.random) == 12
    assert cone.random_views(0).tolist() == bank.random[angle >= 60.0].tolist()
    assert 0 < cone.n_views(0) < 12


def test_the_decoder_is_built_as_configured(subject):
    from dhmlite.model.config import TrainConfig
    from dhmlite.model.data import prepare

    cfg = TrainConfig(pose_input="relative", pose_scale=10.0, skinning="dqs", hidden=16, val_frames=1,
                      pose_init="keypoints", w_scan=0.0, w_scan_reverse=0.0)
    spec = prepare(subject, cfg, quiet=True).decoder.spec
    assert (spec.pose_input, spec.pose_scale, spec.skinning, spec.hidden) == ("relative", 10.0, "dqs", 16)
    setup = prepare(subject, cfg.replace(skinning="lbs", pose_input="absolute", offsets="free", skeleton="mean"),
                    quiet=True)
    spec = setup.decoder.spec
    assert (spec.pose_input, spec.skinning, spec.offsets, setup.notes["skeleton"]) == ("absolute", "lbs", "free", "mean")
    assert prepare(subject, cfg, quiet=True).notes["skeleton"] == "fit"


@pytest.mark.slow
def test_torchrun_two_processes_cli(subject, tmp_path):
    """`torchrun --nproc_per_node=2 -m dhmlite train` end to end (gloo on CPU)."""
    import os
    import subprocess

    torchrun = Path(sys.executable).with_name("torchrun")
    run = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.run([str(torchrun), "--standalone", "--nproc_per_node=2", "-m", "dhmlite", "-q", "train",
                        str(subject), "--out", str(run), *QUICK, "--epochs", "1"],
                       env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.count("best validation") == 1  # printed by rank 0 only
    meta = json.loads((run / "run.json").read_text())
    assert meta["world_size"] == 2 and (run / "checkpoints" / "last.pt").exists()


def test_keypoints_from_scans_bring_their_skeleton(subject, tmp_path):
    """Where `curate keypoints` wrote the subject's keypoints (its report holds the subject's
    bone lengths and palm width, every training frame done), the default skeleton is that
    one: the template widened and re-proportioned to it, not a skeleton fitted to the
    keypoints; without the report, or with a training frame it did not write, the fit."""
    import shutil

    from dhmlite.io import load_subject
    from dhmlite.model.data import subject_template

    root = tmp_path / "subject"
    shutil.copytree(subject, root)
    s = load_subject(root)
    fitted, notes = subject_template(s, "fit")
    assert "skeleton_from" not in notes
    # the fit: joints from fit_skeleton, the wrist's skin widened as its digits' bases spread
    from dhmlite.pose.skeleton import fit_skeleton

    frames = s.split("train")
    joints = fit_skeleton(np.stack([f.keypoints for f in frames]), s.hand, np.stack([f.valid for f in frames]))[0]
    joints = joints.joint_positions
    w = s.hand.palm_width_of(joints)
    assert notes["palm_width"] == pytest.approx(w)
    np.testing.assert_allclose(fitted.joint_positions, joints, atol=1e-9)
    np.testing.assert_allclose(fitted.verts, s.hand.with_palm_width(w).with_joint_positions(joints).verts, atol=1e-9)
    lengths = s.hand.bone_lengths() * 1.05
    report = {"format": "dhmlite-keypoints-report", "version": 1, "subject_bone_lengths_mm": lengths.tolist(),
              "subject_palm_width": 1.1, "scans": {f.id: {"status": "done"} for f in s.split("train")}}
    (root / "keypoints_report.json").write_text(json.dumps(report))
    template, notes = subject_template(load_subject(root), "fit")
    assert notes["skeleton_from"] == "keypoints_report.json" and notes["palm_width"] == 1.1
    ref = s.hand.with_palm_width(1.1).with_bone_lengths(np.where(s.hand.parents >= 0, lengths, 1.0))
    np.testing.assert_allclose(template.joint_positions, ref.joint_positions, atol=1e-9)
    np.testing.assert_allclose(template.verts, ref.verts, atol=1e-9)
    np.testing.assert_allclose(template.bone_lengths()[1:], lengths[1:], rtol=1e-9)
    assert subject_template(load_subject(root), "mean")[1] == {"skeleton": "mean"}  # the paper's stays
    first = s.split("train")[0].id
    report["scans"][first]["status"] = "failed"
    (root / "keypoints_report.json").write_text(json.dumps(report))
    again, notes = subject_template(load_subject(root), "fit")
    assert "skeleton_from" not in notes
    np.testing.assert_allclose(again.joint_positions, fitted.joint_positions, atol=1e-9)
