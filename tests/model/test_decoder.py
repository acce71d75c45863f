"""The decoder against independent references: forward kinematics and skinning written as
slow, obvious loops in NumPy (recursion over the tree, a loop over vertices), and closed
forms (a pure translation of the root, rigid weights where LBS equals DQS)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from dhmlite.errors import InputError
from dhmlite.model.decoder import Decoder, DecoderSpec, lbs_baseline
from dhmlite.rig.hand import JOINT_NAMES, PARENTS, HandModel


def toy_hand(rings: int = 3, sides: int = 5, seed: int = 0, rigid: bool = False) -> HandModel:
    """A small 22-joint hand: five digits fanned in the xy plane, a tube of vertices along
    each bone, weights blended with the parent's near each joint (rigid: one joint each)."""
    rng = np.random.default_rng(seed)
    J = len(JOINT_NAMES)
    pos = np.zeros((J, 3))
    for d, start in enumerate((1, 6, 10, 14, 18)):
        chain = range(start, 6 if d == 0 else start + 4)
        ang = np.deg2rad(-50 + 25 * d)
        direction = np.array([np.sin(ang), np.cos(ang), 0.0])
        p = np.array([(d - 2) * 12.0, 20.0 if d else 5.0, 0.0])
        for k, j in enumerate(chain):
            pos[j] = p
            p = p + direction * (30.0 - 4 * k) + rng.normal(0, 1.0, 3)
    bind = np.tile(np.eye(4), (J, 1, 1))
    child = {j: c for c, j in reversed(list(enumerate(PARENTS))) if j >= 0}
    child[0] = 10
    for j in range(J):
        if j in child:
            x = -(pos[child[j]] - pos[j])
            x /= np.linalg.norm(x)
            y = np.cross(x, [1.0, 0.3, 0.2])
            y /= np.linalg.norm(y)
            bind[j, :3, :3] = np.stack([x, y, np.cross(x, y)], 1)
        else:
            bind[j, :3, :3] = bind[PARENTS[j], :3, :3]
        bind[j, :3, 3] = pos[j]
    verts, faces, weights = [], [], []
    for j in range(1, J):
        if j not in child:
            continue
        a, b = pos[j], pos[child[j]]
        ax = (b - a) / np.linalg.norm(b - a)
        u = np.cross(ax, [0.0, 0.0, 1.0])
        u /= np.linalg.norm(u)
        w = np.cross(ax, u)
        base = len(verts)
        for r in range(rings):
            t = (r + 0.5) / rings
            for s in range(sides):
                th = 2 * np.pi * s / sides
                verts.append(a + t * (b - a) + 4.0 * (np.cos(th) * u + np.sin(th) * w))
                row = np.zeros(J)
                par = PARENTS[j]
                blend = 0.0 if rigid else max(0.0, 0.5 - t)
                row[j] += 1 - blend
                row[par] += blend
                weights.append(row)
        for r in range(rings - 1):
            for s in range(sides):
                i0, i1 = base + r * sides + s, base + r * sides + (s + 1) % sides
                faces += [(i0, i1, i0 + sides), (i1, i1 + sides, i0 + sides)]
    return HandModel(np.array(verts), np.array(faces), list(JOINT_NAMES), np.array(PARENTS),
                     bind, np.array(weights)).validate()


# ------------------------------------------------------------- slow references
def quat_to_matrix_np(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def slow_lbs(hand: HandModel, quats, root=None, rest=None):
    """One sample: recursion over the tree, then a loop over vertices."""
    J = hand.n_joints
    glob = {}

    def g(j):
        if j in glob:
            return glob[j]
        R = np.eye(4)
        R[:3, :3] = quat_to_matrix_np(quats[j])
        p = hand.parents[j]
        local = hand.bind[j] if p < 0 else np.linalg.inv(hand.bind[p]) @ hand.bind[j]
        out = (local @ R) if p < 0 else g(p) @ local @ R
        if p < 0 and root is not None:
            out = out.copy()
            out[:3, 3] = root
        glob[j] = out
        return out

    A = [g(j) @ np.linalg.inv(hand.bind[j]) for j in range(J)]
    rest = hand.verts if rest is None else rest
    out = np.zeros_like(rest)
    for v in range(len(rest)):
        T = sum(hand.weights[v, j] * A[j] for j in range(J))
        out[v] = (T @ np.append(rest[v], 1.0))[:3]
    return out


def random_quats(B, J=22, scale=0.4, seed=0):
    g = torch.Generator().manual_seed(seed)
    axis = torch.randn(B, J, 3, generator=g, dtype=torch.float64)
    q = torch.cat([torch.ones(B, J, 1, dtype=torch.float64), scale * axis], -1)
    return q / q.norm(dim=-1, keepdim=True)


@pytest.fixture(scope="module")
def hand():
    return toy_hand()


def test_no_correctives_is_lbs_of_the_template(hand):
    dec = Decoder(hand, correctives="none", dtype=torch.float64)
    q = random_quats(3)
    root = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [-5.0, 4.0, 10.0]], dtype=torch.float64)
    got = dec(q, root)
    for b in range(3):
        want = slow_lbs(hand, q[b].numpy(), root[b].numpy())
        np.testing.assert_allclose(got[b].detach().numpy(), want, atol=1e-9)


def test_correctives_start_near_zero_and_are_added_before_skinning(hand):
    dec = Decoder(hand, dtype=torch.float64)
    q = random_quats(2, seed=1)
    base = lbs_baseline(dec)(q)
    assert (dec(q) - base).abs().max() < 0.05  # mm; the template is ~100 mm across
    # put a known offset into each corrective's last bias: the result must be LBS of the offset rest
    d_id = torch.randn(hand.n_verts, 3, dtype=torch.float64)
    d_pose = torch.randn(hand.n_verts, 3, dtype=torch.float64)
    with torch.no_grad():
        for mlp, d in ((dec.identity_mlp, d_id), (dec.pose_mlp, d_pose)):
            mlp[2].weight.zero_()
            mlp[2].bias.copy_(d.flatten())
    got = dec(q)
    for b in range(2):
        want = slow_lbs(hand, q[b].numpy(), rest=hand.verts + d_id.numpy() + d_pose.numpy())
        np.testing.assert_allclose(got[b].detach().numpy(), want, atol=1e-9)


def test_pose_corrective_sees_the_pose_identity_only_does_not(hand):
    both = Decoder(hand, init_scale=0.1, dtype=torch.float64)
    ident = Decoder(hand, correctives="identity", init_scale=0.1, dtype=torch.float64)
    q = random_quats(2, seed=2)
    r_both, r_id = both.rest(q), ident.rest(q)
    assert (r_both[0] - r_both[1]).abs().max() > 1e-3
    # no batch: pose-independent, the template plus the identity MLP's output
    want = torch.as_tensor(hand.verts) + ident.identity_mlp(ident.alpha).view(hand.n_verts, 3)
    torch.testing.assert_close(r_id, want.detach(), rtol=0, atol=1e-12)
    assert (r_id - torch.as_tensor(hand.verts)).abs().max() > 1e-3  # the corrective is not trivially 0
    assert ident.pose_mlp is None and Decoder(hand, correctives="none").identity_mlp is None


def test_the_pose_vector_is_canonical(hand):
    dec = Decoder(hand, init_scale=0.1, dtype=torch.float64)
    q = random_quats(2, seed=3)
    flipped = q.clone()
    flipped[:, ::2] *= -1  # same rotations, opposite sign
    np.testing.assert_allclose(dec(q).detach(), dec(3.0 * flipped).detach(), atol=1e-9)


def _np_mlp(seq, x):
    a = seq[0].weight.detach().numpy() @ x + seq[0].bias.detach().numpy()
    return seq[2].weight.detach().numpy() @ np.maximum(a, 0) + seq[2].bias.detach().numpy()


@pytest.mark.parametrize("scale", [1.0, 10.0])
def test_relative_pose_input_against_its_definition(hand, scale):
    """The definition in NumPy: features = scale (q - identity), the wrist's 4 entries zeroed;
    D_pose = MLP(features) - MLP(0)."""
    dec = Decoder(hand, pose_input="relative", pose_scale=scale, init_scale=0.1, dtype=torch.float64)
    q = random_quats(3, seed=11)
    q[1] *= -2.0  # any norm and sign: the same rotations
    got = dec.pose_corrective(q).detach().numpy()
    rest = np.tile([1.0, 0.0, 0.0, 0.0], 22)
    for b in range(3):
        qn = q[b].numpy() / np.linalg.norm(q[b].numpy(), axis=1, keepdims=True)
        qn = np.where(qn[:, :1] < 0, -qn, qn).reshape(-1)
        x = scale * (qn - rest)
        x[:4] = 0.0
        want = _np_mlp(dec.pose_mlp, x) - _np_mlp(dec.pose_mlp, np.zeros(88))
        np.testing.assert_allclose(got[b].reshape(-1), want, atol=1e-9)
    assert np.abs(got).max() > 0.05  # not trivially zero
    # zero at the rest pose, and when only the wrist turns (the hand's orientation)
    q0 = torch.zeros(2, 22, 4, dtype=torch.float64)
    q0[..., 0] = 1
    q0[1, 0] = q[0, 0]
    assert dec.pose_corrective(q0).abs().max() < 1e-12
    # the whole decoder at rest is LBS of template + identity corrective
    want = slow_lbs(hand, q0[1].numpy(), rest=hand.verts + dec.identity_corrective().detach().numpy())
    np.testing.assert_allclose(dec(q0)[1].detach().numpy(), want, atol=1e-9)


def test_pose_scale_multiplies_the_absolute_input(hand):
    dec = Decoder(hand, pose_scale=3.0, init_scale=0.1, dtype=torch.float64)
    q = random_quats(2, seed=12)
    got = dec.pose_corrective(q).detach().numpy()
    for b in range(2):
        qn = q[b].numpy() / np.linalg.norm(q[b].numpy(), axis=1, keepdims=True)
        want = _np_mlp(dec.pose_mlp, 3.0 * qn.reshape(-1))
        np.testing.assert_allclose(got[b].reshape(-1), want, atol=1e-9)


def test_relative_pose_corrective_gradients(hand):
    dec = Decoder(toy_hand(rings=2, sides=3), hidden=4, init_scale=0.1, pose_input="relative",
                  pose_scale=5.0, dtype=torch.float64)
    q = random_quats(1, seed=13).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: dec(x), (q,), eps=1e-6, atol=1e-5)
    dec(q.detach()).sum().backward()
    first, last = dec.pose_mlp[0], dec.pose_mlp[2]
    assert first.weight.grad.abs().sum() > 0 and last.weight.grad.abs().sum() > 0
    assert first.weight.grad[:, :4].abs().max() == 0  # the wrist's rotation is not read
    assert last.bias.grad is None  # it cancels against the value at rest, so it is not used


def test_identity_code_is_a_fixed_seeded_normal_draw(hand):
    a, b, c = Decoder(hand, seed=7), Decoder(hand, seed=7), Decoder(hand, seed=8)
    assert a.alpha.shape == (32,)
    torch.testing.assert_close(a.alpha, b.alpha)
    assert not torch.equal(a.alpha, c.alpha)
    assert "alpha" in a.state_dict() and not a.alpha.requires_grad
    torch.testing.assert_close(a.pose_mlp[0].weight, b.pose_mlp[0].weight)
    assert sum(p.numel() for p in a.identity_mlp.parameters()) == 32 * 256 + 256 + 256 * 3 * hand.n_verts + 3 * hand.n_verts


def test_root_translation_closed_form(hand):
    dec = Decoder(hand, correctives="none", dtype=torch.float64)
    q = torch.zeros(1, 22, 4, dtype=torch.float64)
    q[..., 0] = 1
    r = torch.tensor([[10.0, -20.0, 5.0]], dtype=torch.float64)
    want = torch.as_tensor(hand.verts) + (r - torch.as_tensor(hand.bind[0, :3, 3]))
    torch.testing.assert_close(dec(q, r)[0], want)
    torch.testing.assert_close(dec(q)[0], torch.as_tensor(hand.verts))


def test_dqs_equals_lbs_for_rigid_weights_and_differs_otherwise():
    rigid = toy_hand(rigid=True)
    q = random_quats(2, scale=0.8, seed=4)
    l = Decoder(rigid, correctives="none", skinning="lbs", dtype=torch.float64)(q)
    d = Decoder(rigid, correctives="none", skinning="dqs", dtype=torch.float64)(q)
    torch.testing.assert_close(l, d)
    soft = toy_hand()
    l = Decoder(soft, correctives="none", skinning="lbs", dtype=torch.float64)(q)
    d = Decoder(soft, correctives="none", skinning="dqs", dtype=torch.float64)(q)
    assert (l - d).abs().max() > 1e-2


def test_gradients_wrt_quaternions_and_weights(hand):
    dec = Decoder(toy_hand(rings=2, sides=3), hidden=4, init_scale=0.1, dtype=torch.float64)
    q = random_quats(1, seed=5).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: dec(x), (q,), eps=1e-6, atol=1e-5)
    dec(q).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in dec.parameters())


def test_dtype_follows_the_module_and_inference_cache(hand):
    dec = Decoder(hand, init_scale=0.1)
    q = random_quats(2, seed=6)
    assert dec(q).dtype == torch.float32
    with torch.no_grad():
        a = dec(q)
        dec.identity_mlp[2].bias.add_(1.0)  # the cache must notice the change
        b = dec(q)
    fresh = dec(q)  # with autograd: never cached
    assert (b - a).abs().max() > 0.5
    torch.testing.assert_close(b, fresh.detach())


def test_state_round_trip(hand):
    dec = Decoder(hand, init_scale=0.1, skinning="dqs", seed=3)
    back = Decoder.from_state(dec.describe(), dec.state_dict())
    q = random_quats(2, seed=7)
    torch.testing.assert_close(back(q), dec(q))
    np.testing.assert_allclose(back.bone_lengths.numpy(), hand.bone_lengths(), rtol=1e-6)
    rel = Decoder(hand, init_scale=0.1, pose_input="relative", pose_scale=10.0)
    back = Decoder.from_state(rel.describe(), rel.state_dict())
    assert back.spec == rel.spec
    torch.testing.assert_close(back(q), rel(q))
    # a checkpoint from before the pose_input field decodes as the paper's decoder
    old = dec.describe()
    old["spec"] = {k: v for k, v in old["spec"].items() if k not in ("pose_input", "pose_scale")}
    assert Decoder.from_state(old, dec.state_dict()).spec.pose_input == "absolute"


def test_bad_input_names_the_argument(hand):
    dec = Decoder(hand)
    with pytest.raises(InputError, match="quaternions"):
        dec(torch.zeros(2, 21, 4))
    with pytest.raises(InputError, match="root"):
        dec(random_quats(2).float(), torch.zeros(3, 3))
    with pytest.raises(InputError, match="skinning"):
        DecoderSpec(skinning="quux")
    with pytest.raises(InputError, match="correctives"):
        DecoderSpec(correctives="pose")
    with pytest.raises(InputError, match="pose_input"):
        DecoderSpec(pose_input="quaternion")
    with pytest.raises(InputError, match="pose_scale"):
        DecoderSpec(pose_scale=0.0)


def test_normal_offsets_move_vertices_along_the_template_normals_only(hand):
    """offsets="normal": both correctives are one number a vertex times the template's rest
    normal (area-weighted, from trimesh's face normals and areas), the folded pose
    layers give the same corrective, and the fast runtime decodes it as the decoder."""
    from dhmlite.runtime.fast import FastDecoder

    spec = DecoderSpec(offsets="normal", pose_input="relative", init_scale=0.05)
    dec = Decoder(hand, spec, dtype=torch.float64)
    mesh = trimesh.Trimesh(hand.verts, hand.faces, process=False)
    ref = np.zeros_like(hand.verts)  # area-weighted: a loop over trimesh's faces
    for f, normal, area in zip(hand.faces, mesh.face_normals, mesh.area_faces, strict=True):
        ref[f] += area * normal
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    assert np.allclose(dec.normals.numpy(), ref, atol=1e-6)
    q = random_quats(3, seed=5)
    n = dec.normals
    for off in (dec.identity_corrective(), dec.pose_corrective(q)):
        along = (off * n).sum(-1, keepdim=True)
        assert off.abs().max() > 1e-3
        assert torch.allclose(off, along * n, atol=1e-12)  # nothing across the normal
    rest = np.tile([1.0, 0.0, 0.0, 0.0], 22)
    got = dec.pose_corrective(q).detach().numpy()
    for b in range(3):  # the relative input's definition, one number a vertex, times the normal
        qn = q[b].numpy() / np.linalg.norm(q[b].numpy(), axis=1, keepdims=True)
        x = np.where(qn[:, :1] < 0, -qn, qn).reshape(-1) - rest
        x[:4] = 0.0
        amount = _np_mlp(dec.pose_mlp, x) - _np_mlp(dec.pose_mlp, np.zeros(88))
        np.testing.assert_allclose(got[b], amount[:, None] * ref, atol=1e-6)
    rest_q = torch.zeros(1, 22, 4, dtype=torch.float64)
    rest_q[..., 0] = 1
    assert dec.pose_corrective(rest_q).abs().max() < 1e-12
    fast = FastDecoder.from_decoder(dec)
    root = torch.randn(3, 3, dtype=torch.float64)
    with torch.no_grad():
        assert torch.allclose(fast(q.float(), root.float()).double(), dec(q, root), atol=1e-3)
        assert not torch.allclose(dec(q, root), lbs_baseline(dec)(q, root), atol=1e-3)
    state = Decoder.from_state(dec.describe(), dec.state_dict())
    with torch.no_grad():
        assert torch.allclose(state(q, root), dec(q, root))


def _toy_bones(hand: HandModel, rings: int = 3, sides: int = 5):
    """For each vertex of :func:`toy_hand`: the bone whose tube it is on, and its weight on
    the parent's bone (from how the toy is built, not from its weights)."""
    child = {j for j in PARENTS if j >= 0}
    bones = [j for j in range(1, len(JOINT_NAMES)) if j in child]
    bone = np.repeat(bones, rings * sides)
    t = np.tile(np.repeat((np.arange(rings) + 0.5) / rings, sides), len(bones))
    return bone, np.maximum(0.0, 0.5 - t)


def test_joint_pose_support_against_the_skin_each_joint_bends(hand):
    """pose_support="joints": turning one joint moves the skin of its own bone and, where it
    blends into its parent's, the parent's (the toy's construction), nothing else; the
    values against a NumPy loop over vertices and hidden units; zero at rest and when only
    the wrist turns; the fast runtime and a checkpoint decode it the same."""
    from dhmlite.runtime.fast import FastDecoder

    bone, blend = _toy_bones(hand)
    assert len(bone) == hand.n_verts and np.allclose(hand.weights[np.arange(len(bone)), bone], 1 - blend)
    dec = Decoder(hand, DecoderSpec(pose_input="relative", pose_scale=10.0, pose_support="joints",
                                    init_scale=0.1, hidden=40), dtype=torch.float64)
    rest = torch.zeros(1, 22, 4, dtype=torch.float64)
    rest[..., 0] = 1
    for j in (2, 7, 11, 20):  # thumb1, index2, middle2, pinky3
        q = rest.clone()
        q[0, j] = torch.tensor([np.cos(0.3), 0.0, 0.0, np.sin(0.3)])
        moved = dec.pose_corrective(q)[0].norm(dim=1).detach().numpy()
        parent_of_bone = np.asarray(PARENTS)[bone]
        want = (bone == j) | ((parent_of_bone == j) & (blend > 0.05))
        assert want.sum() >= 15
        assert moved[~want].max() == 0.0, j
        assert (moved[want] > 1e-4).all(), j
    # the values: a loop over vertices and units, units dealt round-robin to the joints read
    bones_read = sorted(set(bone) | {p for b, w in zip(bone, blend, strict=True) if w > 0.05
                                      for p in [PARENTS[b]] if p > 0})
    owner = [bones_read[u % len(bones_read)] for u in range(40)]
    reads = [{b} | ({PARENTS[b]} if w > 0.05 and PARENTS[b] > 0 else set())
             for b, w in zip(bone, blend, strict=True)]
    w1, b1 = dec.pose_mlp[0].weight.detach().numpy(), dec.pose_mlp[0].bias.detach().numpy()
    w2 = dec.pose_mlp[2].weight.detach().numpy().reshape(hand.n_verts, 3, 40)
    q = random_quats(2, seed=21)
    got = dec.pose_corrective(q).detach().numpy()
    for b in range(2):
        qn = q[b].numpy() / np.linalg.norm(q[b].numpy(), axis=1, keepdims=True)
        x = 10.0 * (np.where(qn[:, :1] < 0, -qn, qn) - [1.0, 0.0, 0.0, 0.0])
        h = np.array([max(0.0, w1[u, 4 * j:4 * j + 4] @ x[j] + b1[u]) - max(0.0, b1[u])
                      for u, j in enumerate(owner)])
        for v in range(0, hand.n_verts, 7):
            want = sum(w2[v, :, u] * h[u] for u, j in enumerate(owner) if j in reads[v])
            np.testing.assert_allclose(got[b, v], want, atol=1e-9)
    q0 = rest.repeat(2, 1, 1)
    q0[1, 0] = q[0, 0]
    assert dec.pose_corrective(q0).abs().max() < 1e-12
    root = torch.randn(2, 3, dtype=torch.float64)
    with torch.no_grad():
        fast = FastDecoder.from_decoder(dec)
        assert torch.allclose(fast(q.float(), root.float()).double(), dec(q, root), atol=1e-3)
        back = Decoder.from_state(dec.describe(), dec.state_dict())
        assert back.spec.pose_support == "joints" and torch.allclose(back(q, root), dec(q, root))
    # what is not read is not learned: the masked weights get no gradient
    dec(q).sum().backward()
    g1, g2 = dec.pose_mlp[0].weight.grad, dec.pose_mlp[2].weight.grad
    assert g1[dec.pose_mask_in == 0].abs().max() == 0 and g1.abs().max() > 0
    assert g2[dec.pose_mask_out == 0].abs().max() == 0


def test_joint_pose_support_needs_the_relative_input(hand):
    from dhmlite.model.config import TrainConfig

    with pytest.raises(InputError, match="pose_support"):
        DecoderSpec(pose_support="joints")  # pose_input 'absolute'
    with pytest.raises(InputError, match="pose_support"):
        DecoderSpec(pose_input="relative", pose_support="bones")
    with pytest.raises(InputError, match="pose_input = 'absolute'"):
        TrainConfig(pose_support="joints", pose_input="absolute").validate()
