"""Units of keypoints guessed per frame from the hand's own size (wrist to middle-finger
MCP), not from how far the hand moves."""

from __future__ import annotations

import numpy as np
import pytest

from dhmlite.errors import InputError
from dhmlite.io.units import UNIT_SCALE, guess_keypoint_units, keypoints_to_mm
from dhmlite.rig.hand import KEYPOINT_NAMES

W, M = KEYPOINT_NAMES.index("b_r_wrist"), KEYPOINT_NAMES.index("b_r_middle1")


def moving_hand(T: int, palm_mm: float, travel_mm: float) -> np.ndarray:
    """``(T, 21, 3)`` mm: a hand whose wrist-to-middle-MCP distance is ``palm_mm``, moved
    by ``travel_mm`` along x over the frames."""
    rng = np.random.default_rng(0)
    kp = rng.normal(0, palm_mm / 3, (T, 21, 3))
    kp[:, W] = 0.0
    kp[:, M] = [0.0, palm_mm, 0.0]
    return kp + np.linspace(0, travel_mm, T)[:, None, None] * np.array([1.0, 0, 0])


@pytest.mark.parametrize("units", ["mm", "cm", "m"])
@pytest.mark.parametrize("palm", [40.0, 85.0, 120.0])  # a child's to a large adult's
def test_units_from_the_hands_size_not_its_travel(units, palm):
    kp = moving_hand(6, palm, 600.0) / UNIT_SCALE[units]  # a capture that moves 0.6 m
    assert guess_keypoint_units(kp) == [units] * 6
    if units == "mm":
        got = keypoints_to_mm(kp, where="cap.npy")
    else:
        with pytest.warns(UserWarning, match=f"cap.npy: looks like {units} .*x{UNIT_SCALE[units]:g}"):
            got = keypoints_to_mm(kp, where="cap.npy")
    assert np.abs(got - moving_hand(6, palm, 600.0)).max() < 1e-9


def test_frames_that_disagree_are_refused():
    kp = moving_hand(5, 85.0, 100.0)
    kp[[1, 3]] /= 1000.0  # two frames in metres
    with pytest.raises(InputError, match=r"cap\.npy: .*frame\(s\) 1 \(m\), 3 \(m\), the other 3 mm"):
        keypoints_to_mm(kp, where="cap.npy")


def test_frames_without_a_palm_follow_the_others():
    kp = moving_hand(3, 85.0, 0.0) / 10.0
    valid = np.ones((3, 21), bool)
    valid[1, M] = False
    assert guess_keypoint_units(kp, valid) == ["cm", None, "cm"]
    with pytest.warns(UserWarning, match="looks like cm"):
        assert np.abs(keypoints_to_mm(kp, valid) - kp * 10).max() < 1e-12
