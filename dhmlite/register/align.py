"""The template placed on a scan from the scan alone: where the hand is, which way it
points, which side its thumb is on, and roughly how each digit is bent (beyond the paper).

A scan arrives in any frame, with a forearm of any length, holes and spikes. The search:

1. **Axis**: the scan's principal axes (PCA of its points). A hand with its forearm is
   longest along the forearm; the hand is at one end of that axis (both are tried).
2. **Candidates**: the template, in a few whole-hand poses (flat, half closed, a fist), is
   turned so that its forearm direction (the wrist's ``+x``, docs/contracts.md) lies along
   the axis, with its fingertips at the end tried, and rolled about the axis in
   ``rolls`` steps. Each candidate is also tried on the scan mirrored (``x -> -x``): a
   left hand is a right hand in the mirror, so the right-handed template fits a left hand's
   mirror image and not the left hand itself.
3. **Rigid ICP** (point to point, both directions, the forearm beyond the template's wrist
   plane left out, pairs farther than a shrinking cut dropped) moves each candidate; every
   candidate runs a few iterations, the best few run on.
4. **Digits**: for the best placements, each digit's bend is chosen from a grid (for a
   finger its knuckle's flexion times its two distal joints' curl; for the thumb its base's
   flexion and abduction times its curl) by how near the digit's posed skin lies to the scan;
   the digits are independent under skinning, so one batch of poses scores them all.
5. The placement whose pose fits best (the mean of the two directed mean distances, each
   capped at ``cap`` mm) wins. The runner-up of the other handedness is kept too: how much
   worse it fits says how sure the handedness is.

The result starts :func:`dhmlite.register.register_scan`: the articulated registration
does the fine work.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from dhmlite.errors import InputError
from dhmlite.register.articulated import RegisterSettings, RegistrationError, register_scan
from dhmlite.rig.hand import DIGITS
from dhmlite.rig.kinematics import (
    forward_kinematics,
    kabsch_rotation,
    lbs,
    matrix_to_quaternion,
    quaternion_to_matrix,
    skinning_transforms,
)
from dhmlite.surface import nearest_within
from dhmlite.threads import thread_map

#: the finger joints' flexion grid: knuckle (MCP) degrees, and the curl of PIP/DIP
#: (fractions of ``FINGER_CURL``)
MCP_DEG = (-10.0, 20.0, 50.0, 80.0)
CURL = (0.0, 0.35, 0.7, 1.0)
#: the knuckles' abduction, degrees (toward the thumb side negative for the index finger:
#: each finger's own frame; a grid symmetric about 0 needs no sign)
ABD_DEG = (-12.0, 0.0, 12.0)
FINGER_CURL = (95.0, 55.0)
#: the thumb's grid: base (CMC) flexion and abduction, degrees, and the curl of MCP/IP
THUMB_CMC_DEG = (-15.0, 15.0, 45.0)
THUMB_ABD_DEG = (-25.0, 5.0, 35.0)
THUMB_CURL = (0.0, 0.5, 1.0)
THUMB_DISTAL = (35.0, 45.0)
#: whole-hand poses the placements start from: every finger's grid index (mcp, curl), the thumb's
START_POSES = {"flat": ((1, 0, 1), (1, 1, 0)), "half": ((2, 1, 1), (1, 1, 1)), "fist": ((3, 3, 1), (2, 1, 2))}
FINGERS = ("index", "middle", "ring", "pinky")
#: every grid choice of a finger ``(mcp, curl, abd)`` and of the thumb ``(cmc, abd, curl)``
FINGER_GRID = [(m, c, a) for m in range(len(MCP_DEG)) for c in range(len(CURL)) for a in range(len(ABD_DEG))]
THUMB_GRID = [(a, b, c) for a in range(len(THUMB_CMC_DEG)) for b in range(len(THUMB_ABD_DEG))
              for c in range(len(THUMB_CURL))]  # fmt: skip


@dataclass
class Placement:
    """One candidate placement of the template on a scan.

    Attributes:
        rotation: ``(3, 3)`` the template's turn (template frame -> scan frame).
        translation: ``(3,)`` mm.
        mirrored: the scan was mirrored (``x -> -x``): a left hand.
        grid: per digit (thumb first) its grid indices (finger: mcp, curl, abd; thumb: cmc, abd, curl).
        score: mm, the mean of the two directed mean distances, capped.
    """

    rotation: np.ndarray
    translation: np.ndarray
    mirrored: bool
    grid: tuple
    score: float = np.inf

    def pose(self, hand) -> tuple[np.ndarray, np.ndarray]:
        """``(R (J, 3, 3), root (3,))``: the local rotations and wrist position that pose
        ``hand`` as placed: its grid pose, the wrist turned by ``rotation`` about the wrist
        (``R_0 = B0^T Q B0``, ``B0`` the wrist's bind rotation) and moved."""
        R = digit_rotations(hand.n_joints, self.grid[1:], self.grid[0])
        B0 = hand.bind[0, :3, :3]
        R[0] = B0.T @ self.rotation @ B0
        return R, self.rotation @ hand.bind[0, :3, 3] + self.translation


@dataclass
class Alignment:
    """What :func:`align_template` returns.

    Attributes:
        quaternions: ``(22, 4)`` local rotations (w, x, y, z) that pose the template on the
            (mirrored, where ``mirrored``) scan.
        root: ``(3,)`` mm, the wrist's position in that frame.
        mirrored: the scan is a left hand (fitted in its mirror image).
        score: mm, the winner's fit (capped mean of the two directed mean distances).
        other_hand_score: mm, the best fit of the other handedness.
        candidates: how many placements were tried.
    """

    quaternions: torch.Tensor
    root: torch.Tensor
    mirrored: bool
    score: float
    other_hand_score: float
    candidates: int


def rot(axis: int, deg: float) -> np.ndarray:
    """``(3, 3)`` rotation about coordinate ``axis`` by ``deg`` degrees."""
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _curl_finger(R: np.ndarray, name: str, curl: float) -> None:
    """Set finger ``name``'s PIP and DIP in ``R (J, 3, 3)`` to ``curl`` (a fraction of
    :data:`FINGER_CURL`), in place."""
    j = DIGITS[name]
    R[j[1]] = rot(2, -curl * FINGER_CURL[0])
    R[j[2]] = rot(2, -curl * FINGER_CURL[1])


def digit_rotations(n_joints: int, fingers, thumb) -> np.ndarray:
    """``(J, 3, 3)`` local rotations of a grid pose: ``fingers`` four ``(mcp, curl, abd)``
    grid indices, ``thumb`` one ``(cmc, abd, curl)``; flexion is ``R_z(-deg)`` (toward the
    palm, docs/contracts.md), abduction ``R_y(deg)``."""
    R = np.tile(np.eye(3), (n_joints, 1, 1))
    for name, (m, c, a) in zip(FINGERS, fingers, strict=True):
        j = DIGITS[name]
        R[j[0]] = rot(1, ABD_DEG[a]) @ rot(2, -MCP_DEG[m])
        _curl_finger(R, name, CURL[c])
    t = DIGITS["thumb"]
    cmc, abd, curl = thumb
    R[t[1]] = rot(1, THUMB_ABD_DEG[abd]) @ rot(2, -THUMB_CMC_DEG[cmc])
    R[t[2]] = rot(2, -THUMB_CURL[curl] * THUMB_DISTAL[0])
    R[t[3]] = rot(2, -THUMB_CURL[curl] * THUMB_DISTAL[1])
    return R


class _Posed:
    """The template's skinning buffers (float64) and its grid poses."""

    def __init__(self, hand):
        d = torch.float64
        self.hand = hand
        self.rest = torch.as_tensor(np.asarray(hand.verts), dtype=d)
        self.weights = torch.as_tensor(np.asarray(hand.weights), dtype=d)
        self.bind = torch.as_tensor(np.asarray(hand.bind), dtype=d)
        self.parents = np.asarray(hand.parents)
        w = np.asarray(hand.weights)
        owner = np.argmax(w, axis=1)
        self.digit_of = np.full(len(w), -1)  # vertex -> digit (0 thumb, 1..4 fingers), -1 palm
        for k, name in enumerate(("thumb",) + FINGERS):
            self.digit_of[np.isin(owner, DIGITS[name][1 if name == "thumb" else 0:])] = k
        self.wrist = hand.bind[0, :3, 3].copy()
        self.forearm = hand.bind[0, :3, 0].copy()  # the wrist's +x: toward the elbow
        self.palmar = hand.bind[0, :3, 1].copy()

    def pose(self, R: np.ndarray, idx=None) -> np.ndarray:
        """``(B, V, 3)`` the template posed by local rotations ``R (B, J, 3, 3)``, wrist at its
        bind place (``idx``: only those vertices)."""
        Rt = torch.as_tensor(R, dtype=torch.float64)
        G = forward_kinematics(Rt, self.bind, self.parents)
        rest, w = (self.rest, self.weights) if idx is None else (self.rest[idx], self.weights[idx])
        return lbs(rest, w, skinning_transforms(G, self.bind)).numpy()


def _kabsch(src: np.ndarray, dst: np.ndarray, w: np.ndarray):
    """The rotation and translation taking ``src (N, 3)`` onto ``dst`` in weighted least
    squares (:func:`dhmlite.rig.kinematics.kabsch_rotation` on the weighted, centred sets)."""
    w = w / max(w.sum(), 1e-12)
    cs, cd = w @ src, w @ dst
    H = (src - cs).T @ ((dst - cd) * w[:, None])
    R = kabsch_rotation(torch.as_tensor(H)).numpy()
    return R, cd - R @ cs


class _Problem:
    """One scan (or its mirror) against the template's poses: k-d trees built once."""

    def __init__(self, points, posed: _Posed, n_samples: int, cap: float, seed: int):
        from scipy.spatial import cKDTree

        rng = np.random.default_rng(seed)
        self.points = points
        self.tree = cKDTree(points)
        k = min(n_samples, len(points))
        self.sample = points[rng.choice(len(points), k, replace=False)]
        self.coarse = self.sample[: max(1, k // 3)]  # the first round's sample
        self.posed = posed
        self.cap = cap
        self.rng = rng
        self._trees: dict = {}

    def template(self, grid) -> tuple[np.ndarray, object, np.ndarray]:
        """The template posed at a grid pose: vertices, their k-d tree, a vertex sample (hand side)."""
        if grid not in self._trees:
            from scipy.spatial import cKDTree

            R = digit_rotations(self.posed.hand.n_joints, grid[1:], grid[0])
            v = self.posed.pose(R[None])[0]
            hand_side = (v - self.posed.wrist) @ self.posed.forearm <= 0
            idx = np.flatnonzero(hand_side)
            sub = idx[self.rng.choice(len(idx), min(len(idx), len(self.sample)), replace=False)]
            self._trees[grid] = (v, cKDTree(v), v[sub])
        return self._trees[grid]

    def score(self, p: Placement, iterations: int, coarse: bool = False) -> Placement:
        """``iterations`` of rigid ICP from ``p`` (in place), and its final score (``coarse``:
        on a third of the samples)."""
        v, tree, tsample = self.template(p.grid)
        sample = self.coarse if coarse else self.sample
        tsample = tsample[: len(sample)]
        Q, t = p.rotation, p.translation
        cap = self.cap
        for it in range(iterations + 1):
            wrist = Q @ self.posed.wrist + t
            forearm = Q @ self.posed.forearm
            # the farthest pair that counts: ICP's cut, or (the score alone) the cap
            cut = max(3 * cap * (1 - it / max(iterations, 1)), cap) if it < iterations else cap
            # scan -> template: scan points on the hand's side of the template's wrist
            s = sample[(sample - wrist) @ forearm <= 5.0]
            d1, i1 = nearest_within(tree, (s - t) @ Q, cut)  # into template coordinates
            # template -> scan
            u = tsample @ Q.T + t
            d2, i2 = nearest_within(self.tree, u, cut)
            near = self.points[i2]
            ok2 = (near - wrist) @ forearm <= 5.0
            score = 0.5 * (np.minimum(d1, cap).mean() if len(d1) else cap) + 0.5 * np.minimum(np.where(ok2, d2, cap), cap).mean()
            if it == iterations:
                break
            src = np.concatenate([v[i1] @ Q.T + t, u[ok2]])
            dst = np.concatenate([s, near[ok2]])
            w = (np.concatenate([d1, d2[ok2]]) < cut).astype(np.float64)
            if w.sum() < 10:
                break
            dR, dt = _kabsch(src, dst, w)
            Q, t = dR @ Q, dR @ t + dt
        p.rotation, p.translation, p.score = Q, t, float(score)
        return p

    def best_digits(self, p: Placement, rounds: int = 2) -> Placement:
        """Each digit's grid pose chosen in turn, the placement fixed (:meth:`choose_digits`)."""
        R, root = p.pose(self.posed.hand)
        p.grid, _ = self.choose_digits(R, root, rounds, start=p.grid)
        return p

    def choose_digits(self, R_base: np.ndarray, root: np.ndarray, rounds: int = 2, keep_current: bool = False,
                      start=None):
        """Each digit's grid pose chosen in turn (the others as they are) by the two-way fit:
        its skin's distance to the scan, and the scan's distance to the whole posed hand (a
        digit folded onto the palm lies near the scan, but leaves the scan's own digit
        unexplained). ``R_base (J, 3, 3)``: the pose whose wrist (and, with
        ``keep_current``, whose digits, as one more choice each) is kept; ``root (3,)``;
        ``start``: the grid the search starts from (default: the current digits, or the first choice).

        Returns ``(grid, R)``: per digit its choice (a grid tuple, or None where the
        current digit was kept) and the chosen pose's local rotations ``(J, 3, 3)``."""
        from scipy.spatial import cKDTree

        posed = self.posed
        J = posed.hand.n_joints
        fgrid, tgrid = FINGER_GRID, THUMB_GRID
        n = max(len(fgrid), len(tgrid))
        R = np.stack([digit_rotations(J, [fgrid[k % len(fgrid)]] * 4, tgrid[k % len(tgrid)]) for k in range(n)]
                     + ([R_base, *_knuckle_kept(R_base)] if keep_current else []))  # fmt: skip
        R[:, 0] = R_base[0]
        choices = [list(tgrid)] + [list(fgrid)] * 4
        slots = [list(range(len(tgrid)))] + [list(range(len(fgrid)))] * 4
        if keep_current:  # the current digit, and (fingers) its knuckle with each curl of the grid
            choices = [c + [None] for c in choices]
            slots = [s + [n] for s in slots]
            for k in range(1, 5):
                choices[k] = choices[k] + [("knuckle", c) for c in range(len(CURL))]
                slots[k] = slots[k] + [n + 1 + c for c in range(len(CURL))]
        cap = self.cap
        parts = [np.flatnonzero(posed.digit_of == k) for k in range(-1, 5)]  # palm, thumb, fingers
        parts = [i[:: max(1, len(i) // 200)] for i in parts]
        sub = np.concatenate(parts)
        Rt = torch.as_tensor(R, dtype=torch.float64)
        G = forward_kinematics(Rt, posed.bind, posed.parents, torch.as_tensor(root, dtype=torch.float64).expand(len(R), 3))
        A = skinning_transforms(G, posed.bind)
        V = np.zeros((len(R), posed.hand.n_verts, 3))
        V[:, sub] = lbs(posed.rest[sub], posed.weights[sub], A).numpy()
        wrist = G[0, 0, :3, 3].numpy()
        forearm = G[0, 0, :3, 0].numpy()
        s = self.sample[(self.sample - wrist) @ forearm <= 5.0]
        parts[0] = parts[0][(V[0, parts[0]] - wrist) @ forearm <= 0]
        # per part and choice: its skin's capped distance to the scan, and the scan's to it
        to_scan, from_scan = [], []
        for k in range(5):
            pts = V[slots[k]][:, parts[k + 1]]
            d, nn = nearest_within(self.tree, pts.reshape(-1, 3), cap)
            d = np.where((self.points[nn] - wrist) @ forearm <= 5.0, d, cap)
            to_scan.append(np.minimum(d, cap).reshape(len(slots[k]), -1).sum(1))
            from_scan.append(np.stack([cKDTree(q).query(s, distance_upper_bound=cap)[0] for q in pts]))
        palm = cKDTree(V[0, parts[0]]).query(s, distance_upper_bound=cap)[0]
        n_model = sum(len(i) for i in parts)
        if start is not None:
            index = [choices[k].index(start[k]) for k in range(5)]
        else:
            index = [slots[k].index(n) if keep_current else 0 for k in range(5)]
        for _ in range(rounds):
            for k in range(5):
                rest = palm.copy()
                for o in range(5):
                    if o != k:
                        rest = np.minimum(rest, from_scan[o][index[o]])
                d_scan = np.minimum(np.minimum(rest[None], from_scan[k]), cap).mean(1)  # (C,)
                others = sum(to_scan[o][index[o]] for o in range(5) if o != k)
                d_model = (others + to_scan[k]) / n_model  # the palm's own share is the same for all
                index[k] = int(np.argmin(d_scan + d_model))
        out = R_base.copy() if keep_current else digit_rotations(J, [fgrid[0]] * 4, tgrid[0])
        out[0] = R_base[0]
        for k, name in enumerate(("thumb",) + FINGERS):
            joints = list(DIGITS[name])
            out[joints] = R[slots[k][index[k]]][joints]
        return tuple(choices[k][index[k]] for k in range(5)), out


def _knuckle_kept(R_base: np.ndarray) -> list[np.ndarray]:
    """Per curl of :data:`CURL`, ``R_base (J, 3, 3)`` with every finger's PIP and DIP at that
    curl and its knuckle (MCP flexion and abduction) as it is: a registered finger whose
    knuckle sits right but whose distal joints stopped straight (closest points on the
    neighbouring phalanx) finds its curl again without the grid's coarse knuckle angles."""
    out = []
    for c in CURL:
        R = R_base.copy()
        for name in FINGERS:
            _curl_finger(R, name, c)
        out.append(R)
    return out


def _frames(points: np.ndarray, posed: _Posed, grid, rolls: int):
    """Initial placements of the template at ``grid`` on ``points``: hand at either end of the
    principal axis, rolled about it in ``rolls`` steps."""
    c = points.mean(0)
    _, _, Vt = np.linalg.svd(points - c, full_matrices=False)
    e1, e2, e3 = Vt
    v = posed.pose(digit_rotations(posed.hand.n_joints, grid[1:], grid[0])[None])[0]
    h = -posed.forearm  # wrist -> fingers
    a = posed.palmar - (posed.palmar @ h) * h
    a /= np.linalg.norm(a)
    src = np.stack([h, a, np.cross(h, a)], 1)
    hand_len = float(np.max((v - posed.wrist) @ h))
    centre_t = v[(v - posed.wrist) @ h >= 0].mean(0)
    s = (points - c) @ e1
    out = []
    for sign in (1.0, -1.0):
        end = np.percentile(sign * s, 99.5)
        band = points[sign * s >= end - hand_len]
        c_hand = band.mean(0)
        for k in range(rolls):
            phi = 2 * np.pi * k / rolls
            b = np.cos(phi) * e2 + np.sin(phi) * e3
            dst = np.stack([sign * e1, b, np.cross(sign * e1, b)], 1)
            Q = dst @ src.T
            t = c_hand - Q @ centre_t
            # slide along the axis so the fingertips reach the scan's end
            tip = (Q @ (posed.wrist + hand_len * h) + t - c) @ (sign * e1)
            t = t + (end - tip) * sign * e1
            out.append(Placement(Q, t, False, grid))
    return out


def align_template(hand, points, rolls: int = 12, keep: int = 3, n_samples: int = 1200, cap: float = 10.0,
                   mirror: bool = True, seed: int = 0, distinct_mm: float = 5.0, threads: int = 2) -> list[Alignment]:
    """Place the rigged template ``hand`` on a scan's ``points (N, 3)`` mm (module docstring).

    Args:
        hand: the rigged right-hand template (:class:`dhmlite.rig.HandModel`).
        points: the scan's points (forearm and all).
        rolls: turns about the principal axis tried at each end.
        keep: placements refined after the first round.
        n_samples: scan points (and template vertices) ICP uses.
        cap: mm, distances are capped here in the scores.
        mirror: also try the mirrored scan (left hands).
        seed: of the samples.
        distinct_mm: a placement whose joints lie within this (mean) of a better one's is dropped.
        threads: the first round's placements are scored on this many threads (the result
            does not depend on it).

    Returns:
        :class:`Alignment` s, the best first, each differing from those before it; with
        ``mirrored`` its pose is in the mirrored scan's frame (``x -> -x``).
    """
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 100:
        raise InputError(f"expected at least 100 scan points (N, 3), got shape {pts.shape}", "points")
    posed = _Posed(hand)
    problems = {False: _Problem(pts, posed, n_samples, cap, seed)}
    if mirror:
        problems[True] = _Problem(pts * np.array([-1.0, 1.0, 1.0]), posed, n_samples, cap, seed)
    starts = [(START_POSES[k][1],) + (START_POSES[k][0],) * 4 for k in START_POSES]
    first = []
    for mirrored, prob in problems.items():
        for grid in starts:
            prob.template(grid)  # built (and its sample drawn) here, in order: the threads only read it
            for p in _frames(prob.points, posed, grid, rolls):
                p.mirrored = mirrored
                first.append((prob, p))
    # the first round's placements are independent: side by side on ``threads`` threads
    # (the k-d trees and NumPy release the GIL), torch on one thread each
    cands = thread_map(lambda job: job[0].score(job[1], 3, coarse=True), first, threads)
    n_tried = len(cands)
    cands.sort(key=lambda p: p.score)
    # the best few of each handedness go on: digits chosen, then ICP at that pose
    finals = []
    for mirrored in problems:
        mine = [p for p in cands if p.mirrored == mirrored][:keep]
        for p in mine:
            prob = problems[mirrored]
            prob.score(p, 8)
            for _ in range(2):
                prob.best_digits(p)
                prob.score(p, 6)
            finals.append(p)
    finals.sort(key=lambda p: p.score)
    out, seen = [], []
    for p in finals:
        a = _alignment(hand, p, finals, n_tried)
        joints = _joints(hand, a)
        if all(np.linalg.norm(joints - j, axis=1).mean() > distinct_mm for j in seen):
            out.append(a)
            seen.append(joints)
    return out


def _alignment(hand, p: Placement, finals, n_tried: int) -> Alignment:
    other = [o.score for o in finals if o.mirrored != p.mirrored]
    R, root = p.pose(hand)
    q = matrix_to_quaternion(torch.as_tensor(R, dtype=torch.float64))
    return Alignment(q, torch.as_tensor(root, dtype=torch.float64), p.mirrored, p.score,
                     float(min(other)) if other else float("inf"), n_tried)  # fmt: skip


def _joints(hand, a: Alignment) -> np.ndarray:
    R = quaternion_to_matrix(a.quaternions)[None]
    G = forward_kinematics(R, torch.as_tensor(hand.bind, dtype=torch.float64), hand.parents, a.root[None])
    return G[0, :, :3, 3].numpy()


def regrid_digits(hand, points, quaternions, root, n_samples: int = 1200, cap: float = 10.0, seed: int = 0):
    """Search each digit's grid again about a registered pose (its palm placed far better
    than a rigid fit places it), the registered digit kept as one more choice, and for each
    finger its registered knuckle with each curl of the grid (:func:`_knuckle_kept`).

    Args:
        hand: the template; points: ``(N, 3)`` mm, the scan (mirrored for a left hand).
        quaternions: ``(22, 4)`` the registered local rotations; root: ``(3,)`` mm.

    Returns:
        ``(quaternions (22, 4), changed)``: the pose with each digit at its best choice, and
        the names of the digits that took a grid pose instead of the registered one.
    """
    posed = _Posed(hand)
    prob = _Problem(np.asarray(points, np.float64), posed, n_samples, cap, seed)
    R = quaternion_to_matrix(torch.as_tensor(np.asarray(quaternions), dtype=torch.float64)).numpy()
    grid, out = prob.choose_digits(R, np.asarray(root, np.float64), rounds=2, keep_current=True)
    changed = [name for name, g in zip(("thumb",) + FINGERS, grid, strict=True) if g is not None]
    return matrix_to_quaternion(torch.as_tensor(out)), changed


def short_settings(settings: RegisterSettings) -> RegisterSettings:
    """The short registration that follows a digits' regrid: ``settings`` with 6
    iterations, none of them rigid, and a start scale of at most 4 mm (the start is near)."""
    return replace(settings, iterations=6, rigid_iterations=0, sigma_start=min(4.0, settings.sigma_start))


def regrid_registration(hand, reg, points, normals, short: RegisterSettings, model=None, where: str = "scan"):
    """A registration ``reg`` (:class:`~dhmlite.register.articulated.Registration`) with its
    digits searched again (:func:`regrid_digits`) and, where some digit changes, a short
    registration (``short``: :func:`short_settings`) from there, kept if it fits better.

    Returns ``(registration, digits, iterations)``: the better one, the digits that took a
    grid pose in it (none where ``reg`` stays), and the short registration's iterations (0
    where none ran). A short registration that fails keeps ``reg``."""
    q2, changed = regrid_digits(hand, points, reg.quaternions.numpy(), reg.root.numpy())
    if not changed:
        return reg, [], 0
    try:
        reg2 = register_scan(hand, q2, reg.root, points, normals, short, model=model, where=where)
    except RegistrationError:
        return reg, [], 0
    if reg2.fit_mm < reg.fit_mm:
        return reg2, changed, reg2.iterations
    return reg, [], reg2.iterations
