"""The fast decode path against the plain torch decoder and against a slow NumPy reference
written here from DESIGN.md's equations (recursion over the tree, a loop over joints for
skinning, float64)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dhmlite.errors import InputError
from dhmlite.model.decoder import Decoder
from dhmlite.rig.hand import HandModel
from dhmlite.runtime.fast import (
    INT8_ONEDNN_BATCH,
    FastDecoder,
    _level_plan,
    _top_rows,
    blend_skin,
    chain_transforms,
    int8_weight_kernel,
    precision_error,
    quat_outer_to_matrix,
    random_quaternions,
    stand_in_hand,
)
from tests.runtime.conftest import keypoints_of, make_decoder


def _np_quat_to_matrix(q):
    q = q / np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def reference_decode(decoder, q, root=None) -> np.ndarray:
    """DESIGN.md by hand: rest = T + D_id + D_pose(q), FK by recursion, LBS joint by joint."""
    T = decoder.template.double().numpy()
    bind = decoder.bind.double().numpy()
    parents = decoder.parents.numpy()
    W = decoder.weights.double().numpy()
    V, J = W.shape
    out = []

    def mlp(seq, x):
        a = seq[0].weight.detach().double().numpy() @ x + seq[0].bias.detach().double().numpy()
        return seq[2].weight.detach().double().numpy() @ np.maximum(a, 0) + seq[2].bias.detach().double().numpy()

    for b in range(len(q)):
        qb = q[b].double().numpy()
        rest = T.copy()
        if decoder.identity_mlp is not None:
            rest += mlp(decoder.identity_mlp, decoder.alpha.double().numpy()).reshape(V, 3)
        if decoder.pose_mlp is not None:
            qn = qb / np.linalg.norm(qb, axis=1, keepdims=True)
            x = np.where(qn[:, :1] < 0, -qn, qn).reshape(-1)
            if decoder.spec.pose_input == "relative":  # less the rest pose, the wrist left out
                x = x - np.tile([1.0, 0.0, 0.0, 0.0], J)
                x[:4] = 0.0
                rest -= mlp(decoder.pose_mlp, np.zeros_like(x)).reshape(V, 3)
            rest += mlp(decoder.pose_mlp, decoder.spec.pose_scale * x).reshape(V, 3)
        G = [None] * J

        def glob(j, qb=qb, G=G, b=b):
            if G[j] is None:
                Rj = np.eye(4)
                Rj[:3, :3] = _np_quat_to_matrix(qb[j])
                if parents[j] < 0:
                    local = bind[j].copy()
                    if root is not None:
                        local[:3, 3] = root[b].double().numpy()
                    G[j] = local @ Rj
                else:
                    G[j] = glob(parents[j]) @ (np.linalg.inv(bind[parents[j]]) @ bind[j]) @ Rj
            return G[j]

        posed = np.zeros((V, 3))
        hom = np.concatenate([rest, np.ones((V, 1))], 1)
        for j in range(J):
            A = glob(j) @ np.linalg.inv(bind[j])
            posed += W[:, j : j + 1] * (hom @ A.T)[:, :3]
        out.append(posed)
    return np.stack(out)


@pytest.mark.parametrize("correctives", ["both", "identity", "none", "relative"])
def test_fast_matches_decoder_and_reference(small_hand, gen, correctives):
    if correctives == "relative":  # both correctives, the pose MLP on relative, scaled input
        dec = Decoder(small_hand, init_scale=0.05, pose_input="relative", pose_scale=10.0).eval()
    else:
        dec = make_decoder(small_hand, correctives)
    fast = FastDecoder.from_decoder(dec)
    q = random_quaternions(19, 22, 1.2, gen)  # 19: three LBS chunks of up to 8 frames, the last partial
    q[1] *= 3.0  # not normalised
    q[2, 4] *= -1  # w < 0: the same rotation, the pose vector canonicalises it
    root = torch.randn(19, 3, generator=gen) * 30
    with torch.no_grad():
        ref = dec(q, root).numpy()
    got = fast(q, root).numpy()
    slow = reference_decode(dec, q, root)
    assert np.abs(got - ref).max() < 1e-3, np.abs(got - ref).max()
    assert np.abs(got - slow).max() < 1e-3, np.abs(got - slow).max()
    functional = fast.decode_functional(q, root).numpy()  # the traced / exported form
    assert np.abs(functional - ref).max() < 1e-3, np.abs(functional - ref).max()
    assert np.abs(functional - slow).max() < 1e-3, np.abs(functional - slow).max()
    if correctives != "none":  # the correctives are really there (a few mm)
        bare = reference_decode(make_decoder(small_hand, "none"), q, root)
        assert np.abs(slow - bare).max() > 0.5


def test_fast_dual_quaternion_skinning_is_the_decoders(small_hand, gen):
    """A DQS decoder (normal offsets, relative pose input) on the fast path: the same
    vertices as the Decoder (whose skinning is :func:`dhmlite.rig.kinematics.dqs`), in
    the real-time and the functional (exported) forms, and not LBS's."""
    dec = Decoder(small_hand, init_scale=0.05, pose_input="relative", pose_scale=10.0, skinning="dqs",
                  offsets="normal").eval()
    fast = FastDecoder.from_decoder(dec)
    q = random_quaternions(11, 22, 1.2, gen)
    root = torch.randn(11, 3, generator=gen) * 30
    with torch.no_grad():
        ref = dec(q, root).numpy()
        lbs = Decoder(small_hand, init_scale=0.05, pose_input="relative", pose_scale=10.0,
                      offsets="normal").eval()(q, root).numpy()
    assert np.abs(fast(q, root).numpy() - ref).max() < 1e-3
    assert np.abs(fast.decode_functional(q, root).numpy() - ref).max() < 1e-3
    assert np.abs(ref - lbs).max() > 0.1  # DQS is not LBS at these bends
    # frames with and without joints in opposite hemispheres (the fast path's two branches)
    from dhmlite.rig.kinematics import matrix_to_quaternion
    from dhmlite.runtime.fast import chain_transforms

    A = fast.conjugations(fast._level_quaternions(q / q.norm(dim=-1, keepdim=True)), root)
    qr = matrix_to_quaternion(chain_transforms(A, fast._plan).transpose(0, 1)[..., :3, :3])
    pr = fast.dqs_pairs
    flips = ((qr[:, pr[:, 0]] * qr[:, pr[:, 1]]).sum(-1) < 0).any(-1)
    assert 0 < int(flips.sum()) < len(q), flips


def test_root_none_keeps_the_bind_position(small_decoder, gen):
    fast = FastDecoder.from_decoder(small_decoder)
    q = random_quaternions(2, 22, 0.8, gen)
    with torch.no_grad():
        ref = small_decoder(q).numpy()
    assert np.abs(fast(q).numpy() - ref).max() < 1e-3
    # identity rotations: the corrected rest mesh itself
    ident = torch.tensor([1.0, 0, 0, 0]).repeat(1, 22, 1)
    rest = small_decoder.rest(ident)[0].detach().numpy()
    assert np.abs(fast(ident)[0].numpy() - rest).max() < 1e-3


def test_out_buffer_and_workspaces_do_not_leak_between_calls(small_decoder, gen):
    fast = FastDecoder.from_decoder(small_decoder)
    qa = random_quaternions(3, 22, 1.0, gen)
    qb = random_quaternions(1, 22, 1.0, gen)
    a1 = fast(qa).clone()
    out = torch.empty(1, fast.n_verts, 3)
    b = fast(qb, out=out)
    assert b.data_ptr() == out.data_ptr()
    a2 = fast(qa)
    assert torch.equal(a1, a2)
    with torch.no_grad():
        assert (b - small_decoder(qb)).abs().max() < 1e-3
    with pytest.raises(InputError, match="out"):
        fast(qa, out=torch.empty(2, fast.n_verts, 3))


def test_quaternion_outer_product_map():
    q = random_quaternions(50, 1, 3.0, torch.Generator().manual_seed(0))[:, 0].double()
    q = q / q.norm(dim=-1, keepdim=True)
    outer = (q[:, :, None] * q[:, None, :]).reshape(50, 16)
    R = (outer @ quat_outer_to_matrix()).view(50, 3, 3).numpy()
    ref = np.stack([_np_quat_to_matrix(x) for x in q.numpy()])
    assert np.abs(R - ref).max() < 1e-12


def _shuffled(hand: HandModel, seed: int = 0) -> HandModel:
    """The same hand with its joints stored in a random order (parents before children no
    longer holds): the level plan's gather branch."""
    rng = np.random.default_rng(seed)
    J = hand.n_joints
    order = rng.permutation(J)
    new_of_old = np.empty(J, dtype=np.int64)
    new_of_old[order] = np.arange(J)
    parents = np.array([-1 if hand.parents[o] < 0 else new_of_old[hand.parents[o]] for o in order])
    return HandModel(hand.verts, hand.faces, [f"j{o}" for o in order], parents, hand.bind[order],
                     hand.weights[:, order])  # fmt: skip


def _reference_skinning(dec, q, root):
    """``(B, J, 4, 4)`` skinning transforms by the reference FK of :mod:`dhmlite.rig.kinematics`."""
    from dhmlite.rig.kinematics import forward_kinematics, quaternion_to_matrix, skinning_transforms

    return skinning_transforms(forward_kinematics(quaternion_to_matrix(q), dec.bind, dec.parents, root), dec.bind)


@pytest.mark.parametrize("order", ["tree", "shuffled"])  # shuffled: the plan's gather branch
@pytest.mark.parametrize("inplace", [True, False])  # the workspace path of _decode / decode_functional's
def test_fast_forward_kinematics_is_the_reference(small_hand, gen, order, inplace):
    hand = small_hand if order == "tree" else _shuffled(small_hand, 3)
    dec = Decoder(hand, correctives="none", dtype=torch.float64).eval()
    fast = FastDecoder.from_decoder(dec)
    B = 5
    q = random_quaternions(B, 22, 1.5, gen).double()
    for root in (None, torch.randn(B, 3, generator=gen, dtype=torch.float64) * 30):
        ref = _reference_skinning(dec, q, root)[:, fast.perm].transpose(0, 1)  # (J, B, 4, 4) level order
        ql = fast._level_quaternions(q)
        if inplace:
            ws = fast._workspace(B, ql.device)
            C = fast.conjugations(ql, root, out=ws["conj"])
            A = chain_transforms(C, fast._plan, out=ws["skin"])
            assert A.data_ptr() == ws["skin"].data_ptr()
        else:
            A = chain_transforms(fast.conjugations(ql, root), fast._plan)
        assert (A - ref).abs().max() < 1e-9, float((A - ref).abs().max())


@pytest.mark.parametrize("workspaces", [True, False])
def test_fast_skinning_is_the_reference_lbs(small_hand, gen, workspaces):
    from dhmlite.rig.kinematics import lbs

    dec = Decoder(small_hand, correctives="none", dtype=torch.float64).eval()
    B, V = 3, dec.n_verts
    A = _reference_skinning(dec, random_quaternions(B, 22, 1.5, gen).double(), torch.randn(B, 3, generator=gen))
    rest = dec.template + torch.randn(B, V, 3, generator=gen, dtype=torch.float64)  # per-frame rest meshes
    ref = lbs(rest, dec.weights, A)
    x = rest.transpose(1, 2).reshape(B, 3 * V)  # component-major
    a12 = _top_rows(A.transpose(0, 1))
    ws = (torch.empty(B * 12, V, dtype=torch.float64), torch.empty(B, 3, V, dtype=torch.float64)) if workspaces else ()
    got = blend_skin(a12, dec.weights.t().contiguous(), x, *ws).transpose(1, 2)
    assert (got - ref).abs().max() < 1e-9, float((got - ref).abs().max())
    assert (ref - rest).abs().max() > 1.0  # the pose moves the mesh


def test_any_joint_order(small_hand, gen):
    hand = _shuffled(small_hand, 3)
    perm, plan = _level_plan(hand.parents)
    assert any(lv.parent_index is not None for lv in plan)
    dec = make_decoder(hand)
    fast = FastDecoder.from_decoder(dec)
    q = random_quaternions(4, 22, 1.0, gen)
    root = torch.randn(4, 3, generator=gen)
    with torch.no_grad():
        assert (fast(q, root) - dec(q, root)).abs().max() < 1e-3
    back = fast.hand()  # the baked hand comes back in the original joint order
    assert np.abs(back.bind - hand.bind).max() < 1e-4
    assert np.abs(back.weights - hand.weights).max() < 1e-6


def test_from_keypoints_matches_pose_solver_then_decoder(small_decoder, gen):
    from dhmlite.pose.solver import keypoints_to_pose

    fast = FastDecoder.from_decoder(small_decoder)
    q = random_quaternions(6, 22, 0.5, gen)
    kp = keypoints_of(small_decoder, q, torch.randn(6, 3, generator=gen) * 10).float()
    got = fast.from_keypoints(kp)
    pose = keypoints_to_pose(kp, small_decoder.bone_lengths, hand=small_decoder.hand())
    with torch.no_grad():
        ref = small_decoder(pose.quaternions, pose.root)
    assert (got - ref).abs().max() < 1e-3
    # a left hand: mirrored in, mirrored back
    mirror = torch.tensor([-1.0, 1.0, 1.0])
    left = fast.from_keypoints(kp * mirror, side="left")
    assert (left * mirror - got).abs().max() < 1e-3


@pytest.mark.parametrize("method", ["closed", "fit"])
def test_traced_pose_solve_is_the_eager_solve(small_decoder, gen, monkeypatch, method):
    import dhmlite.runtime.fast as runtime

    fast = FastDecoder.from_decoder(small_decoder, pose_solve=method)
    q = random_quaternions(6, 22, 0.5, gen)
    kp = keypoints_of(small_decoder, q, torch.randn(6, 3, generator=gen) * 10).float()
    kp = kp + torch.randn(kp.shape, generator=gen)  # noisy keypoints: not a fixed point of the solve
    for B, side in ((1, "right"), (6, "right"), (6, "left")):
        graph = fast.solve_graph(B)
        assert graph is not None
        q_t, root_t = graph(kp[:B])
        eager = fast.pose_solver()(kp[:B], fast.bone_lengths)
        assert (q_t - eager.quaternions).abs().max() < 1e-6 and (root_t - eager.root).abs().max() < 1e-5
        got = fast.from_keypoints(kp[:B], side=side).clone()
        monkeypatch.setattr(runtime, "TRACE_SOLVE", False)
        assert fast.solve_graph(B) is None
        ref = fast.from_keypoints(kp[:B], side=side)
        monkeypatch.setattr(runtime, "TRACE_SOLVE", True)
        assert (got - ref).abs().max() < 1e-4
    assert len(fast._graphs) == 2  # one graph per batch size, reused
    # the small-batch solve runs on one thread and gives the pool back as it was
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        fast.from_keypoints(kp[:1])
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)
    # a NaN frame: the closed form's error, naming the keypoints; the fit leaves the
    # keypoint out (eagerly: filled, then fitted from the others)
    bad = kp[:2].clone()
    bad[1, 4, 0] = float("nan")
    if method == "closed":
        with pytest.raises(InputError, match="keypoints"):
            fast.from_keypoints(bad)
    else:
        assert torch.isfinite(fast.from_keypoints(bad)).all()


def test_bf16_moves_vertices_less_than_0_05_mm(small_hand):
    # pose correctives up to ~7 mm (DeepHandMesh's are a few mm): bf16 rounding ~0.4% of it
    dec = make_decoder(small_hand, scale=0.5)
    err = precision_error(dec, "bf16", n=16)
    assert err["corrective_max_mm"] > 5.0  # a corrective that matters
    assert err["max_mm"] < 0.05, err
    fast = FastDecoder.from_decoder(dec, "bf16")
    q = random_quaternions(1, 22, 0.6, torch.Generator().manual_seed(9))  # batch 1: the gemv path
    with torch.no_grad():
        assert 0 < (fast(q) - dec(q)).abs().max() < 0.05


def test_bad_inputs(small_hand, small_decoder):
    fast = FastDecoder.from_decoder(small_decoder)
    with pytest.raises(InputError, match="quaternions"):
        fast(torch.zeros(2, 21, 4))
    with pytest.raises(InputError, match="root"):
        fast(random_quaternions(2), torch.zeros(3, 3))
    with pytest.raises(InputError, match="keypoints"):
        fast.from_keypoints(torch.zeros(1, 20, 3))
    with pytest.raises(InputError, match="precision"):
        FastDecoder.from_decoder(small_decoder, "int3")


def test_stand_in_hand_is_a_valid_rig():
    hand = stand_in_hand(12553)
    assert abs(hand.n_verts - 12553) < 600
    assert ((hand.weights > 0).sum(1) <= 4).all()
    assert ((hand.weights > 0).sum(1) >= 2).mean() > 0.5  # blended, not rigid


def test_int8_moves_vertices_less_than_0_05_mm(small_hand):
    # pose correctives up to ~3.5 mm (DeepHandMesh's are a few mm): int8 per-row weights and
    # uint8 activations err by ~0.8% of the largest corrective
    dec = make_decoder(small_hand, scale=0.2)
    err = precision_error(dec, "int8", n=16)
    assert err["corrective_max_mm"] > 2.5, err  # a corrective that matters
    assert err["max_mm"] < 0.05, err
    fast = FastDecoder.from_decoder(dec, "int8")
    assert fast.w2t.dtype == torch.int8 and fast.precision == "int8"
    g = torch.Generator().manual_seed(9)
    for B in (1, 5, INT8_ONEDNN_BATCH + 3):  # fbgemm's kernel, then oneDNN's
        q = random_quaternions(B, 22, 0.6, g)
        root = torch.randn(B, 3, generator=g) * 10
        with torch.no_grad():
            ref = dec(q, root)
            got = fast(q, root).clone()
            assert 0 < (got - ref).abs().max() < 0.05
            # the functional (export) form uses the dequantised weights: same bound
            assert (fast.decode_functional(q, root) - ref).abs().max() < 0.05
    if "onednn" in torch.backends.quantized.supported_engines:
        assert fast._w2_packed_large is not None
        # the two kernels compute the same product (activations quantised per batch, int32
        # sums): the batch on fbgemm's is the batch on oneDNN's, up to float rounding
        fast._w2_packed_large = None
        with torch.no_grad():
            assert (fast(q, root) - got).abs().max() < 1e-4


@pytest.mark.skipif(not int8_weight_kernel(), reason="no CPU torch._weight_int8pack_mm in this torch")
def test_int8w_moves_vertices_less_than_0_05_mm(small_hand):
    # int8 per-row weights with bfloat16 activations and output: ~0.4% of the corrective
    # from bf16 plus ~0.4% from int8
    dec = make_decoder(small_hand, scale=0.2)
    err = precision_error(dec, "int8w", n=16)
    assert err["corrective_max_mm"] > 2.5, err
    assert err["max_mm"] < 0.05, err
    fast = FastDecoder.from_decoder(dec, "int8w")
    assert fast.w2t.dtype == torch.int8
    g = torch.Generator().manual_seed(3)
    for B in (1, 7):
        q = random_quaternions(B, 22, 0.6, g)
        with torch.no_grad():
            ref = dec(q)
            assert 0 < (fast(q) - ref).abs().max() < 0.05
            # the kernel against the obvious dequantised product
            h = torch.rand(B, fast.w2t.shape[1], generator=g)  # ReLU outputs are >= 0
            w = fast.w2t.float() * fast.w2_scale[:, None]
            want = h @ w.t()
            got = torch._weight_int8pack_mm(h.to(torch.bfloat16), fast.w2t, fast.w2_scale_bf16).float()
            assert (got - want).abs().max() < 0.01 * want.abs().max()

