"""Fixtures of the runtime tests: a small stand-in hand and decoders whose correctives are
large enough (millimetres) that a wrong corrective path shows."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dhmlite.model.decoder import Decoder
from dhmlite.runtime.fast import stand_in_hand


@pytest.fixture(scope="session")
def small_hand():
    return stand_in_hand(1500, seed=1)


def arched(hand, depth: float = 0.004):
    """``hand`` with its palm arched like a real one (the stand-in's is flat, so it has no
    handedness): every point moved by ``-depth x^2`` mm along z, thumb CMC and pinky
    furthest; bind rotations kept (the pose solver calibrates them)."""
    import dataclasses

    def warp(p):
        return p - depth * np.stack([0 * p[:, 0], 0 * p[:, 0], p[:, 0] ** 2], 1)

    bind = hand.bind.copy()
    bind[:, :3, 3] = warp(bind[:, :3, 3])
    return dataclasses.replace(hand, verts=warp(hand.verts), bind=bind).validate("arched hand")


@pytest.fixture(scope="session")
def arched_hand(small_hand):
    return arched(small_hand)


def make_decoder(hand, correctives: str = "both", seed: int = 0, scale: float = 0.05) -> Decoder:
    """A decoder with random weights whose correctives reach a few mm."""
    return Decoder(hand, correctives=correctives, seed=seed, init_scale=scale).eval()


@pytest.fixture(scope="session")
def small_decoder(small_hand):
    return make_decoder(small_hand)


def keypoints_of(decoder, quaternions, root=None) -> torch.Tensor:
    """``(B, 21, 3)`` keypoints of the decoder's skeleton posed by ``quaternions``."""
    from dhmlite.rig.hand import KEYPOINT_TO_JOINT
    from dhmlite.rig.kinematics import forward_kinematics, quaternion_to_matrix

    G = forward_kinematics(quaternion_to_matrix(quaternions), decoder.bind, decoder.parents, root)
    return G[:, list(KEYPOINT_TO_JOINT), :3, 3]


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)


def np_close(a, b) -> float:
    return float(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)).max())
