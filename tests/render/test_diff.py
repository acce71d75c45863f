"""The differentiable renderer against Open3D, a float64 NumPy intersector and finite
differences; inverse rendering of a sphere with and without the silhouette term."""

import numpy as np
import pytest
import torch
import trimesh

from dhmlite.errors import InputError
from dhmlite.model.losses import DepthLossSettings, depth_loss, laplacian_loss, uniform_laplacian
from dhmlite.render import (
    DiffRenderSettings,
    camera_rays,
    frame_cameras,
    raycast_depth,
    render,
    render_depth,
    sphere_directions,
)  # fmt: skip
from dhmlite.render.diff import GRAZING_DEGREES, _edges, edge_table, vertex_reach
from tests.render.reference import numpy_raycast

NO_AA = DiffRenderSettings(antialias=False)


def _torch_cams(cams, dtype=torch.float32):
    return tuple(x[None] for x in cams.to_torch(dtype))


def _boundary(depth: np.ndarray, jump: float = 3.0) -> np.ndarray:
    """Pixels beside a silhouette: a 4-neighbour of the other kind (hit / background) or
    one whose depth differs by more than ``jump`` mm (an occluding contour)."""
    m = depth > 0
    b = np.zeros_like(m)
    for ax in (1, 2):
        a = [slice(None)] * 3
        c = [slice(None)] * 3
        a[ax], c[ax] = slice(1, None), slice(None, -1)
        a, c = tuple(a), tuple(c)
        step = (m[a] != m[c]) | (np.abs(depth[a] - depth[c]) > jump)
        b[a] |= step
        b[c] |= step
    return b


def _assert_matches_open3d(d, face, gt, verts, faces, cams):
    """Hit pixels within 1e-3 mm (cameras ~500 mm away) except where the ray grazes the
    surface (> 85 degrees from its normal): there float32 rays alone move Embree's hit by
    up to ~1e-2 mm (Open3D is then as far from a float64 intersector as this is, see
    test_raycast.py and test_float64_forward_is_exact_against_numpy); silhouettes equal
    but for a few grazing rays."""
    both = (d > 0) & (gt > 0)
    n = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    rays = camera_rays(cams)[..., 3:]
    rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    cos = np.abs(np.sum(n[np.maximum(face, 0)] * rays, -1))
    err = np.abs(d - gt)
    assert err[both & (cos > np.cos(np.radians(85)))].max() < 1e-3
    assert err[both].max() < 0.05
    assert ((d > 0) != (gt > 0)).sum() <= 3


def test_forward_equals_open3d_on_hit_pixels(blob_mesh):
    verts, faces = blob_mesh
    cams = frame_cameras(verts, sphere_directions(6, seed=2), 96, 80, up=np.array([0, 1.0, 0]))
    gt, gt_face = raycast_depth(verts, faces, cams, return_faces=True)
    K, R, t = _torch_cams(cams)
    v = torch.tensor(verts, dtype=torch.float32)[None]
    out = render(v, torch.tensor(faces), K, R, t, 96, 80, NO_AA)
    d = out.depth[0].numpy()
    assert ((d > 0) & (gt > 0)).sum() > 8000
    _assert_matches_open3d(d, out.face[0].numpy(), gt, verts, faces, cams)
    assert np.array_equal(out.mask[0].numpy(), d > 0)
    # antialiasing changes only silhouette pixels, and adds coverage only beside them
    aa = render(v, torch.tensor(faces), K, R, t, 96, 80).depth[0].numpy()
    changed = np.abs(aa - d) > 1e-6
    assert changed.sum() > 200
    assert not (changed & ~_boundary(gt)).any()
    assert not (((aa > 0) != (gt > 0)) & ~_boundary(gt)).any()


def test_float64_forward_is_exact_against_numpy(blob_mesh):
    verts, faces = blob_mesh
    cams = frame_cameras(verts, sphere_directions(2, seed=7), 40, 40, up=np.array([0, 1.0, 0]))
    ref, _ = numpy_raycast(verts, faces, cams)
    K, R, t = _torch_cams(cams, torch.float64)
    d = render_depth(torch.tensor(verts)[None], torch.tensor(faces), K, R, t, 40, 40, antialias=False)
    both = (d[0].numpy() > 0) & (ref > 0)
    assert d.dtype == torch.float64
    assert np.abs(d[0].numpy() - ref)[both].max() < 1e-8


def test_batch_items_use_their_own_cameras(blob_mesh):
    verts, faces = blob_mesh
    a = frame_cameras(verts, sphere_directions(3, seed=1), 32, 32, up=np.array([0, 1.0, 0]))
    moved = verts * 0.9 + [30.0, 0, 0]
    b = frame_cameras(moved, sphere_directions(3, seed=9), 32, 32, up=np.array([0, 0, 1.0]))
    K = torch.stack([torch.as_tensor(a.K), torch.as_tensor(b.K)]).float()
    R = torch.stack([torch.as_tensor(a.R), torch.as_tensor(b.R)]).float()
    t = torch.stack([torch.as_tensor(a.t), torch.as_tensor(b.t)]).float()
    v = torch.tensor(np.stack([verts, moved]), dtype=torch.float32)
    out = render(v, torch.tensor(faces), K, R, t, 32, 32, NO_AA)
    for i, (vv, cams) in enumerate([(verts, a), (moved, b)]):
        gt = raycast_depth(vv, faces, cams)
        _assert_matches_open3d(out.depth[i].numpy(), out.face[i].numpy(), gt, vv, faces, cams)


def test_crop_gives_the_same_image_as_casting_every_pixel(blob_mesh):
    verts, faces = blob_mesh
    cams = frame_cameras(verts, sphere_directions(4, seed=5), 60, 60, up=np.array([0, 1.0, 0]))
    K, R, t = _torch_cams(cams)
    v = torch.tensor(verts, dtype=torch.float32)[None]
    a = render(v, torch.tensor(faces), K, R, t, 60, 60, DiffRenderSettings(tile=8))
    b = render(v, torch.tensor(faces), K, R, t, 60, 60, DiffRenderSettings(tile=0))
    assert torch.equal(a.mask, b.mask)  # the crop loses no pixel
    assert torch.allclose(a.depth, b.depth, atol=1e-3)  # ray directions round differently


def test_crop_keeps_the_pixels_of_long_edges_among_short_ones():
    # a fine sphere (short edges) beside a coarse one (long edges) and a long sliver: the
    # crop grows each vertex class by its own bound, and must still lose no pixel
    fine = trimesh.creation.icosphere(subdivisions=4, radius=20.0)
    coarse = trimesh.creation.icosphere(subdivisions=0, radius=25.0)
    coarse.apply_translation([55.0, 0, 0])
    sliver = trimesh.Trimesh([[-40.0, 50, 0], [80, 60, 0], [-40, 80, 20]], [[0, 1, 2]], process=False)
    m = trimesh.util.concatenate([fine, coarse, sliver])
    verts, faces = np.asarray(m.vertices), np.asarray(m.faces)
    cams = frame_cameras(verts, sphere_directions(6, seed=2), 144, 160, up=np.array([0, 1.0, 0]))
    K, R, t = _torch_cams(cams, torch.float64)
    v = torch.tensor(verts, dtype=torch.float64)[None]
    f = torch.tensor(faces)
    full = render(v, f, K, R, t, 144, 160, DiffRenderSettings(tile=0, antialias=False))
    for tile in (4, 8):
        crop = render(v, f, K, R, t, 144, 160, DiffRenderSettings(tile=tile, antialias=False))
        assert torch.equal(crop.mask, full.mask), tile
        assert torch.allclose(crop.depth, full.depth, atol=1e-6)  # float64: exact planes


def _slow_edges(faces) -> set:
    """The undirected edges, face by face."""
    return {frozenset((int(f[i]), int(f[(i + 1) % 3]))) for f in faces for i in range(3)}


def _slow_reach(verts, faces) -> np.ndarray:
    want = np.zeros(len(verts))
    for a, b in _slow_edges(faces):  # the slow obvious way
        d = np.linalg.norm(verts[a] - verts[b])
        want[a], want[b] = max(want[a], d), max(want[b], d)
    return want


def test_vertex_reach_is_the_longest_incident_edge():
    m = trimesh.creation.icosphere(subdivisions=1)
    m.vertices[0] *= 3.0  # one vertex pulled out: its edges are the longest
    v = torch.tensor(m.vertices)[None]
    got = vertex_reach(v, torch.tensor(m.faces))[0].numpy()
    np.testing.assert_allclose(got, _slow_reach(m.vertices, m.faces), rtol=1e-12)


def test_edge_cache_follows_the_faces_content_not_their_address():
    """Topologies of one size, each made where the last was freed (the allocator hands
    the address back, and the version counter is the same): each gets its own edges."""
    m = trimesh.creation.icosphere(subdivisions=1)
    v = torch.tensor(m.vertices)[None]
    perm = np.random.default_rng(0).permutation(len(m.vertices))
    for faces in [torch.tensor(m.faces), torch.tensor(perm[m.faces])] * 2:
        f = torch.empty_like(faces).copy_(faces)
        assert {frozenset(e) for e in _edges(f)[0].tolist()} == _slow_edges(faces.numpy())
        np.testing.assert_allclose(vertex_reach(v, f)[0].numpy(), _slow_reach(m.vertices, faces.numpy()), rtol=1e-12)
        del f


def test_edge_table_pairs_each_edge_with_its_two_faces():
    m = trimesh.creation.icosphere(subdivisions=1)
    edges, ef, opp = edge_table(m.faces)
    assert len(edges) == len(m.edges_unique) and (ef >= 0).all()
    for e, (f0, f1), (o0, o1) in zip(edges, ef, opp, strict=True):
        assert set(e) <= set(m.faces[f0]) and set(e) <= set(m.faces[f1])
        assert set(m.faces[f0]) == {*e, o0} and set(m.faces[f1]) == {*e, o1}


# ------------------------------------------------------------------ gradients
def _sphere_scene(h=40, w=44, subdivisions=1):
    """An icosphere of radius 40 mm seen by one camera (subdivision 1: 126 coordinates, few
    enough to difference every one)."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    unit = torch.tensor(m.vertices, dtype=torch.float64)
    faces = torch.tensor(m.faces)
    centre = torch.tensor([3.0, -2.0, 1.0], dtype=torch.float64)
    cams = frame_cameras((unit * 40 + centre).numpy(), np.array([[0.3, 0.2, 1.0]]), h, w,
                         up=np.array([0, 1.0, 0]))  # fmt: skip
    return unit, faces, centre, _torch_cams(cams, torch.float64), (h, w)


def _fd_check(fn, x, h, n_check=6, n_random=6, seed=0):
    """Autograd vs central differences of every entry of ``x``, compared on the
    ``n_check`` entries with the largest autograd gradient, the ``n_check`` with the
    largest finite difference (a gradient autograd misses is large there) and
    ``n_random`` more drawn at random. Returns ``(autograd, finite differences)`` there."""
    x = x.detach().clone().requires_grad_(True)
    fn(x).backward()
    g = x.grad.reshape(-1)
    flat = x.detach().reshape(-1)
    fd = torch.empty_like(g)
    for i in range(len(flat)):
        xp, xm = flat.clone(), flat.clone()
        xp[i] += h
        xm[i] -= h
        fd[i] = (fn(xp.view_as(x)) - fn(xm.view_as(x))).item() / (2 * h)
    rand = torch.randperm(len(g), generator=torch.Generator().manual_seed(seed))[:n_random]
    idx = torch.cat([torch.argsort(g.abs(), descending=True)[:n_check],
                     torch.argsort(fd.abs(), descending=True)[:n_check], rand]).unique()  # fmt: skip
    return g[idx], fd[idx]


def test_gradients_of_interior_pixels_match_finite_differences():
    unit, faces, centre, (K, R, t), (H, W) = _sphere_scene()
    base = unit * 40 + centre
    ref = render(base[None], faces, K, R, t, H, W)
    m = ref.mask[0, 0].numpy()
    interior = m.copy()
    for ax in (0, 1):
        for s in (1, -1):
            interior &= np.roll(m, s, axis=ax)
    wts = torch.tensor(np.random.default_rng(0).random((H, W)) * interior)

    def fn(v):
        return (render(v[None], faces, K, R, t, H, W).depth[0, 0] * wts).sum()

    g, fd = _fd_check(fn, base, 1e-4)
    assert fd.abs().max() > 1.0  # the compared entries include large ones
    assert torch.allclose(g, fd, rtol=1e-4, atol=1e-6), (g, fd)


def test_gradients_of_silhouette_pixels_match_finite_differences(monkeypatch):
    # the rim's occluder pixels are grazing: the exact gradient needs the bound off
    monkeypatch.setattr("dhmlite.render.diff.GRAZING_DEGREES", 90.0)
    unit, faces, centre, (K, R, t), (H, W) = _sphere_scene()
    base = unit * 40 + centre
    hard = render(base[None], faces, K, R, t, H, W, NO_AA).depth[0, 0]
    soft = render(base[None], faces, K, R, t, H, W).depth[0, 0]
    edge = (soft - hard).abs() > 1e-9
    assert edge.sum() > 40
    wts = torch.tensor(np.random.default_rng(1).random((H, W))) * edge

    def fn(v):
        return (render(v[None], faces, K, R, t, H, W).depth[0, 0] * wts).sum()

    g, fd = _fd_check(fn, base, 1e-5, n_check=8)
    assert torch.allclose(g, fd, rtol=1e-3, atol=1e-4), (g, fd)

    # and the silhouette moves with a lateral shift: d/dx of the edge pixels' depth
    def shift(p):
        return fn(base + p)

    g2, fd2 = _fd_check(shift, torch.zeros(3, dtype=torch.float64), 1e-5, n_check=3)
    assert g2.abs().max() > 1.0 and torch.allclose(g2, fd2, rtol=1e-3, atol=1e-3), (g2, fd2)


def _tilted_quad(alpha, H=40, W=40, f=400.0):
    """A 200 x 400 mm quad through the origin whose unit normal ``n`` makes ``alpha``
    degrees with the optical axis of a camera 500 mm away (``R = I``)."""
    a = np.radians(alpha)
    n = np.array([0.0, np.sin(a), -np.cos(a)])  # towards the camera
    e1, e2 = np.array([1.0, 0, 0]), np.cross(n, [1.0, 0, 0])
    corners = np.array([100 * i * e1 + 200 * j * e2 for i, j in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]])
    cams = tuple(torch.tensor(x)[None] for x in (K, np.eye(3), [0.0, 0, 500]))
    return torch.tensor(corners), torch.tensor([[0, 1, 2], [0, 2, 3]]), n, cams, (H, W)


@pytest.mark.parametrize("alpha", [30.0, 88.0])
def test_depth_gradient_is_bounded_at_grazing_angles(alpha):
    """Moving the quad by ``s`` along its normal moves pixel ``p``'s depth by ``s / (n . d_p)``
    (``d_p`` its ray, unit camera z), which grows as 1 / cos of the angle between ``n`` and
    ``d_p``; the backward uses ``cos(GRAZING_DEGREES) |d_p|`` where ``|n . d_p|`` is smaller.
    Head-on, the gradient is the exact one (and finite differences'); grazing, it is the
    bounded one, far below the exact one."""
    verts, faces, n, (K, R, t), (H, W) = _tilted_quad(alpha)
    mask = render(verts[None], faces, K, R, t, H, W, NO_AA).mask[0, 0].numpy()
    inner = mask & np.roll(mask, 1, 0) & np.roll(mask, -1, 0) & np.roll(mask, 1, 1) & np.roll(mask, -1, 1)
    assert inner.sum() > 100
    wts = torch.tensor(inner, dtype=torch.float64)

    def fn(s):
        return (render((verts + s * torch.tensor(n))[None], faces, K, R, t, H, W, NO_AA).depth[0, 0] * wts).sum()

    g, fd = _fd_check(fn, torch.zeros(1, dtype=torch.float64), 1e-5, n_check=1, n_random=0)
    v, u = np.nonzero(inner)
    d = np.stack([u, v, np.ones_like(u)], 1) @ np.linalg.inv(K[0].numpy()).T  # (P, 3) rays
    n_d, length = d @ n, np.linalg.norm(d, axis=1)
    floor = np.cos(np.radians(GRAZING_DEGREES)) * length
    exact = (1 / n_d).sum()
    bounded = np.where(np.abs(n_d) < floor, -1 / floor, 1 / n_d).sum()
    np.testing.assert_allclose(fd.item(), exact, rtol=1e-5)  # finite differences: the exact one
    np.testing.assert_allclose(g.item(), bounded, rtol=1e-9)
    if alpha < GRAZING_DEGREES:
        assert bounded == exact
    else:
        assert abs(exact) > 2 * abs(bounded)


# ------------------------------------------------------------------ inverse rendering
def _inverse_sphere(antialias, mask, iters, size, free_iters=0):
    """A sphere moved by (8, -6, 5) mm and scaled by 1.2 is fitted to 4 depth maps of the
    target (radius 40 mm) by its translation and scale, then (``free_iters``) by free
    vertices with the Laplacian term. Returns (centre error, radius error, surface error) mm."""
    m = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    unit = torch.tensor(m.vertices, dtype=torch.float64)
    faces = torch.tensor(m.faces)
    r0, c0 = 40.0, torch.tensor([5.0, -3.0, 2.0], dtype=torch.float64)
    target = unit * r0 + c0
    dirs = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1.0]]) / np.sqrt(3)
    cams = frame_cameras(target.numpy(), dirs, size, size, up=np.array([0, 0, 1.0]))
    gt = torch.tensor(raycast_depth(target.numpy(), m.faces, cams))[None].double()
    K, R, t = _torch_cams(cams, torch.float64)
    st = DepthLossSettings(mask=mask, wrist=False, reduction="masked")
    shift = torch.tensor([8.0, -6.0, 5.0], dtype=torch.float64, requires_grad=True)
    logs = torch.tensor([np.log(1.2)], dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([shift, logs], lr=0.5)
    sch = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iters)
    for _ in range(iters):
        v = (unit * r0 * torch.exp(logs) + c0 + shift)[None]
        loss = depth_loss(render_depth(v, faces, K, R, t, size, size, antialias=antialias), gt, st)
        opt.zero_grad()
        loss.backward()
        logs.grad *= 0.01  # a step of lr in log-scale is 0.01 lr of the radius: like mm
        opt.step()
        sch.step()
    verts = (unit * r0 * torch.exp(logs) + c0 + shift).detach()
    if free_iters:
        lap = uniform_laplacian(faces, len(unit), torch.float64)
        off = torch.zeros_like(verts, requires_grad=True)
        opt = torch.optim.Adam([off], lr=0.1)
        for _ in range(free_iters):
            v = (verts + off)[None]
            d = render_depth(v, faces, K, R, t, size, size, antialias=antialias)
            loss = depth_loss(d, gt, st) + 5.0 * laplacian_loss(off[None], lap)
            opt.zero_grad()
            loss.backward()
            opt.step()
        verts = (verts + off).detach()
    rad = (verts - c0).norm(dim=1)
    return (verts.mean(0) - c0).norm().item(), abs(rad.mean().item() - r0), (rad - r0).abs().mean().item()


def test_inverse_rendering_needs_the_silhouette_term_fast():
    r0 = 40.0
    # 60 steps: at 40 the fit had not yet settled on every CPU (0.52 mm off centre on a
    # Cascade Lake, under 0.4 mm on a Sapphire Rapids; 0.06 mm at 60 on the former)
    with_sil = _inverse_sphere(True, "union", iters=60, size=48)
    without = _inverse_sphere(False, "union", iters=60, size=48)
    assert with_sil[0] < 0.01 * r0 and with_sil[1] < 0.01 * r0, with_sil
    assert without[0] > 10 * with_sil[0] and without[1] > 10 * with_sil[1], (with_sil, without)


@pytest.mark.slow
def test_inverse_rendering_of_a_sphere_full():
    r0 = 40.0
    with_sil = _inverse_sphere(True, "union", iters=80, size=64, free_iters=60)
    without = _inverse_sphere(False, "union", iters=80, size=64, free_iters=60)
    print(f"silhouette on: centre {with_sil[0]:.3f} mm, radius {with_sil[1]:.3f} mm, surface "
          f"{with_sil[2]:.3f} mm; off: {without[0]:.3f}, {without[1]:.3f}, {without[2]:.3f} mm")  # fmt: skip
    assert max(with_sil) < 0.01 * r0, with_sil
    assert min(without) > 5 * max(with_sil), (with_sil, without)


def test_render_checks_its_inputs(blob_mesh):
    verts, faces = blob_mesh
    cams = frame_cameras(verts, sphere_directions(2), 16)
    K, R, t = _torch_cams(cams)
    v = torch.tensor(verts, dtype=torch.float32)[None]
    f = torch.tensor(faces)
    with pytest.raises(InputError, match="verts"):
        render(v[0], f, K, R, t, 16, 16)
    with pytest.raises(InputError, match="R"):
        render(v, f, K, R[:, :1], t, 16, 16)
    with pytest.raises(InputError, match="faces"):
        render(v, f + len(verts), K, R, t, 16, 16)
    with pytest.raises(InputError, match="faces"):
        render(v, f.float(), K, R, t, 16, 16)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(blob_mesh):
    verts, faces = blob_mesh
    cams = frame_cameras(verts, sphere_directions(2), 32)
    K, R, t = _torch_cams(cams)
    v = torch.tensor(verts, dtype=torch.float32)[None]
    cpu = render_depth(v, torch.tensor(faces), K, R, t, 32, 32)
    gpu = render_depth(v.cuda(), torch.tensor(faces).cuda(), K.cuda(), R.cuda(), t.cuda(), 32, 32)
    assert gpu.device.type == "cuda" and torch.allclose(cpu, gpu.cpu(), atol=1e-3)
