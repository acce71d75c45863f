"""``experiments``: the comparison table on the toy subject of test_train_subject.py, with
one-epoch arms: the rows, (b) taken from (a)'s LBS baseline, the paper's figures quoted,
the targets checked, and the restart (finished arms skipped, a finished training not
redone when only its evaluation is missing)."""

from __future__ import annotations

import json

import pytest

from dhmlite.cli import main
from dhmlite.errors import InputError
from tests.model.test_train_subject import make_subject

# the toy subject has view banks and no scans: training poses from the keypoints, no scan term
TINY = {"stride": 1, "views": 2, "repeats": 1, "hidden": 32, "val_frames": 2, "epochs": 1, "pose_init": "keypoints",
        "w_scan": 0.0, "w_scan_reverse": 0.0}


@pytest.fixture(scope="module")
def subject(tmp_path_factory):
    return make_subject(tmp_path_factory.mktemp("exptoy") / "subject", n_train=10, n_test=4, size=40)


def test_plan_arms(subject):
    from dhmlite.evaluate.experiments import ExperimentSettings, base_config, plan_arms

    full = plan_arms(subject, ExperimentSettings())
    keys = [a.key for a in full]
    assert keys[:4] == ["a", "b", "c", "d"] and keys[4:7] == ["e1", "e2", "e3"]
    f = [a for a in full if a.group == "f"]
    assert len(f) == 9 and {a.overrides["views"] for a in f} == {6, 20, 60}
    assert [a.key for a in f if a.same_as == "a"] == ["f_v20_lr0.0003"]  # the default's point is (a)
    d = next(a for a in full if a.key == "d")
    # same items seen as (a): 25 epochs x 8 selected x 3 repeats = 600 over 10 frames
    assert d.overrides == {"frames": "all", "repeats": 1, "epochs": 60}
    e = [a for a in full if a.group == "e"]
    assert {a.overrides["seed"] for a in e} == {1, 2, 3} and all(a.overrides["n_random"] == 8 for a in e)
    some = plan_arms(subject, ExperimentSettings(arms=("c", "f")))
    assert [a.key for a in some][:2] == ["a", "c"] and len(some) == 11  # (a) always comes along
    with pytest.raises(InputError, match="unknown arm"):
        plan_arms(subject, ExperimentSettings(arms=("z",)))
    # with pose refinement in the base, (d) (each frame seen a few times) goes without it
    refined = plan_arms(subject, ExperimentSettings(overrides={"refine_pose": "full"}))
    d = next(a for a in refined if a.key == "d")
    assert d.overrides["refine_pose"] == "none" and "no pose refinement" in d.label
    assert all("refine_pose" not in a.overrides for a in refined if a.key != "d")
    # and without its warm-up, which needs a refinement: (d)'s settings are valid
    warm = ExperimentSettings(overrides={"refine_pose": "full", "refine_warmup": 2})
    d = next(a for a in plan_arms(subject, warm) if a.key == "d")
    assert base_config(warm).replace(**d.overrides).refine_warmup == 0


def test_experiments_table_and_restart(subject, tmp_path):
    from dhmlite.evaluate.experiments import PAPER, ExperimentSettings, run_experiments

    out = tmp_path / "exp"
    settings = ExperimentSettings(quick=True, arms=("a", "b", "c", "e"), draws=2, overrides=TINY)
    res = run_experiments(subject, out, settings, quiet=True)
    rows = {r["arm"]: r for r in res["rows"]}
    assert [r["arm"] for r in res["rows"]] == ["a", "b", "c", "e1", "e2", "e"]
    a_metrics = json.loads((out / "arms" / "a" / "eval" / "metrics.json").read_text())
    assert rows["a"]["depth_loss"] == a_metrics["test_depth_loss"]
    assert rows["b"]["depth_loss"] == a_metrics["baseline_lbs_depth_loss"]
    assert rows["b"]["vertex_error_mm_mean"] == a_metrics["baseline_lbs_vertex_error_mm_mean"]
    mean_e = (rows["e1"]["depth_loss"] + rows["e2"]["depth_loss"]) / 2
    assert rows["e"]["depth_loss"] == pytest.approx(mean_e) and rows["e"]["depth_loss_std"] >= 0
    assert rows["c"]["depth_vs_a_pct"] == pytest.approx(
        100 * (rows["c"]["depth_loss"] - rows["a"]["depth_loss"]) / rows["a"]["depth_loss"])
    assert set(res["targets"]) == {"a_beats_b_depth", "a_beats_b_vertex", "a_beats_c", "a_beats_e"}
    md = (out / "experiments.md").read_text()
    for v in PAPER.values():
        assert str(v) in md
    assert "| (a) |" in md and "| (e) |" in md and ("met:" in md or "MISSED:" in md)
    # the selection table, at the true poses, from the arms' per-frame figures
    selection = md.split("## Does selection matter?")[1]
    for k in ("a", "e1", "e2", "e", "b"):
        assert rows[k]["true_pose_vertex_mm"] is not None and f"| ({k}) " in selection
    coverage = json.loads((out / "experiments.json").read_text())["coverage"]
    per_frame = a_metrics["test_vertex_error_true_pose_mm_per_frame"]
    assert rows["a"]["true_pose_vertex_far_library_mm"] == pytest.approx(
        sum(per_frame[i] for i in coverage["far_library"]) / coverage["n_far"])
    assert rows["e"]["true_pose_vertex_mm"] == pytest.approx(
        (rows["e1"]["true_pose_vertex_mm"] + rows["e2"]["true_pose_vertex_mm"]) / 2)
    assert set(coverage["arms"]) == {"a", "c", "e1", "e2"}
    lbs = a_metrics["baseline_lbs_vertex_error_true_pose_mm_per_frame"]
    assert rows["a"]["lbs_true_pose_vertex_far_own_mm"] == pytest.approx(
        sum(lbs[i] for i in coverage["arms"]["a"]["far"]) / coverage["n_far"])
    saved = json.loads((out / "experiments.json").read_text())
    assert saved["ran"] == ["a", "c", "e1", "e2"] and saved["paper"] == PAPER
    # the arms' runs really differ as configured
    assert json.loads((out / "arms" / "c" / "run.json").read_text())["config"]["depth_mask"] == "intersection"
    assert json.loads((out / "arms" / "e2" / "run.json").read_text())["config"]["frames"] == "random"

    # restart: nothing trained again; an arm without its evaluation is only evaluated
    ck = out / "arms" / "c" / "checkpoints" / "last.pt"
    before = ck.stat().st_mtime_ns
    (out / "arms" / "c" / "eval" / "metrics.json").unlink()
    again = run_experiments(subject, out, settings, quiet=True)
    saved = json.loads((out / "experiments.json").read_text())
    assert saved["ran"] == ["c"] and saved["skipped"] == ["a", "e1", "e2"]
    assert ck.stat().st_mtime_ns == before
    assert [r["depth_loss"] for r in again["rows"]] == pytest.approx([r["depth_loss"] for r in res["rows"]])


def test_cli(subject, tmp_path, capsys):
    assert main(["experiments", str(subject), "--quick", "--list"]) == 0
    listing = capsys.readouterr().out
    assert "(a) ours" in listing and "(f_v12_" in listing and "no training" in listing
    assert "the same run as (a)" in listing and "depth_mask=intersection" in listing
    assert main(["-q", "experiments", str(subject), "--arms", "x"]) == 2
    assert "unknown arm" in capsys.readouterr().err
    assert main(["-q", "experiments", str(tmp_path / "nope")]) == 2


def test_pose_coverage_against_a_loop(subject):
    """The test frames' distances to each arm's training poses, against a slow loop over
    pairs of frames with SciPy's rotations: sum over joints of lever x relative angle."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from dhmlite.curate.select import lever_weights
    from dhmlite.evaluate import experiments as ex
    from dhmlite.io import load_subject
    from dhmlite.model.data import training_frame_ids

    settings = ex.ExperimentSettings(quick=True, arms=("e",), draws=2, overrides=TINY)
    base, arms = ex.base_config(settings), ex.plan_arms(subject, settings)
    cov = ex.pose_coverage(subject, arms, base, fraction=0.5)
    subj = load_subject(subject)
    z = np.load(subject / "truth" / "poses.npz")
    R = {str(i): r for i, r in zip(z["ids"], z["rotations"], strict=True)}
    w = lever_weights(subj.hand.bone_lengths())
    test = [f.id for f in subj.split("test")]
    train = [f.id for f in subj.split("train")]

    def dist(a, b):
        rel = Rotation.from_matrix(np.swapaxes(R[a], -1, -2) @ R[b])
        return float((w * rel.magnitude()).sum())

    D = np.array([[dist(t, i) for i in train] for t in test])
    n_far = round(0.5 * len(test))
    assert cov["n_far"] == n_far
    assert set(cov["far_library"]) == {test[k] for k in np.argsort(-D.min(1))[:n_far]}
    for arm in arms:
        cols = [train.index(i) for i in training_frame_ids(subj, base.replace(**arm.overrides))]
        d = D[:, cols].min(1)
        got = cov["arms"][arm.key]
        assert got["nearest_mean"] == pytest.approx(d.mean(), rel=1e-3, abs=0.05)
        assert got["nearest_max"] == pytest.approx(d.max(), rel=1e-3, abs=0.05)
        assert set(got["far"]) == {test[k] for k in np.argsort(-d)[:n_far]}
