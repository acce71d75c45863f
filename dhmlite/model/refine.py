"""Per-frame pose refinement during training (beyond the paper).

The training poses are solved from noisy keypoints (:class:`dhmlite.pose.solver.PoseSolver`):
on the studio, 2 mm of keypoint noise puts the wrist 3.3 mm off on average and turns the
digits by a few degrees. Trained on such poses, the correctives learn to undo each
frame's pose error instead of the hand's shape, and the vertex error to the truth grows
with every epoch. So each training frame gets a small learnable correction of its pose,
fitted to its depth maps together with the decoder:

- ``root``: ``(N, 3)`` mm, added to the frame's wrist position;
- ``rotation``: ``(N, 22, 3)``, a rotation per joint (Gibbs vector ``g``: the unit
  quaternion ``(1, g / 2)`` normalised, about ``|g|`` radians for small ``g``), applied in
  the joint's local frame: ``R_j' = R_j exp(g_j)``, i.e. ``q_j' = q_j (1, g_j / 2)``.

Both are **centred over the frames** before use (the mean correction is subtracted), so
a refinement cannot take over what every frame shares: a constant offset of the root or a
constant turn of a joint is the hand's shape or a bias of the pose solve, which the
decoder must learn, because it is there at test time too. Only the frame-to-frame noise
is taken out. Test frames are never refined: a user's decode has keypoints only.

The corrections start at zero (the solved poses) and get their own Adam learning rates
(``TrainConfig.refine_lr_root``, ``refine_lr_rotation``). ``TrainConfig.refine_warmup``
fits them alone for the first epochs, the decoder held at the template, so that the
correctives start learning from poses already fitted to the depth maps. Joints that move
no skin are never turned (:func:`skinned_joints`).

:func:`tangential_part` and :class:`RefinedDecoder`'s ``tangential`` prior
(``TrainConfig.w_tangential``) keep the correctives from sliding vertices along the skin:
a depth map sees where the surface is, not which vertex sits where on it.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from dhmlite.errors import InputError
from dhmlite.model.config import CHOICES
from dhmlite.model.decoder import corrected_rest
from dhmlite.rig.kinematics import quaternion_multiply

MODES = CHOICES["refine_pose"]  # ("none", "root", "full"), TrainConfig.refine_pose


def gibbs_quaternion(g: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` Gibbs vectors -> ``(..., 4)`` unit quaternions (w, x, y, z), w > 0:
    ``(1, g / 2) / |(1, g / 2)|``, a rotation by ``2 atan(|g| / 2)`` about ``g`` (smooth
    at 0, where its derivative is that of the exponential map)."""
    q = torch.cat([torch.ones_like(g[..., :1]), 0.5 * g], -1)
    return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)


class PoseRefinement(nn.Module):
    """Learnable pose corrections of ``n_frames`` training frames (the module docstring).

    Args:
        n_frames: frames of the training source (indexed as its ``Batch.frames``).
        mode: ``"root"`` (wrist position only) or ``"full"`` (and every joint's rotation).
        n_joints: joints per pose.
        joints: optional ``(n_joints,)`` bool, the joints whose rotation may be refined
            (default: all). Leave out the joints that move no skin (the fingertips'
            ``*_null`` end joints, weight 0 everywhere): turning them changes no vertex,
            only the pose vector the pose corrective reads, so a refinement of them is a
            free per-frame code for the pose corrective to learn the training frames by
            (on the studio they turned 10 to 20 degrees in 14 epochs; leaving them out
            changed the held-out vertex error by under 0.001 mm, but a turn that moves no
            vertex has no place in a pose fit). :func:`skinned_joints` gives the mask.
    """

    def __init__(self, n_frames: int, mode: str = "full", n_joints: int = 22, joints=None):
        super().__init__()
        if mode not in MODES[1:]:
            raise InputError(f"expected one of {MODES[1:]}, got {mode!r}", "refine_pose")
        self.mode = mode
        self.root = nn.Parameter(torch.zeros(n_frames, 3, dtype=torch.float64))
        self.rotation = nn.Parameter(torch.zeros(n_frames, n_joints, 3, dtype=torch.float64)) if mode == "full" else None
        mask = torch.ones(n_joints, dtype=torch.bool) if joints is None else torch.as_tensor(joints, dtype=torch.bool)
        if mask.shape != (n_joints,):
            raise InputError(f"expected {n_joints} flags, got shape {tuple(mask.shape)}", "joints")
        self.register_buffer("joints", mask, persistent=False)  # derived from the weights

    def offsets(self) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The centred corrections: ``root (N, 3)`` mm and ``rotation (N, J, 3)`` (or None;
        zero at the joints left out)."""
        root = self.root - self.root.mean(0, keepdim=True)
        rot = None
        if self.rotation is not None:
            rot = (self.rotation - self.rotation.mean(0, keepdim=True)) * self.joints[:, None].to(self.rotation.dtype)
        return root, rot

    def forward(self, frames: torch.Tensor, quaternions: torch.Tensor, root: torch.Tensor):
        """Refined ``(quaternions (B, J, 4), root (B, 3))`` of source frames ``frames (B,)``."""
        d_root, d_rot = self.offsets()
        frames = frames.to(self.root.device)
        root = root + d_root[frames].to(root.dtype)
        if d_rot is not None:
            q = quaternion_multiply(quaternions, gibbs_quaternion(d_rot[frames].to(quaternions.dtype)))
            quaternions = torch.where(q[..., :1] < 0, -q, q)  # canonical, as the solver gives them
        return quaternions, root

    def summary(self) -> dict:
        """Sizes of the centred corrections: mean and max root shift (mm), mean and max
        joint turn (degrees), for the run's log."""
        with torch.no_grad():
            d_root, d_rot = self.offsets()
            r = torch.linalg.vector_norm(d_root, dim=-1)
            out = {"root_mm_mean": float(r.mean()), "root_mm_max": float(r.max())}
            if d_rot is not None:
                ang = torch.rad2deg(2 * torch.atan(0.5 * torch.linalg.vector_norm(d_rot[:, self.joints], dim=-1)))
                out.update({"rotation_deg_mean": float(ang.mean()), "rotation_deg_max": float(ang.max())})
        return out


def rest_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """``(V, 3)`` unit vertex normals of a mesh (trimesh's: face normals averaged,
    weighted by angle), in ``verts``' dtype and device."""
    import trimesh

    mesh = trimesh.Trimesh(verts.detach().cpu().double().numpy(), faces.cpu().numpy(), process=False)
    return torch.as_tensor(np.array(mesh.vertex_normals), dtype=verts.dtype, device=verts.device)


def tangential_part(offsets: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """The part of ``offsets (..., V, 3)`` perpendicular to unit ``normals (V, 3)``."""
    return offsets - (offsets * normals).sum(-1, keepdim=True) * normals


def skinned_joints(weights: torch.Tensor) -> torch.Tensor:
    """``(J,)`` bool: the joints that carry some skinning weight (``weights (V, J)``)."""
    return weights.abs().sum(0) > 0


class RefinedDecoder(nn.Module):
    """What the trainer optimises: a decoder behind an optional :class:`PoseRefinement`
    (one module, so DDP averages the gradients of both), with optional priors on the
    correctives.

    ``forward(frames, quaternions, root) -> (verts, quaternions, root, priors)``: the
    posed vertices, the (refined) poses they were posed with, and ``priors``, a dict of
    per-item ``(B,)`` terms: with ``offsets=True``, ``offset``, the mean squared pose
    corrective (mm^2); with ``tangential=True``, ``tangential``, the mean squared part of
    the two correctives together that lies along the template's rest surface
    (:func:`tangential_part`, mm^2).
    """

    def __init__(self, decoder: nn.Module, refine: PoseRefinement | None = None, offsets: bool = False,
                 tangential: bool = False):
        super().__init__()
        self.decoder = decoder
        self.refine = refine
        self.offsets = offsets
        self.tangential = tangential
        if tangential:
            self.register_buffer("normals", rest_normals(decoder.template, decoder.faces), persistent=False)

    def forward(self, frames: torch.Tensor, quaternions: torch.Tensor, root: torch.Tensor):
        if self.refine is not None:
            quaternions, root = self.refine(frames, quaternions, root)
        verts = self.decoder(quaternions, root)
        priors = {}
        B = verts.shape[0]
        if self.offsets or self.tangential:
            q = quaternions.to(self.decoder.template.dtype)
            d_pose = self.decoder.pose_corrective(q)
        if self.offsets:
            priors["offset"] = verts.new_zeros(B) if d_pose is None else d_pose.square().sum(-1).mean(-1)
        if self.tangential:  # both correctives: the corrected rest mesh less the template
            template = self.decoder.template
            d = corrected_rest(template, self.decoder.identity_corrective(), d_pose) - template
            priors["tangential"] = tangential_part(d, self.normals).square().sum(-1).mean(-1).expand(B)
        return verts, quaternions, root, priors


__all__ = ["MODES", "PoseRefinement", "RefinedDecoder", "gibbs_quaternion", "rest_normals", "skinned_joints", "tangential_part"]
