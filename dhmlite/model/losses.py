"""The three training losses: depth maps (L_DM, with the wrist mask), penetration (L_P)
and Laplacian smoothness (L_L); the trainer weighs them, ``L = L_P + L_DM + 5 L_L`` by
default (:func:`dhmlite.model.train.total_loss`, the weights ``TrainConfig.w_*``).

Plain functions on batched tensors; dtype and device follow the inputs.

- :func:`wrist_mask` (paper, section 4.1): the ground-truth pixels that the prediction has
  no counterpart for and that form blobs at least ``kernel x kernel`` wide (the forearm
  and the wrist of a scan), found by a morphological opening of ``GT \\ (GT & pred)``.
- :func:`depth_loss`: smooth-L1 between rendered and (wrist-masked) ground-truth depth over
  the union of the two silhouettes (the paper), or their intersection (DeepHandMesh);
  optionally less the pixels of an ``exclude`` mask.
- :func:`beyond_plane` (beyond the paper): the pixels of depth maps whose 3D point lies
  beyond a plane, e.g. the wrist plane: leaving out of L_DM the prediction's and the
  ground truth's pixels beyond it removes the forearm by geometry, so that a mesh that
  stretches down the forearm earns nothing for it.
- :func:`penetration_loss`: DeepHandMesh's, rigid (spheres along non-adjacent bones) and
  non-rigid (fingertip bones against the skin of the palm and thumb base).
- :func:`laplacian_loss`: DeepHandMesh's uniform Laplacian ``|L x|^2`` with a sparse ``L``.
- :func:`scan_loss` (beyond the paper): the squared point-to-plane distance of points of
  the cleaned scan to the predicted mesh, a 3D term beside L_DM. A first-hit raycast of a
  rough surface is biased toward the camera, so L_DM alone rewards a fatter hand; the
  scan's own points, whose noise is symmetric about the skin, are not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from dhmlite.cache import ContentCache
from dhmlite.checks import check_shape
from dhmlite.errors import InputError
from dhmlite.model.options import DEPTH_MASKS
from dhmlite.surface import closest_on_mesh, vertex_normals

# --------------------------------------------------------------------------- wrist mask
MORPHOLOGY_ENGINES = ("doubling", "maxpool", "kornia")


def _window(x: torch.Tensor, k: int, dim: int, erode: bool) -> torch.Tensor:
    """AND (``erode``) or OR over the centred window of ``k`` (odd) along ``dim`` of a bool
    tensor, pixels outside the image left out; by doubling: windows of 1, 2, 4, 8, ...
    combined along ``k``'s binary digits, ``O(log k)`` whole-tensor operations."""
    r = k // 2
    op = torch.logical_and if erode else torch.logical_or
    pad = [0, 0] * (x.dim() - 1 - dim) + [r, r]
    xp = F.pad(x, pad, value=erode)  # (.., L + 2r, ..): outside pixels never decide
    n = x.shape[dim]
    out, width, w, size = None, 0, xp, 1  # w[j] reduces xp[j .. j + size - 1]
    while True:
        if k & size:
            part = w.narrow(dim, width, n)  # windows starting at i + width
            out = part if out is None else op(out, part)
            width += size
        if 2 * size > k:
            break
        w = op(w.narrow(dim, 0, w.shape[dim] - size), w.narrow(dim, size, w.shape[dim] - size))
        size *= 2
    return out


def binary_opening(mask: torch.Tensor, kernel: int = 13, engine: str = "doubling") -> torch.Tensor:
    """Morphological opening of binary maps with a ``kernel x kernel`` square.

    Args:
        mask: ``(..., H, W)`` bool.
        kernel: odd side of the square structuring element.
        engine: ``"doubling"`` (default: separable boolean AND/OR over windows built by
            doubling, ``O(log k)`` passes), ``"maxpool"`` (separable
            ``torch.nn.functional.max_pool2d``: erosion as ``-max(-x)``) or ``"kornia"``
            (``kornia.morphology.opening``, the reference). All are exact for a flat square
            on binary maps and leave pixels outside the image out of the window (kornia's
            ``geodesic`` border); tests check they agree.

    Returns:
        ``(..., H, W)`` bool, the opened maps.
    """
    if engine not in MORPHOLOGY_ENGINES:
        raise InputError(f"expected one of {MORPHOLOGY_ENGINES}, got {engine!r}", "engine")
    if kernel < 1 or kernel % 2 == 0:
        raise InputError(f"expected an odd kernel size >= 1, got {kernel}", "kernel")
    check_shape(mask, ("...", "H", "W"), "mask")
    if mask.dtype != torch.bool:
        raise InputError(f"expected a bool mask, got {mask.dtype}", "mask")
    shape = mask.shape
    if engine == "doubling":
        x = mask.reshape(-1, *shape[-2:])
        for erode in (True, False):
            x = _window(_window(x, kernel, 1, erode), kernel, 2, erode)
        return x.reshape(shape)
    x = mask.reshape(-1, 1, *shape[-2:]).float()
    r = kernel // 2
    if engine == "kornia":
        import kornia

        out = kornia.morphology.opening(x, torch.ones(kernel, kernel, device=x.device, dtype=x.dtype))
    else:

        def dilate(y):
            y = F.max_pool2d(y, (kernel, 1), stride=1, padding=(r, 0))
            return F.max_pool2d(y, (1, kernel), stride=1, padding=(0, r))

        out = dilate(-dilate(-x))
    return (out > 0.5).reshape(shape)


def wrist_mask(gt_mask: torch.Tensor, pred_mask: torch.Tensor, kernel: int = 13,
               engine: str = "doubling") -> torch.Tensor:
    """The ground-truth pixels to leave out of the depth loss (paper, section 4.1).

    ``opening(GT - (GT & pred))``: the ground-truth foreground the prediction does not
    cover, less every part too thin for a ``kernel x kernel`` square (the silhouette's
    rim, the small misfits the loss must correct). What survives is the forearm and
    wrist of the scan, which the hand model has no counterpart for.

    Args:
        gt_mask, pred_mask: ``(..., H, W)`` bool foreground maps.

    Returns:
        ``(..., H, W)`` bool, True where the ground truth is masked out.
    """
    check_shape(pred_mask, tuple(gt_mask.shape), "pred_mask")
    return binary_opening(gt_mask & ~pred_mask, kernel, engine)


# --------------------------------------------------------------------------- L_DM
#: The pixels L_DM counts (``TrainConfig.depth_mask``): the union of the rendered and the
#: (wrist-masked) ground-truth silhouettes, or their intersection.
REDUCTIONS = ("pixels", "masked", "none")


@dataclass(frozen=True)
class DepthLossSettings:
    """Settings of :func:`depth_loss`.

    Attributes:
        mask: ``"union"`` (default, the paper: pixels where the prediction or the masked
            ground truth is foreground), ``"intersection"`` (DeepHandMesh: only where both
            are) or ``"agree"`` (where both are and differ by less than ``agree_mm``: the
            surfaces' interiors, no silhouette; beyond the paper). :data:`DEPTH_MASKS`.
            A silhouette pixel costs about its whole depth (hundreds of mm) wherever one map
            is background, so silhouettes outweigh the interiors; and the silhouette of a
            rough scan lies outside its smooth surface (the outline is the envelope of the
            roughness), which makes ``"union"``'s optimum a fatter hand (docs/accuracy.md).
        wrist: apply :func:`wrist_mask` to the ground truth (default True).
        kernel: side of the wrist mask's opening (default 13, the paper's).
        engine: morphology engine of the opening (default ``"doubling"``, tested identical
            to kornia's and faster, see bench/losses.py).
        beta: smooth-L1 transition, mm (default 1, torch's and DeepHandMesh's).
        agree_mm: ``"agree"``'s largest depth difference, mm, of a pixel that counts.
        reduction: ``"pixels"`` (default, DeepHandMesh's: the mean over all pixels of the
            masked per-pixel loss, the scale its loss weights were tuned for),
            ``"masked"`` (mean over the loss's pixels) or ``"none"`` (per sample, ``(B,)``,
            each the ``"pixels"`` mean of its own maps).
    """

    mask: str = "union"
    wrist: bool = True
    kernel: int = 13
    engine: str = "doubling"
    beta: float = 1.0
    reduction: str = "pixels"
    agree_mm: float = 2.0

    def __post_init__(self):
        if not self.agree_mm > 0:
            raise InputError(f"expected a number > 0 (mm), got {self.agree_mm!r}", "agree_mm")
        if self.mask not in DEPTH_MASKS:
            raise InputError(f"expected one of {DEPTH_MASKS}, got {self.mask!r}", "mask")
        if self.reduction not in REDUCTIONS:
            raise InputError(f"expected one of {REDUCTIONS}, got {self.reduction!r}", "reduction")
        if self.engine not in MORPHOLOGY_ENGINES:
            raise InputError(f"expected one of {MORPHOLOGY_ENGINES}, got {self.engine!r}", "engine")


def masked_ground_truth(pred_depth: torch.Tensor, gt_depth: torch.Tensor, kernel: int = 13,
                        engine: str = "doubling") -> torch.Tensor:
    """``gt_depth`` with :func:`wrist_mask` pixels set to 0 (background); same shape."""
    drop = wrist_mask(gt_depth > 0, pred_depth.detach() > 0, kernel, engine)
    return gt_depth.masked_fill(drop, 0)


def beyond_plane(depth: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                 point: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
    """The foreground pixels of depth maps whose 3D point lies beyond a plane.

    Pixel ``[v, u]`` of depth ``d`` is the camera point ``d K^-1 (u, v, 1)`` (camera-space
    z, OpenCV convention), the world point ``x = R^T (d K^-1 (u, v, 1) - t)``; it is beyond
    the plane when ``(x - point) . normal > 0``. No gradient (a mask).

    Args:
        depth: ``(B, N, H, W)`` mm, 0 = background (never beyond).
        K, R: ``(B, N, 3, 3)``; t: ``(B, N, 3)`` mm, the maps' cameras (world to camera).
        point: ``(B, 3)`` mm, a point of each item's plane; normal: ``(B, 3)`` its unit
            normal, pointing to the side that is left out.

    Returns:
        ``(B, N, H, W)`` bool.
    """
    B, N, H, W = check_shape(depth, ("B", "N", "H", "W"), "depth").values()
    check_shape(K, (B, N, 3, 3), "K")
    check_shape(R, (B, N, 3, 3), "R")
    check_shape(t, (B, N, 3), "t")
    check_shape(point, (B, 3), "point")
    check_shape(normal, (B, 3), "normal")
    with torch.no_grad():
        dt = torch.float64
        n_cam = torch.einsum("bnij,bj->bni", R.to(dt), normal.to(dt))  # the normal in camera space
        c = torch.einsum("bnji,bnj->bni", torch.linalg.inv(K.to(dt)), n_cam)  # (u, v, 1) . c = ray . n_cam
        const = (t.to(dt) * n_cam).sum(-1) + (point.to(dt) * normal.to(dt)).sum(-1)[:, None]  # (B, N)
        u = torch.arange(W, dtype=dt, device=depth.device)
        v = torch.arange(H, dtype=dt, device=depth.device)
        ray = c[..., 0, None, None] * u + c[..., 1, None, None] * v[:, None] + c[..., 2, None, None]
        side = depth.to(dt) * ray - const[..., None, None]  # (x - point) . normal
        return (side > 0) & (depth != 0)


def depth_loss(pred_depth: torch.Tensor, gt_depth: torch.Tensor,
               settings: DepthLossSettings = DepthLossSettings(),
               exclude: torch.Tensor | None = None) -> torch.Tensor:
    """L_DM: smooth-L1 between rendered and ground-truth depth maps.

    Args:
        pred_depth: ``(B, N, H, W)`` mm, 0 = background, from
            :func:`dhmlite.render.render_depth` (antialiased pixels count as foreground:
            they carry the silhouette gradients).
        gt_depth: ``(B, N, H, W)`` mm, 0 = background (the view bank's).
        settings: :class:`DepthLossSettings`.
        exclude: optional ``(B, N, H, W)`` bool, pixels left out of the loss altogether
            (e.g. :func:`beyond_plane` of the prediction or of the ground truth, the
            wrist cut); the ground truth is background there before the wrist mask is
            found. None: none (the paper).

    Returns:
        A scalar (``(B,)`` for ``reduction="none"``), mm-scale.
    """
    check_shape(pred_depth, ("B", "N", "H", "W"), "pred_depth")
    check_shape(gt_depth, tuple(pred_depth.shape), "gt_depth")
    gt = gt_depth.to(pred_depth.dtype)
    if exclude is not None:
        check_shape(exclude, tuple(pred_depth.shape), "exclude")
        if exclude.dtype != torch.bool:
            raise InputError(f"expected a bool mask, got {exclude.dtype}", "exclude")
        gt = gt.masked_fill(exclude, 0)
    if settings.wrist:
        gt = masked_ground_truth(pred_depth, gt, settings.kernel, settings.engine)
    pred_fg, gt_fg = pred_depth.detach() != 0, gt != 0
    mask = (pred_fg | gt_fg) if settings.mask == "union" else (pred_fg & gt_fg)
    if settings.mask == "agree":
        mask = mask & ((pred_depth.detach() - gt).abs() < settings.agree_mm)
    if exclude is not None:
        mask = mask & ~exclude
    per_pixel = F.smooth_l1_loss(pred_depth, gt, reduction="none", beta=settings.beta) * mask
    if settings.reduction == "none":
        return per_pixel.flatten(1).mean(1)
    if settings.reduction == "masked":
        return per_pixel.sum() / mask.sum().clamp_min(1)
    return per_pixel.mean()


# --------------------------------------------------------------------------- L_P
#: DeepHandMesh's non-rigid joints (its indices 3 and 21 in its skeleton.txt order):
#: the skin that the fingertips must not enter is the skin of these joints' segments.
NON_RIGID_JOINTS: tuple[str, ...] = ("b_r_thumb1", "b_r_wrist")


@dataclass
class PenetrationSpheres:
    """Spheres along the bones, made once from a rest skeleton and rest mesh
    (:func:`penetration_spheres`); :func:`penetration_loss` moves them with the pose.

    Attributes:
        start, end: ``(P,)`` int64 the bone (joint indices) each sphere lies on.
        step: ``(P,)`` float, the sphere's place along its bone, ``0 .. 1 - step_size``.
        radius: ``(P,)`` float mm, the rest-pose distance from the sphere's centre to the
            nearest mesh vertex (DeepHandMesh's radius).
        bone_points: ``(nb, k)`` int64, the spheres of each bone, parent end first.
        rigid_pairs: ``(Q, 2)`` int64 pairs of bones (rows of ``bone_points``) that share
            no joint: their spheres must not overlap.
        rest_overlap: ``(Q, k, k)`` float mm, how much each of those sphere pairs overlaps
            at rest (``max(0, r_i + r_j - |c_i - c_j|)``, often > 0 in the palm, where no
            skin lies between the bones): the rigid part counts only overlap beyond it.
            None: counted from 0 (DeepHandMesh's, not zero at the rest pose).
        tip_bones: ``(T,)`` int64 the last bone of each finger but the thumb.
        skin: ``(G, S)`` int64 vertex indices of the skin of each non-rigid joint's
            segment (vertices whose largest skinning weight is that joint's), padded with
            the segment's first vertex; ``skin_valid (G, S)`` bool marks the real ones.
    """

    start: torch.Tensor
    end: torch.Tensor
    step: torch.Tensor
    radius: torch.Tensor
    bone_points: torch.Tensor
    rigid_pairs: torch.Tensor
    tip_bones: torch.Tensor
    skin: torch.Tensor
    skin_valid: torch.Tensor
    rest_overlap: torch.Tensor | None = None

    def to(self, device=None, dtype=None) -> PenetrationSpheres:
        out = {}
        for k, v in self.__dict__.items():
            if v is not None:
                v = v.to(device=device, dtype=dtype) if v.is_floating_point() else v.to(device)
            out[k] = v
        return PenetrationSpheres(**out)


def _sphere_radius(centres: torch.Tensor, verts: torch.Tensor, chunk: int = 64) -> torch.Tensor:
    """``(..., P)`` distance from each centre ``(..., P, 3)`` to its nearest vertex ``(..., V, 3)``."""
    return torch.cat([torch.cdist(centres[..., s:s + chunk, :], verts).amin(-1)
                      for s in range(0, centres.shape[-2], chunk)], -1)  # fmt: skip


def _centres(joints: torch.Tensor, sp: PenetrationSpheres) -> torch.Tensor:
    """``(B, P, 3)`` sphere centres of the posed ``joints (B, J, 3)``."""
    step = sp.step.to(joints.dtype)
    return joints[:, sp.start] + (joints[:, sp.end] - joints[:, sp.start]) * step[:, None]


def _rigid_overlap(centres: torch.Tensor, sp: PenetrationSpheres) -> torch.Tensor:
    """``(B, Q, k, k)`` mm, ``r_i + r_j - |c_i - c_j|`` for the sphere pairs of each rigid
    bone pair (> 0: they overlap)."""
    radius = sp.radius.to(centres.dtype)
    ia = sp.bone_points[sp.rigid_pairs[:, 0]]  # (Q, k)
    ib = sp.bone_points[sp.rigid_pairs[:, 1]]
    ca, cb = centres[:, ia], centres[:, ib]  # (B, Q, k, 3)
    dist = (ca[:, :, :, None] - cb[:, :, None, :]).norm(dim=-1)  # (B, Q, k, k)
    return radius[ia][:, :, None] + radius[ib][:, None, :] - dist


def penetration_spheres(rest_joints, rest_verts, parents, weights, joint_names,
                        step_size: float = 0.1,
                        non_rigid: tuple[str, ...] = NON_RIGID_JOINTS) -> PenetrationSpheres:
    """Build DeepHandMesh's penetration spheres from a rest pose.

    Args:
        rest_joints: ``(J, 3)`` mm, joint positions at rest (the skeleton the decoder poses).
        rest_verts: ``(V, 3)`` mm, the rest mesh (radii are distances to its vertices).
        parents: ``(J,)`` parent indices, -1 for the root.
        weights: ``(V, J)`` skinning weights (their argmax is DeepHandMesh's segmentation).
        joint_names: the ``J`` names (to find the thumb and the non-rigid joints).
        step_size: spacing of spheres along each bone (DeepHandMesh: 0.1, so 10 a bone).
        non_rigid: joints whose skin the fingertips must not enter (:data:`NON_RIGID_JOINTS`).
    """
    rest_joints = torch.as_tensor(np.asarray(rest_joints), dtype=torch.float64)
    rest_verts = torch.as_tensor(np.asarray(rest_verts), dtype=torch.float64)
    parents = np.asarray(parents, dtype=np.int64)
    weights = np.asarray(weights)
    J = len(parents)
    check_shape(rest_joints, (J, 3), "rest_joints")
    check_shape(weights, (len(rest_verts), J), "weights")
    names = list(joint_names)
    child = np.flatnonzero(parents >= 0)
    bones = np.stack([parents[child], child], 1)  # (nb, 2): start, end
    steps = np.arange(0.0, 1.0 - 1e-9, step_size)
    k = len(steps)
    start = np.repeat(bones[:, 0], k)
    end = np.repeat(bones[:, 1], k)
    step = np.tile(steps, len(bones))
    centres = rest_joints[start] + (rest_joints[end] - rest_joints[start]) * torch.as_tensor(step)[:, None]
    radius = _sphere_radius(centres, rest_verts)
    s1, e1 = bones[:, None, 0], bones[:, None, 1]
    s2, e2 = bones[None, :, 0], bones[None, :, 1]
    apart = ~((s1 == s2) | (s1 == e2) | (e1 == s2))
    iu = np.triu_indices(len(bones), 1)
    pairs = np.stack(iu, 1)[apart[iu]]
    is_leaf = np.ones(J, dtype=bool)
    is_leaf[parents[parents >= 0]] = False
    tips = [i for i, (s, e) in enumerate(bones)
            if is_leaf[e] and "thumb" not in names[s] and "thumb" not in names[e]]  # fmt: skip
    seg = weights.argmax(1)
    groups = [np.flatnonzero(seg == names.index(n)) for n in non_rigid if n in names]
    groups = [g for g in groups if len(g)] or [np.zeros(1, dtype=np.int64)]
    width = max(len(g) for g in groups)
    skin = np.stack([np.concatenate([g, np.full(width - len(g), g[0])]) for g in groups])
    valid = np.stack([np.arange(width) < len(g) for g in groups])
    sp = PenetrationSpheres(
        start=torch.as_tensor(start), end=torch.as_tensor(end),
        step=torch.as_tensor(step, dtype=torch.float32), radius=radius.float(),
        bone_points=torch.arange(len(start)).view(len(bones), k), rigid_pairs=torch.as_tensor(pairs),
        tip_bones=torch.as_tensor(np.array(tips, dtype=np.int64)), skin=torch.as_tensor(skin),
        skin_valid=torch.as_tensor(valid),
    )  # fmt: skip
    # measured as penetration_loss measures (the stored step and radius), so it is exactly 0 there in float64
    sp.rest_overlap = _rigid_overlap(_centres(rest_joints[None], sp), sp)[0].clamp_min(0)
    return sp


def penetration_loss(joints: torch.Tensor, verts: torch.Tensor, spheres: PenetrationSpheres,
                     rigid_weight: float = 1.0, non_rigid_weight: float = 5.0,
                     reduction: str = "mean") -> torch.Tensor:
    """L_P, DeepHandMesh's penetration loss, vectorised over the batch.

    Rigid part: for every pair of bones that share no joint, the mean over their sphere
    pairs of ``max(0, r_i + r_j - |c_i - c_j| - o_ij)``, averaged over the bone pairs;
    ``o_ij`` is the pair's overlap at rest (``spheres.rest_overlap``), so the rigid part is
    0 at the rest pose and grows as bones move into each other (DeepHandMesh: ``o = 0``).
    Non-rigid part: for each fingertip bone (not the thumb's) and each non-rigid joint's
    skin, ``d_i`` = distance from sphere ``i`` to the nearest skin vertex; if some sphere
    is inside the skin (``d_i < r_i``), ``|mean_{i >= first such}(d_i - r_i)|``, else 0;
    averaged over fingers and skins. ``L_P = rigid_weight * rigid + non_rigid_weight *
    non_rigid`` (DeepHandMesh's weights, 1 and 5).

    Args:
        joints: ``(B, J, 3)`` posed joint positions, mm.
        verts: ``(B, V, 3)`` posed mesh, mm.
        spheres: from :func:`penetration_spheres` (on the inputs' device).
        reduction: ``"mean"`` (a scalar) or ``"none"`` (``(B,)``).
    """
    check_shape(joints, ("B", "J", 3), "joints")
    check_shape(verts, (joints.shape[0], "V", 3), "verts")
    sp = spheres
    centres = _centres(joints, sp)  # (B, P, 3)
    radius = sp.radius.to(joints.dtype)
    # rigid: spheres of bone a against spheres of bone b, for the pairs that share no joint
    overlap = _rigid_overlap(centres, sp)  # (B, Q, k, k)
    if sp.rest_overlap is not None:
        overlap = overlap - sp.rest_overlap.to(overlap.dtype)
    rigid = overlap.clamp_min(0).mean((2, 3)).sum(1) / max(len(sp.rigid_pairs), 1)  # (B,)
    # non-rigid: fingertip bones against the skin of the non-rigid joints
    tip = sp.bone_points[sp.tip_bones]  # (T, k)
    ct = centres[:, tip]  # (B, T, k, 3)
    skin = verts[:, sp.skin]  # (B, G, S, 3)
    d = torch.cdist(ct.reshape(len(joints), 1, -1, 3), skin)  # (B, G, T*k, S)
    d = d.masked_fill(~sp.skin_valid[None, :, None, :], float("inf")).amin(-1)
    d = d.view(len(joints), skin.shape[1], *tip.shape)  # (B, G, T, k)
    r = radius[tip]  # (T, k)
    inside = d < r
    after = torch.cumsum(inside.int(), -1) > 0  # from the first sphere inside on
    n_after = after.sum(-1)
    gap = ((d - r) * after).sum(-1) / n_after.clamp_min(1)
    non_rigid = torch.where(n_after > 0, gap.abs(), torch.zeros_like(gap)).flatten(1)
    non_rigid = non_rigid.sum(1) / max(non_rigid.shape[1], 1)
    loss = rigid_weight * rigid + non_rigid_weight * non_rigid
    if reduction == "none":
        return loss
    if reduction != "mean":
        raise InputError(f"expected 'mean' or 'none', got {reduction!r}", "reduction")
    return loss.mean()


# --------------------------------------------------------------------------- L_L
def uniform_laplacian(faces, n_verts: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """DeepHandMesh's uniform Laplacian as a sparse ``(V, V)`` torch tensor (COO):
    ``L = I - D^-1 A`` (``A`` the vertex adjacency, ``D`` the degrees); rows of isolated
    vertices are 0. Built with scipy.sparse, never dense."""
    import scipy.sparse as sps

    faces = np.asarray(faces.cpu() if torch.is_tensor(faces) else faces, dtype=np.int64)
    check_shape(faces, ("F", 3), "faces")
    i = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1)
    j = faces[:, [1, 0, 2, 1, 0, 2]].reshape(-1)
    A = sps.coo_matrix((np.ones(len(i)), (i, j)), shape=(n_verts, n_verts)).tocsr()
    A.data[:] = 1.0  # an edge of two faces counts once
    deg = np.asarray(A.sum(1)).ravel()
    inv = np.where(deg > 0, 1.0 / np.maximum(deg, 1), 0.0)
    L = (sps.diags((deg > 0).astype(float)) - sps.diags(inv) @ A).tocoo()
    idx = torch.as_tensor(np.stack([L.row, L.col]), dtype=torch.int64)
    return torch.sparse_coo_tensor(idx, torch.as_tensor(L.data, dtype=dtype), (n_verts, n_verts),
                                   device=device, check_invariants=False).coalesce()  # fmt: skip


_LAPLACIAN_CACHE = ContentCache()


def _cached_laplacian(faces: torch.Tensor, n_verts: int, dtype, device) -> torch.Tensor:
    """:func:`uniform_laplacian`, cached per faces' content."""
    return _LAPLACIAN_CACHE.get(faces, (n_verts, dtype, str(device)),
                                lambda: uniform_laplacian(faces, n_verts, dtype, device))  # fmt: skip


def laplacian_loss(verts: torch.Tensor, laplacian: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    """L_L: DeepHandMesh's Laplacian loss, ``|L x|^2`` per vertex.

    Args:
        verts: ``(B, V, 3)`` mm (DeepHandMesh applies it to the posed output mesh).
        laplacian: sparse ``(V, V)`` from :func:`uniform_laplacian`, or the ``(F, 3)``
            integer faces (the Laplacian is then built once and cached).
        reduction: ``"mean"`` over batch and vertices (a scalar, as DeepHandMesh's trainer
            averages it) or ``"none"``: ``(B,)``, each sample's mean over its vertices.
    """
    B, V = check_shape(verts, ("B", "V", 3), "verts").values()
    if not laplacian.is_sparse:
        laplacian = _cached_laplacian(laplacian, V, verts.dtype, verts.device)
    check_shape(laplacian, (V, V), "laplacian")
    x = verts.permute(1, 0, 2).reshape(V, B * 3)
    lx = torch.sparse.mm(laplacian.to(verts.dtype), x).view(V, B, 3).permute(1, 0, 2)
    per_vertex = lx.pow(2).sum(-1)  # (B, V)
    if reduction == "none":
        return per_vertex.mean(1)
    if reduction != "mean":
        raise InputError(f"expected 'mean' or 'none', got {reduction!r}", "reduction")
    return per_vertex.mean()


# --------------------------------------------------------------------------- scan term
def scan_loss(verts: torch.Tensor, faces: torch.Tensor, points: torch.Tensor, keep: torch.Tensor | None = None,
              max_mm: float = 5.0, reduction: str = "mean") -> torch.Tensor:
    """Point-to-plane distance of scan ``points (B, P, 3)`` to the meshes ``verts (B, V, 3)``
    (``faces (F, 3)``), mm^2: ``r = n . (x - p)`` with ``p`` the point's closest point on
    the mesh (found without gradient, then written as its triangle's barycentric
    combination of the vertices, so the gradient reaches them) and ``n`` that triangle's
    unit normal (held). Points farther than ``max_mm`` from the mesh (a fragment, a spike,
    the far forearm, a hole's other side), or not in ``keep (B, P)``, are left out.

    Returns ``(B,)`` mean ``r^2`` over the points used (0 where none is), or its mean over
    the batch (``reduction="mean"``).
    """
    check_shape(verts, ("B", "V", 3), "verts")
    check_shape(points, (verts.shape[0], "P", 3), "points")
    f = faces.to(verts.device)
    out = []
    for b in range(verts.shape[0]):
        v = verts[b]
        x = points[b]
        face, bary, dist = closest_on_mesh(x.detach().cpu().double().numpy(), v.detach().cpu().double().numpy(),
                                           f.cpu().numpy())  # fmt: skip
        use = torch.as_tensor(dist <= max_mm, device=v.device)
        if keep is not None:
            use = use & keep[b]
        if not bool(use.any()):
            out.append(v.sum() * 0.0)
            continue
        tri = f[torch.as_tensor(face, device=v.device)[use]]  # (p, 3)
        w = torch.as_tensor(bary, dtype=v.dtype, device=v.device)[use]
        corners = v[tri]  # (p, 3, 3)
        p = (w[..., None] * corners).sum(1)
        n = torch.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0], dim=-1).detach()
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        r = ((x[use] - p) * n).sum(-1)
        out.append((r * r).mean())
    per_item = torch.stack(out)
    return per_item.mean() if reduction == "mean" else per_item


def mesh_to_scan_loss(verts: torch.Tensor, faces: torch.Tensor, points: torch.Tensor, normals: torch.Tensor,
                      keep: torch.Tensor | None = None, max_mm: float = 5.0, min_cos: float = 0.5,
                      reduction: str = "mean") -> torch.Tensor:
    """The scan term's other direction, mm^2: each vertex of the meshes ``verts (B, V, 3)``
    against its nearest scan point of ``points (B, P, 3)`` (a k-d tree, without gradient),
    ``r = m . (v - p)`` with ``m`` that point's unit normal ``normals (B, P, 3)``.

    L_S (:func:`scan_loss`) pulls the mesh onto the scan where there is scan; nothing in it
    or in the ``agree`` depth mask pulls back skin that sticks out where the scan has none
    (a fingertip too long, a finger too fat at its silhouette), so the learned hand grows
    outward. This term does. Left out: vertices not in ``keep (B, V)`` (beyond the wrist
    plane), farther than ``max_mm`` from every scan point (a hole's middle, the far
    forearm), or whose vertex normal makes a larger angle than ``acos(min_cos)`` with the
    point's (the facing side of a neighbouring finger).

    Returns ``(B,)`` mean ``r^2`` over the vertices used (0 where none is), or its mean
    over the batch (``reduction="mean"``).
    """
    from scipy.spatial import cKDTree

    check_shape(verts, ("B", "V", 3), "verts")
    check_shape(points, (verts.shape[0], "P", 3), "points")
    check_shape(normals, tuple(points.shape), "normals")
    f = faces.cpu().numpy()
    out = []
    for b in range(verts.shape[0]):
        v = verts[b]
        v_np = v.detach().cpu().double().numpy()
        dist, idx = cKDTree(points[b].detach().cpu().double().numpy()).query(v_np, k=1)
        idx_t = torch.as_tensor(idx, device=v.device)
        m = normals[b].to(v.device, v.dtype)[idx_t]
        vn = torch.as_tensor(vertex_normals(v_np, f), dtype=v.dtype, device=v.device)
        use = torch.as_tensor(dist <= max_mm, device=v.device) & ((vn * m).sum(-1) >= min_cos)
        if keep is not None:
            use = use & keep[b]
        if not bool(use.any()):
            out.append(v.sum() * 0.0)
            continue
        p = points[b].to(v.device, v.dtype)[idx_t[use]]
        r = ((v[use] - p) * m[use]).sum(-1)
        out.append((r * r).mean())
    per_item = torch.stack(out)
    return per_item.mean() if reduction == "mean" else per_item
