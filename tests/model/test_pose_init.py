"""TrainConfig.pose_init: the training poses registered to the scans once, cached in the
run folder by content (the frames and their initial poses), off in the paper's config."""

from __future__ import annotations

import argparse
import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dhmlite.errors import InputError
from dhmlite.model import data
from dhmlite.model.config import (
    TrainConfig,
    add_config_arguments,
    config_from_args,
    load_config,
    preset,
)
from dhmlite.register.frames import FrameRegistrations


def test_paper_keeps_keypoint_poses_and_the_flag_parses():
    assert TrainConfig().pose_init == "scan"  # the default registers them
    assert load_config(preset("paper")).pose_init == "keypoints"
    p = argparse.ArgumentParser()
    add_config_arguments(p)
    assert config_from_args(p.parse_args(["--pose-init", "keypoints"])).pose_init == "keypoints"
    with pytest.raises(InputError, match="pose_init"):
        TrainConfig(pose_init="registered").validate()


def test_registered_poses_are_cached_by_content(tmp_path, monkeypatch):
    calls = []

    def fake_register(subject, ids, hand, q, root, settings=None, rest_offsets=None, progress=False, regrid=False):
        calls.append(list(ids))
        status = ["converged"] * (len(ids) - 1) + ["skipped"]
        return FrameRegistrations(list(ids), q + 0.5, root + 1.0, status, {i: {"status": s} for i, s in zip(ids, status, strict=True)})

    monkeypatch.setattr(data, "register_frames", fake_register)
    subject = SimpleNamespace(root=tmp_path)
    ids = ["a", "b"]
    q = torch.zeros(2, 22, 4, dtype=torch.float64)
    q[..., 0] = 1
    root = torch.zeros(2, 3, dtype=torch.float64)
    cache = tmp_path / "run" / data.REGISTERED_POSES
    q1, r1 = data.registered_poses(subject, ids, None, q, root, cache)
    assert calls == [ids] and cache.exists() and cache.with_suffix(".json").exists()
    torch.testing.assert_close(q1, q + 0.5)
    torch.testing.assert_close(r1, root + 1.0)
    q2, r2 = data.registered_poses(subject, ids, None, q, root, cache)  # read back: no registration
    assert len(calls) == 1
    torch.testing.assert_close(q2, q1)
    torch.testing.assert_close(r2, r1)
    with np.load(cache) as z:
        assert list(z["status"]) == ["converged", "skipped"]
    root_moved = root + torch.tensor([0.0, 0.0, 1e-3], dtype=torch.float64)  # other initial poses: again
    data.registered_poses(subject, ids, None, q, root_moved, cache)
    assert len(calls) == 2
    data.registered_poses(subject, ["a"], None, q[:1], root[:1], cache)  # other frames: again
    assert len(calls) == 3


def test_registration_settings_are_part_of_the_cache(tmp_path, monkeypatch):
    """Poses registered by LBS are not read back for a run that registers by DQS, nor poses
    registered without the digits' search for a run that searches them, nor with another
    pull toward the last pose or another weight of the anatomy rows."""
    seen = []

    def fake_register(subject, ids, hand, q, root, settings=None, rest_offsets=None, progress=False,
                      regrid=False):
        seen.append((settings.skinning, regrid, settings.prior_rotation, settings.anatomy))
        return FrameRegistrations(list(ids), q, root, ["converged"] * len(ids), {})

    monkeypatch.setattr(data, "register_frames", fake_register)
    subject = SimpleNamespace(root=tmp_path)
    q = torch.zeros(1, 22, 4, dtype=torch.float64)
    q[..., 0] = 1
    root = torch.zeros(1, 3, dtype=torch.float64)
    cache = tmp_path / "run" / data.REGISTERED_POSES
    for kw in ({}, {"skinning": "dqs"}, {"skinning": "dqs", "regrid": True},
               {"skinning": "dqs", "regrid": True, "prior_rotation": 0.1},
               {"skinning": "dqs", "regrid": True, "prior_rotation": 0.1, "anatomy": 0.01}):
        data.registered_poses(subject, ["a"], None, q, root, cache, **kw)
        data.registered_poses(subject, ["a"], None, q, root, cache, **kw)  # the same settings: read back
    assert seen == [("lbs", False, 1.0, 0.0), ("dqs", False, 1.0, 0.0), ("dqs", True, 1.0, 0.0),
                    ("dqs", True, 0.1, 0.0), ("dqs", True, 0.1, 0.01)]


def test_registration_options_follow_the_config():
    """`train`'s registrations get the config's settings; the paper's config keeps the
    settings of the registration that came before them."""
    from dhmlite.model.config import TrainConfig, load_config, preset

    assert data.registration_options(TrainConfig(register_prior_rotation=0.3, register_anatomy=0.02)) == {
        "skinning": "dqs", "regrid": True, "prior_rotation": 0.3, "anatomy": 0.02}
    paper = data.registration_options(load_config(preset("paper")))
    assert paper == {"skinning": "lbs", "regrid": False, "prior_rotation": 1.0, "anatomy": 0.0}


def test_training_registers_again_with_the_learned_identity(tmp_path, monkeypatch):
    """``reregister_epoch = 2``: train two epochs, register the poses so far again on the
    template plus the identity corrective learned so far, train on; a resumed run past that
    epoch reads those poses back instead of registering again."""
    from dhmlite.model.train import train
    from tests.model.test_train_subject import make_subject

    subject = make_subject(tmp_path / "toy", n_train=10, n_test=2, n_val=2, views=4, size=32)
    calls = []

    def fake_register(subject, ids, hand, q, root, settings=None, rest_offsets=None, progress=False,
                      regrid=False):
        calls.append({"ids": list(ids), "offsets": rest_offsets, "skinning": settings.skinning, "regrid": regrid})
        return FrameRegistrations(list(ids), q, root + 0.5, ["converged"] * len(ids), {})

    monkeypatch.setattr(data, "register_frames", fake_register)
    cfg = TrainConfig(views=4, stride=1, hidden=16, repeats=1, epochs=3, w_scan=0.0, w_scan_reverse=0.0, reregister_epoch=2,
                      register_skinning="dqs", lr=3e-3)
    run = tmp_path / "run"
    train(subject, cfg, run, quiet=True)
    train_ids, val_ids = load_run_ids(run), json.loads((run / "run.json").read_text())["val_frames"]
    # the training poses, then the validation frames' (val_pose_init = "train": as the training
    # poses), then the training poses again on the shape learned in 2 epochs
    assert [c["ids"] for c in calls] == [train_ids, val_ids, train_ids] and val_ids
    assert all(c["skinning"] == "dqs" and c["regrid"] for c in calls)
    # the registrations start from the keypoints' fit (register_start = "fit"), not the closed form
    from dhmlite.io import load_subject
    from dhmlite.model.run import load_run
    from dhmlite.pose.solver import PoseSolver

    hand = load_run(run, "last").hand()
    fit_q, fit_root = data.frame_poses(load_subject(subject), train_ids,
                                       PoseSolver(hand, dtype=torch.float64, method="fit"), hand.bone_lengths())
    closed_q, _ = data.frame_poses(load_subject(subject), train_ids, PoseSolver(hand, dtype=torch.float64),
                                   hand.bone_lengths())  # fmt: skip
    with np.load(run / data.REGISTERED_POSES) as z:
        np.testing.assert_allclose(z["initial_quaternions"], fit_q.numpy(), atol=1e-5)  # the saved template is float32
        np.testing.assert_allclose(z["initial_root"], fit_root.numpy(), atol=1e-3)
        assert np.abs(z["initial_quaternions"] - closed_q.numpy()).max() > 1e-3
    assert calls[0]["offsets"] is None and calls[1]["offsets"] is None
    offsets = calls[2]["offsets"]
    assert offsets.shape[1] == 3 and np.abs(offsets).max() > 0  # the identity corrective after 2 epochs
    q_again, root_again = data.read_reregistered_poses(run / data.REREGISTERED_POSES, train_ids)
    with np.load(run / data.REGISTERED_POSES) as z:
        torch.testing.assert_close(root_again, torch.as_tensor(z["root"]) + 0.5)  # from the poses so far
    assert (run / data.VAL_REGISTERED_POSES).exists()
    header = (run / "val.csv").read_text().splitlines()[0].split(",")
    assert header[1:3] == ["train_loss", "train_depth"] and "val_loss" in header  # the criterion
    epochs = [int(r.split(",")[0]) for r in (run / "val.csv").read_text().splitlines()[1:]]
    assert epochs == [1, 2, 3]
    train(subject, None, run, resume=True, quiet=True, given=_given(epochs=4))
    assert len(calls) == 3  # all read back
    (run / data.REREGISTERED_POSES).unlink()
    with pytest.raises(InputError, match="reregister"):
        train(subject, None, run, resume=True, quiet=True, given=_given(epochs=5))


def load_run_ids(run):
    return json.loads((run / "run.json").read_text())["train_frames"]


def _given(**kw):
    from dhmlite.model.config import GivenSettings

    return GivenSettings((("test", {k: (v, f"--{k}") for k, v in kw.items()}),))
