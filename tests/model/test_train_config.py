"""Training settings: files, overrides, bad input, presets, the CLI's flags."""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import tomllib

import pytest

from dhmlite.cli import main
from dhmlite.errors import InputError
from dhmlite.model.config import (
    FIELDS,
    TrainConfig,
    add_config_arguments,
    config_from_args,
    load_config,
    preset,
    save_config,
)


def parse(argv):
    p = argparse.ArgumentParser()
    add_config_arguments(p)
    return config_from_args(p.parse_args(argv))


def test_the_paper_preset_is_the_paper_whatever_the_defaults():
    """configs/paper.toml names every setting of the method, with the paper's value: the
    defaults (the best configuration measured) may change, the paper's may not."""
    paper = load_config(preset("paper"))
    assert (paper.repeats, paper.batch_size, paper.views, paper.epochs, paper.lr) == (3, 8, 60, 25, 1e-3)
    assert (paper.w_depth, paper.w_penetration, paper.w_laplacian, paper.w_scan) == (1.0, 1.0, 5.0, 0.0)
    assert (paper.skeleton, paper.skinning, paper.offsets, paper.pose_input, paper.pose_scale) == (
        "mean", "lbs", "free", "absolute", 1.0)
    assert (paper.pose_init, paper.wrist_cut, paper.refine_pose, paper.correctives) == (
        "keypoints", "none", "none", "both")
    named = set(tomllib.loads(preset("paper").read_text()))
    not_method = {"n_random", "val_frames", "device", "threads", "checkpoint_every", "scan_points", "scan_cut",
                  "scan_max_mm", "scan_reverse_points", "refine_lr_root", "refine_lr_rotation"}
    missing = {f.name for f in dataclasses.fields(TrainConfig)} - named - not_method
    assert not missing, f"paper.toml does not name {sorted(missing)}"
    assert TrainConfig() != paper  # the defaults are not the paper's


def test_model_choices_are_the_implementing_modules_own():
    """Every choice the config accepts is one the decoder or the depth loss accepts (they
    are the same tuples, not copies), and the skinning names are the rig's methods."""
    from dhmlite.model import decoder, losses
    from dhmlite.model.config import CHOICES
    from dhmlite.model.decoder import DecoderSpec
    from dhmlite.model.losses import DepthLossSettings
    from dhmlite.rig.kinematics import SKINNING

    assert CHOICES["correctives"] is decoder.CORRECTIVES and CHOICES["pose_input"] is decoder.POSE_INPUTS
    assert CHOICES["depth_mask"] is losses.DEPTH_MASKS
    assert set(CHOICES["skinning"]) == set(SKINNING)
    for name in ("correctives", "skinning", "pose_input"):
        for value in CHOICES[name]:
            DecoderSpec(**{name: value})
    for value in CHOICES["depth_mask"]:
        DepthLossSettings(mask=value)
        TrainConfig(depth_mask=value).validate()


def test_toml_and_yaml_files_and_precedence(tmp_path):
    (tmp_path / "a.toml").write_text('lr = 1e-4\nepochs = 3\nskinning = "dqs"\n')
    (tmp_path / "b.yaml").write_text("train:\n  epochs: 5\n  wrist_mask: false\n")
    c = load_config(tmp_path / "a.toml", tmp_path / "b.yaml")
    assert (c.lr, c.epochs, c.skinning, c.wrist_mask) == (1e-4, 5, "dqs", False)
    c = parse(["--config", str(tmp_path / "a.toml"), "--set", "epochs=7", "--lr", "0.01",
               "--set", "wrist_mask=no", "--depth-mask", "intersection"])
    assert (c.lr, c.epochs, c.wrist_mask, c.depth_mask, c.skinning) == (0.01, 7, False, "intersection", "dqs")
    assert parse(["--set", "lr=2"]).lr == 2.0  # an int where a float belongs is fine


def test_bundled_presets_by_name():
    c = parse(["--config", "refined", "--set", "epochs=6"])
    assert (c.refine_pose, c.w_pose_offset, c.w_tangential, c.lr, c.epochs) == ("full", 1.0, 10.0, 1e-4, 6)
    assert (c.refine_warmup, c.views, c.pose_input, c.pose_scale) == (4, 20, "relative", 10.0)
    assert (c.repeats, c.batch_size, c.frames) == (3, 8, "selection")  # the rest stays the paper's
    with pytest.raises(InputError, match="refine_warmup"):  # fewer epochs than its warm-up
        parse(["--config", "refined", "--set", "epochs=3"])
    with pytest.raises(InputError, match="nosuch"):
        parse(["--config", "nosuch"])


def test_every_field_has_a_flag():
    p = argparse.ArgumentParser()
    add_config_arguments(p)
    flags = {a for act in p._actions for a in act.option_strings}
    assert {"--" + n.replace("_", "-") for n in FIELDS} <= flags


@pytest.mark.parametrize("text, match", [
    ("learning_rate = 0.1\n", "unknown key 'learning_rate'"),
    ('epochs = "ten"\n', "epochs: expected int"),
    ("epochs = 2.5\n", "epochs: expected int"),
    ("wrist_mask = 1\n", "wrist_mask: expected bool"),
    ('skinning = "slerp"\n', "skinning: expected one of"),
    ('pose_input = "quaternion"\n', "pose_input: expected one of"),
    ("pose_scale = 0.0\n", "pose_scale: expected a number > 0"),
    ("epochs = 0\n", "epochs: expected an integer >= 1"),
    ("lr = -1.0\n", "lr: expected a number > 0"),
    ("lr = \n", "not valid TOML"),
])  # fmt: skip
def test_bad_files_name_the_key_and_file(tmp_path, text, match):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=match) as e:
        load_config(path)
    assert str(path) in str(e.value)


def test_bad_overrides():
    with pytest.raises(InputError, match="unknown key 'lrr'"):
        parse(["--set", "lrr=1"])
    with pytest.raises(InputError, match="epochs: expected int"):
        parse(["--epochs", "many"])
    with pytest.raises(InputError, match="key=value"):
        parse(["--set", "lr"])
    with pytest.raises(InputError, match="wrist_mask: expected bool"):
        parse(["--set", "wrist_mask=maybe"])


def test_saved_config_round_trips(tmp_path):
    c = TrainConfig(lr=3.5e-5, frames="random", wrist_mask=False)
    save_config(c, tmp_path / "c.toml", header={"git_commit": "abc"})
    text = (tmp_path / "c.toml").read_text()
    assert text.startswith("# git_commit: abc")
    tomllib.loads(text)
    assert load_config(tmp_path / "c.toml") == c


def test_cli_bad_config_is_one_line_exit_2(tmp_path, capsys):
    (tmp_path / "bad.toml").write_text("nope = 1\n")
    (tmp_path / "subject").mkdir()
    assert main(["train", str(tmp_path / "subject"), "--config", str(tmp_path / "bad.toml")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "unknown key 'nope'" in err and "bad.toml" in err


def test_cli_help_explains(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = capsys.readouterr().out
    assert "selection.json" in out and "--resume" in out and "torchrun" in out and "--lr" in out


# ------------------------------------------------------------------ --resume
def _saved_run(tmp_path, config: TrainConfig):
    """A run folder as `train` leaves it (run.json with the run's settings, a last.pt that
    loads), without a training: enough for `train --resume` up to the data."""
    from dhmlite.io.atomic import write_json
    from dhmlite.model.run import RUN_FORMAT, RUN_JSON, save_checkpoint

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    write_json(run / RUN_JSON, {"format": RUN_FORMAT, "config": config.to_dict()})
    save_checkpoint(run / "checkpoints" / "last.pt", {"decoder": {}, "model": {}, "epoch": 3})
    (tmp_path / "subject").mkdir()
    return run


@pytest.fixture
def resumed(tmp_path, monkeypatch):
    """``resumed(saved_config, *flags)``: run `train --resume` on a saved run, stopped where
    it would read the subject; returns ``(exit status, config it would train with, run)``."""
    from dhmlite.model import data

    seen = {}

    def stop(subject, config, quiet=False, run=None):
        seen["config"] = config
        raise InputError("stopped before the data", subject)

    monkeypatch.setattr(data, "prepare", stop)

    def run(saved, *flags):
        seen.clear()
        folder = _saved_run(tmp_path, saved) if not (tmp_path / "run").exists() else tmp_path / "run"
        code = main(["-q", "train", str(tmp_path / "subject"), "--out", str(folder), "--resume", *flags])
        return code, seen.get("config"), folder

    return run


def test_resume_keeps_the_saved_runs_settings(resumed):
    quick = load_config(preset("quick"))
    code, config, _ = resumed(quick)
    assert code == 2 and config == quick and config.epochs == 8  # not the default's 25
    # flags that say what the run says are fine, --quick among them
    code, config, _ = resumed(quick, "--quick", "--views", "6", "--set", "stride=2")
    assert config == quick


def test_resume_extends_epochs_only_when_given(resumed):
    refined = load_config(preset("refined"))
    code, config, run = resumed(refined, "--epochs", "40")
    assert config == refined.replace(epochs=40)
    assert json.loads((run / "run.json").read_text())["config"]["epochs"] == 40  # the run now says 40
    code, config, _ = resumed(refined)  # a later resume keeps the extended run
    assert config.epochs == 40
    code, config, _ = resumed(refined, "--device", "cpu", "--threads", "1")  # where it runs may change
    assert (config.device, config.threads, config.epochs) == ("cpu", 1, 40)


@pytest.mark.parametrize("flags, match", [
    (["--views", "7"], r"--views gives views = 7.*resumed.*views = 6"),
    (["--set", "lr=0.01"], r"--set lr=0.01 gives lr = 0.01.*lr = 0.0003"),
    (["--epochs", "4"], r"--epochs gives epochs = 4.*epochs = 8.*only raise"),
    (["--config", "paper"], r"--config .*paper.toml gives \w+ = .*resumed"),
])  # fmt: skip
def test_resume_with_a_conflicting_flag_is_an_error(resumed, capsys, flags, match):
    code, config, _ = resumed(load_config(preset("quick")), *flags)
    err = capsys.readouterr().err
    assert code == 2 and config is None and len(err.strip().splitlines()) == 1
    assert re.search(match, err), err


def test_resume_with_quick_on_a_paper_run_is_an_error(resumed, capsys):
    code, config, _ = resumed(TrainConfig(), "--quick")
    err = capsys.readouterr().err
    assert code == 2 and config is None and re.search(r"--quick gives \w+ = .*resumed", err), err
