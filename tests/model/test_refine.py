"""Pose refinement (dhmlite/model/refine.py): the Gibbs-vector rotation against scipy, the
centring (a correction every frame shares changes nothing), and, on the toy problem of
test_train_loop, that a fit whose training roots are noisy (and refined) ends nearer
the truth on clean poses than the same fit without refinement."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dhmlite.errors import InputError
from dhmlite.model.decoder import Decoder
from dhmlite.model.refine import (
    PoseRefinement,
    RefinedDecoder,
    gibbs_quaternion,
    rest_normals,
    skinned_joints,
    tangential_part,
)
from dhmlite.model.train import fit
from dhmlite.rig.kinematics import quaternion_to_matrix
from tests.model.test_decoder import random_quats, toy_hand
from tests.model.test_train_loop import CFG, ToySource, VertexObjective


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


def test_rest_normals_of_a_sphere_are_radial():
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    v = torch.as_tensor(sphere.vertices)
    n = rest_normals(v, torch.as_tensor(sphere.faces))
    assert torch.allclose(n, v / v.norm(dim=-1, keepdim=True), atol=6e-3)  # closed form: the radius


def test_tangential_part_removes_the_normal_component_only():
    rng = np.random.default_rng(3)
    n = torch.as_tensor(rng.normal(size=(40, 3)))
    n = n / n.norm(dim=-1, keepdim=True)
    a = torch.as_tensor(rng.normal(size=(40, 1)))
    assert torch.allclose(tangential_part(a * n, n), torch.zeros_like(n), atol=1e-12)  # along the normal: none
    side = torch.cross(n, torch.as_tensor(rng.normal(size=(40, 3))), dim=-1)  # perpendicular: all of it
    assert torch.allclose(tangential_part(side + a * n, n), side, atol=1e-12)


def test_tangential_prior_is_the_mean_squared_slide_of_both_correctives():
    hand = toy_hand()
    dec = Decoder(hand, hidden=32, seed=0).double()
    with torch.no_grad():
        for p in dec.parameters():
            p.add_(0.01 * torch.randn_like(p))
    q, root = random_quats(3, seed=4), torch.randn(3, 3, dtype=torch.float64)
    model = RefinedDecoder(dec, tangential=True)
    _, _, _, priors = model(torch.arange(3), q, root)
    import trimesh

    normals = trimesh.Trimesh(hand.verts, hand.faces, process=False).vertex_normals
    for b in range(3):  # by a loop: offset of the corrected rest mesh, less its normal part
        d = (dec.rest(q[b:b + 1])[0] - dec.template).detach().numpy()
        t = [d[v] - (d[v] @ normals[v]) * normals[v] for v in range(len(d))]
        ref = sum(float(x @ x) for x in t) / len(t)
        assert priors["tangential"][b].item() == pytest.approx(ref, rel=1e-6)  # template via float32
    # gradient: the prior pulls the correctives' tangential part only (finite difference)
    loss = lambda: RefinedDecoder(dec, tangential=True)(torch.arange(3), q, root)[3]["tangential"].sum()  # noqa: E731
    bias = dec.identity_mlp[2].bias
    dec.zero_grad()
    loss().backward()
    k, eps = 7, 1e-6
    with torch.no_grad():
        bias[k] += eps
        up = float(loss())
        bias[k] -= 2 * eps
        down = float(loss())
        bias[k] += eps
    assert bias.grad[k].item() == pytest.approx((up - down) / (2 * eps), rel=1e-5)


def test_pose_warmup_holds_the_decoder_and_fits_the_poses():
    hand = toy_hand()
    src = NoisyRoots(hand)
    dec = Decoder(hand, hidden=32, seed=0, correctives="identity")
    start = [p.detach().clone() for p in dec.parameters()]
    cfg = CFG.replace(epochs=3, correctives="identity", refine_pose="root", refine_lr_root=0.3, refine_warmup=2)
    res = fit(dec, src, VertexObjective(), cfg.replace(epochs=2), None, quiet=True)
    assert all(torch.equal(a, b) for a, b in zip(start, dec.parameters(), strict=True))  # held
    assert res.history[-1]["refine_root_mm_mean"] > 0.5  # the poses moved
    # with one epoch more (past the warm-up) the decoder learns
    dec2 = Decoder(hand, hidden=32, seed=0, correctives="identity")
    fit(dec2, src, VertexObjective(), cfg, None, quiet=True)
    assert not all(torch.equal(a, b) for a, b in zip(start, dec2.parameters(), strict=True))
    with pytest.raises(InputError, match="refine_warmup"):
        CFG.replace(refine_warmup=1)  # no refinement to warm up
    with pytest.raises(InputError, match="refine_warmup"):
        CFG.replace(refine_pose="root", refine_warmup=CFG.epochs + 1)


def test_joints_without_skin_are_not_refined():
    hand = toy_hand()
    w = torch.as_tensor(hand.weights)
    mask = skinned_joints(w)
    by_loop = [any(float(w[v, j]) != 0 for v in range(w.shape[0])) for j in range(w.shape[1])]
    assert mask.tolist() == by_loop
    flags = torch.ones(22, dtype=torch.bool)
    flags[[5, 9]] = False  # say these two moved no skin
    r = PoseRefinement(4, "full", joints=flags)
    with torch.no_grad():
        r.rotation.normal_(0, 0.1)
    q = random_quats(4, seed=5)
    q2, _ = r(torch.arange(4), q, torch.zeros(4, 3, dtype=torch.float64))
    assert torch.allclose(q2[:, [5, 9]], q[:, [5, 9]], atol=1e-12)  # left as solved
    assert not torch.allclose(q2[:, 6], q[:, 6])  # the others turned
    assert "joints" not in r.state_dict()  # derived from the weights, not saved
    with pytest.raises(InputError, match="flags"):
        PoseRefinement(4, "full", joints=torch.ones(3, dtype=torch.bool))
