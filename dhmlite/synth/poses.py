"""Anatomical hand poses: joint angles -> local rotations, joint limits, a grasp library,
test sequences, and a capsule self-penetration check.

A pose is 21 joint angles in degrees (:data:`ANGLE_NAMES`); flexion is positive towards
the palm. Finger MCPs swing (flexion about z, abduction about y, no twist: the minimal
rotation taking the bone to its new direction); PIPs and DIPs flex about z only; the
thumb's CMC (``b_r_thumb1``) swings and twists with opposition (``thumb_twist`` degrees of
axial rotation per degree of CMC flexion, as the metacarpal pronates); the thumb's MCP
swings, its IP flexes. ``b_r_thumb0`` and the tips stay at identity. In a joint's frame
the child lies along -x, so a flexion by ``a`` is ``R_z(-a)`` (the child moves to +y, the
palmar side).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dhmlite.rig.hand import DIGITS, N_JOINTS, PARENTS
from dhmlite.rig.kinematics import forward_kinematics

FINGERS = ("index", "middle", "ring", "pinky")
ANGLE_NAMES: tuple[str, ...] = tuple(
    f"{f}_{k}" for f in FINGERS for k in ("mcp_flex", "mcp_abd", "pip", "dip")
) + ("thumb_cmc_flex", "thumb_cmc_abd", "thumb_mcp_flex", "thumb_mcp_abd", "thumb_ip")
N_ANGLES = len(ANGLE_NAMES)
_A = {n: i for i, n in enumerate(ANGLE_NAMES)}

#: joint limits (degrees), (lo, hi) per angle
LIMITS = np.array(
    [(-20.0, 90.0), (-25.0, 25.0), (-5.0, 110.0), (-10.0, 80.0)] * 4
    + [(-25.0, 60.0), (-35.0, 40.0), (-10.0, 65.0), (-12.0, 12.0), (-15.0, 85.0)]
)
#: abduction sign that spreads each finger away from the middle finger
SPREAD_SIGN = {"index": -1.0, "middle": -0.25, "ring": 0.8, "pinky": 1.5}


def _rot(axis: int, deg: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` rotations about coordinate ``axis`` by ``deg`` degrees."""
    a = torch.deg2rad(deg)
    c, s = torch.cos(a), torch.sin(a)
    o, z = torch.ones_like(a), torch.zeros_like(a)
    if axis == 0:
        m = [o, z, z, z, c, -s, z, s, c]
    elif axis == 1:
        m = [c, z, s, z, o, z, -s, z, c]
    else:
        m = [c, -s, z, s, c, z, z, z, o]
    return torch.stack(m, -1).reshape(*deg.shape, 3, 3)


def swing(flex: torch.Tensor, abd: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` the twist-free rotation taking the bone direction ``-x`` to
    ``R_y(abd) R_z(-flex) (-x)``: flexion towards +y, abduction towards +z, degrees."""
    f, a = torch.deg2rad(flex), torch.deg2rad(abd)
    d = torch.stack([-torch.cos(f) * torch.cos(a), torch.sin(f), torch.cos(f) * torch.sin(a)], -1)
    u = torch.zeros_like(d)
    u[..., 0] = -1.0
    axis = torch.cross(u, d, dim=-1)  # sin(angle) * n
    c = (u * d).sum(-1)
    # Rodrigues with K = [axis]_x: R = I + K + K^2 / (1 + c)
    K = torch.zeros(*d.shape[:-1], 3, 3, dtype=d.dtype, device=d.device)
    K[..., 0, 1], K[..., 0, 2] = -axis[..., 2], axis[..., 1]
    K[..., 1, 0], K[..., 1, 2] = axis[..., 2], -axis[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -axis[..., 1], axis[..., 0]
    eye = torch.eye(3, dtype=d.dtype, device=d.device).expand_as(K)
    return eye + K + K @ K / (1.0 + c)[..., None, None].clamp_min(1e-9)


def angles_to_rotations(angles, thumb_twist: float = 0.25) -> torch.Tensor:
    """``angles (B, 21)`` degrees -> ``(B, 22, 3, 3)`` local rotations (float64 unless a
    tensor of another float dtype is given). The wrist's is identity."""
    ang = torch.as_tensor(angles)
    if not ang.is_floating_point():
        ang = ang.double()
    B = ang.shape[0]
    R = torch.eye(3, dtype=ang.dtype, device=ang.device).repeat(B, N_JOINTS, 1, 1)
    for f in FINGERS:
        j = DIGITS[f]
        a = ang[:, [_A[f"{f}_mcp_flex"], _A[f"{f}_mcp_abd"], _A[f"{f}_pip"], _A[f"{f}_dip"]]]
        R[:, j[0]] = swing(a[:, 0], a[:, 1])
        R[:, j[1]] = _rot(2, -a[:, 2])
        R[:, j[2]] = _rot(2, -a[:, 3])
    t = DIGITS["thumb"]
    cmc_f, cmc_a = ang[:, _A["thumb_cmc_flex"]], ang[:, _A["thumb_cmc_abd"]]
    R[:, t[1]] = swing(cmc_f, cmc_a) @ _rot(0, thumb_twist * cmc_f.clamp_min(0.0))
    R[:, t[2]] = swing(ang[:, _A["thumb_mcp_flex"]], ang[:, _A["thumb_mcp_abd"]])
    R[:, t[3]] = _rot(2, -ang[:, _A["thumb_ip"]])
    return R


def flexion_angles(rotations: torch.Tensor) -> torch.Tensor:
    """``(B, J)`` degrees: how far each joint's child bone is turned towards the joint's
    palmar side (+y) from the rest direction -x (the flexion a joint's skin feels)."""
    d = -rotations[..., :, 0]  # R @ (-x)
    return torch.rad2deg(torch.atan2(d[..., 1], -d[..., 0]))


# --------------------------------------------------------------- the grasp library
def _proto(fingers=None, thumb=(0.0, 0.0, 0.0, 0.0, 0.0), spread=0.0) -> np.ndarray:
    """A pose from per-finger ``(mcp, pip, dip)`` flexion (``fingers``: name or 'all' ->
    triple), a thumb ``(cmc_flex, cmc_abd, mcp_flex, mcp_abd, ip)`` and a spread (degrees of
    abduction of the index finger, the others in proportion)."""
    a = np.zeros(N_ANGLES)
    fingers = fingers or {}
    for f in FINGERS:
        mcp, pip, dip = fingers.get(f, fingers.get("all", (0.0, 0.0, 0.0)))
        a[_A[f"{f}_mcp_flex"]], a[_A[f"{f}_pip"]], a[_A[f"{f}_dip"]] = mcp, pip, dip
        a[_A[f"{f}_mcp_abd"]] = SPREAD_SIGN[f] * spread
    a[N_ANGLES - 5:] = thumb
    return a


_FIST = (80.0, 95.0, 55.0)

#: grasp -> (prototype at small object / closed, prototype at large object / open);
#: a pose is drawn between the two, plus a spread and per-joint jitter
GRASPS: dict[str, tuple[np.ndarray, np.ndarray]] = {
    "flat": (_proto(thumb=(0, -5, 0, 0, 0)), _proto({"all": (-12, 0, 0)}, (-15, -20, -5, 0, -5), spread=6)),
    "spread": (_proto(thumb=(-10, -25, 0, 0, 0), spread=12), _proto({"all": (-8, 0, 0)}, (-20, -30, -5, 0, -10), spread=20)),
    "relaxed": (_proto({"index": (12, 20, 10), "middle": (15, 25, 12), "ring": (18, 28, 14), "pinky": (22, 32, 16)}, (10, 0, 10, 0, 10), 3),
                _proto({"index": (28, 40, 20), "middle": (32, 45, 24), "ring": (38, 50, 26), "pinky": (42, 55, 28)}, (20, 5, 20, 0, 20), 0)),
    "fist": (_proto({"all": _FIST}, (45, 15, 35, 0, 45)), _proto({"all": (65, 90, 45)}, (30, 5, 25, 0, 25))),
    "power": (_proto({"all": (62, 80, 40)}, (40, 5, 30, 0, 30)), _proto({"all": (30, 45, 22)}, (20, 25, 10, 0, 10), 3)),
    "hook": (_proto({"all": (5, 90, 55)}, (-5, -15, 0, 0, 0)), _proto({"all": (0, 65, 35)}, (-10, -25, 0, 0, 0), 4)),
    "precision": (_proto({"index": (40, 45, 20), "middle": (45, 55, 30), "ring": (50, 60, 30), "pinky": (55, 65, 30)}, (42, 15, 15, 0, 15)),
                  _proto({"index": (25, 25, 10), "middle": (30, 30, 15), "ring": (35, 40, 20), "pinky": (40, 45, 20)}, (32, 25, 10, 0, 5), 4)),
    "tripod": (_proto({"index": (35, 45, 25), "middle": (35, 50, 25), "ring": (60, 75, 40), "pinky": (65, 80, 40)}, (45, 10, 20, 0, 20)),
               _proto({"index": (25, 30, 15), "middle": (25, 35, 15), "ring": (45, 60, 30), "pinky": (50, 65, 30)}, (35, 20, 10, 0, 10))),
    "lateral": (_proto({"all": (65, 85, 45)}, (5, -15, 10, 0, 25)), _proto({"all": (50, 75, 40)}, (0, -25, 5, 0, 10))),
    "spherical": (_proto({"all": (30, 40, 25)}, (40, 25, 20, 0, 15), 8), _proto({"all": (12, 18, 10)}, (25, 35, 5, 0, 5), 16)),
    "point": (_proto({"index": (0, 0, 0), "middle": _FIST, "ring": _FIST, "pinky": _FIST}, (40, 10, 30, 0, 35)),
              _proto({"index": (15, 15, 8), "middle": (70, 90, 50), "ring": (70, 90, 50), "pinky": (70, 90, 50)}, (25, 0, 20, 0, 20))),
    "pinch": (_proto({"index": (45, 55, 40), "middle": (20, 25, 15), "ring": (15, 20, 10), "pinky": (15, 20, 10)}, (45, 15, 25, 0, 40)),
              _proto({"index": (35, 40, 25), "middle": (10, 10, 5), "ring": (5, 5, 5), "pinky": (5, 5, 5)}, (38, 20, 15, 0, 25), 6)),
    "ok": (_proto({"index": (50, 55, 35), "middle": (5, 5, 5), "ring": (8, 8, 5), "pinky": (10, 10, 5)}, (45, 12, 25, 0, 30), 6),
           _proto({"index": (40, 45, 25), "middle": (15, 15, 10), "ring": (20, 20, 10), "pinky": (25, 25, 10)}, (40, 18, 20, 0, 20), 10)),
    "victory": (_proto({"index": (0, 0, 0), "middle": (0, 0, 0), "ring": _FIST, "pinky": _FIST}, (45, 15, 30, 0, 40), 10),
                _proto({"index": (10, 10, 5), "middle": (10, 10, 5), "ring": (70, 90, 50), "pinky": (70, 90, 50)}, (35, 5, 25, 0, 25), 16)),
    "thumbs_up": (_proto({"all": _FIST}, (-10, -20, -5, 0, -5)), _proto({"all": (65, 90, 45)}, (-20, -30, -10, 0, -15))),
    "rock": (_proto({"index": (0, 0, 0), "middle": _FIST, "ring": _FIST, "pinky": (0, 0, 0)}, (40, 10, 30, 0, 35), 8),
             _proto({"index": (10, 10, 5), "middle": (70, 90, 50), "ring": (70, 90, 50), "pinky": (10, 10, 5)}, (-10, -20, 0, 0, 0), 14)),
    "three": (_proto({"index": (0, 0, 0), "middle": (0, 0, 0), "ring": (0, 0, 0), "pinky": _FIST}, (45, 15, 30, 0, 40), 8),
              _proto({"index": (8, 8, 4), "middle": (8, 8, 4), "ring": (8, 8, 4), "pinky": (70, 90, 50)}, (35, 10, 25, 0, 30), 14)),
    "claw": (_proto({"all": (-5, 70, 60)}, (20, 20, 20, 0, 40), 10), _proto({"all": (10, 55, 50)}, (10, 30, 10, 0, 30), 16)),
    "disc": (_proto({"all": (20, 25, 20)}, (20, 35, 10, 0, 10), 14), _proto({"all": (10, 10, 10)}, (5, 40, 0, 0, 0), 20)),
}


def sample_grasps(rng: np.random.Generator, n: int, names=None, jitter_deg: float = 6.0):
    """``n`` poses drawn from the library: ``(angles (n, 21) deg, grasp index (n,), names)``.

    Grasps are used in turn (round robin over ``names``); each pose is a random blend of
    the grasp's two prototypes (object size), a random extra spread (+-4 deg at the
    index) and Gaussian jitter of ``jitter_deg`` per angle, clipped to :data:`LIMITS`."""
    names = list(GRASPS) if names is None else list(names)
    g = np.arange(n) % len(names)
    protos = np.stack([np.stack(GRASPS[k]) for k in names])  # (G, 2, 21)
    s = rng.uniform(0.0, 1.0, size=n)
    a = protos[g, 0] * (1 - s[:, None]) + protos[g, 1] * s[:, None]
    spread = rng.uniform(-4.0, 4.0, size=n)
    for f in FINGERS:
        a[:, _A[f"{f}_mcp_abd"]] += SPREAD_SIGN[f] * spread
    a = a + rng.normal(0.0, jitter_deg, size=a.shape)
    return np.clip(a, LIMITS[:, 0], LIMITS[:, 1]), g, names


#: grasps whose thumb tip meets a finger tip: grasp -> the fingers whose tips it meets
CONTACTS = {"pinch": ("index",), "ok": ("index",), "precision": ("index",), "tripod": ("index", "middle")}
THUMB_ANGLES = [_A[n] for n in ("thumb_cmc_flex", "thumb_cmc_abd", "thumb_mcp_flex", "thumb_ip")]


def close_contacts(angles: np.ndarray, grasp_names, bind: np.ndarray, gap_mm: float = 13.0,
                   steps: int = 80, thumb_twist: float = 0.25) -> np.ndarray:
    """Bend the thumb of contact grasps (:data:`CONTACTS`) until its tip joint is ``gap_mm``
    from the target finger tip(s) (the pads then touch): a few Adam steps on the thumb's
    CMC flexion/abduction, MCP and IP flexion, batched, within :data:`LIMITS`.

    ``angles (B, 21)`` deg, ``grasp_names`` (B,) names, ``bind (22, 4, 4)`` the skeleton.
    Returns the new ``(B, 21)`` angles (other grasps unchanged)."""
    rows = [i for i, g in enumerate(grasp_names) if g in CONTACTS]
    if not rows:
        return angles
    out = np.array(angles, dtype=np.float64)
    tips = np.zeros((len(rows), N_JOINTS))
    for k, i in enumerate(rows):
        for f in CONTACTS[grasp_names[i]]:
            tips[k, DIGITS[f][-1]] = 1.0 / len(CONTACTS[grasp_names[i]])
    tips = torch.as_tensor(tips)
    base = torch.as_tensor(out[rows])
    lo = torch.as_tensor(LIMITS[THUMB_ANGLES, 0])
    hi = torch.as_tensor(LIMITS[THUMB_ANGLES, 1])
    bind_t = torch.as_tensor(bind, dtype=torch.float64)
    with torch.no_grad():  # the finger tips do not move with the thumb
        p = forward_kinematics(angles_to_rotations(base, thumb_twist), bind_t, PARENTS)[:, :, :3, 3]
        target = torch.einsum("bj,bjc->bc", tips, p)
    t = DIGITS["thumb"]
    L = [torch.linalg.inv(bind_t[t[k - 1]]) @ bind_t[t[k]] for k in range(2, 5)]  # thumb2, 3, tip

    def thumb_tip(y):  # the thumb's chain alone (wrist and thumb0 stay at identity)
        R1 = swing(y[:, 0], y[:, 1]) @ _rot(0, thumb_twist * y[:, 0].clamp_min(0.0))
        R2 = swing(y[:, 2], base[:, _A["thumb_mcp_abd"]])
        R3 = _rot(2, -y[:, 3])
        G = bind_t[t[1], :3, :3] @ R1
        o = bind_t[t[1], :3, 3].expand(len(y), 3)
        for Lk, Rk in ((L[0], R2), (L[1], R3), (L[2], None)):
            o = o + (G @ Lk[:3, 3, None])[..., 0]
            G = G @ Lk[:3, :3] if Rk is None else G @ Lk[:3, :3] @ Rk
        return o

    def loss(x):
        d = torch.linalg.vector_norm(thumb_tip(torch.minimum(torch.maximum(x, lo), hi)) - target, dim=-1)
        return ((d - gap_mm) ** 2).sum() + 1e-3 * ((x - base[:, THUMB_ANGLES]) ** 2).sum()

    x = _adam(base[:, THUMB_ANGLES], loss, steps, lr=1.5)
    out[np.ix_(rows, THUMB_ANGLES)] = torch.minimum(torch.maximum(x, lo), hi).numpy()
    return out


def random_rotations(rng: np.random.Generator, n: int, max_deg: float) -> np.ndarray:
    """``(n, 3, 3)`` rotations about uniformly random axes by angles uniform in [0, max_deg]."""
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ang = np.deg2rad(rng.uniform(0.0, max_deg, size=n))
    K = np.zeros((n, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K = K - K.transpose(0, 2, 1)
    s, c = np.sin(ang)[:, None, None], np.cos(ang)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * K @ K


def with_wrist(rotations: torch.Tensor, world_rot: np.ndarray, bind: np.ndarray) -> torch.Tensor:
    """Set the wrist's local rotation so that the whole hand turns by ``world_rot (B, 3, 3)``
    about the wrist: ``R_0 = B0^T W B0`` with ``B0`` the wrist's bind rotation."""
    B0 = torch.as_tensor(bind[0, :3, :3], dtype=rotations.dtype)
    W = torch.as_tensor(world_rot, dtype=rotations.dtype)
    out = rotations.clone()
    out[:, 0] = B0.T @ W @ B0
    return out


# --------------------------------------------------------------- penetration
@dataclass(frozen=True)
class Capsules:
    """The hand as capsules for collision tests: ``a, b (C, 3)`` rest end points (mm),
    ``radius (C,)``, ``joint (C,)`` the joint whose transform carries each, ``digit (C,)``
    (0 thumb .. 4 pinky, 5 palm)."""

    a: np.ndarray
    b: np.ndarray
    radius: np.ndarray
    joint: np.ndarray
    digit: np.ndarray


def hand_capsules(joints: np.ndarray, finger_radii: dict, thumb_radii, palm_radius: float = 9.0,
                  thickness: dict | None = None) -> Capsules:
    """Capsules of the phalanges (joint -> child, mean radius) and of the palm (wrist
    region -> each MCP), from rest ``joints (22, 3)``; ``thickness``: per-digit factors."""
    thickness = thickness or {}
    a, b, r, jt, dg = [], [], [], [], []
    names = ("thumb",) + FINGERS
    for d, name in enumerate(names):
        idx = DIGITS[name]
        chain = idx[1:] if name == "thumb" else idx
        radii = thumb_radii if name == "thumb" else finger_radii[name]
        for k in range(len(chain) - 1):
            rk = 0.5 * (radii[k] + radii[k + 1]) * 0.95 * thickness.get(name, 1.0)
            p, q = joints[chain[k]], joints[chain[k + 1]]
            if k == len(chain) - 2:  # the skin ends about 1 mm beyond the tip joint
                u = (q - p) / np.linalg.norm(q - p)
                q = q - u * max(rk - 1.0, 0.0)
            a.append(p)
            b.append(q)
            r.append(rk)
            jt.append(chain[k])
            dg.append(d)
    for name in FINGERS:  # palm: from near the wrist to each knuckle, rigid with the wrist
        m = joints[DIGITS[name][0]]
        a.append(np.array([m[0] * 0.55, joints[0][1] + 14.0, m[2] - 3.0]))
        b.append(m - np.array([0.0, 6.0, 3.0]))
        r.append(palm_radius)
        jt.append(0)
        dg.append(5)
    return Capsules(np.array(a), np.array(b), np.array(r), np.array(jt), np.array(dg))


def capsule_pairs(caps: Capsules) -> np.ndarray:
    """``(P, 2)`` capsule pairs to test: different digits, palm vs the fingers' middle and
    distal phalanges and the thumb beyond its metacarpal."""
    i, j = np.triu_indices(len(caps.radius), 1)
    di, dj = caps.digit[i], caps.digit[j]
    keep = di != dj
    palm = (di == 5) | (dj == 5)
    other = np.where(di == 5, j, i)
    # palm only against segments that do not start at an MCP / the CMC
    starts_at_base = np.isin(caps.joint[other], [DIGITS[n][0] for n in FINGERS] + [DIGITS["thumb"][1]])
    keep &= ~(palm & starts_at_base)
    keep &= ~((di == 5) & (dj == 5))
    return np.stack([i[keep], j[keep]], 1)


def segment_distance(p1, q1, p2, q2, eps: float = 1e-9) -> torch.Tensor:
    """``(...,)`` closest distance between segments ``p1-q1`` and ``p2-q2`` (``(..., 3)``
    each), after Ericson, Real-Time Collision Detection 5.1.9 (branch-free)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, f = (d1 * d1).sum(-1), (d2 * d2).sum(-1), (d2 * r).sum(-1)
    c, b = (d1 * r).sum(-1), (d1 * d2).sum(-1)
    denom = a * e - b * b
    s = torch.where(denom > eps, ((b * f - c * e) / denom.clamp_min(eps)).clamp(0, 1), torch.zeros_like(a))
    t = (b * s + f) / e.clamp_min(eps)
    t_c = t.clamp(0, 1)
    s = torch.where(t < 0, (-c / a.clamp_min(eps)).clamp(0, 1), torch.where(t > 1, ((b - c) / a.clamp_min(eps)).clamp(0, 1), s))
    c1 = p1 + d1 * s[..., None]
    c2 = p2 + d2 * t_c[..., None]
    return torch.linalg.vector_norm(c1 - c2, dim=-1)


def _adam(x: torch.Tensor, loss_fn, steps: int, lr: float) -> torch.Tensor:
    """Minimise ``loss_fn(x)`` by Adam, written out (importing torch.optim costs seconds:
    it pulls in dynamo). Returns the optimised copy of ``x``."""
    x = x.detach().clone().requires_grad_(True)
    m, v = torch.zeros_like(x), torch.zeros_like(x)
    for k in range(1, steps + 1):
        (g,) = torch.autograd.grad(loss_fn(x), x)
        with torch.no_grad():
            m.mul_(0.9).add_(0.1 * g)
            v.mul_(0.999).add_(0.001 * g * g)
            x -= lr * (m / (1 - 0.9**k)) / ((v / (1 - 0.999**k)).sqrt() + 1e-8)
    return x.detach()


def resolve_penetration(angles: np.ndarray, bind, caps: Capsules, tol: float, pairs=None,
                        steps: int = 60, thumb_twist: float = 0.25, margin: float = 0.5) -> np.ndarray:
    """Back poses out of self-penetration: a few Adam steps (batched, all 21 angles, kept
    in :data:`LIMITS`) on ``sum relu(depth - tol + margin)^2`` over the capsule pairs plus
    a small pull towards the original angles, so a fist stays a fist with its fingertips
    resting on the palm. ``angles (B, 21)`` deg -> ``(B, 21)`` deg."""
    pairs = capsule_pairs(caps) if pairs is None else pairs
    base = torch.as_tensor(np.asarray(angles, dtype=np.float64))
    lo, hi = torch.as_tensor(LIMITS[:, 0]), torch.as_tensor(LIMITS[:, 1])
    bad = penetration_depth(angles_to_rotations(base, thumb_twist), bind, caps, pairs) > tol - margin
    if not bad.any():
        return np.asarray(angles, dtype=np.float64)
    b0 = base[bad]

    def loss(x):
        a = torch.minimum(torch.maximum(x, lo), hi)
        d = pair_depths(angles_to_rotations(a, thumb_twist), bind, caps, pairs)
        return (torch.relu(d - tol + margin) ** 2).sum() + 1e-3 * ((x - b0) ** 2).sum()

    x = _adam(b0, loss, steps, lr=1.0)
    out = base.clone()
    out[bad] = torch.minimum(torch.maximum(x, lo), hi)
    return out.numpy()


def pair_depths(rotations: torch.Tensor, bind, caps: Capsules, pairs) -> torch.Tensor:
    """``(B, P)`` mm: interpenetration ``radius_i + radius_j - distance`` of each capsule pair."""
    dt = rotations.dtype
    bind_t = torch.as_tensor(bind, dtype=dt)
    G = forward_kinematics(rotations, bind_t, PARENTS)
    A = G @ torch.linalg.inv(bind_t)  # (B, J, 4, 4)
    jt = torch.as_tensor(caps.joint)

    def move(p):
        p = torch.as_tensor(p, dtype=dt)
        T = A[:, jt]
        return (T[..., :3, :3] @ p[None, :, :, None])[..., 0] + T[..., :3, 3]

    a, b = move(caps.a), move(caps.b)
    i, j = torch.as_tensor(pairs[:, 0]), torch.as_tensor(pairs[:, 1])
    dist = segment_distance(a[:, i], b[:, i], a[:, j], b[:, j])
    rad = torch.as_tensor(caps.radius, dtype=dt)
    return rad[i] + rad[j] - dist


def penetration_depth(rotations: torch.Tensor, bind, caps: Capsules, pairs=None) -> torch.Tensor:
    """``(B,)`` mm: the deepest interpenetration between capsule pairs (``radius_i +
    radius_j - distance``; <= 0 when nothing touches) of the hand posed by ``rotations
    (B, 22, 3, 3)`` on the skeleton ``bind (22, 4, 4)``."""
    pairs = capsule_pairs(caps) if pairs is None else pairs
    return pair_depths(rotations, bind, caps, pairs).max(-1).values
