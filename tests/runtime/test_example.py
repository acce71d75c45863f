"""examples/drive_real_keypoints.py on the real captures (skips where they are absent)."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from tests.conftest import ROOT


def _example():
    spec = importlib.util.spec_from_file_location("drive_real_keypoints", ROOT / "examples" / "drive_real_keypoints.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("capture", ["leap_pinch_right21.npz", "handyjs_poses_right_25.npz"])
def test_drive_real_keypoints(real_data, tmp_path, capture, small_hand):
    from dhmlite.io import save_hand_model

    save_hand_model(small_hand, tmp_path / "hand_model")  # (the default builds the studio template)
    mod = _example()
    assert mod.main(["--capture", capture, "--every", "9", "--max-frames", "4", "--size", "48",
                     "--run", str(tmp_path / "hand_model"), "--out", str(tmp_path)]) == 0  # fmt: skip
    name = capture[:-4]
    summary = json.loads((tmp_path / f"{name}.json").read_text())
    assert summary["frames"] == 4
    plys = sorted((tmp_path / name).glob("*.ply"))
    assert len(plys) == 4 and (tmp_path / f"{name}.gif").stat().st_size > 0
    from dhmlite.io import load_mesh

    v, _ = load_mesh(plys[0])
    assert np.isfinite(v).all() and np.ptp(v, axis=0).max() > 100  # a hand-sized mesh, in mm
