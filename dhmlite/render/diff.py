"""Differentiable depth maps of a batch of meshes, with silhouette gradients.

:func:`render` (and :func:`render_depth`, its depth alone) draws ``B`` meshes, each from
its own ``N`` cameras, in three steps:

1. **Visibility** (no gradient): which triangle each pixel centre sees, from one Open3D
   ``RaycastingScene`` (Embree) holding all ``B`` meshes, placed apart so that no ray of
   one mesh's cameras can meet another mesh first. Only the pixels of the *crop that
   matters* are cast: the image tiles (``tile x tile`` pixels) that hold a projected
   vertex, grown by a bound on the projected edge length, so that every pixel a triangle
   can cover, and its neighbours, is cast and the rest is known to be background.
2. **Depth** (exact, differentiable): the visible triangle's plane is intersected with the
   pixel's ray in torch, ``z = n . (v0 - o) / n . d`` (``n`` the triangle's normal, ``o``
   the camera centre, ``d = R^T K^-1 (u, v, 1)`` with unit camera z), with a hand-written
   backward (``dz/dn = -X / (n . d)``, ``dz/d(n . v0) = 1 / (n . d)``, ``X`` the hit point).
   Both grow as ``1 / cos`` of the angle between ray and normal; past
   :data:`GRAZING_DEGREES` the backward uses the value at that angle instead (the depth
   itself stays exact), so that a few grazing pixels cannot dominate a step.
3. **Antialiasing** (differentiable in the silhouette edges' end points), as nvdiffrast's
   ``antialias`` does it: for every pair of horizontally or vertically neighbouring
   pixels that see different triangles, the occluder (the nearer; background is
   infinitely far) is tested for a silhouette edge (its neighbour across the edge faces
   the other way, or it has none) that crosses the segment between the two pixel
   centres. If the edge crosses at fraction ``s`` from the occluder's pixel ``A`` to the
   other pixel ``B``, the pixel on the far side of the segment's midpoint is blended
   towards its partner: ``B += (s - 1/2)(z_A - z_B)`` if ``s > 1/2``, else
   ``A += (1/2 - s)(z_B - z_A)``, background counting as ``z = 0``. ``s`` moves with the
   projected edge, so the loss pulls silhouettes.

The mesh must be consistently oriented (counter-clockwise seen from outside: the
template's topology is) for the silhouette test; visibility runs on the CPU (Embree)
whatever the device, the rest runs where the inputs live.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from dhmlite.cache import ContentCache
from dhmlite.checks import check_shape
from dhmlite.errors import InputError


@dataclass(frozen=True)
class DiffRenderSettings:
    """Settings of :func:`render`.

    Attributes:
        antialias: blend silhouette pixels (gives silhouette gradients). Default True.
        tile: tile size in pixels of the crop that is cast (default 8); 0 casts every pixel.
    """

    antialias: bool = True
    tile: int = 8


@dataclass(frozen=True)
class DepthRender:
    """What :func:`render` returns.

    Attributes:
        depth: ``(B, N, H, W)`` float, camera-space z in mm, 0 = background; differentiable
            in ``verts``; with antialiasing the pixels along silhouettes are blended.
        mask: ``(B, N, H, W)`` bool, the pixel centre sees the mesh (before antialiasing).
        face: ``(B, N, H, W)`` int32, the triangle each pixel centre sees, -1 = none.
        timings: seconds spent in ``visibility``, ``depth``, ``antialias`` (forward).
    """

    depth: torch.Tensor
    mask: torch.Tensor
    face: torch.Tensor
    timings: dict


# --------------------------------------------------------------------------- topology
_EDGE_CACHE = ContentCache()


def edge_table(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mesh's unique edges and the faces on each side.

    Returns ``edges (E, 2)`` int64 end points (in the order of the first face that has
    the edge), ``edge_faces (E, 2)`` the faces on either side (-1: a boundary edge; an
    edge of more than two faces keeps its first face only) and ``opposite (E, 2)`` each
    of those faces' third vertex (-1 likewise).
    """
    faces = np.asarray(faces, dtype=np.int64)
    a = faces.reshape(-1)
    b = np.roll(faces, -1, axis=1).reshape(-1)
    c = np.roll(faces, -2, axis=1).reshape(-1)
    key = np.minimum(a, b) * (int(faces.max()) + 1) + np.maximum(a, b)
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    order = np.argsort(inv, kind="stable")
    start = np.cumsum(counts) - counts
    first = order[start]
    two = counts == 2
    second = np.where(two, order[np.minimum(start + 1, len(order) - 1)], -1)
    fid = np.arange(len(a)) // 3
    edges = np.stack([a[first], b[first]], 1)
    edge_faces = np.stack([fid[first], np.where(two, fid[second], -1)], 1)
    opposite = np.stack([c[first], np.where(two, c[second], -1)], 1)
    return edges, edge_faces, opposite


def _edges(faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`edge_table` as tensors on ``faces``' device, cached per faces' content."""
    return _EDGE_CACHE.get(faces, (str(faces.device),), lambda: tuple(
        torch.as_tensor(x, device=faces.device) for x in edge_table(faces.cpu().numpy())))  # fmt: skip


# --------------------------------------------------------------------------- checks
def _check_inputs(verts, faces, K, R, t, height, width):
    if not torch.is_tensor(verts):
        raise InputError(f"expected a torch tensor, got {type(verts).__name__}", "verts")
    s = check_shape(verts, ("B", "V", 3), "verts")
    check_shape(faces, ("F", 3), "faces")
    if faces.dtype not in (torch.int32, torch.int64):
        raise InputError(f"expected integer faces, got {faces.dtype}", "faces")
    if K.dim() == 3:  # one camera set for the whole batch
        K, R, t = (x.unsqueeze(0).expand(s["B"], *x.shape) for x in (K, R, t))
    s = check_shape(K, (s["B"], "N", 3, 3), "K", s)
    check_shape(R, (s["B"], s["N"], 3, 3), "R", s)
    check_shape(t, (s["B"], s["N"], 3), "t", s)
    if int(height) < 1 or int(width) < 1:
        raise InputError(f"expected a positive image size, got {height}x{width}", "height/width")
    if len(faces) and (int(faces.min()) < 0 or int(faces.max()) >= s["V"]):
        raise InputError(f"face indices must lie in [0, {s['V'] - 1}]", "faces")
    return K, R, t


# --------------------------------------------------------------------------- depth op
#: degrees between a pixel's ray and its face's normal past which the depth's gradient is
#: bounded: :class:`_PlaneDepth`'s backward takes ``1 / (n . d)`` at most
#: ``1 / (cos(GRAZING_DEGREES) |n| |d|)`` in magnitude, 11.5 times the head-on value (the
#: exact one grows as ``1 / cos`` without bound). 85 degrees is also where the tests stop
#: comparing depth with Open3D's float32 rays.
GRAZING_DEGREES = 85.0


class _PlaneDepth(torch.autograd.Function):
    """``z = (h - n . o) / (n . d)`` per pixel from a per-face plane table ``(n, h)``; the
    backward's ``1 / (n . d)`` is bounded past :data:`GRAZING_DEGREES`."""

    @staticmethod
    def forward(ctx, table, key, origin, dirs):
        g = table[key]
        n_d = (g[:, :3] * dirs).sum(1)
        inv_q = 1.0 / n_d
        z = (g[:, 3] - (g[:, :3] * origin).sum(1)) * inv_q
        floor = math.cos(math.radians(GRAZING_DEGREES)) * g[:, :3].norm(dim=1) * dirs.norm(dim=1)
        inv_q = torch.where(n_d.abs() < floor, torch.copysign(1.0 / floor, n_d), inv_q)
        ctx.save_for_backward(key, origin, dirs, z, inv_q)
        ctx.n_rows = table.shape[0]
        return z

    @staticmethod
    def backward(ctx, grad):
        key, origin, dirs, z, inv_q = ctx.saved_tensors
        w = grad * inv_q
        hit = origin + z[:, None] * dirs
        rows = torch.cat([-w[:, None] * hit, w[:, None]], dim=1)
        out = torch.zeros(ctx.n_rows, 4, dtype=rows.dtype, device=rows.device)
        out.index_add_(0, key, rows)
        return out, None, None, None


def plane_table(verts: torch.Tensor, faces: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """``(B, F, 4)``: each face's normal ``n = (v1 - v0) x (v2 - v0)`` and ``n . (v0 - ref)``."""
    v0, v1, v2 = (verts[:, faces[:, k]] - ref[:, None] for k in range(3))
    n = torch.linalg.cross(v1 - v0, v2 - v0, dim=-1)
    return torch.cat([n, (n * v0).sum(-1, keepdim=True)], dim=-1)


# --------------------------------------------------------------------------- visibility
#: rays cast per Embree call: small enough that every temporary of a chunk stays below
#: glibc's mmap threshold and is recycled from the heap instead of being faulted in anew.
CAST_CHUNK = 1 << 18
#: vertex classes of the crop (see :func:`_crop_tiles`)
_REACH_CLASSES = 3


def vertex_reach(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """``(B, V)`` the length of each vertex's longest incident edge (0 for a lone vertex)."""
    B, V = verts.shape[:2]
    edges = _edges(faces.to(verts.device))[0]  # (E, 2) unique edges, cached per topology
    length = (verts[:, edges[:, 0]] - verts[:, edges[:, 1]]).norm(dim=-1)  # (B, E)
    reach = torch.zeros(B, V, dtype=verts.dtype, device=verts.device)
    for end in edges.unbind(1):
        reach.scatter_reduce_(1, end.expand(B, -1), length, "amax")
    return reach


def _crop_tiles(K: torch.Tensor, P: torch.Tensor, verts_h: torch.Tensor, reach: torch.Tensor,
                H: int, W: int, tile: int) -> torch.Tensor:
    """``(BN, nty, ntx)`` bool: the image tiles a triangle of the mesh could reach.

    Every point of a triangle lies within the triangle's longest edge of each of its
    corners, so a pixel centre the mesh covers lies within ``L_v`` of some vertex ``v``,
    ``L_v`` a bound on the projected length of ``v``'s incident edges. For points in front
    of the camera at depth >= ``z_min`` whose normalised image radius is <= ``rho``, an
    edge of length ``l`` projects to at most ``f l (1 + rho) / z_min`` pixels. A tile is
    kept when it lies within ``ceil((L_v + 1) / tile)`` tiles of the tile holding vertex
    ``v`` (the extra pixel covers the rounding of the vertex to its pixel). Vertices are
    sorted into a few classes by their longest incident edge (halving from the mesh's
    longest), each class grown by its own bound, so that a few long edges (the wrist
    cut) do not widen the crop everywhere. A view with a vertex behind the camera is
    cast whole.
    """
    B, N = P.shape[:2]
    BN, C = B * N, _REACH_CLASSES
    nty, ntx = math.ceil(H / tile), math.ceil(W / tile)
    img = verts_h[:, None] @ P.transpose(-1, -2)  # (B, N, V, 3)
    z = img[..., 2]
    zmin = z.amin(-1)
    safe = z.clamp_min(1e-6)
    u, v = img[..., 0] / safe, img[..., 1] / safe
    fx, fy = K[..., 0, 0].abs(), K[..., 1, 1].abs()
    f = torch.maximum(fx, fy) + K[..., 0, 1].abs()
    rho = torch.sqrt(((u - K[..., 0, 2, None]) / fx[..., None]) ** 2
                     + ((v - K[..., 1, 2, None]) / fy[..., None]) ** 2).amax(-1)  # fmt: skip
    px_per_mm = f * (1 + rho) / zmin.clamp_min(1e-6)  # (B, N)
    # class c holds the vertices whose reach is in (top / 2^(c+1), top / 2^c]; the last
    # class everything below
    top = reach.amax(1, keepdim=True).clamp_min(1e-12)  # (B, 1)
    cls = torch.floor(torch.log2(top / reach.clamp_min(1e-30))).clamp(0, C - 1).long()  # (B, V)
    limit = top * 0.5 ** torch.arange(C, device=P.device, dtype=top.dtype)  # (B, C)
    most = max(nty, ntx)
    grow = torch.ceil((px_per_mm[..., None] * limit[:, None] + 1.0) / tile).clamp_max(most).long()
    grow = torch.where((zmin > 0)[..., None], grow, torch.full_like(grow, most)).reshape(BN, C)
    tx = torch.floor((u + 0.5) / tile).clamp(0, ntx - 1).long()
    ty = torch.floor((v + 0.5) / tile).clamp(0, nty - 1).long()
    occ = torch.zeros(BN * C * nty * ntx, dtype=torch.bool, device=P.device)
    view = torch.arange(BN, device=P.device).view(B, N, 1)
    occ[(((view * C + cls[:, None]) * nty + ty) * ntx + tx).reshape(-1)] = True
    occ = occ.view(BN, C, nty, ntx).float()
    out = torch.zeros(BN, nty, ntx, dtype=torch.bool, device=P.device)
    for c in range(C):
        for r in torch.unique(grow[:, c]).tolist():  # a few distinct radii per class
            sel = grow[:, c] == r
            out[sel] |= F.max_pool2d(occ[sel, c : c + 1], 2 * r + 1, stride=1, padding=r)[:, 0] > 0
    return out


def visibility(verts: torch.Tensor, faces: torch.Tensor, K: torch.Tensor, R: torch.Tensor,
               t: torch.Tensor, height: int, width: int, tile: int = 8):
    """Which triangle each pixel centre sees (no gradient; Open3D/Embree on the CPU).

    Args: as :func:`render` (``K, R, t`` of shape ``(B, N, ...)``); ``tile``: crop tile size
    (0: cast every pixel).

    Returns:
        ``pix (P,)`` int64 flat indices into ``(B * N * H * W)`` of the hit pixels,
        ``face (P,)`` int64 their triangles, ``dirs (P, 3)`` their world ray directions
        (unit camera z; float64 for float64 input, else float32), all on the CPU, and
        ``(scene, offsets (B, 3))``: the Embree scene, mesh ``b`` moved by ``offsets[b]``.

    The kept tiles are cast in chunks of about :data:`CAST_CHUNK` rays, each made, cast
    and filtered to its hits before the next, so that no temporary is larger than a
    chunk.
    """
    import open3d as o3d

    B, N = K.shape[:2]
    H, W = int(height), int(width)
    wdt = torch.float64 if verts.dtype == torch.float64 else torch.float32
    with torch.no_grad():
        vd = verts.detach().to("cpu", torch.float64)
        fd = faces.detach().cpu().long()
        Kd, Rd, td = (x.detach().to("cpu", torch.float64) for x in (K, R, t))
        centre = vd.mean(1)  # (B, 3)
        origin = -(Rd.transpose(-1, -2) @ td[..., None])[..., 0]  # (B, N, 3) camera centres
        M = (Rd.transpose(-1, -2) @ torch.linalg.inv(Kd)).reshape(B * N, 3, 3).to(wdt)
        T = tile if tile > 0 else max(H, W)
        nty, ntx = math.ceil(H / T), math.ceil(W / T)
        if tile > 0:
            P = Kd @ torch.cat([Rd, td[..., None]], -1)  # (B, N, 3, 4)
            vh = torch.cat([vd, torch.ones_like(vd[..., :1])], -1)
            occ = _crop_tiles(Kd.float(), P.float(), vh.float(), vertex_reach(vd, fd).float(), H, W, T)
            tiles = torch.nonzero(occ.reshape(-1)).squeeze(1)
        else:
            tiles = torch.arange(B * N * nty * ntx)
        # place the meshes apart: no ray of mesh b's cameras meets another mesh first
        reach = (origin - centre[:, None]).norm(dim=-1).amax() + (vd - centre[:, None]).norm(dim=-1).amax()
        g = math.ceil(B ** (1 / 3) - 1e-9)
        b = torch.arange(B)
        offs = 2.5 * float(reach) * torch.stack([b % g, (b // g) % g, b // (g * g)], 1).double()
        offs = offs - centre  # mesh b's centre goes to offs[b]
        origins = (origin + offs[:, None]).reshape(B * N, 3).float()
        scene = o3d.t.geometry.RaycastingScene()
        shifted = (vd + offs[:, None]).float().numpy()
        fnp = fd.numpy().astype(np.uint32)
        for bi in range(B):  # B calls that only hand arrays to Embree
            scene.add_triangles(shifted[bi], fnp)

        dv, du = torch.meshgrid(torch.arange(T), torch.arange(T), indexing="ij")
        du, dv = du.reshape(1, -1), dv.reshape(1, -1)
        local = torch.stack([du[0], dv[0], torch.zeros(T * T, dtype=torch.long)], 1).to(wdt)  # (T*T, 3)
        per = max(1, CAST_CHUNK // (T * T))
        pieces = []
        for c0 in range(0, len(tiles), per):
            tl = tiles[c0 : c0 + per]
            view = tl // (nty * ntx)
            rest = tl - view * (nty * ntx)
            ty, tx = rest // ntx, rest % ntx
            u, v = tx[:, None] * T + du, ty[:, None] * T + dv  # (n, T*T)
            # M (u, v, 1) = M (u0, v0, 1) + M (du, dv, 0): one small matmul per tile
            Mv = M[view]  # (n, 3, 3)
            base = Mv @ torch.stack([tx * T, ty * T, torch.ones_like(tx)], 1).to(wdt)[..., None]
            dirs = torch.baddbmm(base.transpose(1, 2), local.expand(len(Mv), -1, -1), Mv.transpose(1, 2))
            rays = torch.cat([origins[view][:, None].expand(-1, T * T, -1), dirs.float()], 2)
            out = scene.cast_rays(o3d.core.Tensor.from_numpy(rays.reshape(-1, 6).numpy()))
            geom = torch.from_numpy(out["geometry_ids"].numpy().view(np.int32)).view(len(tl), T * T)
            ok = geom == (view // N).int()[:, None]  # a miss reads -1, another mesh its id
            if H % T or W % T:
                ok &= (u < W) & (v < H)
            hit = torch.nonzero(ok.reshape(-1)).squeeze(1)
            prim = torch.from_numpy(out["primitive_ids"].numpy().view(np.int32))[hit].long()
            pix = (view[:, None] * (H * W) + v * W + u).reshape(-1)[hit]
            pieces.append((pix, prim, dirs.reshape(-1, 3)[hit]))
        if not pieces:
            return (torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long),
                    torch.zeros(0, 3, dtype=wdt), (scene, offs))  # fmt: skip
        pix, prim, dirs = (torch.cat(x) for x in zip(*pieces, strict=True))
        return pix, prim, dirs, (scene, offs)


# --------------------------------------------------------------------------- render
def render(
    verts: torch.Tensor,
    faces: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    height: int,
    width: int,
    settings: DiffRenderSettings = DiffRenderSettings(),
) -> DepthRender:
    """Differentiable depth maps of ``B`` meshes, each seen from its own ``N`` cameras.

    Args:
        verts: ``(B, V, 3)`` float, world mm; gradients flow to it.
        faces: ``(F, 3)`` int64, shared topology, counter-clockwise seen from outside.
        K: ``(B, N, 3, 3)`` intrinsics (or ``(N, 3, 3)`` shared by the batch).
        R: ``(B, N, 3, 3)`` world-to-camera rotations (or ``(N, 3, 3)``).
        t: ``(B, N, 3)`` world-to-camera translations, mm (or ``(N, 3)``).
        height, width: image size.
        settings: :class:`DiffRenderSettings`.

    Returns:
        :class:`DepthRender` with ``depth (B, N, H, W)`` (dtype and device of ``verts``;
        camera-space z, mm, 0 = background), ``mask`` and ``face``.

    Pixel ``[v, u]`` samples the ray ``K^-1 (u, v, 1)`` (DESIGN.md), so without
    antialiasing ``depth`` equals :func:`dhmlite.render.raycast_depth` of each mesh.
    """
    import time

    K, R, t = _check_inputs(verts, faces, K, R, t, height, width)
    faces = faces.long()
    B, N = K.shape[:2]
    H, W = int(height), int(width)
    dev, dt = verts.device, verts.dtype
    timings = {}

    t0 = time.perf_counter()
    pix, face, dirs, scene = visibility(verts, faces, K, R, t, H, W, settings.tile)
    pix, face, dirs = pix.to(dev), face.to(dev), dirs.to(dev, dt)
    timings["visibility"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    HW = H * W
    view = pix // HW  # (P,) index into B * N
    bidx = view // N
    ref = verts.detach().mean(1)  # (B, 3): planes relative to it, for float32 precision
    table = plane_table(verts, faces, ref)  # (B, F, 4)
    Kd, Rd, td = (x.to(dt) for x in (K, R, t))
    origin = -(Rd.transpose(-1, -2) @ td[..., None])[..., 0] - ref[:, None]  # (B, N, 3)
    origin_flat = origin.reshape(B * N, 3)
    nF = faces.shape[0]
    z = _PlaneDepth.apply(table.reshape(B * nF, 4), bidx * nF + face, origin_flat[view], dirs)
    depth = torch.zeros(B * N * HW, dtype=dt, device=dev).index_put((pix,), z)
    face_map = torch.full((B * N * HW,), -1, dtype=torch.int32, device=dev)
    face_map[pix] = face.int()
    timings["depth"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    if settings.antialias:
        depth = depth + _antialias_delta(verts, faces, table, origin, ref, Kd, Rd, td, depth,
                                         face_map, scene, B, N, H, W)  # fmt: skip
    timings["antialias"] = time.perf_counter() - t0
    shape = (B, N, H, W)
    return DepthRender(depth.view(shape), (face_map >= 0).view(shape), face_map.view(shape), timings)


def render_depth(verts, faces, K, R, t, height, width, antialias: bool = True) -> torch.Tensor:
    """``(B, N, H, W)`` depth of :func:`render` (camera z, mm, 0 = background)."""
    return render(verts, faces, K, R, t, height, width, DiffRenderSettings(antialias=antialias)).depth


# --------------------------------------------------------------------------- antialias
def _crossings(lo: torch.Tensor, hi: torch.Tensor, limit: int):
    """Integer lines ``c`` with ``lo <= c < hi`` (half-open, so an edge chain crosses each
    line once), clipped to ``[0, limit)``: ``(item (X,), line (X,))``."""
    first = torch.ceil(lo).clamp(0, limit).long()
    last = torch.ceil(hi).clamp(0, limit).long()
    count = (last - first).clamp_min(0)
    item = torch.repeat_interleave(torch.arange(len(lo), device=lo.device), count)
    start = torch.cumsum(count, 0) - count
    line = first[item] + torch.arange(len(item), device=lo.device) - start[item]
    return item, line


def _antialias_delta(verts, faces, table, origin, ref, K, R, t, depth, face_map, scene,
                     B, N, H, W):
    """``(B * N * H * W,)`` the antialiasing change of each pixel (see the module notes).

    Edge-centric, so that silhouettes made of triangles smaller than a pixel are found:
    every silhouette edge of every view (its two faces face opposite ways, or it has one)
    is intersected with the rows (for horizontal pixel pairs) and columns (vertical
    pairs) it spans; each crossing names a pixel pair ``A`` (on the side the edge's
    front face projects to) and ``B``; it counts when ``A`` sees the mesh, ``B`` sees
    nothing or something farther, and the 3D edge point is visible (an Embree occlusion
    ray towards it hits nothing before it).
    """
    import open3d as o3d

    dev, dt = verts.device, verts.dtype
    HW = H * W
    edges, edge_faces, opposite = _edges(faces)
    emb, offs = scene
    with torch.no_grad():
        tab = table.detach()
        e = tab[..., 3][:, None, :] - origin.detach() @ tab[..., :3].transpose(1, 2)  # (B, N, F)
        front = e < 0  # n . (v0 - o) < 0: the face looks at the camera
        f0 = front[..., edge_faces[:, 0]]
        f1 = front[..., edge_faces[:, 1].clamp_min(0)]
        sil = (f0 != f1) | (edge_faces[:, 1] < 0)  # (B, N, E)
        item = torch.nonzero(sil)  # (S, 3): b, n, edge
        b, n, ei = item.unbind(1)
        use0 = f0[b, n, ei] | (edge_faces[ei, 1] < 0)
        third = torch.where(use0, opposite[ei, 0], opposite[ei, 1])
        corner = torch.stack([edges[ei, 0], edges[ei, 1], third], 1)  # (S, 3) vertices
        vd = verts.detach()
        pts = vd[b[:, None], corner]  # (S, 3, 3)
        Rs, ts, Ks = R[b, n], t[b, n], K[b, n]
        cam = (Rs[:, None] @ pts[..., None])[..., 0] + ts[:, None]
        img = (Ks[:, None] @ cam[..., None])[..., 0]
        uv = img[..., :2] / img[..., 2:]
        ok_z = (cam[..., 2] > 0).all(1)
        p, q, r = uv[:, 0], uv[:, 1], uv[:, 2]
        side_r = torch.sign((q[:, 0] - p[:, 0]) * (r[:, 1] - p[:, 1]) - (q[:, 1] - p[:, 1]) * (r[:, 0] - p[:, 0]))
        fm = face_map
        dd = depth.detach()

        def zd(i):  # depth at pixels i, background infinitely far
            return torch.where(fm[i] >= 0, dd[i], torch.full_like(dd[i], float("inf")))

        picks = []
        for along, across, limit_a, limit_x, step in ((0, 1, W, H, 1), (1, 0, H, W, W)):
            # lines of constant `across` (rows for horizontal pairs, columns for vertical)
            lo = torch.minimum(p[:, across], q[:, across])
            hi = torch.maximum(p[:, across], q[:, across])
            lo = torch.where(ok_z, lo, hi)  # drop edges behind the camera
            it, line = _crossings(lo, hi, limit_x)
            pi, qi = p[it], q[it]
            lam = (line.to(dt) - pi[:, across]) / (qi[:, across] - pi[:, across])
            x = pi[:, along] + lam * (qi[:, along] - pi[:, along])
            left = torch.floor(x)
            inside = (left >= 0) & (left + 1 <= limit_a - 1)
            # which of the two pixels lies on the front face's side of the edge
            pt = torch.stack([left, line.to(dt)], 1) if along == 0 else torch.stack([line.to(dt), left], 1)
            d = qi - pi
            side_l = torch.sign(d[:, 0] * (pt[:, 1] - pi[:, 1]) - d[:, 1] * (pt[:, 0] - pi[:, 0]))
            a_left = side_l == side_r[it]
            view = b[it] * N + n[it]
            lc = left.clamp(0, limit_a - 2).long()
            first = view * HW + (line * W + lc if along == 0 else lc * W + line)
            pa = torch.where(a_left, first, first + step)
            pb = torch.where(a_left, first + step, first)
            keep = inside & (side_l != 0) & (fm[pa] >= 0) & (zd(pa) <= zd(pb))
            picks.append((it[keep], lam[keep], pa[keep], pb[keep], along, across, line[keep]))
        # visibility of the crossing's 3D point: an occlusion ray from the camera towards it
        rays = []
        for it, lam, *_ in picks:
            cz = cam[it, :, 2]
            w = lam * cz[:, 0] / ((1 - lam) * cz[:, 1] + lam * cz[:, 0])  # perspective-correct
            X = pts[it, 0] + w[:, None] * (pts[it, 1] - pts[it, 0])
            o = origin.detach()[b[it], n[it]] + ref[b[it]]
            sh = offs.to(dev, dt)[b[it]]
            rays.append(torch.cat([o + sh, X - o], 1))
        allrays = torch.cat(rays).float().cpu().contiguous()
        occluded = torch.from_numpy(emb.test_occlusions(o3d.core.Tensor.from_numpy(allrays.numpy()),
                                                        tfar=1 - 1e-4).numpy()).to(dev)  # fmt: skip
        sizes = [len(pk[0]) for pk in picks]
        vis = torch.split(~occluded, sizes)
    deltas, targets = [], []
    for (it, lam, pa, pb, along, across, line), ok in zip(picks, vis, strict=True):
        it, pa, pb, line = it[ok], pa[ok], pb[ok], line[ok]
        if len(it) == 0:
            continue
        bb, nn = b[it], n[it]
        ends = verts[bb[:, None], corner[it, :2]]  # (X, 2, 3), with gradient
        c2 = (R[bb, nn][:, None] @ ends[..., None])[..., 0] + t[bb, nn][:, None]
        i2 = (K[bb, nn][:, None] @ c2[..., None])[..., 0]
        e2 = i2[..., :2] / i2[..., 2:]  # (X, 2, 2)
        P0, P1 = e2[:, 0], e2[:, 1]
        lam = (line.to(dt) - P0[:, across]) / (P1[:, across] - P0[:, across])
        x = P0[:, along] + lam * (P1[:, along] - P0[:, along])
        ra = pa - (pa // HW) * HW
        xa = (ra - (ra // W) * W if along == 0 else ra // W).to(dt)
        sign = torch.where(pb > pa, 1.0, -1.0).to(dt)
        s = (x - xa) * sign  # fraction from A's centre towards B where the edge crosses
        za, zb = depth[pa], depth[pb]
        far = s > 0.5
        deltas.append(torch.where(far, (s - 0.5) * (za - zb), (0.5 - s) * (zb - za)))
        targets.append(torch.where(far, pb, pa))
    out = torch.zeros_like(depth)
    if deltas:
        out = out.index_add(0, torch.cat(targets), torch.cat(deltas))
    return out
