"""The real-time decode path: keypoints -> pose -> vertices, with everything constant baked.

:class:`FastDecoder` computes exactly what :class:`~dhmlite.model.decoder.Decoder` computes
(LBS skinning), rearranged for inference:

- the identity corrective ``D_id(alpha)`` and the pose MLP's output bias are added to the
  template once (``rest``); the pose corrective's last layer then writes the corrected
  rest mesh directly: ``x = rest + relu(q W1^T + b1) W2^T`` is one ``addmm``;
- joints are stored in tree-level order, so forward kinematics is one batched product per
  level of the tree (5 for a hand) on contiguous slices, no gathers or scatters;
- a quaternion's rotation matrix is linear in its outer product ``q q^T``, so the 22
  rotations come from one ``(16, 9)`` product instead of a dozen elementwise ops;
- LBS blends the 22 skinning transforms per vertex with one ``(V, J) x (J, 12)`` product
  and applies them with four fused multiply-adds; all large intermediates live in
  workspaces allocated once per batch size (no allocator round trips per call).

Call ``fast(quaternions (B, 22, 4), root=None, out=None) -> (B, V, 3)`` mm, or
``fast.from_keypoints(keypoints (B, 21, 3))`` for the whole path (needs the pose solver
of :mod:`dhmlite.model.pose`). Inference only: no autograd, float32 (or bf16 weights for
the pose corrective's big layer, ``precision="bf16"``), on the decoder's device.
Not thread-safe: one FastDecoder per thread (workspaces are shared between calls).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from dhmlite.checks import check_shape
from dhmlite.errors import InputError
from dhmlite.hand import JOINT_NAMES, PARENTS, HandModel, tree_levels

PRECISIONS = ("fp32", "bf16")


def _quat_outer_to_matrix() -> torch.Tensor:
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


@dataclass(frozen=True)
class _Level:
    start: int  # first joint of this level (level order)
    stop: int
    parent: int | None  # previous level's slice start when the parents are its joints in order
    parent_index: torch.Tensor | None  # else indices (level order) of the parents


def _level_plan(parents) -> tuple[np.ndarray, list[_Level]]:
    """Joint order sorted by tree depth (``perm[i]`` = original index of level-order joint
    ``i``) and, per level after the root's, where its parents are."""
    parents = np.asarray(parents, dtype=np.int64)
    levels = tree_levels(parents)
    if len(levels[0]) != 1:
        raise InputError(f"expected one root joint, got {len(levels[0])}", "parents")
    perm = np.concatenate(levels)
    where = np.empty_like(perm)
    where[perm] = np.arange(len(perm))
    plan, start = [], 1
    prev = (0, 1)
    for lv in levels[1:]:
        p = where[parents[lv]]
        stop = start + len(lv)
        if len(p) <= prev[1] - prev[0] and np.array_equal(p, np.arange(prev[0], prev[0] + len(p))):
            plan.append(_Level(start, stop, int(prev[0]), None))
        else:
            plan.append(_Level(start, stop, None, torch.as_tensor(p)))
        prev = (start, stop)
        start = stop
    return perm, plan


class FastDecoder(nn.Module):
    """A decoder baked for inference (see the module docstring).

    Build it with :meth:`from_decoder`. Buffers (level order of joints, ``perm``):
    ``rest (3V,)`` template + identity corrective + pose-MLP output bias, mm;
    ``w1t (4J, H)`` and ``b1 (H,)`` the pose MLP's first layer (rows in level order);
    ``w2t (H, 3V)`` its last layer (float32 or bfloat16); ``bind_local (J, 4, 4)``;
    ``bind_inv (J, 4, 4)``; ``weights (V, J)``; ``quat_to_rot (16, 9)``.
    """

    def __init__(self, rest, w1t, b1, w2t, bind_local, bind_inv, weights, parents, faces,
                 bone_lengths, precision: str = "fp32"):
        super().__init__()
        if precision not in PRECISIONS:
            raise InputError(f"expected one of {PRECISIONS}, got {precision!r}", "precision")
        self.precision = precision
        parents = np.asarray(parents, dtype=np.int64)
        perm, self._plan = _level_plan(parents)
        self.n_joints = len(parents)
        self.n_verts = int(rest.numel() // 3)
        dt = rest.dtype
        p = torch.as_tensor(perm)
        self.register_buffer("perm", p)
        self.register_buffer("rest", rest.reshape(-1).clone())
        self.has_pose = w2t is not None
        if self.has_pose:
            H = w2t.shape[0]
            self.register_buffer("w1t", w1t.view(self.n_joints, 4, H)[p].reshape(-1, H).contiguous())
            self.register_buffer("b1", b1.clone())
            w2t = w2t.contiguous()
            self.register_buffer("w2t", w2t.to(torch.bfloat16) if precision == "bf16" else w2t)
        self.register_buffer("bind_local", bind_local[p].contiguous())
        self.register_buffer("bind_inv", bind_inv[p].contiguous())
        self.register_buffer("weights", weights[:, p].contiguous())
        self.register_buffer("quat_to_rot", _quat_outer_to_matrix().to(dt))
        self.register_buffer("faces", torch.as_tensor(faces, dtype=torch.int64))
        self.register_buffer("bone_lengths", torch.as_tensor(bone_lengths, dtype=dt))
        self._parents = parents
        self._ws: dict = {}
        self._solver = None

    # ------------------------------------------------------------------ building
    @classmethod
    @torch.no_grad()
    def from_decoder(cls, decoder, precision: str = "fp32") -> FastDecoder:
        """Bake a :class:`~dhmlite.model.decoder.Decoder` (LBS skinning only).

        ``precision``: ``"fp32"`` (exact up to float32 rounding) or ``"bf16"`` (the pose
        corrective's last layer in bfloat16; use :func:`precision_error` to see how far
        the vertices move — it is fast at batch 64 with AMX, not at batch 1).
        """
        if getattr(decoder.spec, "skinning", "lbs") != "lbs":
            raise InputError(f"the fast path does LBS only; this decoder skins with "
                             f"{decoder.spec.skinning!r} (use the Decoder itself)", "decoder")
        dt = decoder.template.dtype
        rest = decoder.template.detach().clone()
        idc = decoder.identity_corrective()
        if idc is not None:
            rest = rest + idc.detach()
        w1t = b1 = w2t = None
        if decoder.pose_mlp is not None:
            first, last = decoder.pose_mlp[0], decoder.pose_mlp[2]
            w1t = first.weight.detach().t().contiguous()
            b1 = first.bias.detach().clone()
            w2t = last.weight.detach().t().contiguous()
            rest = rest + last.bias.detach().view(-1, 3)
        fast = cls(rest.to(dt), w1t, b1, w2t, decoder.bind_local.detach(), decoder.bind_inv.detach(),
                   decoder.weights.detach(), decoder.parents.cpu().numpy(), decoder.faces,
                   decoder.bone_lengths.detach(), precision)
        return fast.to(decoder.template.device).eval()

    # ------------------------------------------------------------------ workspaces
    def _workspace(self, B: int, device) -> dict:
        key = (B, device)
        ws = self._ws.get(key)
        if ws is None:
            if len(self._ws) >= 4:  # keep the few batch sizes in use
                self._ws.pop(next(iter(self._ws)))
            J, V, dt = self.n_joints, self.n_verts, self.rest.dtype
            hom = torch.zeros(B, J, 4, 4, dtype=dt, device=device)
            hom[..., 3, 3] = 1
            ws = {
                "hom": hom,  # [R 0; 0 1]
                "local": torch.empty(B, J, 4, 4, dtype=dt, device=device),
                "glob": torch.empty(B, J, 4, 4, dtype=dt, device=device),
                "skin": torch.empty(B, J, 4, 4, dtype=dt, device=device),
                "x": torch.empty(B, 3 * V, dtype=dt, device=device),
                "blend": torch.empty(B, V, 12, dtype=dt, device=device),
            }
            self._ws[key] = ws
        return ws

    # ------------------------------------------------------------------ decoding
    @torch.inference_mode()
    def forward(self, quaternions: torch.Tensor, root: torch.Tensor | None = None,
                out: torch.Tensor | None = None) -> torch.Tensor:
        """Decode poses: ``quaternions (B, J, 4)`` (w, x, y, z; normalised here), optional
        ``root (B, 3)`` mm (None: the wrist stays at its bind position), optional ``out
        (B, V, 3)`` to write into. Returns ``(B, V, 3)`` posed vertices, mm, float32."""
        check_shape(quaternions, ("B", self.n_joints, 4), "quaternions")
        B = quaternions.shape[0]
        if root is not None:
            check_shape(root, (B, 3), "root")
        if out is not None:
            check_shape(out, (B, self.n_verts, 3), "out")
        return self._decode(quaternions, root, out)

    def _decode(self, quaternions, root, out):
        B, J, V = quaternions.shape[0], self.n_joints, self.n_verts
        dt, dev = self.rest.dtype, self.rest.device
        ws = self._workspace(B, dev)
        q = quaternions.to(device=dev, dtype=dt).index_select(1, self.perm)
        q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min_(1e-12)
        # corrected rest mesh x = rest + pose corrective (the bias is in rest)
        x = ws["x"]
        if self.has_pose:
            pv = torch.where(q[..., :1] < 0, -q, q).view(B, 4 * J)
            h = torch.addmm(self.b1, pv, self.w1t).relu_()
            if self.w2t.dtype == dt:
                torch.addmm(self.rest, h, self.w2t, out=x)
            else:
                torch.add(self.rest, torch.mm(h.to(self.w2t.dtype), self.w2t), out=x)
        else:
            x.copy_(self.rest.expand(B, -1))
        # local rotations from q q^T, then posed local transforms bind_local @ [R 0; 0 1]
        hom = ws["hom"]
        outer = (q[..., :, None] * q[..., None, :]).view(B * J, 16)
        hom[..., :3, :3] = torch.mm(outer, self.quat_to_rot).view(B, J, 3, 3)
        local = torch.matmul(self.bind_local, hom, out=ws["local"])
        if root is not None:
            local[:, 0, :3, 3] = root.to(device=dev, dtype=dt)
        # forward kinematics, one product per tree level (joints in level order)
        glob = ws["glob"]
        glob[:, 0] = local[:, 0]
        for lv in self._plan:
            if lv.parent is not None:
                par = glob[:, lv.parent:lv.parent + (lv.stop - lv.start)]
            else:
                par = glob.index_select(1, lv.parent_index)
            glob[:, lv.start:lv.stop] = torch.matmul(par, local[:, lv.start:lv.stop])
        skin = torch.matmul(glob, self.bind_inv, out=ws["skin"])
        # LBS: per-vertex blended transform (B, V, 3, 4), applied with 4 multiply-adds
        blend = torch.matmul(self.weights, skin[:, :, :3, :].reshape(B, J, 12), out=ws["blend"])
        T = blend.view(B, V, 3, 4)
        xv = x.view(B, V, 1, 3)
        if out is None:
            out = torch.empty(B, V, 3, dtype=dt, device=dev)
        out.copy_(T[..., 3])
        out.addcmul_(T[..., 0], xv[..., 0])
        out.addcmul_(T[..., 1], xv[..., 1])
        out.addcmul_(T[..., 2], xv[..., 2])
        return out

    # ------------------------------------------------------------------ keypoints
    def pose_solver(self):
        """The :class:`dhmlite.model.pose.PoseSolver` for this decoder's skeleton (built on
        first use, kept on the decoder's device)."""
        if self._solver is None:
            try:
                from dhmlite.model.pose import PoseSolver
            except ImportError:
                raise InputError("the pose solver (dhmlite.model.pose) is not available in this "
                                 "installation", "keypoints") from None
            self._solver = PoseSolver(self.hand()).to(self.rest.device)
        return self._solver

    def solve(self, keypoints: torch.Tensor, side: str = "right"):
        """``keypoints (B, 21, 3)`` mm -> :class:`~dhmlite.model.pose.Pose` (quaternions,
        root) for this decoder: bone lengths normalised to the decoder's."""
        check_shape(keypoints, ("B", 21, 3), "keypoints")
        kp = torch.as_tensor(keypoints).to(device=self.rest.device, dtype=self.rest.dtype)
        return self.pose_solver()(kp, self.bone_lengths, side=side)

    def from_keypoints(self, keypoints: torch.Tensor, out: torch.Tensor | None = None,
                       side: str = "right") -> torch.Tensor:
        """The whole path: ``keypoints (B, 21, 3)`` mm (DeepHandMesh's keypoint order,
        :data:`dhmlite.hand.KEYPOINT_NAMES`) -> ``(B, V, 3)`` posed vertices, mm. A left
        hand (``side="left"``) is mirrored into right-hand space, decoded, mirrored back."""
        with torch.inference_mode():
            pose = self.solve(keypoints, side)
            verts = self._decode(pose.quaternions, pose.root, out)
            if pose.mirrored:
                verts[..., 0].neg_()
            return verts

    def hand(self) -> HandModel:
        """The baked rest mesh (template + identity corrective + bias) as a HandModel in
        the original joint order (NumPy, float64), for exporters."""
        perm = self.perm.cpu().numpy()
        inv = np.empty_like(perm)
        inv[perm] = np.arange(len(perm))
        bind_inv = self.bind_inv.double().cpu().numpy()[inv]
        return HandModel(
            verts=self.rest.view(-1, 3).double().cpu().numpy(), faces=self.faces.cpu().numpy(),
            joint_names=list(JOINT_NAMES) if self.n_joints == len(JOINT_NAMES) else
            [f"joint{j}" for j in range(self.n_joints)],
            parents=self._parents, bind=np.linalg.inv(bind_inv),
            weights=self.weights.double().cpu().numpy()[:, inv],
        )  # fmt: skip

    def extra_repr(self) -> str:
        return f"verts={self.n_verts}, joints={self.n_joints}, precision={self.precision!r}"


@torch.no_grad()
def precision_error(decoder, precision: str = "bf16", n: int = 64, seed: int = 0,
                    angle: float = 0.6) -> dict:
    """How far the ``precision`` fast path moves vertices from the float32 decoder on ``n``
    random poses (each joint rotated by up to ``angle`` rad about a random axis).
    Returns ``{"max_mm", "mean_mm", "corrective_max_mm"}``."""
    gen = torch.Generator().manual_seed(seed)
    q = random_quaternions(n, decoder.n_joints, angle, gen)
    ref = decoder(q)
    got = FastDecoder.from_decoder(decoder, precision)(q)
    err = (got - ref).norm(dim=-1)
    pc = decoder.pose_corrective(q)
    return {"max_mm": float(err.max()), "mean_mm": float(err.mean()),
            "corrective_max_mm": 0.0 if pc is None else float(pc.norm(dim=-1).max())}


def random_quaternions(n: int, joints: int = 22, angle: float = 0.6,
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """``(n, joints, 4)`` unit quaternions (w >= 0): rotations about random axes by angles
    uniform in [0, ``angle``] rad (a plausible spread of hand poses for tests)."""
    axis = torch.randn(n, joints, 3, generator=generator)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    th = torch.rand(n, joints, 1, generator=generator) * angle
    return torch.cat([torch.cos(th / 2), torch.sin(th / 2) * axis], -1)


# ---------------------------------------------------------------------- stand-in template
def stand_in_hand(target_verts: int = 12553, seed: int = 0) -> HandModel:
    """A rigged 22-joint stand-in hand of about ``target_verts`` vertices, for benchmarks
    and tests when no studio template is at hand: a tube along every bone on a fanned
    skeleton (DeepHandMesh's joint frames: -x towards the child), skinning weights from the
    distance to each bone (softmax, kept to the 4 largest, renormalised)."""
    rng = np.random.default_rng(seed)
    J = len(JOINT_NAMES)
    parents = np.array(PARENTS)
    pos = np.zeros((J, 3))
    for d, start in enumerate((1, 6, 10, 14, 18)):
        chain = range(start, 6 if d == 0 else start + 4)
        ang = np.deg2rad(-60 + 25 * d)
        direction = np.array([np.sin(ang), np.cos(ang), 0.0])
        p = np.array([(d - 2) * 18.0, 10.0 if d == 0 else 60.0, 0.0])
        for k, j in enumerate(chain):
            pos[j] = p
            p = p + direction * (40.0 if d == 0 and k == 0 else 30.0 - 4 * k) + rng.normal(0, 0.5, 3)
    child = {j: c for c, j in reversed(list(enumerate(PARENTS))) if j >= 0}
    child[0] = 10
    bind = np.tile(np.eye(4), (J, 1, 1))
    for j in range(J):
        if j in child:
            x = -(pos[child[j]] - pos[j])
            x /= np.linalg.norm(x)
            y = np.cross(x, [0.0, 0.0, 1.0])
            y /= np.linalg.norm(y)
            bind[j, :3, :3] = np.stack([x, y, np.cross(x, y)], 1)
        else:
            bind[j, :3, :3] = bind[parents[j], :3, :3]
        bind[j, :3, 3] = pos[j]
    bones = [(parents[j], j) for j in range(1, J)]
    sides = 24
    rings = max(2, round(target_verts / (len(bones) * sides)))
    t = (np.arange(rings) + 0.5) / rings
    th = 2 * np.pi * np.arange(sides) / sides
    verts, faces = [], []
    for b, (a, c) in enumerate(bones):
        A, C = pos[a], pos[c]
        ax = (C - A) / np.linalg.norm(C - A)
        u = np.cross(ax, [0.0, 0.0, 1.0])
        u /= np.linalg.norm(u)
        w = np.cross(ax, u)
        ring = (np.cos(th)[:, None] * u + np.sin(th)[:, None] * w) * (8.0 if a else 12.0)
        verts.append((A + t[:, None, None] * (C - A) + ring[None]).reshape(-1, 3))
        r, s = np.meshgrid(np.arange(rings - 1), np.arange(sides), indexing="ij")
        i00 = b * rings * sides + r * sides + s
        i01 = b * rings * sides + r * sides + (s + 1) % sides
        i10, i11 = i00 + sides, i01 + sides
        faces.append(np.stack([np.stack([i00, i10, i11], -1), np.stack([i00, i11, i01], -1)], 2).reshape(-1, 3))
    verts = np.concatenate(verts)
    faces = np.concatenate(faces)
    # distance of every vertex to every bone segment -> joint weights (the bone's child end)
    A = pos[[a for a, _ in bones]]
    C = pos[[c for _, c in bones]]
    d = C - A
    s = np.clip(np.einsum("vbk,bk->vb", verts[:, None] - A[None], d) / (d * d).sum(1), 0, 1)
    dist = np.linalg.norm(verts[:, None] - (A[None] + s[..., None] * d[None]), axis=-1)
    logits = -(dist / 6.0) ** 2
    wb = np.exp(logits - logits.max(1, keepdims=True))
    weights = np.zeros((len(verts), J))
    np.add.at(weights.T, np.array([a for a, _ in bones]), wb.T)  # a bone moves with its parent joint
    top = np.argsort(-weights, axis=1)[:, 4:]
    np.put_along_axis(weights, top, 0.0, axis=1)
    weights /= weights.sum(1, keepdims=True)
    return HandModel(verts, faces, list(JOINT_NAMES), parents, bind, weights).validate("stand-in hand")
