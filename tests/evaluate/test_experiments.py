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
        "w_scan": 0.0}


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
