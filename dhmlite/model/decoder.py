"""The hand decoder: template + identity corrective + pose corrective, then skinning.

The paper's Eq. 1 (after DeepHandMesh's decoder)::

    M(theta) = W( T + D_id(alpha) + D_pose(q(theta)), J, theta, w )

``T (V, 3)`` the template re-proportioned to the subject's bone lengths, ``alpha (32,)`` a
fixed standard-normal identity code, ``D_id`` = Linear(32, 256)-ReLU-Linear(256, 3V),
``q`` the 88-vector of canonical quaternions (w >= 0) of the 22 local joint rotations,
``D_pose`` = Linear(88, 256)-ReLU-Linear(256, 3V), ``W`` linear blend skinning (or
dual-quaternion skinning) with the template's weights. Both correctives are in mm and
start near zero, so an untrained decoder is the template posed by skinning alone.

The pure functions (:func:`corrected_rest`, :func:`decode`) do the work; :class:`Decoder`
holds the buffers and the two MLPs. The decoder is a function of the quaternions alone
(rotation matrices come from :func:`~dhmlite.rig.kinematics.quaternion_to_matrix`), so it
traces and exports to ONNX as one graph.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from dhmlite.checks import check_shape
from dhmlite.errors import InputError
from dhmlite.model.options import CORRECTIVES, OFFSETS, POSE_INPUTS, POSE_SUPPORTS
from dhmlite.rig.hand import HandModel, tree_levels
from dhmlite.rig.kinematics import (
    SKINNING,
    canonical_quaternion,
    forward_kinematics,
    local_bind,
    quaternion_to_matrix,
    skin,
)
from dhmlite.surface import vertex_normals


@dataclass(frozen=True)
class DecoderSpec:
    """What a decoder is made of, besides its template (saved in checkpoints).

    Attributes:
        correctives: ``"both"`` (identity + pose, the paper), ``"identity"`` (identity
            corrective only: a personalised rest shape, no pose dependence) or ``"none"``
            (the template posed by skinning alone: the LBS baseline).
        skinning: ``"lbs"`` (the paper) or ``"dqs"`` (dual quaternions).
        code_dim: length of the identity code alpha (32).
        hidden: hidden width of both MLPs (256).
        seed: seed of alpha's standard-normal draw and of the MLPs' initialisation.
        init_scale: standard deviation of the last layers' initial weights (their biases
            start at 0), so the correctives start within about a millimetre of zero.
        pose_input: what the pose MLP reads. ``"absolute"`` (the paper): the 88-vector of
            canonical quaternions. ``"relative"`` (beyond the paper, as SMPL's pose blend
            shapes): the same vector less the rest pose's, with the wrist's rotation (the
            hand's orientation in the world, which deforms no skin) left out, and the
            corrective measured from its value at the rest pose, so it is zero there.
            Without this the MLP's hidden units vary little about a large constant, and
            the last layer learns a second identity offset, not what poses do.
        pose_scale: factor on the pose MLP's input (1 = the paper). Joint rotations move
            the quaternions by tenths; a larger factor lets the pose-dependent part of the
            hidden units reach millimetres within a short training.
        offsets: how the correctives move a vertex. ``"free"`` (the paper): any
            direction, 3 outputs a vertex. ``"normal"`` (beyond the paper): along the
            template's rest vertex normal only, 1 output a vertex (a displacement map, as
            scan-fitted body models add to SMPL). Depth maps see a vertex move across the
            skin, never along it: free offsets let vertices slide where nothing holds
            them; normal offsets cannot, so where vertices sit on the skin stays the
            template's (and the skeleton's) business.
        pose_support: which joints a vertex's pose offset reads. ``"global"`` (the paper):
            every hidden unit reads all 88 inputs and every vertex reads every unit.
            ``"joints"`` (beyond the paper, as STAR's sparse pose correctives, Osman et al.
            2020): the hidden units are shared out among the joints that carry skin, each
            reads its own joint's quaternion alone, and a vertex reads the units of the
            joints that bend its skin (:func:`pose_support`). A frame with a straight
            finger then says what that finger's rest shape is, whatever the other digits
            do; with every vertex reading every joint, no frame but the rest pose does.
            On the studio it takes in the fat bones of the learned rest shape but spreads
            the fat to the others and the wrist (docs/accuracy.md, 0.2.10), so it is not
            `train`'s default. Needs ``pose_input="relative"``.
    """

    correctives: str = "both"
    skinning: str = "lbs"
    code_dim: int = 32
    hidden: int = 256
    seed: int = 0
    init_scale: float = 1e-3
    pose_input: str = "absolute"
    pose_scale: float = 1.0
    offsets: str = "free"
    pose_support: str = "global"

    def __post_init__(self):
        if self.correctives not in CORRECTIVES:
            raise InputError(f"expected one of {CORRECTIVES}, got {self.correctives!r}", "correctives")
        if self.skinning not in SKINNING:
            raise InputError(f"expected one of {tuple(SKINNING)}, got {self.skinning!r}", "skinning")
        if self.pose_input not in POSE_INPUTS:
            raise InputError(f"expected one of {POSE_INPUTS}, got {self.pose_input!r}", "pose_input")
        if self.offsets not in OFFSETS:
            raise InputError(f"expected one of {OFFSETS}, got {self.offsets!r}", "offsets")
        if self.pose_support not in POSE_SUPPORTS:
            raise InputError(f"expected one of {POSE_SUPPORTS}, got {self.pose_support!r}", "pose_support")
        if self.pose_support == "joints" and self.pose_input != "relative":
            raise InputError("pose_support 'joints' reads each joint's rotation less the rest pose's: "
                             f"it needs pose_input 'relative', got {self.pose_input!r}", "pose_support")
        if not float(self.pose_scale) > 0:
            raise InputError(f"expected a number > 0, got {self.pose_scale!r}", "pose_scale")
        for name in ("code_dim", "hidden"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"expected an integer >= 1, got {getattr(self, name)!r}", name)

    def to_dict(self) -> dict:
        return asdict(self)


# ------------------------------------------------------------------ pure functions
def pose_vector(quaternions: torch.Tensor) -> torch.Tensor:
    """``(B, J, 4)`` quaternions (w, x, y, z; any norm, any sign) -> ``(B, 4 J)`` the
    pose vector: unit quaternions canonicalised to w >= 0, flattened (88 for 22 joints)."""
    q = quaternions / torch.linalg.vector_norm(quaternions, dim=-1, keepdim=True).clamp_min(1e-12)
    return canonical_quaternion(q).flatten(1)


def corrected_rest(template: torch.Tensor, identity: torch.Tensor | None,
                   pose: torch.Tensor | None) -> torch.Tensor:
    """The rest-pose mesh with its correctives: ``template (V, 3)`` + ``identity (V, 3)``
    + ``pose (B, V, 3)`` (either corrective may be None). Returns ``(V, 3)`` when there is
    no pose corrective, else ``(B, V, 3)``; mm."""
    rest = template if identity is None else template + identity
    return rest if pose is None else rest[None] + pose


def decode(rest: torch.Tensor, rotations: torch.Tensor, bind: torch.Tensor, bind_inv: torch.Tensor,
           bind_local: torch.Tensor, parents, levels, weights: torch.Tensor,
           root: torch.Tensor | None = None, method: str = "lbs") -> torch.Tensor:
    """Pose a (corrected) rest mesh by skinning.

    Args:
        rest: ``(V, 3)`` or ``(B, V, 3)`` rest-pose vertices, mm.
        rotations: ``(B, J, 3, 3)`` local joint rotations.
        bind, bind_inv, bind_local: ``(J, 4, 4)`` joint-to-world at rest, its inverse, and
            each joint's bind transform relative to its parent.
        parents, levels: the tree (``(J,)`` parent indices; joints grouped by depth).
        weights: ``(V, J)`` skinning weights.
        root: optional ``(B, 3)`` world position of the root joint, mm (None: bind position).
        method: ``"lbs"`` or ``"dqs"``.

    Returns:
        ``(B, V, 3)`` posed vertices, mm.
    """
    G = forward_kinematics(rotations, bind, parents, root, bind_local=bind_local, levels=levels)
    return skin(rest, weights, G @ bind_inv, method)


#: The weight on a joint's bone above which a vertex reads that joint (``pose_support="joints"``).
SUPPORT_WEIGHT = 0.05


def pose_support(weights: np.ndarray, parents) -> np.ndarray:
    """``(V, J)`` bool: the joints whose rotation may bend each vertex's skin.

    Vertex ``v`` reads joint ``j`` (not the root, whose rotation is the hand's orientation)
    if its skinning weight on ``j``'s bone is above :data:`SUPPORT_WEIGHT` (the skin beyond
    the joint), or if its weight on the parent's bone is and it has some weight on ``j``'s
    (the skin before the joint, where the two bones blend). A palm vertex far from a
    knuckle does not read that finger; one by it does.
    """
    w = np.asarray(weights)
    par = np.asarray(parents)
    out = np.zeros(w.shape, dtype=bool)
    for j in range(w.shape[1]):
        if par[j] >= 0:
            out[:, j] = (w[:, j] > SUPPORT_WEIGHT) | ((w[:, par[j]] > SUPPORT_WEIGHT) & (w[:, j] > 0))
    return out


def _support_masks(weights: np.ndarray, parents, hidden: int, per_vertex: int) -> tuple[np.ndarray, np.ndarray]:
    """The masks of ``pose_support="joints"``, in the layout of the pose MLP's weights. Each
    hidden unit belongs to one joint (dealt round-robin over the joints that some vertex
    reads): ``inputs (H, 4 J)`` its quaternion's four entries; ``outputs (per_vertex V, H)``
    the units each vertex's ``per_vertex`` outputs read."""
    support = pose_support(weights, parents)
    joints = np.flatnonzero(support.any(axis=0))
    if len(joints) == 0:
        raise InputError("no vertex has skinning weight on any joint but the root", "pose_support")
    owner = joints[np.arange(hidden) % len(joints)]
    inputs = np.zeros((hidden, 4 * support.shape[1]), dtype=bool)
    for u, j in enumerate(owner):
        inputs[u, 4 * j:4 * j + 4] = True
    return inputs, np.repeat(support[:, owner], per_vertex, axis=0)


def _mlp(n_in: int, hidden: int, n_out: int, init_scale: float, gen: torch.Generator) -> nn.Sequential:
    first, last = nn.Linear(n_in, hidden), nn.Linear(hidden, n_out)
    with torch.no_grad():
        bound = 1.0 / np.sqrt(n_in)  # PyTorch's default, drawn from our generator
        first.weight.uniform_(-bound, bound, generator=gen)
        first.bias.uniform_(-bound, bound, generator=gen)
        last.weight.normal_(0.0, init_scale, generator=gen)
        last.bias.zero_()
    return nn.Sequential(first, nn.ReLU(), last)


# ------------------------------------------------------------------ the module
class Decoder(nn.Module):
    """The personalised hand decoder (see the module docstring).

    Args:
        hand: the template, already re-proportioned to the subject's bone lengths
            (``hand.with_bone_lengths(mean_bone_lengths)``, docs/contracts.md).
        spec: a :class:`DecoderSpec` (or keyword arguments for one: ``correctives``,
            ``skinning``, ``code_dim``, ``hidden``, ``seed``, ``init_scale``).
        bone_lengths: optional ``(J,)`` mm, the subject's bone lengths the template was
            re-proportioned to; kept as a buffer so a trained run carries what the pose
            solver needs (default: the template's own).
        dtype: of the buffers and weights (default: torch's default, float32); buffers are
            built from the float64 template, so ``dtype=torch.float64`` loses nothing.

    Buffers: ``template (V, 3)``, ``faces (F, 3)``, ``weights (V, J)``, ``bind``,
    ``bind_inv``, ``bind_local (J, 4, 4)``, ``parents (J,)``, ``bone_lengths (J,)``,
    ``alpha (code_dim,)``. Call: ``decoder(quaternions (B, J, 4), root=None) -> (B, V, 3)``.
    """

    def __init__(self, hand: HandModel, spec: DecoderSpec | None = None, *,
                 bone_lengths=None, dtype: torch.dtype | None = None, **spec_kwargs):
        super().__init__()
        if spec is None:
            spec = DecoderSpec(**spec_kwargs)
        elif spec_kwargs:
            raise TypeError("give either spec or its keyword arguments, not both")
        hand.validate("decoder template")
        self.spec = spec
        self.joint_names = list(hand.joint_names)
        V, J = hand.n_verts, hand.n_joints
        self.n_verts, self.n_joints = V, J
        dt = dtype or torch.get_default_dtype()
        bind = torch.as_tensor(hand.bind, dtype=torch.float64)
        self.register_buffer("template", torch.as_tensor(hand.verts, dtype=dt))
        self.register_buffer("faces", torch.as_tensor(hand.faces, dtype=torch.int64))
        self.register_buffer("weights", torch.as_tensor(hand.weights, dtype=dt))
        self.register_buffer("parents", torch.as_tensor(hand.parents, dtype=torch.int64))
        self.register_buffer("bind", bind.to(dt))
        self.register_buffer("bind_inv", torch.linalg.inv(bind).to(dt))
        self.register_buffer("bind_local", local_bind(bind, hand.parents).to(dt))
        bl = hand.bone_lengths() if bone_lengths is None else np.asarray(bone_lengths, dtype=np.float64)
        check_shape(bl, (J,), "bone_lengths")
        self.register_buffer("bone_lengths", torch.as_tensor(bl, dtype=dt))
        self._levels = [torch.as_tensor(lv, dtype=torch.long) for lv in tree_levels(hand.parents)]
        self._parents_np = np.asarray(hand.parents)

        gen = torch.Generator().manual_seed(int(spec.seed))
        self.register_buffer("alpha", torch.randn(spec.code_dim, generator=gen).to(dt))
        per_vertex = 1 if spec.offsets == "normal" else 3
        # the template's rest normals (offsets="normal"): derived from the template, not saved
        self.register_buffer("normals", torch.as_tensor(vertex_normals(hand.verts, hand.faces), dtype=dt)
                             if spec.offsets == "normal" else None, persistent=False)  # fmt: skip
        self.identity_mlp = (_mlp(spec.code_dim, spec.hidden, per_vertex * V, spec.init_scale, gen)
                             if spec.correctives in ("both", "identity") else None)
        self.pose_mlp = (_mlp(4 * J, spec.hidden, per_vertex * V, spec.init_scale, gen)
                         if spec.correctives == "both" else None)
        # pose_support="joints": which inputs each hidden unit reads, which units each vertex
        # reads; derived from the template's weights, not saved
        mask_in = mask_out = None
        if self.pose_mlp is not None and spec.pose_support == "joints":
            m_in, m_out = _support_masks(hand.weights, hand.parents, spec.hidden, per_vertex)
            mask_in, mask_out = torch.as_tensor(m_in, dtype=dt), torch.as_tensor(m_out, dtype=dt)
            with torch.no_grad():  # PyTorch's default bound for the 4 inputs a unit reads
                self.pose_mlp[0].weight.mul_(float(np.sqrt(J)))
                self.pose_mlp[0].bias.mul_(float(np.sqrt(J)))
        self.register_buffer("pose_mask_in", mask_in, persistent=False)
        self.register_buffer("pose_mask_out", mask_out, persistent=False)
        self._id_cache: tuple | None = None
        self.to(dt)

    # -------------------------------------------------------------- pieces
    def hand(self) -> HandModel:
        """The template as a :class:`HandModel` (NumPy, float64), e.g. for the pose solver."""
        return HandModel(
            verts=self.template.detach().cpu().double().numpy(),
            faces=self.faces.cpu().numpy(), joint_names=list(self.joint_names),
            parents=self.parents.cpu().numpy(), bind=self.bind.detach().cpu().double().numpy(),
            weights=self.weights.detach().cpu().double().numpy(),
        )  # fmt: skip

    def identity_corrective(self) -> torch.Tensor | None:
        """``(V, 3)`` mm, the identity corrective D_id(alpha) (None if switched off).

        Without autograd (inference) it is computed once and cached until the weights
        change (an optimiser step or ``load_state_dict`` bumps their version counters).
        """
        if self.identity_mlp is None:
            return None
        if torch.is_grad_enabled() or torch.jit.is_tracing():
            return self._offsets(self.identity_mlp(self.alpha))
        key = tuple((p._version, p.data_ptr(), p.dtype, p.device) for p in self.identity_mlp.parameters())
        if self._id_cache is None or self._id_cache[0] != key:
            self._id_cache = (key, self._offsets(self.identity_mlp(self.alpha)))
        return self._id_cache[1]

    def _offsets(self, out: torch.Tensor) -> torch.Tensor:
        """An MLP's output ``(V * k,)`` as ``(V, 3)`` offsets (``k`` = 3, or 1 along the normals)."""
        if self.normals is None:
            return out.view(self.n_verts, 3)
        return out.view(self.n_verts, 1) * self.normals

    def pose_layers(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """The pose corrective as one MLP on the plain pose vector :func:`pose_vector`:
        ``(W1 (H, 4J), b1 (H,), W2 (3V, H), b2 (3V,))`` with D_pose = W2 relu(W1 x + b1) + b2.

        For ``pose_input="absolute"`` and ``pose_scale=1`` these are the MLP's own weights;
        otherwise the input's offset, mask and scale are folded into the first layer and
        the value at rest into ``b2`` (differentiably), so the fast path and the exports
        need no special case. None if the pose corrective is switched off.
        """
        if self.pose_mlp is None:
            return None
        first, last = self.pose_mlp[0], self.pose_mlp[2]
        w1, b1, w2, b2 = first.weight, first.bias, last.weight, last.bias
        if self.pose_mask_in is not None:  # pose_support="joints"
            w1, w2 = w1 * self.pose_mask_in, w2 * self.pose_mask_out
        if self.normals is not None:  # one output a vertex, along its normal: as 3 outputs
            w2 = (self.normals[:, :, None] * w2[:, None, :]).reshape(3 * self.n_verts, -1)
            b2 = (self.normals * b2[:, None]).reshape(-1)
        if self.spec.pose_scale != 1.0:
            w1 = w1 * self.spec.pose_scale
        if self.spec.pose_input == "relative":
            mask = torch.ones(self.n_joints, 4, dtype=w1.dtype, device=w1.device)
            mask[0] = 0  # the wrist's rotation: the hand's orientation, no deformation
            rest = torch.zeros_like(mask)
            rest[:, 0] = 1  # identity quaternions (w, x, y, z) = (1, 0, 0, 0)
            w1 = w1 * mask.flatten()
            b1 = b1 - w1 @ rest.flatten()
            b2 = -(w2 @ torch.relu(first.bias))  # less the value at rest, W2 relu(b1) + b2
        return w1, b1, w2, b2

    def pose_corrective(self, quaternions: torch.Tensor) -> torch.Tensor | None:
        """``(B, V, 3)`` mm, the pose corrective D_pose(q) (None if switched off)."""
        if self.pose_mlp is None:
            return None
        w1, b1, w2, b2 = self.pose_layers()
        h = torch.relu(nn.functional.linear(pose_vector(quaternions), w1, b1))
        return nn.functional.linear(h, w2, b2).view(quaternions.shape[0], self.n_verts, 3)

    def rest(self, quaternions: torch.Tensor | None = None) -> torch.Tensor:
        """The corrected rest-pose mesh, before skinning: ``(V, 3)`` without quaternions or
        pose corrective, else ``(B, V, 3)``; mm."""
        pose = None if quaternions is None else self.pose_corrective(quaternions)
        return corrected_rest(self.template, self.identity_corrective(), pose)

    def forward(self, quaternions: torch.Tensor, root: torch.Tensor | None = None) -> torch.Tensor:
        """Decode poses into meshes.

        Args:
            quaternions: ``(B, J, 4)`` local joint rotations as quaternions (w, x, y, z);
                normalised and canonicalised here.
            root: optional ``(B, 3)`` mm, where the wrist goes (None: its bind position).

        Returns:
            ``(B, V, 3)`` posed vertices, mm, dtype and device of the decoder's buffers.
        """
        if not torch.jit.is_tracing():
            check_shape(quaternions, ("B", self.n_joints, 4), "quaternions")
            if root is not None:
                check_shape(root, (quaternions.shape[0], 3), "root")
        quaternions = quaternions.to(self.template.dtype)
        rotations = quaternion_to_matrix(quaternions)
        if root is not None:
            root = root.to(self.template.dtype)
        return decode(self.rest(quaternions), rotations, self.bind, self.bind_inv, self.bind_local,
                      self._parents_np, self._levels, self.weights, root, self.spec.skinning)

    def extra_repr(self) -> str:
        s = self.spec
        return (f"verts={self.n_verts}, joints={self.n_joints}, correctives={s.correctives!r}, "
                f"skinning={s.skinning!r}, code_dim={s.code_dim}, hidden={s.hidden}, "
                f"pose_input={s.pose_input!r}, pose_scale={s.pose_scale}, offsets={s.offsets!r}, "
                f"pose_support={s.pose_support!r}")

    # -------------------------------------------------------------- (de)serialisation
    def describe(self) -> dict:
        """What :meth:`from_state` needs besides the state dict (JSON-able)."""
        return {"spec": self.spec.to_dict(), "joint_names": list(self.joint_names),
                "n_verts": self.n_verts, "n_faces": int(self.faces.shape[0])}

    @classmethod
    def from_state(cls, description: dict, state_dict: dict) -> Decoder:
        """Rebuild a decoder from :meth:`describe` and ``state_dict()`` (a checkpoint)."""
        try:
            spec = DecoderSpec(**description["spec"])
            hand = HandModel(
                verts=state_dict["template"].double().numpy(), faces=state_dict["faces"].numpy(),
                joint_names=description["joint_names"], parents=state_dict["parents"].numpy(),
                bind=state_dict["bind"].double().numpy(), weights=state_dict["weights"].double().numpy(),
            )  # fmt: skip
            bone_lengths = state_dict["bone_lengths"].double().numpy()
        except (KeyError, TypeError, AttributeError) as e:
            raise InputError(f"not a decoder checkpoint (missing or bad entry: {e})", "checkpoint") from None
        dec = cls(hand, spec, bone_lengths=bone_lengths, dtype=state_dict["template"].dtype)
        dec.load_state_dict(state_dict)
        return dec


def lbs_baseline(decoder_or_hand, skinning: str | None = None, dtype: torch.dtype | None = None) -> Decoder:
    """A decoder with no correctives on the same template: the LBS-only baseline.

    From a :class:`Decoder` it keeps the template, bone lengths, skinning method, dtype and
    device (``skinning``/``dtype`` override); from a :class:`HandModel` it wraps it as is.
    """
    if isinstance(decoder_or_hand, Decoder):
        src = decoder_or_hand
        spec = DecoderSpec(correctives="none", skinning=skinning or src.spec.skinning)
        out = Decoder(src.hand(), spec, bone_lengths=src.bone_lengths.cpu().double().numpy(),
                      dtype=dtype or src.template.dtype)
        return out.to(src.template.device)
    return Decoder(decoder_or_hand, DecoderSpec(correctives="none", skinning=skinning or "lbs"), dtype=dtype)
