"""The hidden true subject: a different hand from the template (bone lengths, palm width,
digit thickness, smooth local shape), posed by dual-quaternion skinning plus what linear
blend skinning cannot make: knuckles that protrude on flexion, palmar skin that creases
and bulges at bent joints, a thenar bulge on thumb opposition.

Pose effects are rest-space offsets, linear in each joint's flexion (0 at rest, full at
90 degrees), added before skinning; their fields over the vertices are precomputed once,
so posing a batch is a few einsums.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from dhmlite.rig.hand import DIGITS, N_JOINTS, PARENTS, HandModel
from dhmlite.rig.kinematics import dqs, forward_kinematics, skinning_transforms
from dhmlite.rig.skeleton import frame_child
from dhmlite.surface import vertex_normals
from dhmlite.synth.config import SubjectConfig
from dhmlite.synth.poses import FINGERS, flexion_angles
from dhmlite.synth.template import joint_radii

DIGIT_NAMES = ("thumb",) + FINGERS
#: joints whose flexion drives knuckle and crease effects
BENDING = tuple(j for f in FINGERS for j in DIGITS[f][:3]) + DIGITS["thumb"][2:4]


def segment_offsets(verts: np.ndarray, joints: np.ndarray, parents) -> np.ndarray:
    """``(V, J, 3)``: each vertex minus its closest point on the bone from joint ``j`` to
    its first child (zeros for tips)."""
    child = frame_child(parents)
    a = joints
    b = np.where((child >= 0)[:, None], joints[np.maximum(child, 0)], joints)
    ab = b - a
    L2 = np.maximum((ab * ab).sum(1), 1e-12)
    t = np.clip(((verts[:, None] - a[None]) * ab[None]).sum(-1) / L2, 0, 1)
    return verts[:, None] - (a[None] + t[..., None] * ab[None])


@dataclass
class TrueSubject:
    """The hidden subject. ``rest (V, 3)`` mm in the template's topology, ``bind (22, 4, 4)``
    (the template's orientations at the true joint positions), ``weights (V, 22)`` (the
    template's), ``params``: the drawn differences (JSON-able)."""

    rest: np.ndarray
    faces: np.ndarray
    bind: np.ndarray
    weights: np.ndarray
    params: dict
    cfg: SubjectConfig
    effects: dict = field(default_factory=dict)

    @property
    def joints(self) -> np.ndarray:
        return self.bind[:, :3, 3].copy()

    def bone_lengths(self) -> np.ndarray:
        p = self.joints
        out = np.zeros(N_JOINTS)
        par = np.asarray(PARENTS)
        out[1:] = np.linalg.norm(p[1:] - p[par[1:]], axis=1)
        return out

    def pose_offsets(self, rotations: torch.Tensor) -> torch.Tensor:
        """``(B, V, 3)`` rest-space offsets of the pose effects for local ``rotations``."""
        e = self.effects
        dt = rotations.dtype
        flex = flexion_angles(rotations)  # (B, J) deg
        f = (flex[:, list(BENDING)].clamp_min(0.0) / 90.0)  # (B, K)
        out = torch.einsum("bk,vkc->bvc", f, torch.as_tensor(e["bend"], dtype=dt))
        opp = (flex[:, DIGITS["thumb"][1]].clamp_min(0.0) / 60.0).clamp_max(1.0)  # CMC flexion
        out = out + opp[:, None, None] * torch.as_tensor(e["thenar"], dtype=dt)[None]
        return out

    def pose(self, rotations, root=None, effects: bool = True):
        """Pose the truth: ``rotations (B, 22, 3, 3)`` local, ``root (B, 3)`` wrist position
        (None: at rest). Returns ``(verts (B, V, 3), joints (B, 22, 3))`` mm, float64."""
        R = torch.as_tensor(rotations, dtype=torch.float64)
        bind = torch.as_tensor(self.bind)
        root = None if root is None else torch.as_tensor(root, dtype=torch.float64)
        G = forward_kinematics(R, bind, PARENTS, root)
        A = skinning_transforms(G, bind)
        rest = torch.as_tensor(self.rest)[None]
        if effects:
            rest = rest + self.pose_offsets(R)
        v = dqs(rest, torch.as_tensor(self.weights), A)
        return v, G[:, :, :3, 3]


def _bend_fields(rest, bind, cfg: SubjectConfig) -> np.ndarray:
    """``(V, K, 3)`` offsets at 90 degrees of flexion of each joint in :data:`BENDING`."""
    K = len(BENDING)
    radius = joint_radii()
    out = np.zeros((len(rest), K, 3))
    for k, j in enumerate(BENDING):  # 17 joints: a loop over fields, each vectorised
        Rj, pj = bind[j, :3, :3], bind[j, :3, 3]
        loc = (rest - pj) @ Rj  # joint-frame coordinates
        s = -loc[:, 0]  # along the bone, towards the child
        r = np.linalg.norm(loc[:, 1:], axis=1) + 1e-9
        palmar = np.clip(loc[:, 1] / r, 0, 1) ** 2
        dorsal = np.clip(-loc[:, 1] / r, 0, 1) ** 2
        # this joint's skin: near its bone axis (not the neighbouring digits, not deep palm)
        R0 = radius[j]
        near = (np.exp(-0.5 * (loc[:, 2] / (0.8 * R0)) ** 2)
                * np.exp(-0.5 * (np.maximum(r - 1.2 * R0, 0.0) / 3.0) ** 2))
        knuckle = cfg.knuckle_mm * np.exp(-0.5 * (s / cfg.knuckle_radius_mm) ** 2) * dorsal
        sb = cfg.bulge_radius_mm
        crease = (cfg.bulge_mm * (np.exp(-0.5 * ((s - sb) / (0.6 * sb)) ** 2)
                                  + np.exp(-0.5 * ((s + sb) / (0.6 * sb)) ** 2))
                  - cfg.fold_mm * np.exp(-0.5 * (s / cfg.fold_radius_mm) ** 2)) * palmar
        amount = (crease - knuckle) * near  # along +y (palmar) of the joint
        out[:, k] = amount[:, None] * Rj[:, 1][None]
    return out


def _thenar_field(rest, bind, normals, cfg: SubjectConfig) -> np.ndarray:
    t1, t2 = bind[DIGITS["thumb"][1], :3, 3], bind[DIGITS["thumb"][2], :3, 3]
    pal = bind[DIGITS["thumb"][1], :3, 1]
    c = t1 + 0.4 * (t2 - t1) + 8.0 * pal
    g = np.exp(-0.5 * (np.linalg.norm(rest - c, axis=1) / 13.0) ** 2)
    side = np.clip((normals @ pal), 0, 1)
    return cfg.thenar_mm * (g * side)[:, None] * normals


def make_subject(template: HandModel, cfg: SubjectConfig, rng: np.random.Generator) -> TrueSubject:
    """Draw the hidden subject from ``template`` (the amplitudes of ``cfg``)."""
    par = np.asarray(PARENTS)
    W = template.weights
    # 1. bone lengths
    scale = np.ones(N_JOINTS)
    scale[1:] = 1.0 + rng.uniform(-cfg.bone_length, cfg.bone_length, size=N_JOINTS - 1)
    hand = template.with_bone_lengths(template.bone_lengths() * scale)
    v, j = hand.verts.copy(), hand.joint_positions
    # 2. palm width: lateral (template x) scaling about the middle finger; digits shift rigidly
    pw = 1.0 + rng.uniform(-cfg.palm_width, cfg.palm_width)
    cx = j[DIGITS["middle"][0], 0]
    shift = np.zeros(N_JOINTS)
    for name in DIGIT_NAMES:
        idx = list(DIGITS[name])
        shift[idx] = (pw - 1.0) * (j[idx[0], 0] - cx)
    dv = W[:, 0] * (pw - 1.0) * (v[:, 0] - cx) + W[:, 1:] @ shift[1:]
    v[:, 0] += dv
    j[:, 0] += shift
    # 3. digit thickness: radial offsets from the bones, blended by the digit's weights
    thick = 1.0 + rng.uniform(-cfg.finger_thickness, cfg.finger_thickness, size=len(DIGIT_NAMES))
    off = segment_offsets(v, j, par)  # (V, J, 3)
    digit_of = np.full(N_JOINTS, -1)
    for d, name in enumerate(DIGIT_NAMES):
        idx = list(DIGITS[name])
        digit_of[idx[1:] if name == "thumb" else idx] = d
    tj = np.where(digit_of >= 0, thick[np.maximum(digit_of, 0)] - 1.0, 0.0)  # (J,)
    v = v + np.einsum("vj,vjc->vc", W * tj[None], off)
    # 4. smooth local shape: Gaussian bumps along the normals, peak |offset| = local_shape_mm
    n = vertex_normals(v, template.faces)
    centres = v[rng.choice(len(v), cfg.local_shape_bumps, replace=False)]
    radii = cfg.local_shape_radius_mm * rng.uniform(0.7, 1.3, cfg.local_shape_bumps)
    amp = rng.uniform(-1, 1, cfg.local_shape_bumps)
    d2 = ((v[:, None] - centres[None]) ** 2).sum(-1)
    field_ = (np.exp(-0.5 * d2 / radii**2) * amp).sum(1)
    field_ *= cfg.local_shape_mm / max(np.abs(field_).max(), 1e-9)
    v = v + field_[:, None] * n
    bind = template.bind.copy()
    bind[:, :3, 3] = j
    normals = vertex_normals(v, template.faces)
    params = {
        "bone_scale": scale.tolist(), "palm_width_scale": float(pw),
        "digit_thickness_scale": dict(zip(DIGIT_NAMES, thick.tolist(), strict=True)),
        "local_shape_peak_mm": float(np.abs(field_).max()),
    }
    subj = TrueSubject(v, template.faces.copy(), bind, W.copy(), params, cfg)
    subj.effects = {"bend": _bend_fields(v, bind, cfg), "thenar": _thenar_field(v, bind, normals, cfg)}
    return subj
