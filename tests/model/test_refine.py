"""Pose refinement (dhmlite/model/refine.py): the Gibbs-vector rotation against scipy, the
centring (a correction every frame shares changes nothing), and, on the toy problem of
test_train_loop, that a fit whose training roots are noisy (and refined) ends nearer
the truth on clean poses than the same fit without refinement."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dhmlite.errors import InputError
from dhmlite.model.decoder import Decoder
from dhmlite.model.kinematics import quaternion_to_matrix
from dhmlite.model.refine import PoseRefinement, RefinedDecoder, gibbs_quaternion
from dhmlite.model.train import fit

sys.path.insert(0, str(Path(__file__).parent))
from test_decoder import random_quats, toy_hand  # noqa: E402
from test_train_loop import CFG, ToySource, VertexObjective  # noqa: E402


def test_gibbs_quaternion_against_scipy():
    g = torch.as_tensor(np.random.default_rng(0).normal(0, 0.7, size=(50, 3)))
    R = quaternion_to_matrix(gibbs_quaternion(g))
    n = g.norm(dim=-1, keepdim=True)
    ref = Rotation.from_rotvec((g / n * 2 * torch.atan(n / 2)).numpy()).as_matrix()
    assert np.allclose(R.numpy(), ref, atol=1e-12)
    small = torch.full((1, 3), 1e-7, dtype=torch.float64)
    assert np.allclose(quaternion_to_matrix(gibbs_quaternion(small)).numpy(),
                       Rotation.from_rotvec(small.numpy()).as_matrix(), atol=1e-15)


def test_zero_and_shared_corrections_change_nothing():
    q = random_quats(6, seed=1)
    root = torch.randn(6, 3, dtype=torch.float64)
    frames = torch.arange(6)
    r = PoseRefinement(6, "full")
    q1, root1 = r(frames, q, root)
    assert torch.allclose(q1, q) and torch.allclose(root1, root)
    with torch.no_grad():  # the same shift and turn for every frame: centred away
        r.root += torch.tensor([3.0, -1.0, 2.0], dtype=torch.float64)
        r.rotation += 0.2
    q2, root2 = r(frames, q, root)
    assert torch.allclose(q2, q, atol=1e-12) and torch.allclose(root2, root, atol=1e-12)
    with torch.no_grad():
        r.root[2] += torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
        r.rotation[4, 3] += torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64)
    q3, root3 = r(frames, q, root)
    assert torch.allclose(root3[2] - root[2], torch.tensor([5 / 6, 0, 0], dtype=torch.float64))
    turn = (quaternion_to_matrix(q[4, 3]).T @ quaternion_to_matrix(q3[4, 3])).detach()  # R' = R exp(g)
    ref = Rotation.from_rotvec([0, 0, 2 * np.arctan(0.5 * 0.1 * 5 / 6)]).as_matrix()
    assert np.allclose(turn.numpy(), ref, atol=1e-12)
    assert (q3[..., 0] >= 0).all()
    with pytest.raises(InputError, match="refine_pose"):
        PoseRefinement(6, "none")


class NoisyRoots(ToySource):
    """The toy frames with 3 mm of (centred) noise on the roots the model is given; the
    targets stay those of the true roots."""

    def __init__(self, hand, n=12, seed=0):
        super().__init__(hand, n, seed)
        self.true_root = self.root.clone()
        noise = torch.randn(n, 3, generator=torch.Generator().manual_seed(99)) * 3.0
        self.root = self.true_root + (noise - noise.mean(0))


def test_refinement_of_noisy_roots_learns_the_shape_better():
    hand = toy_hand()
    src = NoisyRoots(hand)
    clean = ToySource(hand)  # same poses and truth, true roots
    cfg = CFG.replace(epochs=12, correctives="identity", refine_lr_root=0.3)
    errs = {}
    for mode in ("none", "root"):
        dec = Decoder(hand, hidden=32, seed=0, correctives="identity")
        res = fit(dec, src, VertexObjective(), cfg.replace(refine_pose=mode), None, val_source=clean,
                  val_objective=VertexObjective(), quiet=True)
        errs[mode] = res.history[-1]["val_vertex"]
        if mode == "root":
            assert "refine_root_mm_mean" in res.history[-1]
    noise = (src.root - src.true_root).norm(dim=-1).mean()
    assert errs["root"] < 0.5 * errs["none"], errs
    assert noise > 2.0


def test_refined_decoder_is_the_decoder_without_refinement():
    hand = toy_hand()
    dec = Decoder(hand, hidden=32, seed=0).double()
    q, root = random_quats(3, seed=2), torch.randn(3, 3, dtype=torch.float64)
    verts, q2, root2, priors = RefinedDecoder(dec)(torch.arange(3), q, root)
    assert torch.equal(verts, dec(q, root)) and q2 is q and root2 is root and priors == {}
    # the pose-offset prior: mean squared pose corrective, by a loop
    with torch.no_grad():
        for p in dec.parameters():
            p.add_(0.01 * torch.randn_like(p))
    _, _, _, priors = RefinedDecoder(dec, offsets=True)(torch.arange(3), q, root)
    off = priors["offset"]
    for b in range(3):
        d = (dec.rest(q[b:b + 1])[0] - dec.rest()).detach()  # rest with minus without the pose corrective
        ref = sum(float(d[v] @ d[v]) for v in range(len(d))) / len(d)
        assert off[b].item() == pytest.approx(ref, rel=1e-9)
    assert off.min() > 0
