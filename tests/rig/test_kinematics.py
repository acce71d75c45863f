"""Forward kinematics, LBS, DQS and the quaternion helpers against independent references:
slow loops over joints and vertices, SciPy's rotations, closed forms, float64 gradcheck,
and the volume of twisted and bent cylinders (trimesh)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from dhmlite.errors import InputError
from dhmlite.rig.hand import PARENTS
from dhmlite.rig.kinematics import (
    canonical_quaternion,
    dqs,
    forward_kinematics,
    lbs,
    matrix_to_quaternion,
    pose_mesh,
    quaternion_multiply,
    quaternion_to_matrix,
    skin,
    skinning_transforms,
)


def random_bind(J, parents, rng):
    bind = np.tile(np.eye(4), (J, 1, 1))
    bind[:, :3, :3] = Rotation.random(J, random_state=int(rng.integers(1 << 30))).as_matrix()
    for j in range(J):
        bind[j, :3, 3] = (bind[parents[j], :3, 3] if parents[j] >= 0 else 0) + rng.normal(size=3) * 20
    return bind


def slow_fk(R, bind, parents, root=None):
    """Recursion over joints, one sample at a time, straight from DESIGN.md."""
    B, J = R.shape[:2]
    out = np.zeros((B, J, 4, 4))
    for b in range(B):
        for j in range(J):  # parents before children
            p = parents[j]
            local = bind[j] if p < 0 else np.linalg.inv(bind[p]) @ bind[j]
            Rj = np.eye(4)
            Rj[:3, :3] = R[b, j]
            posed = local @ Rj
            if p < 0:
                if root is not None:
                    posed[:3, 3] = root[b]
                out[b, j] = posed
            else:
                out[b, j] = out[b, p] @ posed
    return out


def slow_lbs(verts, weights, A):
    B, V = A.shape[0], verts.shape[0]
    out = np.zeros((B, V, 3))
    for b in range(B):
        for v in range(V):
            T = np.zeros((4, 4))
            for j in range(weights.shape[1]):
                T += weights[v, j] * A[b, j]
            out[b, v] = (T @ np.append(verts[v], 1.0))[:3]
    return out


def random_weights(V, J, rng, k=3):
    w = np.zeros((V, J))
    for v in range(V):
        js = rng.choice(J, size=k, replace=False)
        w[v, js] = rng.uniform(0.1, 1, size=k)
    return w / w.sum(1, keepdims=True)


# --------------------------------------------------------------------------- FK
def test_forward_kinematics_matches_slow_recursion():
    rng = np.random.default_rng(0)
    bind = random_bind(22, PARENTS, rng)
    R = Rotation.random(3 * 22, random_state=1).as_matrix().reshape(3, 22, 3, 3)
    root = rng.normal(size=(3, 3)) * 50
    for r in (None, root):
        got = forward_kinematics(torch.as_tensor(R), torch.as_tensor(bind), PARENTS,
                                 None if r is None else torch.as_tensor(r)).numpy()  # fmt: skip
        assert np.allclose(got, slow_fk(R, bind, PARENTS, r), atol=1e-9)


def test_identity_rotations_give_the_bind_pose():
    rng = np.random.default_rng(1)
    bind = torch.as_tensor(random_bind(22, PARENTS, rng))
    G = forward_kinematics(torch.eye(3, dtype=torch.float64).repeat(2, 22, 1, 1), bind, PARENTS)
    assert torch.allclose(G, bind.expand(2, -1, -1, -1), atol=1e-9)
    A = skinning_transforms(G, bind)
    assert torch.allclose(A, torch.eye(4, dtype=torch.float64).expand_as(A), atol=1e-9)


def test_fk_follows_dtype():
    rng = np.random.default_rng(2)
    bind = torch.as_tensor(random_bind(22, PARENTS, rng), dtype=torch.float32)
    G = forward_kinematics(torch.eye(3).repeat(1, 22, 1, 1), bind, PARENTS)
    assert G.dtype == torch.float32


def test_gradcheck_fk():
    parents = [-1, 0, 1, 1]
    rng = np.random.default_rng(3)
    bind = torch.as_tensor(random_bind(4, parents, rng))
    q = torch.as_tensor(rng.normal(size=(2, 4, 4)), dtype=torch.float64).requires_grad_(True)
    root = torch.as_tensor(rng.normal(size=(2, 3)), dtype=torch.float64).requires_grad_(True)
    b = bind.clone().requires_grad_(True)
    f = lambda q, root, b: forward_kinematics(quaternion_to_matrix(q), b, parents, root)  # noqa: E731
    assert torch.autograd.gradcheck(f, (q, root, b))


# --------------------------------------------------------------------------- LBS
def test_lbs_matches_slow_loop():
    rng = np.random.default_rng(4)
    bind = random_bind(22, PARENTS, rng)
    R = Rotation.random(2 * 22, random_state=5).as_matrix().reshape(2, 22, 3, 3)
    G = slow_fk(R, bind, PARENTS)
    A = G @ np.linalg.inv(bind)
    verts = rng.normal(size=(40, 3)) * 30
    w = random_weights(40, 22, rng)
    got = lbs(torch.as_tensor(verts), torch.as_tensor(w), torch.as_tensor(A)).numpy()
    assert np.allclose(got, slow_lbs(verts, w, A), atol=1e-9)
    # batched rest vertices and pose_mesh give the same
    hand = {"bind": torch.as_tensor(bind), "parents": torch.as_tensor(PARENTS),
            "verts": torch.as_tensor(verts), "weights": torch.as_tensor(w)}  # fmt: skip
    pm = pose_mesh(hand, torch.as_tensor(R)).numpy()
    assert np.allclose(pm, got, atol=1e-9)
    vb = torch.as_tensor(verts).expand(2, -1, -1)
    assert np.allclose(lbs(vb, torch.as_tensor(w), torch.as_tensor(A)).numpy(), got, atol=1e-9)


def test_gradcheck_lbs_and_dqs():
    rng = np.random.default_rng(6)
    J, V = 3, 5
    verts = torch.as_tensor(rng.normal(size=(V, 3)), dtype=torch.float64).requires_grad_(True)
    w = torch.as_tensor(random_weights(V, J, rng, k=2)).requires_grad_(True)
    q = torch.as_tensor(rng.normal(size=(2, J, 4)), dtype=torch.float64)
    q = canonical_quaternion(q / q.norm(dim=-1, keepdim=True)).requires_grad_(True)
    t = torch.as_tensor(rng.normal(size=(2, J, 3)), dtype=torch.float64).requires_grad_(True)

    def transforms(q, t):
        R = quaternion_to_matrix(q)
        top = torch.cat([R, t[..., None]], -1)
        bottom = torch.tensor([0, 0, 0, 1.0], dtype=torch.float64).expand(*top.shape[:-2], 1, 4)
        return torch.cat([top, bottom], -2)

    for fn in (lbs, dqs):
        assert torch.autograd.gradcheck(lambda v, w, q, t: fn(v, w, transforms(q, t)), (verts, w, q, t))  # noqa: B023


# --------------------------------------------------------------------------- DQS
def test_dqs_is_exact_for_rigid_and_agrees_with_lbs_on_one_joint():
    rng = np.random.default_rng(7)
    verts = torch.as_tensor(rng.normal(size=(30, 3)) * 10)
    A = torch.eye(4, dtype=torch.float64).repeat(1, 3, 1, 1)
    A[0, :, :3, :3] = torch.as_tensor(Rotation.from_rotvec([0.3, -1.0, 2.0]).as_matrix())
    A[0, :, :3, 3] = torch.tensor([4.0, -2.0, 7.0], dtype=torch.float64)
    w = torch.as_tensor(random_weights(30, 3, rng))
    expected = verts @ A[0, 0, :3, :3].T + A[0, 0, :3, 3]
    assert torch.allclose(dqs(verts, w, A)[0], expected, atol=1e-9)
    A2 = skinning_transforms(forward_kinematics(
        torch.as_tensor(Rotation.random(3, random_state=8).as_matrix())[None],
        torch.eye(4, dtype=torch.float64).repeat(3, 1, 1), [-1, 0, 1]), torch.eye(4, dtype=torch.float64))  # fmt: skip
    one = torch.zeros(30, 3, dtype=torch.float64)
    one[:, 2] = 1
    assert torch.allclose(dqs(verts, one, A2), lbs(verts, one, A2), atol=1e-9)


def test_dqs_closed_form_two_joint_blend():
    """A point weighted half/half between I and a rotation by theta about z (through the
    origin) goes, under DQS, to the rotation by theta/2: the quaternion slerp midpoint."""
    theta = 2.0
    A = torch.eye(4, dtype=torch.float64).repeat(1, 2, 1, 1)
    A[0, 1, :3, :3] = torch.as_tensor(Rotation.from_rotvec([0, 0, theta]).as_matrix())
    p = torch.tensor([[10.0, 0.0, 3.0]], dtype=torch.float64)
    w = torch.tensor([[0.5, 0.5]], dtype=torch.float64)
    half = Rotation.from_rotvec([0, 0, theta / 2]).apply(p.numpy())
    assert np.allclose(dqs(p, w, A)[0].numpy(), half, atol=1e-9)
    lin = 0.5 * (p.numpy() + Rotation.from_rotvec([0, 0, theta]).apply(p.numpy()))
    assert np.allclose(lbs(p, w, A)[0].numpy(), lin, atol=1e-9)


def test_dqs_takes_the_short_way_across_hemispheres():
    """Quaternions q and -q are the same rotation: DQS must blend the pivot's hemisphere.

    Turns of +2 and -2 rad about z have canonical (w >= 0) quaternions ``(cos 1, 0, 0,
    +-sin 1)`` whose dot product is ``cos 2 < 0``: the second is flipped to ``(-cos 1, 0, 0,
    sin 1)`` (the turn by ``2 pi - 2``), so weights 0.7 / 0.3 blend to ``(0.4 cos 1, 0, 0,
    sin 1)``, the turn by ``phi = 2 atan2(sin 1, 0.4 cos 1)`` (about 151 degrees; the long
    way would give about 64). Both joints share the translation ``t``, so the dual part
    gives ``R_z(phi) p + t``.
    """
    A = torch.eye(4, dtype=torch.float64).repeat(1, 2, 1, 1)
    A[0, 0, :3, :3] = torch.as_tensor(Rotation.from_rotvec([0, 0, 2.0]).as_matrix())
    A[0, 1, :3, :3] = torch.as_tensor(Rotation.from_rotvec([0, 0, -2.0]).as_matrix())
    t = torch.tensor([5.0, -3.0, 7.0], dtype=torch.float64)
    A[0, :, :3, 3] = t
    q = matrix_to_quaternion(A[0, :, :3, :3])
    assert (q[0] * q[1]).sum() < -0.4  # opposite hemispheres after canonicalisation
    p = torch.tensor([[10.0, 0.0, 0.0], [3.0, -4.0, 5.0]], dtype=torch.float64)
    out = dqs(p, torch.tensor([[0.7, 0.3], [0.7, 0.3]], dtype=torch.float64), A)
    phi = 2 * np.arctan2(np.sin(1.0), 0.4 * np.cos(1.0))
    want = p @ torch.as_tensor(Rotation.from_rotvec([0, 0, phi]).as_matrix()).T + t
    torch.testing.assert_close(out[0], want, rtol=0, atol=1e-12)


def cylinder_rig(length=100.0, radius=10.0, sections=48, rings=60):
    """A closed cylinder along x with two joints (at 0 and at the middle); weights blend
    smoothly over the middle fifth."""
    mesh = trimesh.creation.cylinder(radius=radius, height=length, sections=sections)
    mesh = mesh.subdivide_to_size(length / rings)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    mesh.apply_translation([length / 2, 0, 0])
    x = mesh.vertices[:, 0]
    t = np.clip((x - 0.4 * length) / (0.2 * length), 0, 1)
    t = t * t * (3 - 2 * t)
    weights = np.stack([1 - t, t], 1)
    bind = np.tile(np.eye(4), (2, 1, 1))
    bind[1, 0, 3] = length / 2
    return mesh, weights, bind


def posed_volume(mesh, weights, bind, rotation, method):
    R = torch.eye(3, dtype=torch.float64).repeat(1, 2, 1, 1)
    R[0, 1] = torch.as_tensor(rotation)
    hand = {"bind": torch.as_tensor(bind), "parents": torch.tensor([-1, 0]),
            "verts": torch.as_tensor(mesh.vertices), "weights": torch.as_tensor(weights)}  # fmt: skip
    v = pose_mesh(hand, R, method=method)[0].numpy()
    return trimesh.Trimesh(v, mesh.faces, process=False).volume


@pytest.mark.parametrize(
    "name, rotvec, lbs_max, dqs_tol",
    [("twist 150 deg", [np.deg2rad(150), 0, 0], 0.93, 0.005), ("bend 90 deg", [0, 0, np.pi / 2], 0.985, 0.005)],
)
def test_dqs_keeps_volume_where_lbs_loses_it(name, rotvec, lbs_max, dqs_tol):
    mesh, weights, bind = cylinder_rig()
    assert mesh.is_watertight
    rest = mesh.volume
    R = Rotation.from_rotvec(rotvec).as_matrix()
    r_lbs = posed_volume(mesh, weights, bind, R, "lbs") / rest
    r_dqs = posed_volume(mesh, weights, bind, R, "dqs") / rest
    print(f"{name}: volume ratio LBS {r_lbs:.4f}, DQS {r_dqs:.4f}")
    assert r_lbs < lbs_max, f"{name}: LBS kept {r_lbs:.4f} of the volume"
    assert abs(r_dqs - 1) < dqs_tol, f"{name}: DQS volume ratio {r_dqs:.4f}"


# --------------------------------------------------------------------------- quaternions
def test_quaternions_against_scipy():
    rots = Rotation.random(500, random_state=9)
    near_pi = Rotation.from_rotvec(np.array([[np.pi - 1e-7, 0, 0], [0, np.pi, 0], [0, 0, np.pi],
                                             [1, 1, 1]]) / np.array([[1], [1], [1], [np.sqrt(3) / np.pi]]))  # fmt: skip
    for r in (rots, near_pi):
        R = torch.as_tensor(r.as_matrix())
        ref = torch.as_tensor(r.as_quat()[:, [3, 0, 1, 2]])
        q = matrix_to_quaternion(R)
        assert (q[:, 0] >= 0).all()
        assert torch.allclose(torch.minimum((q - ref).abs().amax(-1), (q + ref).abs().amax(-1)),
                              torch.zeros(len(q), dtype=torch.float64), atol=1e-7)  # fmt: skip
        assert torch.allclose(quaternion_to_matrix(q), R, atol=1e-9)
    # batch shapes are kept, each quaternion in its place
    R = torch.as_tensor(rots.as_matrix()).view(20, 25, 3, 3)
    ref = canonical_quaternion(torch.as_tensor(rots.as_quat()[:, [3, 0, 1, 2]])).view(20, 25, 4)
    torch.testing.assert_close(matrix_to_quaternion(R), ref, rtol=0, atol=1e-7)


def test_quaternion_multiply_composes_rotations():
    a, b = Rotation.random(20, random_state=10), Rotation.random(20, random_state=11)
    qa = torch.as_tensor(a.as_quat()[:, [3, 0, 1, 2]])
    qb = torch.as_tensor(b.as_quat()[:, [3, 0, 1, 2]])
    assert torch.allclose(quaternion_to_matrix(quaternion_multiply(qa, qb)), torch.as_tensor((a * b).as_matrix()), atol=1e-9)


def test_unknown_skinning_method():
    with pytest.raises(InputError, match="skinning"):
        skin(torch.zeros(1, 3), torch.ones(1, 1), torch.eye(4)[None, None], method="cubic")


def test_dq_apply_jacobian_matches_autodiff_and_dq_apply():
    """The closed-form derivatives of the blended dual quaternions' normalise-and-apply
    (what registration by DQS chains through) against torch.func.jacfwd of dq_apply,
    at unnormalised blends (as the weights make them)."""
    from dhmlite.rig.kinematics import dq_apply, dq_apply_jacobian

    g = torch.Generator().manual_seed(3)
    br = torch.randn(50, 4, generator=g, dtype=torch.float64) * 1.3
    bd = torch.randn(50, 4, generator=g, dtype=torch.float64) * 20.0
    x = torch.randn(50, 3, generator=g, dtype=torch.float64) * 30.0
    p, Jb, Jx = dq_apply_jacobian(br, bd, x)
    torch.testing.assert_close(p, dq_apply(br, bd, x))

    def one(b, xi):
        return dq_apply(b[:4], b[4:], xi)

    ref_b, ref_x = torch.func.vmap(torch.func.jacfwd(one, argnums=(0, 1)))(torch.cat([br, bd], -1), x)
    torch.testing.assert_close(Jb, ref_b)
    torch.testing.assert_close(Jx, ref_x)
