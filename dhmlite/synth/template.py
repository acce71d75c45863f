"""The procedural template hand: an implicit surface (smooth union of tapered, flattened
capsules, a palm volume, thenar and hypothenar eminences, knuckles and finger pads) on
the skeleton of :mod:`dhmlite.synth.skeleton`, meshed by marching cubes, remeshed by
pymeshlab's isotropic remeshing to about 12,500 vertices, skinned with bone-heat weights.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from dhmlite.errors import InputError
from dhmlite.rig.hand import DIGITS, JOINT_NAMES, PARENTS, HandModel
from dhmlite.rig.skinning import compute_weights
from dhmlite.synth import sdf
from dhmlite.synth.config import TemplateConfig
from dhmlite.synth.skeleton import template_bind, template_joints
from dhmlite.synth.volume import marching_cubes, sample_narrow_band

log = logging.getLogger(__name__)

#: radii (mm) of each finger at its MCP, PIP, DIP and tip joints
FINGER_RADII = {
    "index": (9.0, 8.1, 7.3, 6.4),
    "middle": (9.3, 8.4, 7.5, 6.6),
    "ring": (8.8, 7.9, 7.1, 6.2),
    "pinky": (7.8, 7.0, 6.3, 5.6),
}
#: radii of the thumb at its CMC (thumb1), MCP, IP joints and tip
THUMB_RADII = (11.0, 10.0, 9.2, 7.6)
FLATTEN = 0.86  # finger thickness / width
WRIST_CUT_Y = -6.0  # the template ends at this plane (no forearm)


def joint_radii(scale: float = 1.0) -> np.ndarray:
    """``(22,)`` mm: the template digit's radius at each joint (the wrist's: half the palm
    thickness; ``b_r_thumb0``: the thumb's at its CMC)."""
    r = np.full(len(JOINT_NAMES), 14.0)
    for f, radii in FINGER_RADII.items():
        r[list(DIGITS[f])] = radii
    t = DIGITS["thumb"]
    r[list(t[1:])] = THUMB_RADII
    r[t[0]] = THUMB_RADII[0]
    return r * scale


def _frames(bind):
    return bind[:, :3, 0], bind[:, :3, 1], bind[:, :3, 2]  # x (to parent side), palmar, lateral


def digit_sdf(p: np.ndarray, joints: np.ndarray, bind: np.ndarray, digit: str,
              radii, flatten: float = FLATTEN) -> np.ndarray:
    """``(N,)`` distance to one digit (phalanges, PIP/DIP knuckles, finger pad).

    The last segment stops short of the tip joint so that the skin ends about 1 mm
    beyond it (the tip keypoint lies just inside the fingertip)."""
    idx = DIGITS[digit]
    chain = idx[1:] if digit == "thumb" else idx  # thumb: CMC (thumb1) onwards
    _, palmar, _ = _frames(bind)
    d = None
    for k in range(len(chain) - 1):
        a, b = joints[chain[k]], joints[chain[k + 1]]
        r1, r2 = radii[k], radii[k + 1]
        if k == len(chain) - 2:
            u = (b - a) / np.linalg.norm(b - a)
            b = b - u * (r2 - 1.0)
        q = sdf.squash(p, a, palmar[chain[k]], flatten)
        dk = sdf.round_cone(q, a, b, r1, r2) * flatten
        d = dk if d is None else sdf.smooth_union(d, dk, 1.5)
    # dorsal knuckle bumps at the two distal interphalangeal joints before the tip
    for k in (1, 2):
        j = chain[k]
        c = joints[j] - palmar[j] * radii[k] * 0.25
        d = sdf.smooth_union(d, np.linalg.norm(p - c, axis=1) - radii[k] * 0.85, 2.5)
    # finger pad on the palmar side of the last phalanx
    j3, tip = joints[chain[-2]], joints[chain[-1]]
    ax = (tip - j3) / np.linalg.norm(tip - j3)
    pal = palmar[chain[-2]]
    lat = np.cross(ax, pal)
    c = j3 + 0.5 * (tip - j3) + pal * radii[-2] * 0.3
    pad = sdf.ellipsoid(p, c, np.stack([ax, pal, lat]), (9.0, radii[-2] * 0.72, radii[-2] * 0.85))
    return sdf.smooth_union(d, pad, 2.0)


def palm_sdf(p: np.ndarray, joints: np.ndarray, bind: np.ndarray) -> np.ndarray:
    """``(N,)`` distance to the palm: a tapered rounded slab whose distal edge follows the
    knuckle line, metacarpal heads, thenar and hypothenar eminences, the wrist."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    mcp = joints[[DIGITS[f][0] for f in ("index", "middle", "ring", "pinky")]]
    # distal edge: piecewise linear through the MCPs along x
    order = np.argsort(mcp[:, 0])
    top = np.interp(x, mcp[order, 0], mcp[order, 1]) - 2.0
    bottom = 4.0
    half_w = 21.0 + 8.0 * np.clip(y / 80.0, 0.0, 1.0)  # widens towards the knuckles
    cx = 2.5
    cz = -3.0
    q = np.stack([np.abs(x - cx) - half_w, np.abs(y - 0.5 * (top + bottom)) - 0.5 * (top - bottom),
                  np.abs(z - cz) - 7.5], 1)
    d = np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(1), 0.0) - 6.5
    # metacarpals ending in the knuckle heads
    for m in mcp:
        base = np.array([m[0] * 0.55, 12.0, -2.0])
        head = m + np.array([0.0, -2.0, 1.5])
        d = sdf.smooth_union(d, sdf.round_cone(p, base, head, 8.5, 9.0), 7.0)
    # thenar eminence along the thumb's metacarpal, hypothenar along the ulnar edge
    t1, t2 = joints[DIGITS["thumb"][1]], joints[DIGITS["thumb"][2]]
    ax = (t2 - t1) / np.linalg.norm(t2 - t1)
    pal = np.array([0.35, 0.0, -1.0])
    pal = pal - (pal @ ax) * ax
    pal /= np.linalg.norm(pal)
    c = t1 + 0.35 * (t2 - t1) + pal * 4.0 + np.array([6.0, -2.0, 0.0])
    thenar = sdf.ellipsoid(p, c, np.stack([ax, pal, np.cross(ax, pal)]), (25.0, 13.0, 15.0))
    d = sdf.smooth_union(d, thenar, 9.0)
    hypo = sdf.ellipsoid(p, (23.0, 36.0, -8.0), np.eye(3), (12.0, 30.0, 10.0))
    d = sdf.smooth_union(d, hypo, 8.0)
    # the wrist: a flattened cylinder
    q = sdf.squash(p, np.array([0.0, 0.0, -3.0]), (0.0, 0.0, 1.0), 0.66)
    wrist = sdf.round_cone(q, (0.0, -25.0, -3.0), (0.0, 22.0, -3.0), 27.0, 28.0) * 0.66
    d = sdf.smooth_union(d, wrist, 10.0)
    return d


def hand_sdf(p: np.ndarray, joints: np.ndarray | None = None, bind: np.ndarray | None = None,
             scale: float = 1.0) -> np.ndarray:
    """``(N,)`` float32 signed distance (mm, negative inside) of the template hand at
    ``p (N, 3)`` mm, cut flat at the wrist (``y = WRIST_CUT_Y``)."""
    if joints is None:
        joints = template_joints(scale)
    if bind is None:
        bind = template_bind(scale)
    p = np.asarray(p, dtype=np.float64) / scale
    joints = joints / scale
    d = palm_sdf(p, joints, bind)
    for f, r in FINGER_RADII.items():
        d = sdf.smooth_union(d, digit_sdf(p, joints, bind, f, r), 5.0)
    d = sdf.smooth_union(d, digit_sdf(p, joints, bind, "thumb", THUMB_RADII, 0.84), 7.0)
    d = sdf.smooth_intersection(d, WRIST_CUT_Y - p[:, 1], 3.0)
    return (d * scale).astype(np.float32)


def template_bounds(scale: float = 1.0, margin: float = 16.0):
    j = template_joints(scale)
    lo = j.min(0) - margin * scale
    hi = j.max(0) + margin * scale
    lo[1] = (WRIST_CUT_Y - 4.0) * scale
    return lo, hi


def remesh(verts, faces, target_verts: int, iterations: int = 8):
    """Isotropic remeshing (pymeshlab) to about ``target_verts`` vertices; keeps the
    largest connected component. Returns ``(verts, faces)``."""
    import pymeshlab

    def run(edge):
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(verts, faces))
        ms.meshing_isotropic_explicit_remeshing(iterations=iterations, targetlen=pymeshlab.PureValue(edge),
                                                selectedonly=False)  # pymeshlab keeps earlier calls' values
        ms.meshing_remove_connected_component_by_diameter(mincomponentdiag=pymeshlab.PercentageValue(50))
        m = ms.current_mesh()
        return m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)

    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()
    edge = np.sqrt(2.0 * area / (np.sqrt(3.0) * target_verts))
    v, f = run(edge)
    edge *= np.sqrt(len(v) / target_verts)  # one correction step
    return run(edge)


def _cache_dir() -> Path:
    return Path(os.environ.get("DHMLITE_CACHE", Path.home() / ".cache" / "dhmlite"))


def build_template(cfg: TemplateConfig | None = None, cache: bool = True) -> HandModel:
    """The studio's template :class:`HandModel` (deterministic from ``cfg``; cached under
    ``$DHMLITE_CACHE`` or ``~/.cache/dhmlite``)."""
    cfg = cfg or TemplateConfig()
    if cfg.target_verts < 500:
        raise InputError(f"target_verts must be >= 500, got {cfg.target_verts}", "template")
    import dataclasses
    import hashlib
    import json

    key = hashlib.sha1(json.dumps([dataclasses.asdict(cfg), _VERSION], sort_keys=True).encode()).hexdigest()[:12]
    path = _cache_dir() / f"template-{key}.npz"
    bind = template_bind(cfg.scale)
    if cache and path.exists():
        try:
            z = np.load(path)
            return HandModel(z["verts"], z["faces"], list(JOINT_NAMES), np.asarray(PARENTS), bind,
                             z["weights"], meta={"source": "dhmlite.synth", "template_key": key})
        except (OSError, ValueError, KeyError):
            log.warning("template cache %s unreadable; rebuilding", path)
    lo, hi = template_bounds(cfg.scale)
    vol = sample_narrow_band(lambda q: hand_sdf(q, scale=cfg.scale), lo, hi, cfg.grid_mm * cfg.scale)
    v, f = marching_cubes(vol)
    v, f = remesh(v, f, cfg.target_verts)
    w = compute_weights(v, f, bind[:, :3, 3], np.asarray(PARENTS), cfg.max_influences)
    hand = HandModel(v, f, list(JOINT_NAMES), np.asarray(PARENTS), bind, w,
                     meta={"source": "dhmlite.synth", "template_key": key}).validate("studio template")
    if cache:
        from dhmlite.io.atomic import save_npz

        try:
            save_npz(path, verts=hand.verts, faces=hand.faces, weights=hand.weights)
        except OSError as e:
            log.warning("could not cache the template at %s (%s)", path, e)
    return hand


_VERSION = 2  # bump when the template geometry changes
