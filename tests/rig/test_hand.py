"""HandModel.validate: the bind frames are rotations (the fast decoder inverts them by
transposing), within what a text file of limited decimals keeps."""

import numpy as np
import pytest

from dhmlite.errors import InputError
from tests.model.test_decoder import toy_hand


def test_scaled_bind_frame_is_rejected_naming_the_joint():
    hand = toy_hand()
    hand.bind[7, :3, :3] *= 1.02  # a 2% scale: its transpose is no longer its inverse
    with pytest.raises(InputError, match=r"bind: joint 'b_r_index2' .*not a rotation.*0\.04"):
        hand.validate()


def test_sheared_bind_frame_is_rejected():
    hand = toy_hand()
    hand.bind[3, :3, 1] += 0.01 * hand.bind[3, :3, 0]  # y leans towards x: not orthogonal
    with pytest.raises(InputError, match="joint 'b_r_thumb2'"):
        hand.validate()


def test_mirrored_bind_frame_is_rejected():
    hand = toy_hand()
    hand.bind[12, :3, 2] *= -1  # orthonormal, but a reflection (determinant -1)
    with pytest.raises(InputError, match=r"joint 'b_r_middle3'.*determinant -1"):
        hand.validate()


@pytest.mark.parametrize("decimals", [4, 6])
def test_bind_frames_rounded_as_in_a_text_file_pass(decimals):
    hand = toy_hand()
    hand.bind[:, :3, :3] = np.round(hand.bind[:, :3, :3], decimals)
    hand.validate()
