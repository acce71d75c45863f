"""Forward kinematics and skinning as small pure tensor functions (in the manner of smplx's
``lbs``): forward kinematics vectorised per tree level, linear blend skinning as one
einsum, dual-quaternion skinning (Kavan et al. 2007) behind the same interface.

Conventions (DESIGN.md): ``bind (J, 4, 4)`` joint-to-world at rest; local rotations act
in each joint's own frame after its bind transform::

    posed_local_j  = bind_local_j @ R_j,     bind_local_j = bind_parent^-1 @ bind_j
    posed_global_j = posed_global_parent @ posed_local_j

``R = I`` everywhere is the bind pose. Skinning transforms are
``posed_global_j @ bind_j^-1``. Dtype and device follow the inputs.
"""

from __future__ import annotations

import numpy as np
import torch

from dhmlite.errors import InputError
from dhmlite.rig.hand import tree_levels


def _parents_cpu(parents) -> torch.Tensor:
    """``parents`` (sequence, array or tensor) as a CPU int64 tensor."""
    return torch.as_tensor(np.asarray(parents.detach().cpu() if torch.is_tensor(parents) else parents),
                           dtype=torch.long)


def _levels(parents) -> list[torch.Tensor]:
    return [torch.as_tensor(lv, dtype=torch.long) for lv in tree_levels(_parents_cpu(parents).numpy())]


def local_bind(bind: torch.Tensor, parents) -> torch.Tensor:
    """``(J, 4, 4)`` bind transform of each joint relative to its parent (root: its bind)."""
    p = _parents_cpu(parents)
    child = p >= 0
    out = bind.clone()
    out[child] = torch.linalg.inv(bind[p[child]]) @ bind[child]
    return out


def homogeneous(rot: torch.Tensor, trans: torch.Tensor | None = None) -> torch.Tensor:
    """``(..., 3, 3)`` rotations (and ``(..., 3)`` translations) -> ``(..., 4, 4)``."""
    top = torch.cat([rot, (torch.zeros_like(rot[..., :1]) if trans is None else trans[..., None])], -1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], -2)


def forward_kinematics(
    rotations: torch.Tensor,
    bind: torch.Tensor,
    parents,
    root: torch.Tensor | None = None,
    bind_local: torch.Tensor | None = None,
    levels: list[torch.Tensor] | None = None,
) -> torch.Tensor:
    """Posed joint-to-world transforms.

    Args:
        rotations: ``(B, J, 3, 3)`` local rotations.
        bind: ``(J, 4, 4)`` joint-to-world at rest.
        parents: ``(J,)`` parent indices (-1 root).
        root: optional ``(B, 3)`` world position of the root joint (mm); None keeps the
            bind position.
        bind_local, levels: optional precomputed :func:`local_bind` and tree levels.

    Returns:
        ``(B, J, 4, 4)`` posed global transforms.
    """
    B, J = rotations.shape[:2]
    if bind_local is None:
        bind_local = local_bind(bind, parents)
    if levels is None:
        levels = _levels(parents)
    p = _parents_cpu(parents)
    # posed local transforms: bind_local @ [R 0; 0 1] (rotation block times, translation kept)
    L_rot = bind_local[None, :, :3, :3] @ rotations  # (B, J, 3, 3)
    L_t = bind_local[None, :, :3, 3].expand(B, J, 3)
    G_rot = L_rot
    G_t = L_t
    if root is not None:
        r = levels[0]
        G_t = G_t.index_copy(1, r.to(G_t.device), root[:, None, :].expand(B, len(r), 3).to(G_t.dtype))
    for lv in levels[1:]:
        lv = lv.to(rotations.device)
        par = p[lv.cpu()].to(rotations.device)
        pr, pt = G_rot[:, par], G_t[:, par]
        new_rot = pr @ L_rot[:, lv]
        new_t = (pr @ L_t[:, lv, :, None])[..., 0] + pt
        G_rot = G_rot.index_copy(1, lv, new_rot)
        G_t = G_t.index_copy(1, lv, new_t)
    return homogeneous(G_rot, G_t)


def skinning_transforms(global_transforms: torch.Tensor, bind: torch.Tensor,
                        bind_inv: torch.Tensor | None = None) -> torch.Tensor:
    """``(B, J, 4, 4)`` transforms that carry rest-pose points to posed points."""
    if bind_inv is None:
        bind_inv = torch.linalg.inv(bind)
    return global_transforms @ bind_inv


def lbs(verts: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Linear blend skinning.

    Args:
        verts: ``(B, V, 3)`` or ``(V, 3)`` rest-pose vertices.
        weights: ``(V, J)`` skinning weights (rows sum to 1).
        transforms: ``(B, J, 4, 4)`` skinning transforms (:func:`skinning_transforms`).

    Returns:
        ``(B, V, 3)`` posed vertices.
    """
    if verts.dim() == 2:
        verts = verts[None].expand(transforms.shape[0], -1, -1)
    T = torch.einsum("vj,bjk->bvk", weights, transforms[:, :, :3, :].flatten(2)).view(
        verts.shape[0], verts.shape[1], 3, 4
    )
    return (T[..., :3] @ verts[..., None])[..., 0] + T[..., 3]


# ----------------------------------------------------------------- quaternions
def _shepperd_table() -> tuple[np.ndarray, np.ndarray]:
    """``W (9, 16), b (16,)``: ``R.flatten() @ W + b`` is the 4x4 matrix whose row k is
    ``4 q_k q`` (w, x, y, z) for the rotation ``R``."""
    W, b = np.zeros((9, 4, 4)), np.zeros((4, 4))
    m = lambda i, j: 3 * i + j  # noqa: E731

    def put(r, c, terms, const=0.0):
        for sign, i, j in terms:
            W[m(i, j), r, c] += sign
        b[r, c] += const

    diag = {0: (1, 1, 1), 1: (1, -1, -1), 2: (-1, 1, -1), 3: (-1, -1, 1)}
    for k, (a0, a1, a2) in diag.items():
        put(k, k, [(a0, 0, 0), (a1, 1, 1), (a2, 2, 2)], 1.0)
    off = {  # (row, col): terms; symmetric
        (0, 1): [(1, 2, 1), (-1, 1, 2)], (0, 2): [(1, 0, 2), (-1, 2, 0)], (0, 3): [(1, 1, 0), (-1, 0, 1)],
        (1, 2): [(1, 1, 0), (1, 0, 1)], (1, 3): [(1, 0, 2), (1, 2, 0)], (2, 3): [(1, 2, 1), (1, 1, 2)],
    }  # fmt: skip
    for (r, c), terms in off.items():
        put(r, c, terms)
        put(c, r, terms)
    return W.reshape(9, 16), b.reshape(16)


_SHEPPERD = _shepperd_table()
_SHEPPERD_CACHE: dict = {}


def matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` rotations -> ``(..., 4)`` unit quaternions (w, x, y, z), w >= 0.

    Shepperd's method, branch-free: the four candidate rows ``4 q_k q`` are one linear map
    of the matrix entries; the row with the largest diagonal ``4 q_k^2`` is normalised and
    signed by its w in one division (the four diagonals sum to 4, so the largest is >= 1
    and so is that row's norm: no epsilon). Exact near 180 degrees, few ops (the pose
    solver runs it per frame at decode time, traced), exports to ONNX. The one conversion
    in the package.
    """
    key = (R.dtype, R.device)
    Wb = _SHEPPERD_CACHE.get(key)
    if Wb is None:
        with torch.inference_mode(False):  # a normal tensor even if first made in inference mode
            Wb = tuple(torch.as_tensor(a, dtype=R.dtype, device=R.device) for a in _SHEPPERD)
        _SHEPPERD_CACHE[key] = Wb
    rows = torch.addmm(Wb[1], R.reshape(-1, 9), Wb[0]).view(-1, 4, 4)
    q = rows.gather(1, rows.diagonal(dim1=-2, dim2=-1).argmax(-1).view(-1, 1, 1).expand(-1, 1, 4))
    norm = torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return (q / torch.where(q[..., :1] < 0, -norm, norm)).view(*R.shape[:-2], 4)


def canonical_quaternion(q: torch.Tensor) -> torch.Tensor:
    """Flip ``(..., 4)`` quaternions (w, x, y, z) so that w >= 0."""
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """``(..., 4)`` quaternions (w, x, y, z; normalised here) -> ``(..., 3, 3)`` rotations."""
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(*q.shape[:-1], 3, 3)  # fmt: skip


def _cross_matrix(a: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` -> ``(..., 3, 3)`` the matrix ``[a]x`` with ``[a]x b = a x b``."""
    x, y, z = a.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(*a.shape, 3)


def axis_angle_to_matrix(v: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` axis-angle vectors (radians, the axis scaled by the angle) -> ``(..., 3, 3)``
    rotations, by Rodrigues' formula ``I + a K + b K^2`` (``K`` the cross-product matrix,
    ``a = sin t / t``, ``b = (1 - cos t) / t^2``), with the Taylor series below
    ``t = 1e-4`` so that the value and its derivatives are exact and finite at 0 (where the
    derivative is ``K``: the exponential map)."""
    t2 = (v * v).sum(-1)[..., None, None]
    small = t2 < 1e-8
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = t2s.sqrt()
    a = torch.where(small, 1 - t2 / 6, torch.sin(t) / t)
    b = torch.where(small, 0.5 - t2 / 24, (1 - torch.cos(t)) / t2s)
    K = _cross_matrix(v)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def quaternion_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of ``(..., 4)`` quaternions (w, x, y, z)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], -1)  # fmt: skip


def dual_quaternions(transforms: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(..., 4, 4)`` (or ``(..., 3, 4)``) rigid transforms -> their unit dual quaternions:
    the real part ``(..., 4)`` (w, x, y, z; w >= 0) and the dual part ``(..., 4)``."""
    qr = matrix_to_quaternion(transforms[..., :3, :3])
    t = transforms[..., :3, 3]
    qd = 0.5 * quaternion_multiply(torch.cat([torch.zeros_like(t[..., :1]), t], -1), qr)
    return qr, qd


def dqs_signed_weights(weights: torch.Tensor, qr: torch.Tensor) -> torch.Tensor:
    """``(B, V, J)``: skinning ``weights (V, J)`` times -1 where joint ``j``'s quaternion of
    ``qr (B, J, 4)`` lies in the other hemisphere than that of the vertex's most weighted
    joint (DQS blends within one hemisphere). Piecewise constant: no gradient flows."""
    pivot = weights.argmax(1)  # (V,)
    dots = qr @ qr.transpose(-1, -2)  # (B, J, J) quaternion dot products
    sign = torch.where(dots[:, pivot] < 0, -1.0, 1.0).to(qr.dtype)  # (B, V, J)
    return weights[None] * sign


def dq_apply(br: torch.Tensor, bd: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Points ``x (..., 3)`` moved by blended dual quaternions ``br, bd (..., 4)``
    (normalised here: DQS's last step)."""
    n = torch.linalg.vector_norm(br, dim=-1, keepdim=True).clamp_min(1e-12)
    br, bd = br / n, bd / n
    w, v = br[..., :1], br[..., 1:]
    dw, dv = bd[..., :1], bd[..., 1:]
    rotated = x + 2 * torch.cross(v, torch.cross(v, x, dim=-1) + w * x, dim=-1)
    return rotated + 2 * (w * dv - dw * v + torch.cross(v, dv, dim=-1))


def dq_apply_jacobian(br: torch.Tensor, bd: torch.Tensor, x: torch.Tensor):
    """:func:`dq_apply` and its derivatives in closed form: ``p (..., 3)``, ``dp/d(br, bd)
    (..., 3, 8)`` and ``dp/dx (..., 3, 3)`` (the rotation). With ``r = br / |br|``,
    ``d = bd / |br|`` (``(w, v)`` and ``(dw, dv)``): ``p = R(r) x + 2 (w dv - dw v + v x dv)``;
    ``dr/dbr = (I - r r^T) / |br|``, ``dd/dbr = -d r^T / |br|``, ``dd/dbd = I / |br|``."""
    n = torch.linalg.vector_norm(br, dim=-1, keepdim=True).clamp_min(1e-12)
    r, d = br / n, bd / n
    w, v, dw, dv = r[..., :1], r[..., 1:], d[..., :1], d[..., 1:]
    eye = torch.eye(3, dtype=x.dtype, device=x.device).expand(*x.shape[:-1], 3, 3)
    V, Xc, Dv = _cross_matrix(v), _cross_matrix(x), _cross_matrix(dv)
    vx = torch.cross(v, x, dim=-1)
    rot = eye + 2 * (V @ V) + 2 * w[..., None] * V  # dp/dx
    outer = lambda a, b: a[..., :, None] * b[..., None, :]  # noqa: E731
    dp_dw = 2 * vx + 2 * dv
    dp_dv = (2 * (outer(v, x) + (v * x).sum(-1)[..., None, None] * eye - 2 * outer(x, v))
             - 2 * w[..., None] * Xc - 2 * dw[..., None] * eye - 2 * Dv)  # fmt: skip
    dp_dr = torch.cat([dp_dw[..., None], dp_dv], -1)  # (..., 3, 4)
    dp_dd = torch.cat([-2 * v[..., None], 2 * (w[..., None] * eye + V)], -1)  # (..., 3, 4)
    eye4 = torch.eye(4, dtype=x.dtype, device=x.device)
    n4 = n[..., None]
    d_br = (dp_dr @ (eye4 - outer(r, r)) - dp_dd @ outer(d, r)) / n4
    return dq_apply(br, bd, x), torch.cat([d_br, dp_dd / n4], -1), rot


def dqs(verts: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Dual-quaternion skinning (Kavan et al. 2007), same interface as :func:`lbs`.

    Each skinning transform becomes a unit dual quaternion; per vertex the joints'
    quaternions are brought into the hemisphere of the vertex's most weighted joint,
    blended linearly, normalised, and applied. Rigid transforms are kept rigid, so bends
    and twists keep their volume where LBS collapses them.
    """
    if verts.dim() == 2:
        verts = verts[None].expand(transforms.shape[0], -1, -1)
    qr, qd = dual_quaternions(transforms)  # (B, J, 4) each
    ws = dqs_signed_weights(weights, qr)  # (B, V, J)
    br = torch.einsum("bvj,bjk->bvk", ws, qr)
    bd = torch.einsum("bvj,bjk->bvk", ws, qd)
    return dq_apply(br, bd, verts)


SKINNING = {"lbs": lbs, "dqs": dqs}


def check_skinning(method: str) -> str:
    """``method`` if it names a skinning method of :data:`SKINNING`, else :class:`InputError`."""
    if method not in SKINNING:
        raise InputError(f"unknown skinning method {method!r} (use 'lbs' or 'dqs')", "skinning")
    return method


def skin(verts, weights, transforms, method: str = "lbs") -> torch.Tensor:
    """Skin with ``method`` (``"lbs"`` or ``"dqs"``); see :func:`lbs`."""
    return SKINNING[check_skinning(method)](verts, weights, transforms)


def pose_mesh(hand_tensors: dict, rotations: torch.Tensor, root: torch.Tensor | None = None,
              verts: torch.Tensor | None = None, method: str = "lbs") -> torch.Tensor:
    """Pose a template: ``hand_tensors`` from :meth:`HandModel.tensors`, ``rotations
    (B, J, 3, 3)`` local; ``verts`` overrides the rest vertices (``(V, 3)`` or ``(B, V, 3)``).
    Returns ``(B, V, 3)``."""
    G = forward_kinematics(rotations, hand_tensors["bind"], hand_tensors["parents"], root)
    A = skinning_transforms(G, hand_tensors["bind"])
    v = hand_tensors["verts"] if verts is None else verts
    return skin(v, hand_tensors["weights"], A, method)


def quat_outer_to_matrix() -> torch.Tensor:
    """``(16, 9)``: flattened ``q q^T`` (w, x, y, z) of a unit quaternion -> its flattened
    rotation matrix (row-major). Each entry of R is a quadratic form in q."""
    w, x, y, z = range(4)
    M = np.zeros((4, 4, 9))
    terms = {  # R_rc = sum coef * q_i q_j
        0: [(w, w, 1), (x, x, 1), (y, y, -1), (z, z, -1)],
        1: [(x, y, 2), (w, z, -2)],
        2: [(x, z, 2), (w, y, 2)],
        3: [(x, y, 2), (w, z, 2)],
        4: [(w, w, 1), (x, x, -1), (y, y, 1), (z, z, -1)],
        5: [(y, z, 2), (w, x, -2)],
        6: [(x, z, 2), (w, y, -2)],
        7: [(y, z, 2), (w, x, 2)],
        8: [(w, w, 1), (x, x, -1), (y, y, -1), (z, z, 1)],
    }
    for k, lst in terms.items():
        for i, j, c in lst:
            M[i, j, k] += c
    return torch.as_tensor(M.reshape(16, 9))


def axis_angle_right_jacobian(v: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` axis-angle vectors -> ``(..., 3, 3)`` the right Jacobian ``J_r`` of the
    exponential map: ``exp(v + dv) = exp(v) exp(J_r(v) dv)`` to first order, ``J_r = I - b K
    + c K^2`` (``K`` the cross-product matrix of ``v``, ``b = (1 - cos t) / t^2``,
    ``c = (t - sin t) / t^3``; Taylor series below ``t = 1e-4``). With it a derivative taken
    with respect to a rotation's right increment (``R exp(d)``, d at 0) becomes one with
    respect to the axis-angle vector of :func:`axis_angle_to_matrix`."""
    t2 = (v * v).sum(-1)[..., None, None]
    small = t2 < 1e-8
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = t2s.sqrt()
    b = torch.where(small, 0.5 - t2 / 24, (1 - torch.cos(t)) / t2s)
    c = torch.where(small, 1.0 / 6 - t2 / 120, (t - torch.sin(t)) / (t2s * t))
    K = _cross_matrix(v)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand_as(K)
    return eye - b * K + c * (K @ K)


def kabsch_rotation(H: torch.Tensor) -> torch.Tensor:
    """The rotation ``Q (..., 3, 3)`` maximising ``tr(Q H)`` for ``H (..., 3, 3) = sum_i b_i
    x_i^T`` (both point sets centred): Q maps the b_i onto the x_i, det Q = +1 (Kabsch's SVD
    solution; the reference for :func:`dhmlite.pose.solver.horn_outer`'s palm fit)."""
    U, _, Vh = torch.linalg.svd(H)
    V = Vh.transpose(-1, -2)
    d = torch.sign(torch.linalg.det(V @ U.transpose(-1, -2)))
    d = torch.where(d == 0, torch.ones_like(d), d)
    V = torch.cat([V[..., :2], V[..., 2:] * d[..., None, None]], -1)
    return V @ U.transpose(-1, -2)
