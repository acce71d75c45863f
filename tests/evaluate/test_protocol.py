"""``evaluate``: the paper's protocol on a toy subject (tubes on the 22-joint skeleton, the
truth 2 mm thicker, views ray-cast by Open3D; see test_train_subject.py), checked against
independent references: the depth loss against a NumPy/SciPy computation on hand-built
maps, the vertex error against truth meshes read by trimesh and meshes decoded the way a
user decodes (``load_run`` + ``PoseSolver``), the LBS baseline against plain skinning."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from dhmlite.cli import main
from dhmlite.errors import InputError
from tests.model.test_train_subject import make_subject

# the toy subject has view banks and no scans: training poses from the keypoints, no scan term,
# the silhouette-aware L_DM (its fingers are 2 mm thicker, beyond the 'agree' mask's reach).
# Its poses are not a hand's (no hinges, no limits), so the fitted solve a fitted skeleton is
# read through misplaces it by millimetres: the paper's mean bone lengths (its exact ones)
QUICK = dict(stride=1, views=4, repeats=2, lr=3e-3, hidden=64, val_frames=0, epochs=2, pose_init="keypoints", w_scan=0.0, w_scan_reverse=0.0,
             depth_mask="union", w_depth=1.0, skeleton="mean")


def smooth_l1(x: np.ndarray, beta: float = 1.0) -> np.ndarray:
    a = np.abs(x)
    return np.where(a < beta, 0.5 * a * a / beta, a - 0.5 * beta)


def reference_depth_loss(pred: np.ndarray, gt: np.ndarray, kernel: int = 13) -> float:
    """The paper's L_DM of one map, from scratch: wrist mask = opening of GT \\ pred by a
    kernel x kernel square (SciPy), loss over pixels where either map is foreground, mean
    over all pixels."""
    from scipy import ndimage

    gt_fg, pred_fg = gt > 0, pred > 0
    drop = ndimage.binary_opening(gt_fg & ~pred_fg, structure=np.ones((kernel, kernel), bool))
    g = np.where(drop, 0.0, gt)
    mask = (pred > 0) | (g > 0)
    return float((smooth_l1(pred - g) * mask).sum() / pred.size)


def test_per_map_depth_loss_matches_a_hand_built_case():
    from dhmlite.evaluate.protocol import per_map_depth_loss

    H = W = 64
    yy, xx = np.mgrid[:H, :W]
    gt = np.zeros((H, W))
    hand = (xx - 30) ** 2 + (yy - 24) ** 2 < 14**2
    forearm = (np.abs(xx - 30) < 9) & (yy > 30) & (yy < 58)  # a 17 px wide arm, kept clear of the border
    gt[hand] = 500 + 0.2 * xx[hand]
    gt[forearm & ~hand] = 520.0
    pred = np.zeros((H, W))
    ph = (xx - 32) ** 2 + (yy - 24) ** 2 < 13**2  # shifted, smaller: silhouette misses both ways
    pred[ph] = 502 + 0.1 * yy[ph]
    pred2 = np.where(ph, pred + 0.4, 0)  # within beta of gt somewhere: the quadratic branch
    P = torch.as_tensor(np.stack([pred, pred2]))[None]
    G = torch.as_tensor(np.stack([gt, gt]))[None]
    got = per_map_depth_loss(P, G).numpy()
    want = [reference_depth_loss(pred, gt), reference_depth_loss(pred2, gt)]
    np.testing.assert_allclose(got[0], want, rtol=1e-10)
    # maps subsampled by 2: the trainer's wrist kernel shrinks to 7
    got2 = per_map_depth_loss(P, G, stride=2).numpy()
    np.testing.assert_allclose(got2[0], [reference_depth_loss(pred, gt, 7), reference_depth_loss(pred2, gt, 7)],
                               rtol=1e-10)
    # the forearm is masked out: without the mask the loss would be far larger
    from scipy import ndimage

    assert ndimage.binary_opening(forearm & ~ph, np.ones((13, 13), bool)).sum() > 100
    no_mask = float((smooth_l1(pred - gt) * ((pred > 0) | (gt > 0))).sum() / pred.size)
    assert no_mask > 1.5 * want[0]


def test_marked_frames_and_error_summary():
    from dhmlite.evaluate.protocol import error_summary, marked_frames

    best, worst = marked_frames(np.array([5.0, 1.0, 3.0, 9.0, 2.0, 7.0]), 2)
    assert list(best) == [1, 4] and list(worst) == [3, 5]
    e = np.array([[1.0, 2.0], [3.0, 10.0]])
    s = error_summary(e)
    assert s == {"mean": 4.0, "median": 2.5, "max": 10.0, "p95": pytest.approx(np.percentile(e, 95))}


@pytest.fixture(scope="module")
def subject(tmp_path_factory):
    return make_subject(tmp_path_factory.mktemp("evaltoy") / "subject", n_train=10, n_test=6, size=48)


@pytest.fixture(scope="module")
def run(subject, tmp_path_factory):
    from dhmlite.model.config import load_config, preset
    from dhmlite.model.train import train

    out = tmp_path_factory.mktemp("evalruns") / "run"
    train(subject, load_config(preset("quick")).replace(**QUICK), out, quiet=True)
    return out


@pytest.fixture(scope="module")
def evaluation(run):
    from dhmlite.evaluate.protocol import EvalSettings, evaluate_run

    # the closed form: the toy's poses are not a hand's (no hinges, no limits), so the fit's
    # anatomy would pull them off; test_pose_solve_fit covers the default, the fit
    return evaluate_run(run, settings=EvalSettings(timing_frames=8, warmup=1, pose_solve="closed"), quiet=True)


def test_metrics_keys_are_all_documented(evaluation):
    from dhmlite.evaluate.protocol import METRIC_KEYS

    m = json.loads((evaluation.out / "metrics.json").read_text())
    assert set(m) == set(METRIC_KEYS)
    for k in ("test_depth_loss", "test_vertex_error_mm_mean", "test_vertex_error_mm_max",
              "baseline_lbs_depth_loss", "baseline_lbs_vertex_error_mm_mean", "decode_ms_median"):
        assert isinstance(m[k], float) and np.isfinite(m[k]) and m[k] > 0, k
    assert m["n_test_frames"] == 6 and m["views"] == ["top", "bottom", "left", "right"]
    report = (evaluation.out / "report.md").read_text()
    for k in METRIC_KEYS:
        assert f"`{k}`" in report
    for name in ("eval_per_frame.png", "eval_depth_grid.png", "eval_vertex_error.png"):
        assert f"]({name})" in report
        assert (evaluation.out / name).stat().st_size > 10_000


def test_vertex_error_against_truth_and_a_user_decode(evaluation, run, subject):
    """Poses from the keypoints through the run's solver (as `decode` does), meshes from
    load_run, truth read by trimesh: the same mean/median/max as metrics.json."""
    import trimesh

    from dhmlite.io import load_subject
    from dhmlite.model import PoseSolver, load_run

    dec = load_run(run)
    subj = load_subject(subject)
    test = subj.split("test")
    kp = torch.as_tensor(np.stack([f.keypoints for f in test]), dtype=torch.float32)
    pose = PoseSolver(dec.hand())(kp, dec.bone_lengths)
    with torch.no_grad():
        pred = dec(pose.quaternions, pose.root).double().numpy()
    truth = np.stack([np.asarray(trimesh.load(f.truth, process=False).vertices) for f in test])
    err = np.sqrt(((pred - truth) ** 2).sum(-1))
    m = evaluation.metrics
    assert m["test_vertex_error_mm_mean"] == pytest.approx(err.mean(), rel=1e-4)
    assert m["test_vertex_error_mm_median"] == pytest.approx(np.median(err), rel=1e-3)
    assert m["test_vertex_error_mm_max"] == pytest.approx(err.max(), rel=1e-3)
    # frames.csv agrees, frame by frame, and names the same best/worst frames
    rows = list(csv.DictReader(open(evaluation.out / "frames.csv")))
    assert [r["frame"] for r in rows] == [f.id for f in test]
    np.testing.assert_allclose([float(r["vertex_mm_mean"]) for r in rows], err.mean(1), rtol=1e-3)
    per_frame = np.array([float(r["depth"]) for r in rows])
    assert m["best_frames"] == [rows[i]["frame"] for i in np.argsort(per_frame)[:4]]
    assert m["worst_frames"] == [rows[i]["frame"] for i in np.argsort(per_frame)[::-1][:4]]


def test_lbs_baseline_is_plain_skinning(evaluation, run, subject):
    import trimesh

    from dhmlite.io import load_hand_model, load_subject
    from dhmlite.model import keypoints_to_pose
    from dhmlite.model.data import subject_bone_lengths
    from dhmlite.rig.kinematics import pose_mesh

    # the paper's baseline: the subject's template at its training keypoints' mean bone
    # lengths (not the run's fitted skeleton), posed by LBS from its own solved poses
    subj = load_subject(subject)
    bl = subject_bone_lengths(subj, load_hand_model(subject / "hand_model"))
    template = load_hand_model(subject / "hand_model").with_bone_lengths(bl)
    test = subj.split("test")
    kp = torch.as_tensor(np.stack([f.keypoints for f in test]), dtype=torch.float64)
    pose = keypoints_to_pose(kp, bl, hand=template)
    verts = pose_mesh(template.tensors(dtype=torch.float64), pose.rotations, pose.root).numpy()
    truth = np.stack([np.asarray(trimesh.load(f.truth, process=False).vertices) for f in test])
    err = np.linalg.norm(verts - truth, axis=-1)
    assert evaluation.metrics["baseline_lbs_vertex_error_mm_mean"] == pytest.approx(err.mean(), rel=1e-3)
    # the truth's fingers are 2 mm thicker than the template's: LBS misses by about that
    assert 1.0 < err.mean() < 4.0
    # at the true poses (truth/poses.npz) instead of the keypoint-solved ones
    z = np.load(subject / "truth" / "poses.npz")
    sel = [z["ids"].tolist().index(f.id) for f in test]
    at_true = pose_mesh(template.tensors(dtype=torch.float64), torch.as_tensor(z["rotations"][sel]),
                        torch.as_tensor(z["root"][sel])).numpy()
    err_true = np.linalg.norm(at_true - truth, axis=-1)
    assert evaluation.metrics["baseline_lbs_vertex_error_true_pose_mm_mean"] == pytest.approx(err_true.mean(), rel=1e-3)
    # the surface distance there: dhmlite.surface on these meshes and the truth files' own triangles
    from dhmlite.surface import surface_distance

    m = evaluation.metrics
    n = m["surface_distance_points"]
    want = [surface_distance(at_true[i], template.faces, truth[i], np.asarray(trimesh.load(f.truth, process=False).faces),
                             n=n) for i, f in enumerate(test)]  # fmt: skip
    got = m["baseline_lbs_surface_distance_true_pose_mm_per_frame"]
    assert list(got) == [f.id for f in test]
    np.testing.assert_allclose(list(got.values()), want, rtol=1e-3)
    assert m["baseline_lbs_surface_distance_true_pose_mm_mean"] == pytest.approx(np.mean(want), rel=1e-3)
    assert m["baseline_lbs_surface_distance_true_pose_mm_max"] == pytest.approx(np.max(want), rel=1e-3)
    # the truth is 0.5 radius thicker everywhere: the surfaces lie about that far apart
    assert 0.5 < np.mean(want) < err_true.mean()
    assert m["test_surface_distance_true_pose_mm_mean"] < m["baseline_lbs_surface_distance_true_pose_mm_mean"]
    assert 0 < m["surface_distance_seconds"] < 60
    rows = list(csv.DictReader(open(evaluation.out / "frames.csv")))
    np.testing.assert_allclose([float(r["lbs_surface_mm_true_pose"]) for r in rows], want, rtol=1e-3)
    report = (evaluation.out / "report.md").read_text()
    assert "| surface distance mean at the true poses (symmetric), mm |" in report
    assert f"| {test[0].id} | {m['test_surface_distance_true_pose_mm_per_frame'][test[0].id]:.2f} |" in report


def test_depth_loss_matches_the_trainers_validation(evaluation, run, subject):
    """The mean over frames and views equals the trainer's own validation of the same
    decoder (same renderer, same loss): the per-view bookkeeping loses nothing."""
    from dhmlite.evaluate.protocol import test_poses
    from dhmlite.io import load_subject
    from dhmlite.model import load_run
    from dhmlite.model.config import TrainConfig
    from dhmlite.model.data import DepthObjective, ViewBankSource
    from dhmlite.model.train import evaluate as trainer_evaluate

    dec = load_run(run)
    subj = load_subject(subject)
    test = subj.split("test")
    q, root = test_poses(test, dec.hand(), dec.bone_lengths.double().numpy())
    src = ViewBankSource(subj, [f.id for f in test], q, root)
    obj = DepthObjective(dec.hand(), dec.faces, TrainConfig(wrist_cut="none", depth_mask="union"),
                        terms=("depth",))  # the paper's L_DM, as `evaluate` reports it
    val = trainer_evaluate(dec, src, obj)["depth"]
    assert evaluation.metrics["test_depth_loss"] == pytest.approx(val, rel=1e-4)


def test_depth_loss_against_open3d_and_numpy(run, subject, tmp_path):
    """Without antialiasing, every frame's and view's loss equals the from-scratch loss
    (SciPy opening, NumPy smooth-L1) on Open3D ray casts of meshes decoded as a user would."""
    from dhmlite.evaluate.protocol import EvalSettings, evaluate_run
    from dhmlite.io import load_subject
    from dhmlite.model import PoseSolver, load_run
    from dhmlite.render import Cameras, raycast_depth
    from dhmlite.render.viewbank import load_views

    ev = evaluate_run(run, subject, tmp_path / "ev",
                      EvalSettings(antialias=False, figures=False, timing_frames=0, pose_solve="closed"), quiet=True)
    dec = load_run(run)
    test = load_subject(subject).split("test")
    kp = torch.as_tensor(np.stack([f.keypoints for f in test]), dtype=torch.float32)
    pose = PoseSolver(dec.hand())(kp, dec.bone_lengths)
    with torch.no_grad():
        verts = dec(pose.quaternions, pose.root).double().numpy()
    ref = []
    for i, f in enumerate(test):
        bank = load_views(subject / "views" / f"{f.id}.npz")
        fx = bank.fixed
        cams = Cameras(bank.cameras.K[fx], bank.cameras.R[fx], bank.cameras.t[fx], *bank.image_size)
        pred = raycast_depth(verts[i], dec.faces.numpy(), cams)
        ref.append([reference_depth_loss(pred[k], bank.depth[fx][k]) for k in range(4)])
    ref = np.array(ref)
    np.testing.assert_allclose(ev.losses, ref, rtol=2e-3, atol=1e-3)
    assert ev.metrics["test_depth_loss"] == pytest.approx(ref.mean(), rel=1e-3)
    np.testing.assert_allclose(ev.metrics["test_depth_loss_per_view"]["left"], ref[:, 2].mean(), rtol=1e-3)


def test_cli_and_bad_input(run, subject, tmp_path, capsys):
    import shutil

    out = tmp_path / "ev"
    assert main(["-q", "evaluate", str(run), "--subject", str(subject), "--out", str(out),
                 "--timing-frames", "0", "--no-figures"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith(str(out / "report.md")) and "L_DM" in line and "vertex error" in line
    m = json.loads((out / "metrics.json").read_text())
    assert m["decode_ms_median"] is None and not (out / "eval_per_frame.png").exists()

    # a folder that is not a run
    assert main(["-q", "evaluate", str(subject)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and str(subject) in err
    # a subject without views for its test frames
    bare = tmp_path / "bare"
    shutil.copytree(subject, bare, ignore=shutil.ignore_patterns("views"))
    assert main(["-q", "evaluate", str(run), "--subject", str(bare), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "views" in err and "curate render" in err and len(err.strip().splitlines()) == 1
    # a subject without test frames
    from dhmlite.io import load_manifest, save_manifest

    frames = [f for f in load_manifest(bare)["frames"] if f["split"] == "train"]
    save_manifest(bare, frames, name="no-test")
    with pytest.raises(InputError, match="no test frames"):
        from dhmlite.evaluate.protocol import evaluate_run

        evaluate_run(run, bare, tmp_path / "y")
    # the run's subject is gone: say so and ask for --subject
    moved = tmp_path / "run"
    shutil.copytree(run, moved)
    meta = json.loads((moved / "run.json").read_text())
    meta["subject"] = str(tmp_path / "gone")
    (moved / "run.json").write_text(json.dumps(meta))
    assert main(["-q", "evaluate", str(moved)]) == 2
    assert "--subject" in capsys.readouterr().err


def test_pose_solve_fit(run, subject, tmp_path):
    """`evaluate --pose-solve fit` solves the test frames as `decode --pose-solve fit` does."""
    from dhmlite.evaluate.protocol import EvalSettings, evaluate_run, test_poses
    from dhmlite.io import load_subject
    from dhmlite.model import PoseSolver, load_run

    with pytest.raises(InputError, match="pose_solve"):
        EvalSettings(pose_solve="exact")
    assert EvalSettings().pose_solve == "fit"  # the default, as decode's
    dec = load_run(run)
    test = load_subject(subject).split("test")
    bl = dec.bone_lengths.double().numpy()
    q, root = test_poses(test, dec.hand(), bl, method="fit")
    kp = torch.as_tensor(np.stack([f.keypoints for f in test]), dtype=torch.float64)
    want = PoseSolver(dec.hand(), dtype=torch.float64, method="fit")(kp, torch.as_tensor(bl))
    assert torch.equal(q, want.quaternions) and torch.equal(root, want.root)
    ev = evaluate_run(run, subject, tmp_path / "ev", EvalSettings(pose_solve="fit", figures=False, timing_frames=2,
                                                                  warmup=0, surface_points=0), quiet=True)  # fmt: skip
    assert ev.metrics["settings"]["pose_solve"] == "fit" and ev.metrics["pose_solve_ms_median"] > 0
    assert "fitted solve" in (tmp_path / "ev" / "report.md").read_text()
