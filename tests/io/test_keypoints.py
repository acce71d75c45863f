"""Keypoint readers/writers: DeepHandMesh .pts, .npy, .npz, .json; units; bad input."""

import json

import numpy as np
import pytest

from dhmlite.errors import InputError
from dhmlite.io import load_keypoints, read_pts, save_keypoints


@pytest.fixture
def kp():
    rng = np.random.default_rng(3)
    return rng.normal(size=(21, 3)) * 40 + np.array([100.0, -20.0, 900.0])


@pytest.mark.parametrize("suffix", [".pts", ".npy", ".npz", ".json"])
def test_round_trip_exact(tmp_path, kp, suffix):
    valid = np.ones(21, bool)
    valid[[3, 17]] = False
    save_keypoints(tmp_path / f"k{suffix}", kp, valid)
    back, back_valid = load_keypoints(tmp_path / f"k{suffix}")
    np.testing.assert_array_equal(back_valid, valid)
    expected = kp.copy()
    expected[~valid] = 0
    np.testing.assert_array_equal(back, expected)


def test_pts_line_format_and_left_hand(tmp_path):
    # DeepHandMesh .pts: joint_idx x y z score num_view; rows 0-20 right, 21-41 left
    lines = [f"{i} {10 * i}.5 {-i} {2 * i} 0.9 5" for i in range(21)]
    lines += [f"{i} {10 * i} 1 1 0.0 0" if i == 30 else f"{i} {10 * i} 1 1 0.8 3" for i in range(21, 42)]
    path = tmp_path / "image0001.pts"
    path.write_text("\n".join(lines) + "\n")
    kp, valid = load_keypoints(path)
    np.testing.assert_array_equal(kp[:, 0], 10 * np.arange(21) + 0.5)
    np.testing.assert_array_equal(kp[:, 1], -np.arange(21))
    assert valid.all()
    left, lvalid, scores = read_pts(path, hand="left")
    assert not lvalid[30 - 21] and lvalid.sum() == 20
    np.testing.assert_array_equal(left[:, 0][lvalid], (10 * np.arange(21, 42))[lvalid])


def test_pts_with_nan(tmp_path):
    lines = [f"{i} 1 2 3 1 1" for i in range(21)]
    lines[5] = "5 1 nan 3 1 1"
    path = tmp_path / "bad.pts"
    path.write_text("\n".join(lines))
    with pytest.raises(InputError, match=r"bad\.pts: line 6: NaN"):
        load_keypoints(path)


def test_pts_with_20_rows(tmp_path):
    path = tmp_path / "short.pts"
    path.write_text("\n".join(f"{i} 100 2 3 1 1" for i in range(20)))
    with pytest.raises(InputError, match=r"short\.pts: the right hand needs all 21 rows.*missing joint_idx \[20\]"):
        load_keypoints(path)


def test_npy_with_20_rows(tmp_path):
    np.save(tmp_path / "short.npy", np.ones((20, 3)))
    with pytest.raises(InputError, match=r"short\.npy: expected 21 keypoints.*\(20, 3\)"):
        load_keypoints(tmp_path / "short.npy")


def test_json_nan_and_garbage(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps({"keypoints": [[float("nan"), 0, 0]] + [[1, 2, 3]] * 20}))
    with pytest.raises(InputError, match="NaN"):
        load_keypoints(tmp_path / "a.json")
    (tmp_path / "b.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        load_keypoints(tmp_path / "b.json")


def test_units_metres_converted_with_warning(tmp_path, kp):
    np.save(tmp_path / "m.npy", (kp - kp.mean(0)) / 1000.0)
    with pytest.warns(UserWarning, match="looks like m"):
        back, _ = load_keypoints(tmp_path / "m.npy")
    np.testing.assert_allclose(back, kp - kp.mean(0), atol=1e-9)
    (tmp_path / "cm.json").write_text(json.dumps({"units": "cm", "keypoints": (kp / 10).tolist()}))
    np.testing.assert_allclose(load_keypoints(tmp_path / "cm.json")[0], kp, atol=1e-9)


def test_missing_and_unknown_format(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_keypoints(tmp_path / "x.pts")
    (tmp_path / "x.txt").write_text("1 2 3")
    with pytest.raises(InputError, match="unknown keypoint format '.txt'"):
        load_keypoints(tmp_path / "x.txt")


def test_nan_is_never_written(tmp_path, kp):
    kp[2, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        save_keypoints(tmp_path / "k.pts", kp)
    assert list(tmp_path.iterdir()) == []
