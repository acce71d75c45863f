"""The real-time decode path: keypoints -> pose -> vertices, with everything constant baked.

:class:`FastDecoder` computes exactly what :class:`~dhmlite.model.decoder.Decoder` computes
(LBS or dual-quaternion skinning), rearranged for inference:

- the identity corrective ``D_id(alpha)`` and the pose MLP's output bias are added to the
  template once (``rest``); the pose corrective's last layer then writes the corrected
  rest mesh directly: ``x = rest + relu(q W1^T + b1) W2^T`` is one ``addmm``;
- joints are stored in tree-level order, so forward kinematics is one batched product per
  level of the tree (5 for a hand) on contiguous slices, no gathers or scatters;
- a quaternion's rotation matrix is linear in its outer product ``q q^T``, so the 22
  joints' transforms (each rotation about its joint's bind position) come from one batched
  ``(16, 16)`` product instead of a dozen elementwise ops;
- LBS blends the 22 skinning transforms per vertex with one ``(V, J) x (J, 12)`` product
  and applies them with three fused multiply-adds (the translation is the first one's
  addend); all large intermediates live in workspaces allocated once per batch size (no
  allocator round trips per call);
- int8 weights are prepacked for fbgemm (small batches) and for oneDNN (from
  :data:`INT8_ONEDNN_BATCH` frames on: AMX where the CPU has it);
- :meth:`FastDecoder.from_keypoints` runs the pose solve (some 70 small ops) as a
  TorchScript graph traced once per batch size, so Python does not run between the ops.

The real-time path (``fast(...)``, in place, in workspaces) and
:meth:`FastDecoder.decode_functional` (no in-place ops, for tracers and ONNX) share the
forward kinematics (:func:`chain_transforms`) and the skinning (:func:`blend_skin`); both
are tested against :mod:`dhmlite.rig.kinematics`, the reference.

Call ``fast(quaternions (B, 22, 4), root=None, out=None) -> (B, V, 3)`` mm, or
``fast.from_keypoints(keypoints (B, 21, 3))`` for the whole path (needs the pose solver
of :mod:`dhmlite.pose.solver`). Inference only: no autograd, float32 (or bf16 or int8
weights for the pose corrective's big layer, ``precision="bf16"|"int8"|"int8w"``), on
the decoder's device.
Not thread-safe: one FastDecoder per thread (workspaces are shared between calls).
"""

from __future__ import annotations

import contextlib
import functools
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from dhmlite.checks import check_shape
from dhmlite.errors import InputError
from dhmlite.rig.hand import JOINT_NAMES, PARENTS, HandModel, tree_levels
from dhmlite.rig.kinematics import matrix_to_quaternion, quat_outer_to_matrix, quaternion_multiply
from dhmlite.rig.skeleton import bind_frames, frame_child
from dhmlite.runtime import PRECISIONS
from dhmlite.threads import torch_threads

#: Run :meth:`FastDecoder.from_keypoints`'s pose solve as a TorchScript graph
#: (:meth:`FastDecoder.solve_graph`); False: the eager solve.
TRACE_SOLVE = True
#: Up to this batch size :meth:`FastDecoder.from_keypoints` runs the pose solve on one
#: thread (torch's pool set to 1 for the solve and back): its hundreds of tiny ops each
#: cost more to hand to a second thread than they take (a 9 x 9 Cholesky factorisation,
#: 7.8 us on one thread, took 37 us on two with passive OpenMP workers; 2-core AMD EPYC).
SOLVE_ONE_THREAD_BATCH = 16
#: Frames skinned together: their blended transforms (8 x 12 x V floats, 4.8 MB for the
#: studio's 12.5k vertices) stay in cache between the product and the multiply-adds.
#: Measured on 2 cores at batch 64: 0.080 ms per frame against 0.099 for the whole batch
#: at once (bench/decode.py).
LBS_CHUNK = 8
#: From this batch size on, the int8 pose corrective runs on oneDNN's kernel (AMX where the
#: CPU has it) instead of fbgemm's. Measured on the 2-core test machine (Sapphire Rapids),
#: ms per frame for the 256 x 37,536 layer: fbgemm 0.047 / 0.035 / 0.026 at batch 8 / 16 /
#: 64, oneDNN 0.057 / 0.031 / 0.012; at batch 1, 0.265 against 0.285.
INT8_ONEDNN_BATCH = 16


@functools.cache
def int8_weight_kernel() -> bool:
    """Whether this torch has ``torch._weight_int8pack_mm`` on the CPU (int8 weights,
    bfloat16 activations: the weight-only kernel that LLM decoding on CPUs uses)."""
    if not hasattr(torch, "_weight_int8pack_mm"):
        return False
    try:
        x = torch.ones(1, 32, dtype=torch.bfloat16)
        y = torch._weight_int8pack_mm(x, torch.ones(8, 32, dtype=torch.int8), torch.ones(8, dtype=torch.bfloat16))
        return bool(torch.all(y == 32))
    except RuntimeError:
        return False


def _quantize_rows(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(N, K)`` float weights -> ``int8 (N, K)`` and ``scales (N,)`` float32: symmetric
    per-output-channel (per-row) quantisation, ``w ~ q * scale``, ``|q| <= 127``."""
    scale = (w.abs().amax(1) / 127.0).clamp_min(1e-12).float()
    q = torch.round(w.float() / scale[:, None]).clamp_(-127, 127).to(torch.int8).contiguous()
    return q, scale


@functools.cache
def int8_reduce_range() -> bool:
    """Whether dynamic int8 must quantise its activations to 7 bits (``reduce_range``).

    Without VNNI, fbgemm multiplies uint8 by int8 with ``vpmaddubsw``, whose int16 pair
    sums saturate: on a Skylake-class Xeon (AVX-512, no VNNI) full-range activations moved
    vertices by up to 0.14 mm. 7-bit activations cannot saturate it. CPUs that list
    ``avx512_vnni``, ``avx_vnni`` or ``amx_int8`` (Linux's /proc/cpuinfo) keep 8 bits;
    where the flags cannot be read, 7 bits (safe everywhere)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        return True
    return not {"avx512_vnni", "avx_vnni", "amx_int8"} & set(flags)


def _pack_int8(q: torch.Tensor, scale: torch.Tensor, engines=("x86", "fbgemm", "onednn")):
    """Prepacked weights for ``torch.ops.quantized.linear_dynamic`` (uint8 activations
    quantised per call, int8 weights per output channel, int32 accumulation), for the first
    of ``engines`` that this torch supports (``x86``/``fbgemm``: fbgemm's AVX2/AVX-512
    kernels; ``onednn``: oneDNN's, with AMX where the CPU has it). None if none is."""
    import warnings

    engine = torch.backends.quantized.engine
    want = next((e for e in engines if e in torch.backends.quantized.supported_engines), None)
    if want is None:
        return None
    try:
        torch.backends.quantized.engine = want
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # quantized tensor constructors are deprecated
            qw = torch._make_per_channel_quantized_tensor(q.cpu(), scale.double().cpu(),
                                                          torch.zeros(len(scale), dtype=torch.long), 0)
            return torch.ops.quantized.linear_prepack(qw, None)
    finally:
        torch.backends.quantized.engine = engine


@dataclass(frozen=True)
class _Level:
    start: int  # first joint of this level (level order)
    stop: int
    parent_index: torch.Tensor | None  # indices of the parents within the previous level;
    # None when they are its first ``stop - start`` joints in order (a plain slice)


def _level_plan(parents) -> tuple[np.ndarray, list[_Level]]:
    """Joint order sorted by tree depth (``perm[i]`` = original index of level-order joint
    ``i``) and, per level after the root's, where its parents are in the previous level."""
    parents = np.asarray(parents, dtype=np.int64)
    levels = tree_levels(parents)
    if len(levels[0]) != 1:
        raise InputError(f"expected one root joint, got {len(levels[0])}", "parents")
    perm = np.concatenate(levels)
    where = np.empty_like(perm)
    where[perm] = np.arange(len(perm))
    plan, start, prev_start = [], 1, 0
    for lv in levels[1:]:
        p = where[parents[lv]] - prev_start  # a parent is one level up: in the previous level
        stop = start + len(lv)
        plan.append(_Level(start, stop, None if np.array_equal(p, np.arange(len(p))) else torch.as_tensor(p)))
        prev_start, start = start, stop
    return perm, plan


def chain_transforms(C: torch.Tensor, plan: list[_Level], out: torch.Tensor | None = None) -> torch.Tensor:
    """Forward kinematics on skinning transforms, one batched product per tree level:
    ``A_root = C_root``, ``A_j = A_parent(j) @ C_j``.

    ``C (J, B, 4, 4)``: per joint (level order, :func:`_level_plan`) its rotation about its
    bind position in world space (:meth:`FastDecoder.conjugations`). Returns ``A (J, B, 4,
    4)``, the skinning transforms (:func:`dhmlite.rig.kinematics.skinning_transforms` of
    :func:`~dhmlite.rig.kinematics.forward_kinematics`, in level order). ``out (J, B, 4,
    4)``: written in place and returned (the real-time path's workspace); None: the
    levels are concatenated, no in-place op (what tracers and exporters need).
    """
    done = [C[:1] if out is None else out[:1].copy_(C[:1])]
    for lv in plan:
        prev = done[-1]
        par = prev[:lv.stop - lv.start] if lv.parent_index is None else prev.index_select(0, lv.parent_index)
        done.append(torch.matmul(par, C[lv.start:lv.stop], out=None if out is None else out[lv.start:lv.stop]))
    return torch.cat(done) if out is None else out


def blend_skin(a12: torch.Tensor, weights_t: torch.Tensor, x: torch.Tensor, blend: torch.Tensor | None = None,
               soa: torch.Tensor | None = None) -> torch.Tensor:
    """Linear blend skinning, component-major (:func:`dhmlite.rig.kinematics.lbs`):
    ``a12 (C * 12, J)`` each frame's skinning transforms' top 3 x 4 rows, row-major, frame
    by frame (:func:`_top_rows`); ``weights_t (J, V)``; ``x (C, 3V)`` rest vertices, x of
    every vertex, then y, then z; mm. Returns ``(C, 3, V)`` posed vertices, mm: the blended
    transforms as one 2D product, applied with three multiply-adds (the translation is the
    first one's addend). ``blend (C * 12, V)``, ``soa (C, 3, V)``: workspaces to write
    into (None: allocated; no in-place op on inputs either way)."""
    C, V = x.shape[0], weights_t.shape[1]
    T = torch.mm(a12, weights_t, out=blend).view(C, 3, 4, V)
    xs = x.view(C, 1, 3, V)
    acc = torch.addcmul(T[:, :, 3], T[:, :, 0], xs[:, :, 0], out=soa)
    acc = torch.addcmul(acc, T[:, :, 1], xs[:, :, 1], out=soa)
    return torch.addcmul(acc, T[:, :, 2], xs[:, :, 2], out=soa)


def _top_rows(A: torch.Tensor) -> torch.Tensor:
    """``A (J, B, 4, 4)`` -> ``(B * 12, J)``: rows 0-2 of each frame's transforms, what
    :func:`blend_skin` takes."""
    J, B = A.shape[:2]
    return A[..., :3, :].permute(1, 2, 3, 0).reshape(B * 12, J)


def _conjugation_maps(bind: np.ndarray) -> np.ndarray:
    """``(J, 16, 16)``: flattened ``q_j q_j^T`` -> ``C_j = bind_j [R(q_j) 0; 0 1]
    bind_j^-1`` (row-major 4 x 4), exact for unit quaternions.

    ``C_j`` is joint j's rotation expressed in world space about its bind position; the
    skinning transforms then follow the tree as ``A_j = A_parent(j) @ C_j`` (because
    ``bind_parent @ bind_local_j = bind_j``), so FK runs directly on skinning transforms
    (:func:`chain_transforms`). The constant entries (the translations' ``pos`` terms, the
    bottom row's 1) come from ``ww + xx + yy + zz = 1``.
    """
    M = quat_outer_to_matrix().numpy().reshape(16, 3, 3)
    Rb = bind[:, :3, :3]
    pos = bind[:, :3, 3]
    rot = np.einsum("pbd,jab,jcd->jpac", M, Rb, Rb)  # (J, 16, 3, 3)
    diag = np.zeros(16)
    diag[[0, 5, 10, 15]] = 1.0
    trans = diag[None, :, None] * pos[:, None, :] - np.einsum("jpac,jc->jpa", rot, pos)
    top = np.concatenate([rot, trans[..., None]], -1)  # (J, 16, 3, 4)
    bottom = np.zeros((len(bind), 16, 1, 4))
    bottom[:, :, 0, 3] = diag
    return np.concatenate([top, bottom], 2).reshape(len(bind), 16, 16)


class FastDecoder(nn.Module):
    """A decoder baked for inference (see the module docstring).

    Build it with :meth:`from_decoder`. Joints are kept in tree-level order (``perm``),
    vertex coordinates component-major (x of every vertex, then y, then z). Buffers:
    ``rest (3V,)`` template + identity corrective + pose-MLP output bias (with
    ``pose_input="relative"``, less the MLP's value at rest), mm;
    ``w1t (4J, H)``, ``b1 (H,)`` the pose MLP's first layer; ``w2t (H, 3V)`` its last
    layer (float32; bfloat16 is stored transposed, ``(3V, H)``; int8 too, with
    ``w2_scale (3V,)``, and prepacked for fbgemm and oneDNN on the CPU); ``conj (J, 16, 16)`` see :func:`_conjugation_maps`;
    ``weights_t (J, V)``; ``bind (J, 4, 4)`` (original order, for :meth:`hand`).
    """

    def __init__(self, rest, w1t, b1, w2t, bind, weights, parents, faces, bone_lengths,
                 precision: str = "fp32", joint_names=None, pose_solve: str = "closed",
                 skinning: str = "lbs"):  # fmt: skip
        super().__init__()
        if precision not in PRECISIONS:
            raise InputError(f"expected one of {PRECISIONS}, got {precision!r}", "precision")
        if skinning not in ("lbs", "dqs"):
            raise InputError(f"expected 'lbs' or 'dqs', got {skinning!r}", "skinning")
        self.precision = precision
        self.skinning = skinning
        self._pose_solve = "closed"
        parents = np.asarray(parents, dtype=np.int64)
        perm, self._plan = _level_plan(parents)
        self.n_joints = J = len(parents)
        self.n_verts = V = int(rest.numel() // 3)
        dt = rest.dtype
        p = torch.as_tensor(perm)
        soa = torch.arange(3 * V).view(V, 3).t().reshape(-1)  # interleaved -> component-major
        self.register_buffer("perm", p)
        self.register_buffer("rest", rest.reshape(-1)[soa].contiguous())
        self.has_pose = w2t is not None
        if self.has_pose:
            H = w2t.shape[0]
            self.register_buffer("w1t", w1t.view(J, 4, H)[p].reshape(-1, H).contiguous())
            self.register_buffer("b1", b1.clone())
            w2t = w2t[:, soa].contiguous()
            if precision == "bf16":  # row-major (3V, H): oneDNN's bf16 gemv/gemm want it so
                w2t = w2t.t().contiguous().to(torch.bfloat16)
            self._w2_packed = self._w2_packed_large = None
            if precision in ("int8", "int8w"):  # (3V, H) int8 + per-row scales
                w2t, w2_scale = _quantize_rows(w2t.t())
                self.register_buffer("w2_scale", w2_scale)
                if precision == "int8" and w2t.device.type == "cpu":  # prepacked for fbgemm
                    self._w2_packed = _pack_int8(w2t, w2_scale)
                    if self._w2_packed is None:
                        raise InputError("this torch build has no x86/fbgemm/onednn quantized engine",
                                         "precision")
                    self._w2_packed_large = _pack_int8(w2t, w2_scale, ("onednn",))  # None without oneDNN
                if precision == "int8w":
                    if not int8_weight_kernel():
                        raise InputError("this torch has no CPU torch._weight_int8pack_mm "
                                         "(torch >= 2.3); use precision 'int8'", "precision")  # fmt: skip
                    self.register_buffer("w2_scale_bf16", w2_scale.to(torch.bfloat16))
            self.register_buffer("w2t", w2t)
        bind64 = torch.as_tensor(bind, dtype=torch.float64).cpu()
        self.register_buffer("bind", bind64.to(dt))
        self.register_buffer("conj", torch.as_tensor(_conjugation_maps(bind64.numpy()[perm])).to(dt))
        self.register_buffer("root_bind", bind64[perm[0], :3, 3].to(dt))
        self.register_buffer("weights_t", weights[:, p].t().contiguous())
        if skinning == "dqs":  # (V, J) weights in level order, each vertex's heaviest joint, and
            # the (pivot, joint) pairs that share a vertex: where a frame can need a sign flip
            wl = weights[:, p].contiguous()
            pivot = wl.argmax(1)
            pairs = torch.unique(torch.stack([pivot.repeat_interleave(wl.shape[1]),
                                              torch.arange(wl.shape[1]).repeat(wl.shape[0])], 1)[wl.reshape(-1) > 0],
                                 dim=0)  # fmt: skip
            self.register_buffer("dqs_weights", wl)
            self.register_buffer("dqs_pivot", pivot)
            self.register_buffer("dqs_pairs", pairs[pairs[:, 0] != pairs[:, 1]].contiguous())
        self.register_buffer("faces", torch.as_tensor(faces, dtype=torch.int64))
        self.register_buffer("bone_lengths", torch.as_tensor(bone_lengths, dtype=dt))
        self._parents = parents
        self.joint_names = list(joint_names) if joint_names is not None else (
            list(JOINT_NAMES) if J == len(JOINT_NAMES) else [f"joint{j}" for j in range(J)])
        self._ws: dict = {}
        self._solver = None
        self._pose_library = None
        self._graphs: dict = {}
        self._trace_failed = False
        self.pose_solve = pose_solve

    # ------------------------------------------------------------------ building
    @classmethod
    @torch.no_grad()
    def from_decoder(cls, decoder, precision: str = "fp32", pose_solve: str = "closed") -> FastDecoder:
        """Bake a :class:`~dhmlite.model.decoder.Decoder` (LBS, or dual-quaternion
        skinning: :func:`dhmlite.rig.kinematics.dqs` on the chained transforms).

        ``pose_solve``: how :meth:`from_keypoints` and :meth:`solve` solve poses
        (:attr:`pose_solve`).

        ``precision``: ``"fp32"`` (exact up to float32 rounding), ``"bf16"`` (the pose
        corrective's last layer in bfloat16; it pays at large batches, with AMX) or
        ``"int8"`` (that layer's weights int8 per output channel, its input quantised to
        uint8 per call, ``torch.ops.quantized.linear_dynamic``: a quarter of the bytes the
        memory-bound batch-1 product reads; fbgemm's kernel below
        :data:`INT8_ONEDNN_BATCH` frames, oneDNN's from there on) or ``"int8w"`` (the same int8 weights, the
        input and output in bfloat16, ``torch._weight_int8pack_mm``, the weight-only
        kernel of LLM decoding on CPUs; on the 2-core test machine it was no faster than
        ``"int8"`` end to end, see bench/decode.py). Use :func:`precision_error` to see
        how far the vertices move.
        """
        dt = decoder.template.dtype
        rest = decoder.template.detach().clone()
        idc = decoder.identity_corrective()
        if idc is not None:
            rest = rest + idc.detach()
        w1t = b1 = w2t = None
        layers = decoder.pose_layers()
        if layers is not None:
            w1, b1, w2, b2 = (t.detach() for t in layers)
            w1t = w1.t().contiguous()
            b1 = b1.clone()
            w2t = w2.t().contiguous()
            rest = rest + b2.view(-1, 3)
        fast = cls(rest.to(dt), w1t, b1, w2t, decoder.bind.detach().double(), decoder.weights.detach(),
                   decoder.parents.cpu().numpy(), decoder.faces, decoder.bone_lengths.detach(), precision,
                   decoder.joint_names, pose_solve, getattr(decoder.spec, "skinning", "lbs"))
        return fast.to(decoder.template.device).eval()

    # ------------------------------------------------------------------ workspaces
    def _workspace(self, B: int, device) -> dict:
        key = (B, device)
        ws = self._ws.get(key)
        if ws is None:
            if len(self._ws) >= 4:  # keep the few batch sizes in use
                self._ws.pop(next(iter(self._ws)))
            J, V, dt = self.n_joints, self.n_verts, self.rest.dtype
            ws = {
                "conj": torch.empty(J, B, 16, dtype=dt, device=device),  # C_j, 4 x 4 row-major
                "skin": torch.empty(J, B, 4, 4, dtype=dt, device=device),  # A_j
                "x": torch.empty(B, 3 * V, dtype=dt, device=device),  # component-major
                "blend": torch.empty(min(B, LBS_CHUNK) * 12, V, dtype=dt, device=device),
                "soa": torch.empty(min(B, LBS_CHUNK), 3, V, dtype=dt, device=device),
            }
            self._ws[key] = ws
        return ws

    # ------------------------------------------------------------------ decoding
    # Both decode paths, :meth:`_decode` (in place, in workspaces: the real-time path) and
    # :meth:`decode_functional` (no in-place ops: tracing, ONNX), are built from the same
    # pieces: :meth:`_level_quaternions`, :meth:`_pose_hidden`, :meth:`conjugations`,
    # :func:`chain_transforms` (FK) and :func:`blend_skin` (LBS). Only the pose
    # corrective's last product differs (the precision's kernel, or its exportable form).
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

    def _level_quaternions(self, quaternions: torch.Tensor) -> torch.Tensor:
        """``(B, J, 4)`` -> ``(J, B, 4)`` unit quaternions in level order, on this
        decoder's device and dtype."""
        q = quaternions.to(device=self.rest.device, dtype=self.rest.dtype).transpose(0, 1).index_select(0, self.perm)
        return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(1e-12)

    def _pose_hidden(self, q: torch.Tensor) -> torch.Tensor:
        """``q (J, B, 4)`` level order -> ``(B, H)`` the pose MLP's hidden layer (its input
        the canonical (w >= 0) quaternions)."""
        pv = torch.where(q[..., :1] < 0, -q, q).transpose(0, 1).reshape(q.shape[1], -1)
        return torch.relu(torch.addmm(self.b1, pv, self.w1t))

    def conjugations(self, q: torch.Tensor, root: torch.Tensor | None = None,
                     out: torch.Tensor | None = None) -> torch.Tensor:
        """``q (J, B, 4)`` unit quaternions, level order -> ``C (J, B, 4, 4)``: each joint's
        rotation in world space about its bind position, ``bind_j R(q_j) bind_j^-1``, one
        product with the maps of :func:`_conjugation_maps`; the root's moved by ``root (B,
        3)`` mm less its bind position (None: not moved). ``out (J, B, 16)``: written in
        place (None: no in-place op)."""
        J, B = q.shape[:2]
        C = torch.bmm((q[..., :, None] * q[..., None, :]).view(J, B, 16), self.conj, out=out).view(J, B, 4, 4)
        if root is None:
            return C
        shift = root.to(device=C.device, dtype=C.dtype) - self.root_bind  # (B, 3)
        if out is not None:
            C[0, :, :3, 3] += shift
            return C
        return torch.cat([C[:1] + torch.nn.functional.pad(shift[None, :, :, None], (3, 0, 0, 1)), C[1:]], 0)

    def _decode(self, quaternions, root, out):
        B, V = quaternions.shape[0], self.n_verts
        dt, dev = self.rest.dtype, self.rest.device
        ws = self._workspace(B, dev)
        q = self._level_quaternions(quaternions)
        # corrected rest mesh x = rest + pose corrective (its bias is in rest)
        x = ws["x"]
        if self.has_pose:
            h = self._pose_hidden(q)
            if self.w2t.dtype == dt:
                torch.addmm(self.rest, h, self.w2t, out=x)
            elif self.precision == "int8w" and dev.type == "cpu":  # int8 weights, bf16 activations
                y = torch._weight_int8pack_mm(h.to(torch.bfloat16), self.w2t, self.w2_scale_bf16)
                torch.add(self.rest, y, out=x)
            elif self._w2_packed is not None:  # int8: dynamic uint8 activations, int32 sums
                packed = self._w2_packed
                if B >= INT8_ONEDNN_BATCH and self._w2_packed_large is not None:
                    packed = self._w2_packed_large
                torch.add(self.rest, torch.ops.quantized.linear_dynamic(h, packed, int8_reduce_range()), out=x)
            elif self.w2t.dtype == torch.int8:  # int8 off the CPU: dequantised product
                torch.addmm(self.rest, h, (self.w2t.to(dt) * self.w2_scale[:, None]).t(), out=x)
            elif B == 1:
                torch.add(self.rest, torch.mv(self.w2t, h[0].to(self.w2t.dtype)), out=x[0])
            else:
                torch.add(self.rest, torch.nn.functional.linear(h.to(self.w2t.dtype), self.w2t), out=x)
        else:
            x.copy_(self.rest.expand(B, -1))
        A = chain_transforms(self.conjugations(q, root, out=ws["conj"]), self._plan, out=ws["skin"])
        if self.skinning == "dqs":
            v = self._dqs(A, x)
            return v if out is None else out.copy_(v)
        # LBS_CHUNK frames at a time, so that the blended transforms stay in cache
        a12 = _top_rows(A)
        if out is None:
            out = torch.empty(B, V, 3, dtype=dt, device=dev)
        for s in range(0, B, LBS_CHUNK):
            C = min(LBS_CHUNK, B - s)
            soa = blend_skin(a12[12 * s:12 * (s + C)], self.weights_t, x[s:s + C], ws["blend"][:12 * C], ws["soa"][:C])
            out[s:s + C].copy_(soa.transpose(1, 2))
        return out

    def decode_functional(self, quaternions: torch.Tensor, root: torch.Tensor) -> torch.Tensor:
        """The same math as :meth:`forward` without workspaces or in-place ops (what
        tracers and exporters need): ``quaternions (B, J, 4)``, ``root (B, 3)`` mm ->
        ``(B, V, 3)`` mm. Slower in eager torch (it allocates every intermediate)."""
        B = quaternions.shape[0]
        q = self._level_quaternions(quaternions)
        x = self.rest.expand(B, -1)
        if self.has_pose:
            h = self._pose_hidden(q)
            if self.w2t.dtype == torch.int8:  # the dequantised weights (what ONNX gets)
                w2t = (self.w2t.to(x.dtype) * self.w2_scale[:, None]).t()
            else:
                w2t = self.w2t if self.w2t.dtype == x.dtype else self.w2t.t()
            x = x + torch.mm(h.to(w2t.dtype), w2t).to(x.dtype)
        A = chain_transforms(self.conjugations(q, root), self._plan)
        if self.skinning == "dqs":
            return self._dqs(A, x, branchless=True)
        return blend_skin(_top_rows(A), self.weights_t, x).transpose(1, 2).contiguous()

    def _dqs(self, A: torch.Tensor, x: torch.Tensor, branchless: bool = False) -> torch.Tensor:
        """Dual-quaternion skinning of ``x (B, 3V)`` (component-major) by the skinning
        transforms ``A (J, B, 4, 4)`` (level order): :func:`dhmlite.rig.kinematics.dqs`.
        The blend is one product of the weights with every frame's joint quaternions; a
        frame in which some vertex's joints lie in opposite hemispheres (a negative dot
        between two joints that share a vertex, rare) is blended again with each joint
        brought into its vertex's pivot's hemisphere, as the reference does.
        ``branchless``: every frame that way, no data-dependent branch (what tracers and
        exporters need)."""
        At = A.transpose(0, 1)  # (B, J, 4, 4)
        qr = matrix_to_quaternion(At[..., :3, :3])
        t = At[..., :3, 3]
        qd = 0.5 * quaternion_multiply(torch.cat([torch.zeros_like(t[..., :1]), t], -1), qr)
        q8 = torch.cat([qr, qd], -1)  # (B, J, 8)
        if branchless:
            rows = torch.matmul(qr, qr.transpose(-1, -2)).index_select(1, self.dqs_pivot)  # (B, V, J)
            ws = torch.where(rows < 0, -self.dqs_weights, self.dqs_weights)  # ONNX has no copysign
            return self._dq_apply(torch.matmul(ws, q8), x)
        B, J = q8.shape[:2]
        b = torch.mm(self.dqs_weights, q8.transpose(0, 1).reshape(J, B * 8)).view(-1, B, 8).transpose(0, 1)
        pr = self.dqs_pairs
        flip = ((qr[:, pr[:, 0]] * qr[:, pr[:, 1]]).sum(-1) < 0).any(-1)  # (B,)
        for k in torch.nonzero(flip).flatten().tolist():
            rows = (qr[k] @ qr[k].t()).index_select(0, self.dqs_pivot)  # (V, J) dots with the pivot
            b[k] = torch.copysign(self.dqs_weights, rows) @ q8[k]
        return self._dq_apply(b, x)

    def _dq_apply(self, b: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Blended dual quaternions ``b (B, V, 8)`` normalised and applied to ``x (B, 3V)``
        (component-major), component by component: ``p + 2 v x (v x p + w p)`` plus the
        translation ``2 (w d - d_w v + v x d)``."""
        B, V = x.shape[0], self.n_verts
        b = b / torch.linalg.vector_norm(b[..., :4], dim=-1, keepdim=True).clamp_min(1e-12)
        w, vx, vy, vz, dw, dx, dy, dz = b.transpose(1, 2).unbind(1)  # each (B, V)
        px, py, pz = x.view(B, 3, V).unbind(1)
        cx = vy * pz - vz * py + w * px
        cy = vz * px - vx * pz + w * py
        cz = vx * py - vy * px + w * pz
        ox = px + 2 * (vy * cz - vz * cy + w * dx - dw * vx + vy * dz - vz * dy)
        oy = py + 2 * (vz * cx - vx * cz + w * dy - dw * vy + vz * dx - vx * dz)
        oz = pz + 2 * (vx * cy - vy * cx + w * dz - dw * vz + vx * dy - vy * dx)
        return torch.stack([ox, oy, oz], -1)

    # ------------------------------------------------------------------ keypoints
    @property
    def pose_solve(self) -> str:
        """How keypoints are solved to poses: ``"closed"`` (default; the paper's closed form,
        traced: :meth:`solve_graph`) or ``"fit"`` (``PoseSolver(method="fit")``, least
        squares of the keypoints with joint limits on top of it, traced too: at batch 1 about
        1.8 ms a frame against 0.4, on one thread of a 2-core AMD EPYC). Settable."""
        return self._pose_solve

    @pose_solve.setter
    def pose_solve(self, method: str) -> None:
        from dhmlite.pose import POSE_METHODS

        if method not in POSE_METHODS:
            raise InputError(f"expected one of {POSE_METHODS}, got {method!r}", "pose_solve")
        if method != self._pose_solve:
            self._solver = None
            self._graphs = {}
        self._pose_solve = method

    @property
    def pose_library(self):
        """``(N, 21, 3)`` mm keypoints of the subject's own poses (a run's
        ``pose_library.npy``) or None: with ``pose_solve = "fit"``, a frame's missing
        keypoints (NaN rows) are filled from the nearest of them
        (``PoseSolver(library=...)``). Settable."""
        return self._pose_library

    @pose_library.setter
    def pose_library(self, library) -> None:
        self._pose_library = None if library is None else np.asarray(library, dtype=np.float32)
        self._solver = None
        self._graphs = {}

    def pose_solver(self):
        """The :class:`dhmlite.pose.solver.PoseSolver` for this decoder's skeleton, of method
        :attr:`pose_solve` (built on first use, kept on the decoder's device)."""
        if self._solver is None:
            try:
                from dhmlite.pose.solver import PoseSolver
            except ImportError:
                raise InputError("the pose solver (dhmlite.pose.solver) is not available in this "
                                 "installation", "keypoints") from None
            self._solver = PoseSolver(self.hand(), method=self.pose_solve,
                                      library=self.pose_library).to(self.rest.device)  # fmt: skip
        return self._solver

    def solve(self, keypoints: torch.Tensor, side: str = "right"):
        """``keypoints (B, 21, 3)`` mm -> :class:`~dhmlite.pose.solver.Pose` (quaternions,
        root) for this decoder: bone lengths normalised to the decoder's."""
        return self.pose_solver()(self._keypoints(keypoints), self.bone_lengths, side=side)

    def _keypoints(self, keypoints) -> torch.Tensor:
        """``(B, 21, 3)`` keypoints checked and on this decoder's device and dtype."""
        check_shape(keypoints, ("B", 21, 3), "keypoints")
        return torch.as_tensor(keypoints).to(device=self.rest.device, dtype=self.rest.dtype)

    def from_keypoints(self, keypoints: torch.Tensor, out: torch.Tensor | None = None,
                       side: str = "right") -> torch.Tensor:
        """The whole path: ``keypoints (B, 21, 3)`` mm (DeepHandMesh's keypoint order,
        :data:`dhmlite.rig.hand.KEYPOINT_NAMES`) -> ``(B, V, 3)`` posed vertices, mm. A left
        hand (``side="left"``) is mirrored into right-hand space, decoded, mirrored back;
        keypoints of the other hand than ``side`` raise :class:`InputError`
        (:meth:`dhmlite.pose.solver.PoseSolver.check_side`).

        The pose solve (either :attr:`pose_solve`) runs as a traced graph
        (:meth:`solve_graph`) where every keypoint is finite: the same ops as :meth:`solve`,
        without Python between them; a frame with missing keypoints (NaN rows, filled first)
        is solved eagerly."""
        with torch.inference_mode():
            kp = self._keypoints(keypoints)
            graph = None
            if side in ("right", "left") and bool(torch.isfinite(kp).all()):
                graph = self.solve_graph(kp.shape[0])
            small = kp.shape[0] <= SOLVE_ONE_THREAD_BATCH and kp.device.type == "cpu"
            with torch_threads(1) if small else contextlib.nullcontext():
                if graph is None:  # the eager solver; it names a bad side, a frame with NaN or of the other hand
                    pose = self.pose_solver()(kp, self.bone_lengths, side=side)
                    quaternions, root, mirrored = pose.quaternions, pose.root, pose.mirrored
                else:
                    from dhmlite.pose.solver import mirror_points

                    self.pose_solver().check_side(kp, side)  # the graph has no branches: refuse the other hand here
                    mirrored = side == "left"
                    quaternions, root = graph(mirror_points(kp) if mirrored else kp)
            verts = self._decode(quaternions, root, out)
            if mirrored:
                verts[..., 0].neg_()
            return verts

    def solve_graph(self, batch: int):
        """The fused pose solve (keypoints ``(batch, 21, 3)`` -> quaternions, root), bone
        lengths normalised to this decoder's, traced and frozen by TorchScript for this
        batch size on first use (kept for a few sizes), for either :attr:`pose_solve`: the
        closed form is some 70 small ops and the fit some 200 more a step, and eager torch
        pays Python and dispatch for each. None where tracing is off (:data:`TRACE_SOLVE`)
        or failed (a warning says why; the eager solve is used)."""
        if not TRACE_SOLVE or self._trace_failed:
            return None
        key = (batch, self.rest.dtype, self.rest.device)
        graph = self._graphs.get(key)
        if graph is None:
            import warnings

            example = torch.zeros(batch, 21, 3, dtype=self.rest.dtype, device=self.rest.device)
            example[:, :, 0] = torch.arange(21, dtype=example.dtype)  # any finite input: the
            example[:, :, 1] = torch.arange(21, dtype=example.dtype) % 5  # graph has no branches
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # TorchScript's deprecation notices
                    traced = torch.jit.trace(_SolveGraph(self.pose_solver(), self.bone_lengths), (example,),
                                             check_trace=False)
                    graph = torch.jit.freeze(traced.eval())
            except Exception as e:  # noqa: BLE001 - any tracer failure: fall back to eager
                warnings.warn(f"the pose solve could not be traced ({type(e).__name__}: {e}); "
                              "decoding with the eager solve", RuntimeWarning, stacklevel=3)
                self._trace_failed = True
                return None
            if len(self._graphs) >= 4:
                self._graphs.pop(next(iter(self._graphs)))
            self._graphs[key] = graph
        return graph

    def hand(self) -> HandModel:
        """The mesh this decoder gives at the rest pose (template + identity corrective +
        the pose corrective at rest, which is zero for ``pose_input="relative"``) as a
        HandModel in the original joint order (NumPy, float64), for exporters."""
        perm = self.perm.cpu().numpy()
        inv = np.empty_like(perm)
        inv[perm] = np.arange(len(perm))
        q = torch.zeros(1, self.n_joints, 4, dtype=self.rest.dtype, device=self.rest.device)
        q[..., 0] = 1.0  # identity rotations, the wrist at its bind position: no skinning motion
        return HandModel(
            verts=self(q)[0].double().cpu().numpy(), faces=self.faces.cpu().numpy(),
            joint_names=list(self.joint_names), parents=self._parents, bind=self.bind.double().cpu().numpy(),
            weights=self.weights_t.t().double().cpu().numpy()[:, inv],
        )  # fmt: skip

    def extra_repr(self) -> str:
        return (f"verts={self.n_verts}, joints={self.n_joints}, precision={self.precision!r}, "
                f"skinning={self.skinning!r}")


class _SolveGraph(nn.Module):
    """The fused pose solve as a module of tensors in, tensors out (what the tracer takes):
    ``keypoints (B, 21, 3)`` -> ``(quaternions (B, J, 4), root (B, 3))``."""

    def __init__(self, solver, bone_lengths):
        super().__init__()
        self.solver = solver
        self.register_buffer("bone_lengths", bone_lengths)

    def forward(self, keypoints):  # every keypoint valid: no fill, and the side is checked outside
        pose = self.solver._solve_any(keypoints, self.bone_lengths, False, None, "right", True)
        return pose.quaternions, pose.root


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
    child = frame_child(parents)
    palmar = np.cross(pos - pos[np.maximum(child, 0)], [0.0, 0.0, 1.0])  # in the skeleton's plane
    palmar[child < 0] = (1.0, 0.0, 0.0)  # tips take their parent's frame
    bind = bind_frames(pos, parents, palmar)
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
