"""The training losses against constructed cases, closed forms, dense references (as
DeepHandMesh wrote them) and gradcheck."""

import numpy as np
import pytest
import torch
import trimesh

from dhmlite.errors import InputError
from dhmlite.model.losses import (
    DepthLossSettings,
    PenetrationSpheres,
    beyond_plane,
    binary_opening,
    depth_loss,
    laplacian_loss,
    mesh_to_scan_loss,
    penetration_loss,
    penetration_spheres,
    scan_loss,
    uniform_laplacian,
    wrist_mask,
)  # fmt: skip
from dhmlite.rig.hand import JOINT_NAMES, PARENTS
from dhmlite.surface import closest_on_mesh, vertex_normals


# ------------------------------------------------------------------ opening / wrist mask
def _shapes(n=3, h=64, w=72, seed=0):
    """Masks with blobs, thin strips, border-touching blobs and noise."""
    g = np.random.default_rng(seed)
    m = np.zeros((n, h, w), bool)
    for i in range(n):
        for _ in range(6):
            y, x = g.integers(0, h), g.integers(0, w)
            hh, ww = g.integers(1, 30, size=2)
            m[i, max(0, y - hh):y + hh, max(0, x - ww):x + ww] = True
        m[i] ^= g.random((h, w)) < 0.03
    return torch.tensor(m)


@pytest.mark.parametrize("kernel", [1, 3, 7, 13, 15])
def test_opening_engines_agree_with_kornia(kernel):
    m = _shapes(seed=kernel)
    ref = binary_opening(m, kernel, "kornia")
    assert torch.equal(binary_opening(m, kernel, "doubling"), ref)
    assert torch.equal(binary_opening(m, kernel, "maxpool"), ref)
    assert 0 < ref.sum() < m.sum() or kernel == 1


def test_opening_keeps_wide_blobs_and_drops_thin_parts():
    m = torch.zeros(1, 40, 60, dtype=torch.bool)
    m[0, 5:25, 5:25] = True  # 20 x 20: survives a 13 x 13 opening whole
    m[0, 27:37, 10:50] = True  # 10 rows inside the image: too thin, goes
    m[0, 10:12, 25:55] = True  # a 2-pixel strip attached to the blob: goes
    m[0, 0:7, 47:60] = True  # 7 rows on the border: stays (outside pixels are left out of
    # the window, as kornia's geodesic border does: a forearm leaving the image is kept)
    m[0, 33:40, 52:60] = True  # 7 x 8 in the bottom-right corner: stays likewise
    out = binary_opening(m, 13)
    want = torch.zeros_like(m)
    want[0, 5:25, 5:25] = True
    want[0, 0:7, 47:60] = True
    want[0, 33:40, 52:60] = True
    assert torch.equal(out, want)
    assert torch.equal(out, binary_opening(m, 13, "kornia"))


def test_wrist_mask_removes_the_forearm_only():
    gt = torch.zeros(2, 1, 64, 64, dtype=torch.bool)
    gt[..., 10:40, 20:44] = True  # the hand
    gt[..., 40:64, 24:40] = True  # the forearm, 16 wide, down to the border
    pred = torch.zeros_like(gt)
    pred[..., 11:40, 21:43] = True  # the hand, a pixel short all round
    pred[1, ..., 20:25, 30:33] = False  # a small hole in the prediction
    drop = wrist_mask(gt, pred)
    want = torch.zeros_like(gt)
    want[..., 40:64, 24:40] = True
    assert torch.equal(drop, want)  # the 1-pixel rim and the hole stay in the loss


def test_opening_rejects_bad_arguments():
    m = torch.zeros(4, 4, dtype=torch.bool)
    with pytest.raises(InputError, match="kernel"):
        binary_opening(m, 4)
    with pytest.raises(InputError, match="engine"):
        binary_opening(m, 3, "scipy")
    with pytest.raises(InputError, match="mask"):
        binary_opening(m.float(), 3)


# ------------------------------------------------------------------ L_DM
def test_depth_loss_masks_closed_form():
    gt = torch.zeros(1, 1, 4, 4, dtype=torch.float64)
    pred = torch.zeros_like(gt)
    gt[..., 0, :] = 500.0  # row 0: ground truth only
    pred[..., 1, :] = 500.0  # row 1: prediction only
    gt[..., 2, :] = 400.0
    pred[..., 2, :] = 400.5  # row 2: both, 0.5 mm apart (quadratic part: 0.125)
    off = DepthLossSettings(wrist=False, reduction="masked")
    # union: rows 0 and 1 cost |500| - 0.5 each, row 2 0.125; 12 pixels
    want = (8 * 499.5 + 4 * 0.125) / 12
    assert torch.isclose(depth_loss(pred, gt, off), torch.tensor(want, dtype=torch.float64))
    both = DepthLossSettings(mask="intersection", wrist=False, reduction="masked")
    assert torch.isclose(depth_loss(pred, gt, both), torch.tensor(0.125, dtype=torch.float64))
    pixels = DepthLossSettings(wrist=False)  # DeepHandMesh's: over all 16 pixels
    assert torch.isclose(depth_loss(pred, gt, pixels), torch.tensor(want * 12 / 16, dtype=torch.float64))
    per = depth_loss(pred.expand(3, -1, -1, -1), gt.expand(3, -1, -1, -1),
                     DepthLossSettings(wrist=False, reduction="none"))  # fmt: skip
    assert per.shape == (3,) and torch.allclose(per, torch.tensor(want * 12 / 16, dtype=torch.float64))


def test_depth_loss_agree_mask_closed_form():
    """``mask="agree"``: only the pixels both maps cover and that lie within ``agree_mm``
    of each other count (no silhouette, no misplaced surface)."""
    gt = torch.zeros(1, 1, 4, 4, dtype=torch.float64)
    pred = torch.zeros_like(gt)
    gt[..., 0, :] = 500.0  # row 0: ground truth only
    pred[..., 1, :] = 500.0  # row 1: prediction only
    gt[..., 2, :] = 400.0
    pred[..., 2, :] = 400.5  # row 2: both, 0.5 mm apart (smooth-L1 0.125)
    gt[..., 3, :] = 400.0
    pred[..., 3, :2] = 401.5  # row 3: both, 1.5 mm apart (smooth-L1 1.0) ...
    pred[..., 3, 2:] = 430.0  # ... and 30 mm apart (another surface: left out)
    pred.requires_grad_(True)
    agree = DepthLossSettings(mask="agree", wrist=False, reduction="masked")
    loss = depth_loss(pred, gt, agree)
    torch.testing.assert_close(loss, torch.tensor((4 * 0.125 + 2 * 1.0) / 6, dtype=torch.float64))
    loss.backward()
    assert (pred.grad[..., :2, :] == 0).all() and (pred.grad[..., 3, 2:] == 0).all()
    assert (pred.grad[..., 2, :] > 0).all() and (pred.grad[..., 3, :2] > 0).all()
    tight = DepthLossSettings(mask="agree", agree_mm=1.0, wrist=False, reduction="masked")
    torch.testing.assert_close(depth_loss(pred, gt, tight), torch.tensor(0.125, dtype=torch.float64))
    with pytest.raises(InputError, match="agree_mm"):
        DepthLossSettings(mask="agree", agree_mm=0.0)


def test_depth_loss_ignores_the_masked_forearm_and_gets_gradients():
    gt = torch.zeros(1, 2, 48, 48)
    gt[..., 5:30, 10:38] = 450.0
    gt[..., 30:48, 16:32] = 470.0  # forearm: the prediction has none
    pred = torch.zeros_like(gt)
    pred[..., 5:30, 10:38] = 451.0
    pred.requires_grad_(True)
    loss = depth_loss(pred, gt, DepthLossSettings(reduction="masked"))
    assert torch.isclose(loss, torch.tensor(0.5))  # smooth-L1 of 1 mm, the forearm masked out
    loss.backward()
    assert (pred.grad[..., 30:, :] == 0).all() and (pred.grad[..., 5:30, 10:38] > 0).all()
    unmasked = depth_loss(pred, gt, DepthLossSettings(wrist=False, reduction="masked"))
    assert unmasked > 100


# ------------------------------------------------------------------ wrist cut (beyond_plane, exclude)
def _random_cameras(B, N, seed):
    g = np.random.default_rng(seed)
    K = np.zeros((B, N, 3, 3))
    K[..., 0, 0], K[..., 1, 1] = g.uniform(200, 400, (B, N)), g.uniform(200, 400, (B, N))
    K[..., 0, 1] = g.uniform(-5, 5, (B, N))  # a skew, so that no term of K^-1 is left out
    K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = g.uniform(2, 6, (B, N)), g.uniform(1, 4, (B, N)), 1.0
    R = np.linalg.qr(g.normal(size=(B, N, 3, 3)))[0]
    t = g.normal(0, 50, (B, N, 3))
    return K, R, t


def test_beyond_plane_matches_a_slow_per_pixel_loop():
    B, N, H, W = 2, 3, 5, 7
    g = np.random.default_rng(3)
    K, R, t = _random_cameras(B, N, 4)
    depth = g.uniform(300, 700, (B, N, H, W)) * (g.random((B, N, H, W)) > 0.2)
    point = g.normal(0, 100, (B, 3))
    normal = g.normal(size=(B, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    want = np.zeros((B, N, H, W), bool)
    sides = []
    for b in range(B):
        for n in range(N):
            for v in range(H):
                for u in range(W):
                    d = depth[b, n, v, u]
                    if d == 0:
                        continue
                    x_cam = d * np.linalg.solve(K[b, n], [u, v, 1.0])
                    x = R[b, n].T @ (x_cam - t[b, n])
                    side = (x - point[b]) @ normal[b]
                    sides.append(side)
                    want[b, n, v, u] = side > 0
    assert 0.05 < want.mean() < 0.95 and min(abs(s) for s in sides) > 1e-6  # both sides, none on the plane
    T = torch.as_tensor
    got = beyond_plane(T(depth), T(K), T(R), T(t), T(point), T(normal))
    assert got.dtype == torch.bool
    np.testing.assert_array_equal(got.numpy(), want)
    got32 = beyond_plane(*(T(x).float() for x in (depth, K, R, t, point, normal)))
    assert (got32.numpy() != want).sum() <= 1  # float32 inputs: at most a pixel on the edge


def test_beyond_plane_closed_form_fronto_parallel():
    # camera at the origin looking down +z, fx = fy = 100, centre (2, 2): pixel u sees
    # x = d (u - 2) / 100; a wall at d = 500 mm, the plane x = 7 (normal +x): beyond from u = 4 on
    K = torch.tensor([[100.0, 0, 2], [0, 100.0, 2], [0, 0, 1]]).expand(1, 1, 3, 3)
    R, t = torch.eye(3).expand(1, 1, 3, 3), torch.zeros(1, 1, 3)
    depth = torch.full((1, 1, 5, 6), 500.0)
    depth[..., 0, 5] = 0  # background is never beyond
    got = beyond_plane(depth, K, R, t, torch.tensor([[7.0, 0, 0]]), torch.tensor([[1.0, 0, 0]]))
    want = torch.zeros(1, 1, 5, 6, dtype=torch.bool)
    want[..., 4:] = True  # x = 10, 15 mm
    want[..., 0, 5] = False
    assert torch.equal(got, want)
    flipped = beyond_plane(depth, K, R, t, torch.tensor([[7.0, 0, 0]]), torch.tensor([[-1.0, 0, 0]]))
    assert torch.equal(flipped, ~want & (depth != 0))


def test_depth_loss_exclude_drops_pixels_of_both_and_their_gradients():
    gt = torch.zeros(1, 1, 40, 40, dtype=torch.float64)
    gt[..., 5:25, 10:30] = 450.0
    gt[..., 25:40, 14:26] = 470.0  # forearm, beyond the "plane" at row 25
    pred = torch.zeros_like(gt)
    pred[..., 5:25, 10:30] = 451.0
    pred[..., 25:40, 14:26] = 470.0  # the prediction stretched down the forearm, matching it
    exclude = torch.zeros_like(gt, dtype=torch.bool)
    exclude[..., 25:, :] = True
    pred.requires_grad_(True)
    s = DepthLossSettings(reduction="masked")
    loss = depth_loss(pred, gt, s, exclude)
    assert torch.isclose(loss, torch.tensor(0.5, dtype=torch.float64))  # only the hand's 1 mm counts
    loss.backward()
    assert (pred.grad[..., 25:, :] == 0).all() and (pred.grad[..., 5:25, 10:30] > 0).all()
    # without the cut the stretched prediction is rewarded: its forearm pixels lower the mean
    assert depth_loss(pred, gt, s) < loss
    # a prediction without the forearm costs the same as the stretched one with the cut
    short = pred.detach().clone()
    short[..., 25:, :] = 0
    assert torch.isclose(depth_loss(short, gt, s, exclude), loss)
    with pytest.raises(InputError, match="exclude"):
        depth_loss(pred, gt, s, exclude.float())


def test_wrist_cut_distance_and_objective_plane():
    from types import SimpleNamespace

    from dhmlite.model.data import wrist_cut_distance

    bind = np.tile(np.eye(4), (2, 1, 1))
    bind[0, :3, :3] = [[0, 0, 1], [1, 0, 0], [0, 1, 0]]  # the wrist's x-axis is world +y
    bind[0, :3, 3] = [1, 2, 3]
    verts = np.array([[1, 2 + 9.5, 3], [1, 2 - 50, 3], [4, 2 + 3, 0]])
    hand = SimpleNamespace(bind=bind, verts=verts)
    assert wrist_cut_distance(hand, "template") == pytest.approx(9.5)
    assert wrist_cut_distance(hand, "template", 2.0) == pytest.approx(11.5)
    assert wrist_cut_distance(hand, "joint", -1.0) == pytest.approx(-1.0)
    with pytest.raises(InputError, match="wrist_cut"):
        wrist_cut_distance(hand, "elbow")


def test_depth_loss_checks_shapes():
    with pytest.raises(InputError, match="gt_depth"):
        depth_loss(torch.zeros(1, 2, 8, 8), torch.zeros(1, 2, 8, 9))
    with pytest.raises(InputError, match="mask"):
        DepthLossSettings(mask="either")  # the old word: one vocabulary, the config's


# ------------------------------------------------------------------ L_L
def _dense_dhm_laplacian(faces, nv):
    """DeepHandMesh's LaplacianLoss matrix, dense, as it builds it."""
    lap = np.zeros((nv, nv))
    for a, b in ((0, 1), (1, 0), (1, 2), (2, 1), (2, 0), (0, 2)):
        lap[faces[:, a], faces[:, b]] = -1
    r, c = np.diag_indices(nv)
    lap[r, c] = -lap.sum(1)
    return lap / (np.diag(lap)[:, None] + 1e-8)


def test_sparse_laplacian_equals_deepandmesh_dense():
    m = trimesh.creation.icosphere(subdivisions=2)
    L = uniform_laplacian(m.faces, len(m.vertices), torch.float64)
    assert L.is_sparse
    assert np.allclose(L.to_dense().numpy(), _dense_dhm_laplacian(m.faces, len(m.vertices)), atol=1e-7)
    x = torch.randn(3, len(m.vertices), 3, dtype=torch.float64)
    dense = torch.tensor(_dense_dhm_laplacian(m.faces, len(m.vertices)))
    want = (dense @ x).pow(2).sum(-1)
    assert torch.allclose(laplacian_loss(x, L), want.mean())
    assert torch.allclose(laplacian_loss(x, L, "none"), want.mean(1))
    assert torch.allclose(laplacian_loss(x, torch.tensor(m.faces)), want.mean())  # built from faces


def test_laplacian_from_faces_follows_their_content_not_their_address():
    """Topologies of one size, each made where the last was freed (the allocator hands
    the address back, and the version counter is the same): each gets its own Laplacian."""
    m = trimesh.creation.icosphere(subdivisions=1)
    nv = len(m.vertices)
    perm = np.random.default_rng(0).permutation(nv)
    x = torch.randn(1, nv, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    for faces in [torch.tensor(m.faces), torch.tensor(perm[m.faces])] * 2:
        f = torch.empty_like(faces).copy_(faces)
        want = (torch.tensor(_dense_dhm_laplacian(faces.numpy(), nv)) @ x[0]).pow(2).sum(-1).mean()
        torch.testing.assert_close(laplacian_loss(x, f), want, rtol=1e-6, atol=0)
        del f


def test_laplacian_loss_gradcheck_and_zero_on_a_plane_interior():
    m = trimesh.creation.icosphere(subdivisions=1)
    L = uniform_laplacian(m.faces, len(m.vertices), torch.float64)
    x = torch.randn(2, len(m.vertices), 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: laplacian_loss(v, L), (x,))
    # a regular grid: interior vertices of a linear field have L x = 0
    n = 6
    yy, xx = np.mgrid[0:n, 0:n]
    verts = np.stack([xx.ravel(), yy.ravel(), 0.3 * xx.ravel() + 0.1 * yy.ravel()], 1).astype(float)
    q = (yy[:-1, :-1] * n + xx[:-1, :-1]).ravel()
    faces = np.concatenate([np.stack([q, q + 1, q + n + 1], 1), np.stack([q, q + n + 1, q + n], 1)])
    per = laplacian_loss(torch.tensor(verts)[None], uniform_laplacian(faces, len(verts), torch.float64), "none")
    lx = uniform_laplacian(faces, len(verts), torch.float64).to_dense() @ torch.tensor(verts)
    interior = ((xx > 0) & (xx < n - 1) & (yy > 0) & (yy < n - 1)).ravel()
    assert torch.allclose(lx[interior], torch.zeros(1, dtype=torch.float64), atol=1e-12)
    torch.testing.assert_close(per, lx.pow(2).sum(-1).mean()[None], rtol=1e-12, atol=0)  # mean |L x|^2


# ------------------------------------------------------------------ L_P
def _hand_skeleton(palm: bool = True):
    """22 joints of a flat hand (mm) and a mesh of points around its bones (without
    ``palm``, none around the bones from the wrist: the palm's spheres grow to the
    fingers' skin and overlap the thumb's and the fingers' at rest)."""
    J = np.zeros((22, 3))
    J[0] = [0, 0, 0]
    bases = {"thumb": (1, [25, 15, 0], [1, 1, 0]), "index": (6, [25, 80, 0], [0.1, 1, 0]),
             "middle": (10, [5, 85, 0], [0, 1, 0]), "ring": (14, [-15, 80, 0], [-0.1, 1, 0]),
             "pinky": (18, [-32, 70, 0], [-0.2, 1, 0])}  # fmt: skip
    for name, (first, p, d) in bases.items():
        n = 5 if name == "thumb" else 4
        d = np.array(d) / np.linalg.norm(d)
        for k in range(n):
            J[first + k] = np.array(p) + d * 22 * k
    # a "mesh": rings of points of radius 8 mm around every bone
    pts = []
    for j, p in enumerate(PARENTS):
        if p < 0 or (p == 0 and not palm):
            continue
        for s in np.linspace(0, 1, 6):
            c = J[p] + s * (J[j] - J[p])
            for a in np.linspace(0, 2 * np.pi, 8, endpoint=False):
                pts.append(c + 8 * np.array([np.cos(a), 0, np.sin(a)]))
    verts = np.array(pts)
    # skinning: each point to the nearest joint (segmentation)
    W = np.zeros((len(verts), 22))
    W[np.arange(len(verts)), np.linalg.norm(verts[:, None] - J[None], axis=-1).argmin(1)] = 1
    return J, verts, W


def test_penetration_spheres_structure():
    J, verts, W = _hand_skeleton()
    sp = penetration_spheres(J, verts, PARENTS, W, JOINT_NAMES)
    assert len(sp.start) == 21 * 10 and sp.bone_points.shape == (21, 10)
    assert np.allclose(sp.radius.numpy(), np.min(np.linalg.norm(
        (J[sp.start] + (J[sp.end] - J[sp.start]) * sp.step.numpy()[:, None])[:, None] - verts[None], axis=-1), 1),
        atol=1e-5)  # fmt: skip
    bones = [(p, j) for j, p in enumerate(PARENTS) if p >= 0]
    for a, b in sp.rigid_pairs.tolist():
        (s1, e1), (s2, e2) = bones[a], bones[b]
        assert len({s1, e1} & {s2, e2}) == 0
    n_apart = sum(1 for i in range(21) for k in range(i + 1, 21) if not {*bones[i]} & {*bones[k]})
    assert len(sp.rigid_pairs) == n_apart
    tips = [JOINT_NAMES[bones[b][1]] for b in sp.tip_bones.tolist()]
    assert tips == ["b_r_index_null", "b_r_middle_null", "b_r_ring_null", "b_r_pinky_null"]


def _two_bone_spheres(radius, skin_valid=None):
    """A skeleton of 4 joints: bones 0->1 and 2->3, two spheres each; bone 1 is a 'tip'."""
    return PenetrationSpheres(
        start=torch.tensor([0, 0, 2, 2]), end=torch.tensor([1, 1, 3, 3]),
        step=torch.tensor([0.0, 0.5]).repeat(2), radius=torch.tensor(radius, dtype=torch.float64),
        bone_points=torch.tensor([[0, 1], [2, 3]]), rigid_pairs=torch.tensor([[0, 1]]),
        tip_bones=torch.tensor([1]), skin=torch.tensor([[0, 1]]),
        skin_valid=torch.tensor([[True, True]]) if skin_valid is None else skin_valid,
    )  # fmt: skip


def test_penetration_loss_closed_form():
    sp = _two_bone_spheres([5.0, 5.0, 5.0, 5.0])
    # bone a along x at y = 0, bone b along x at y = d: sphere centres 0, 10 (a) and 0, 10 (b)
    d = 6.0
    joints = torch.tensor([[[0, 0, 0], [20, 0, 0], [0, d, 0], [20, d, 0]]], dtype=torch.float64)
    # rigid: pairs (same x): overlap 10 - 6 = 4; (dx = 10): 10 - sqrt(136) < 0 -> 0
    rigid = (2 * 4.0 + 2 * max(0.0, 10 - np.sqrt(100 + d * d))) / 4
    # non-rigid: skin vertices far away -> no collision
    far = torch.tensor([[[100.0, 100, 100], [120, 100, 100]]], dtype=torch.float64)
    got = penetration_loss(joints, far, sp, rigid_weight=1, non_rigid_weight=5)
    assert torch.isclose(got, torch.tensor(rigid, dtype=torch.float64))
    # a skin vertex 2 mm from the tip bone's second sphere (x = 10): inside its 5 mm radius.
    # spheres of the tip bone: (0, d), (10, d); d_i to the nearest skin vertex
    skin = torch.tensor([[[10.0, d + 2, 0], [300, 0, 0]]], dtype=torch.float64)
    dist = np.array([np.hypot(10, 2), 2.0])
    nr = abs(np.mean((dist - 5.0)[1:]))  # from the first sphere inside on
    got = penetration_loss(joints, skin, sp, rigid_weight=0, non_rigid_weight=1)
    assert torch.isclose(got, torch.tensor(nr, dtype=torch.float64))


def test_penetration_loss_is_batched_and_differentiable():
    J, verts, W = _hand_skeleton()
    sp = penetration_spheres(J, verts, PARENTS, W, JOINT_NAMES).to(dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    joints = torch.tensor(J)[None] + 6 * torch.randn(4, 22, 3, generator=g, dtype=torch.float64)
    vv = torch.tensor(verts)[None] + 6 * torch.randn(4, len(verts), 3, generator=g, dtype=torch.float64)
    # curl the index tip into the palm for sample 0
    joints[0, 9] = torch.tensor([20.0, 30.0, 0.0])
    per = penetration_loss(joints, vv, sp, reduction="none")
    one = torch.stack([penetration_loss(joints[i:i + 1], vv[i:i + 1], sp) for i in range(4)])
    assert per.shape == (4,) and torch.allclose(per, one) and (per > 0).all()
    # gradcheck on the small closed-form skeleton, colliding in both parts
    small = _two_bone_spheres([5.0, 4.0, 5.0, 3.0])
    j = torch.tensor([[[0, 0, 0], [20, 0, 0], [1, 6, 0.5], [21, 7, 0]]], dtype=torch.float64,
                     requires_grad=True)  # fmt: skip
    v = torch.tensor([[[10.0, 8.5, 0.3], [300, 0, 0]]], dtype=torch.float64, requires_grad=True)
    assert penetration_loss(j, v, small, rigid_weight=0) > 0
    assert torch.autograd.gradcheck(lambda a, b: penetration_loss(a, b, small), (j, v))


def test_trainers_total_is_the_papers_with_the_papers_weights():
    from dhmlite.model.config import load_config, preset
    from dhmlite.model.train import total_loss

    cfg = load_config(preset("paper"))
    weights = {"depth": cfg.w_depth, "penetration": cfg.w_penetration, "laplacian": cfg.w_laplacian}
    terms = {"penetration": torch.tensor([1.0, 0.5]), "depth": torch.tensor([2.0, 0.0]),
             "laplacian": torch.tensor([3.0, 0.25])}  # fmt: skip
    assert torch.equal(total_loss(terms, weights), torch.tensor([1 + 2 + 5 * 3, 0.5 + 0 + 5 * 0.25]))
    with pytest.raises(InputError, match="objective"):
        total_loss({"depth": torch.tensor([1.0])}, {"laplacian": 5.0})


def test_opening_default_engine_identical_at_the_training_size():
    """The default engine on maps of the training's size (bench/losses.py times 480)."""
    m = _shapes(n=4, h=256, w=256, seed=3)
    assert torch.equal(binary_opening(m, 13), binary_opening(m, 13, "kornia"))


def _parallel_bones(gap):
    """Two 8 mm bones along x, ``gap`` mm apart in y (joints 0->1 at y = 0, 2->3 at y =
    gap), and four mesh vertices 5 mm outside them: two spheres a bone (x = 0 and 8), each
    of radius 5."""
    joints = np.array([[0, 0, 0], [16, 0, 0], [0, gap, 0], [16, gap, 0]], dtype=np.float64)
    verts = np.array([[0, -5, 0], [8, -5, 0], [0, gap + 5, 0], [8, gap + 5, 0]], dtype=np.float64)
    W = np.array([[1.0, 0, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 1, 0]])
    return joints, verts, W


def test_penetration_rigid_part_is_measured_from_the_rest_pose():
    rest, verts, W = _parallel_bones(8.0)
    sp = penetration_spheres(rest, verts, [-1, 0, -1, 2], W, ["a0", "a1", "b0", "b1"], step_size=0.5)
    sp = sp.to(dtype=torch.float64)
    np.testing.assert_allclose(sp.radius.numpy(), 5.0)
    # at rest the facing spheres overlap by 10 - 8 = 2 mm; the diagonal ones (8 apart in x)
    # do not: 10 - sqrt(64 + 64) < 0. That is the rest shape, not a collision.
    j = torch.tensor(rest)[None]
    assert penetration_loss(j, torch.tensor(verts)[None], sp, non_rigid_weight=0).item() == 0.0
    # push bone b to 2 mm from bone a: facing pairs overlap 10 - 2 = 8 (2 of them at rest),
    # diagonal pairs 10 - sqrt(64 + 4) (none at rest); the mean over the 2 x 2 sphere pairs
    pushed, pverts, _ = _parallel_bones(2.0)
    want = (2 * (8.0 - 2.0) + 2 * (10 - np.sqrt(68.0))) / 4
    got = penetration_loss(torch.tensor(pushed)[None], torch.tensor(pverts)[None], sp, non_rigid_weight=0)
    assert got.item() == pytest.approx(want, rel=1e-12)


def test_penetration_loss_is_zero_at_the_rest_pose_of_an_overlapping_hand():
    J, verts, W = _hand_skeleton(palm=False)
    sp = penetration_spheres(J, verts, PARENTS, W, JOINT_NAMES)
    j, v = torch.tensor(J, dtype=torch.float32)[None], torch.tensor(verts, dtype=torch.float32)[None]
    # this hand's spheres overlap at rest (the thumb's base against the index's, ...)
    c = j[0, sp.start] + (j[0, sp.end] - j[0, sp.start]) * sp.step[:, None]
    ia, ib = sp.bone_points[sp.rigid_pairs[:, 0]], sp.bone_points[sp.rigid_pairs[:, 1]]
    gap = (c[ia][:, :, None] - c[ib][:, None, :]).norm(dim=-1) - sp.radius[ia][:, :, None] - sp.radius[ib][:, None, :]
    assert (gap < -1).any()
    assert penetration_loss(j, v, sp).item() == pytest.approx(0.0, abs=1e-6)
    # the index tip bent onto the middle finger's still costs: each bone pair that shares
    # no joint, sphere pair by sphere pair, overlapping more than at rest (a slow reference)
    bent = J.copy()
    bent[9] = J[12]
    bones = [(p, c) for c, p in enumerate(PARENTS) if p >= 0]
    r = sp.radius.double().numpy().reshape(len(bones), -1)
    t = sp.step.double().numpy()[: r.shape[1], None]

    def overlap(pose, a, b):
        ca = pose[bones[a][0]] + t * (pose[bones[a][1]] - pose[bones[a][0]])
        cb = pose[bones[b][0]] + t * (pose[bones[b][1]] - pose[bones[b][0]])
        return r[a][:, None] + r[b][None, :] - np.linalg.norm(ca[:, None] - cb[None], axis=-1)

    apart = [(a, b) for a in range(len(bones)) for b in range(a + 1, len(bones))
             if not {*bones[a]} & {*bones[b]}]  # fmt: skip
    want = np.mean([np.maximum(0, overlap(bent, a, b) - np.maximum(0, overlap(J, a, b))).mean()
                    for a, b in apart])  # fmt: skip
    got = penetration_loss(torch.tensor(bent)[None], torch.tensor(verts)[None], sp.to(dtype=torch.float64),
                           non_rigid_weight=0)  # fmt: skip
    assert want > 0.01 and got.item() == pytest.approx(want, rel=1e-9)


def test_objective_wrist_plane_is_the_posed_wrists_x_axis():
    """The objective's plane: through the posed wrist joint moved ``wrist_cut_offset`` along
    the posed wrist's x-axis (toward the forearm), computed here from the quaternion by hand."""
    from dhmlite.model.config import TrainConfig
    from dhmlite.model.data import Batch, DepthObjective, wrist_cut_distance
    from dhmlite.rig.kinematics import quaternion_to_matrix
    from tests.model.test_decoder import random_quats, toy_hand

    hand = toy_hand()
    faces = torch.as_tensor(hand.faces)
    q = random_quats(3)
    root = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [-5.0, 4.0, 10.0]], dtype=torch.float64)
    batch = Batch(torch.arange(3), q, root)
    for where, offset in (("joint", 5.0), ("template", -2.0)):
        cfg = TrainConfig(wrist_cut=where, wrist_cut_offset=offset)
        obj = DepthObjective(hand, faces, cfg, terms=("depth",))
        point, normal = obj.wrist_plane(batch)
        axis = np.einsum("ij,bjk->bik", hand.bind[0, :3, :3], quaternion_to_matrix(q[:, 0]).numpy())[:, :, 0]
        dist = wrist_cut_distance(hand, where, offset)
        np.testing.assert_allclose(normal.numpy(), axis, atol=1e-12)
        np.testing.assert_allclose(point.numpy(), root.numpy() + dist * axis, atol=1e-9)
    assert DepthObjective(hand, faces, TrainConfig(wrist_cut="none"), terms=("depth",)).wrist_cut is None  # the paper: off


def test_objective_total_is_the_weighted_sum_of_its_terms():
    """``total=True`` (the validation criterion at registered poses): ``loss`` first among
    the names, each item's sum of its terms times the config's weights."""
    from dhmlite.model.config import TrainConfig
    from dhmlite.model.data import Batch, DepthObjective
    from tests.model.test_decoder import random_quats, toy_hand

    hand = toy_hand()
    faces = torch.as_tensor(hand.faces)
    cfg = TrainConfig(w_penetration=2.0, w_laplacian=7.0)
    terms = ("penetration", "laplacian")
    obj = DepthObjective(hand, faces, cfg, terms=terms, total=True)
    assert obj.names == ("loss", *terms)
    q = random_quats(2)
    verts = torch.as_tensor(hand.verts)[None].repeat(2, 1, 1) + 0.3 * torch.randn(2, hand.n_verts, 3, dtype=torch.float64)
    out = obj(verts, Batch(torch.arange(2), q, torch.zeros(2, 3, dtype=torch.float64)))
    torch.testing.assert_close(out["loss"], 2.0 * out["penetration"] + 7.0 * out["laplacian"])
    assert out["loss"].shape == (2,) and float(out["laplacian"].min()) > 0
    assert DepthObjective(hand, faces, cfg, terms=terms).names == terms  # training: no total


def _grid(n: int = 6, size: float = 10.0):
    """A flat square mesh in z = 0, ``n x n`` vertices over ``size`` mm."""
    x, y = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n), indexing="ij")
    verts = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return verts, faces


def test_closest_on_mesh_barycentrics_rebuild_the_closest_point():
    """Open3D's closest points, as barycentrics: their combination is the closest point,
    at the distance given; on a plane it is the point's foot."""
    verts, faces = _grid()
    pts = np.random.default_rng(0).uniform([1, 1, -3], [9, 9, 3], (50, 3))
    face, bary, dist = closest_on_mesh(pts, verts, faces)
    p = (bary[:, :, None] * verts[faces[face]]).sum(1)
    np.testing.assert_allclose(p[:, :2], pts[:, :2], atol=1e-4)
    np.testing.assert_allclose(p[:, 2], 0.0, atol=1e-5)
    np.testing.assert_allclose(dist, np.abs(pts[:, 2]), atol=1e-4)
    assert (bary >= -1e-6).all() and np.allclose(bary.sum(1), 1.0)


def test_scan_loss_closed_form_limits_and_gradient():
    """Points at heights h over a plane: the loss is mean(h^2) over the points within
    max_mm and in keep; its gradient matches finite differences (float64)."""
    verts, faces = _grid()
    rng = np.random.default_rng(1)
    h = np.r_[rng.uniform(-2, 2, 30), 8.0, -9.0]  # the last two beyond max_mm
    pts = np.c_[rng.uniform(1, 9, (32, 2)), h]
    V = torch.tensor(verts[None], dtype=torch.float64, requires_grad=True)
    F = torch.as_tensor(faces)
    X = torch.as_tensor(pts[None])
    loss = scan_loss(V, F, X, max_mm=5.0)
    assert abs(float(loss.detach()) - float(np.mean(h[:30] ** 2))) < 1e-5
    keep = torch.ones(1, 32, dtype=torch.bool)
    keep[0, :10] = False
    assert abs(float(scan_loss(V, F, X, keep, max_mm=5.0).detach()) - float(np.mean(h[10:30] ** 2))) < 1e-5
    none = scan_loss(V, F, X, torch.zeros_like(keep), reduction="none")
    assert none.shape == (1,) and float(none.detach()) == 0.0
    # the gradient against central differences of the same objective
    V2 = torch.tensor(verts[None] + rng.normal(0, 0.05, (1, len(verts), 3)), dtype=torch.float64, requires_grad=True)
    loss = scan_loss(V2, F, X, max_mm=5.0)
    (grad,) = torch.autograd.grad(loss, V2)
    eps = 1e-6
    for v in (8, 14, 15, 21, 27):  # along the plane's normal (the term holds the normals)
        up, down = V2.detach().clone(), V2.detach().clone()
        up[0, v, 2] += eps
        down[0, v, 2] -= eps
        fd = (float(scan_loss(up, F, X)) - float(scan_loss(down, F, X))) / (2 * eps)
        assert abs(fd - float(grad[0, v, 2])) < 1e-4 * max(1.0, abs(fd)), (v, fd, float(grad[0, v, 2]))
    assert grad[0, :, 2].abs().max() > 1e-3


def test_mesh_to_scan_loss_closed_form_limits_and_gradient():
    """A flat mesh at height d over scan points of the plane z = 0 (normals +z): the loss
    is d^2; vertices beyond max_mm of every point, outside keep, or facing away from
    their point's normal are left out; the gradient is 2 d / V along z."""
    verts, faces = _grid()
    F = torch.as_tensor(faces)
    g = np.linspace(-1, 11, 25)
    sx, sy = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([sx.ravel(), sy.ravel(), np.zeros(sx.size)], 1)
    X = torch.as_tensor(pts[None])
    N = torch.zeros_like(X)
    N[..., 2] = 1.0
    d = 0.7
    V = torch.tensor((verts + [0, 0, d])[None], dtype=torch.float64, requires_grad=True)
    loss = mesh_to_scan_loss(V, F, X, N)
    assert abs(float(loss.detach()) - d * d) < 1e-12
    (grad,) = torch.autograd.grad(loss, V)
    np.testing.assert_allclose(grad[0, :, 2].numpy(), 2 * d / len(verts), rtol=1e-9)
    np.testing.assert_allclose(grad[0, :, :2].numpy(), 0.0, atol=1e-12)  # the point's normal only
    # beyond max_mm: nothing used
    far = mesh_to_scan_loss(V.detach() + torch.tensor([0, 0, 6.0]), F, X, N, max_mm=5.0, reduction="none")
    assert far.shape == (1,) and float(far) == 0.0
    # facing away: the grid's normals are +z (counter-clockwise faces) or -z; flipped scan normals
    vn = torch.as_tensor(vertex_normals(V.detach()[0].numpy(), faces))
    assert torch.allclose(vn.abs(), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand_as(vn))
    flipped = -N * torch.sign(vn[0, 2])
    assert float(mesh_to_scan_loss(V.detach(), F, X, flipped)) == 0.0
    keep = torch.zeros(1, len(verts), dtype=torch.bool)
    keep[0, :3] = True
    W = V.detach().clone()
    W[0, :3, 2] = torch.tensor([0.2, -0.4, 1.1], dtype=torch.float64)
    ref = np.mean(np.array([0.2, -0.4, 1.1]) ** 2)
    assert abs(float(mesh_to_scan_loss(W, F, X, N, keep)) - ref) < 1e-12


def test_mesh_to_scan_loss_matches_a_slow_loop():
    """A bumpy sphere against noisy points of another sphere, with their normals: the term
    equals a per-vertex loop (brute-force nearest point, the normal test by trimesh's
    vertex normals), and its gradient matches central differences."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    rng = np.random.default_rng(4)
    verts = sphere.vertices * (1 + rng.normal(0, 0.01, (len(sphere.vertices), 1)))
    faces = np.asarray(sphere.faces)
    target = trimesh.creation.icosphere(subdivisions=4, radius=10.5)
    pts = target.vertices + rng.normal(0, 0.1, target.vertices.shape)
    nrm = np.asarray(target.vertex_normals)
    pts, nrm = pts[pts[:, 0] < 6], nrm[pts[:, 0] < 6]  # a scan that covers part of it
    V = torch.tensor(verts[None], requires_grad=True)
    F, X, N = torch.as_tensor(faces), torch.as_tensor(pts[None]), torch.as_tensor(nrm[None])
    got = mesh_to_scan_loss(V, F, X, N, max_mm=2.0, min_cos=0.5)
    value = float(got.detach())
    mesh_normals = trimesh.Trimesh(verts, faces, process=False).vertex_normals
    r2 = []
    for v, m in zip(verts, mesh_normals, strict=True):
        j = int(np.argmin(((pts - v) ** 2).sum(1)))
        if np.linalg.norm(pts[j] - v) <= 2.0 and m @ nrm[j] >= 0.5:
            r2.append(((v - pts[j]) @ nrm[j]) ** 2)
    assert 100 < len(r2) < len(verts)  # some left out
    assert abs(value - np.mean(r2)) < 1e-6 * np.mean(r2)
    (grad,) = torch.autograd.grad(got, V)
    eps = 1e-6
    for v in rng.choice(np.flatnonzero(verts[:, 0] < 4), 5, replace=False):
        for k in range(3):
            up, down = V.detach().clone(), V.detach().clone()
            up[0, v, k] += eps
            down[0, v, k] -= eps
            fd = (float(mesh_to_scan_loss(up, F, X, N, max_mm=2.0)) - float(mesh_to_scan_loss(down, F, X, N, max_mm=2.0))) / (2 * eps)
            assert abs(fd - float(grad[0, v, k])) < 1e-5, (v, k, fd, float(grad[0, v, k]))
