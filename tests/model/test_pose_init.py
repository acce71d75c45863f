"""TrainConfig.pose_init: the training poses registered to the scans once, cached in the
run folder by content (the frames and their initial poses), off in the paper's config."""

from __future__ import annotations

import argparse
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

    def fake_register(subject, ids, hand, q, root, settings=None, rest_offsets=None, progress=False):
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
