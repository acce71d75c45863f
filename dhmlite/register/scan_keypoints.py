"""Keypoints from a scan alone: the rigged template found on the scan, registered to it,
and its joints read off as DeepHandMesh's 21 keypoints (beyond the paper).

For one scan (:func:`scan_keypoints`):

1. **Placement** (:func:`dhmlite.register.align.align_template`): where the hand is, which
   way it points, whether it is a left hand (fitted in its mirror image), each digit's
   rough bend; the best few distinct placements, best first.
2. **Articulated registration** (:func:`dhmlite.register.register_scan`, the engine
   training's pose refinement uses) from the best placement, with the bone lengths as
   unknowns (``RegisterSettings.lengths``) and the pose solver's anatomy rows (hinges, soft
   joint limits) on.
3. **Digits again** (:func:`dhmlite.register.align.regrid_registration`): about the registered
   pose each digit's grid is searched again; where one changes, a short registration runs
   from there and is kept if it fits better.
4. The best ``probes`` placements (and the other handedness's best) are each probed first
   by a short registration, and the full one starts from the best probe; a fit worse than
   ``accept_mm`` goes on to the next probe (at most ``tries``); the best fit wins.

For a subject (:func:`subject_lengths` and :func:`subject_palm_width`, then
:func:`refit`): the bone lengths and the palm's width are re-estimated over all scans (each
one's median over the scans that fitted) and every scan is registered again from its pose
with them fixed, so that one skeleton explains every scan.

Each keypoint gets a confidence in [0.01, 1]: the fraction of the skin around its joint
(vertices whose main weight is on the joint or its parent) that lies within
``inlier_mm`` of the scan, times a factor of the whole fit (1 up to ``good_fit_mm``,
falling to 0 at ``max_fit_mm``) and the same factor of its digit's own fit (its skin's mean
distance to the scan): a finger registered into another pose lies near some scan, but not
all of it. A fit above ``max_fit_mm``, or too few inliers, raises
:class:`~dhmlite.register.RegistrationError`: the scan is not a hand this template fits.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from dhmlite.errors import InputError
from dhmlite.register.align import align_template, regrid_registration, short_settings
from dhmlite.register.articulated import RegisterSettings, RegistrationError, register_scan
from dhmlite.rig.hand import KEYPOINT_TO_JOINT
from dhmlite.threads import thread_map

MIRROR = np.array([-1.0, 1.0, 1.0])

#: registration from a placement: lengths and the palm's width free (held weakly: a scan's
#: energy is a mean over its points, and the subject's skeleton is a median over the scans),
#: anatomy on, a wide start
FIRST = RegisterSettings(lengths=True, palm_width=True, prior_length=0.2, anatomy=0.01, sigma_start=10.0,
                         max_points=4000, max_fit_mm=1e9, min_inliers=0.0)  # fmt: skip
#: the short registrations: after a digit's regrid, and the subject's refit
SHORT = short_settings(FIRST)
#: the probe that ranks the placements: a few iterations on few points, lengths fixed
PROBE = replace(FIRST, lengths=False, palm_width=False, iterations=4, rigid_iterations=1, max_points=1500)


@dataclass(frozen=True)
class ScanKeypointSettings:
    """Settings of :func:`scan_keypoints` (mm).

    Attributes:
        accept_mm: a fit at or below this ends the search over placements.
        tries: placements registered at most.
        good_fit_mm: fits up to this take full confidence.
        max_fit_mm: a fit above this is refused (not a hand, or not found).
        min_inliers: the fraction of points (both directions) within ``inlier_mm`` of the
            other surface below which the fit is refused.
        inlier_mm: the distance that counts a point as explained.
        ambiguous_mm: the other handedness fitting within this of the chosen one is a warning.
        probes: placements ranked by a probe (a short registration; ``probe``: its settings).
        register: the first registration's settings; ``short``: the short ones'.
        threads: the placements' first round and the probes run side by side on this many
            threads, torch on one thread each (they are independent: the result does not
            depend on it).
    """

    accept_mm: float = 1.5
    tries: int = 3
    probes: int = 4
    good_fit_mm: float = 1.5
    max_fit_mm: float = 3.0
    min_inliers: float = 0.6
    inlier_mm: float = 3.0
    ambiguous_mm: float = 0.15
    register: RegisterSettings = FIRST
    short: RegisterSettings = SHORT
    probe: RegisterSettings = PROBE
    threads: int = 2


@dataclass
class ScanKeypoints:
    """What :func:`scan_keypoints` returns.

    Attributes:
        keypoints: ``(21, 3)`` mm in the scan's own frame (a left hand's as they are, not mirrored).
        confidence: ``(21,)`` in [0.01, 1].
        hand: ``"right"`` or ``"left"``.
        quaternions, root, bone_lengths: the registered pose (in right-hand space: mirrored
            for a left hand) and the rest skeleton's ``(22,)`` bone lengths, mm.
        palm_width: the palm's width relative to the template's (``HandModel.with_palm_width``).
        fit_mm: the final mean of the two directed mean distances; inliers: the fraction
            within ``inlier_mm``.
        digits: per digit, the mean distance (mm) of its skin to the scan.
        iterations: registration iterations run in all; seconds: wall time.
        tries: placements registered; handedness_margin_mm: how much worse the other
            handedness's best probe fitted.
        warnings: plain-language notes (a low confidence, an uncertain handedness).
    """

    keypoints: np.ndarray
    confidence: np.ndarray
    hand: str
    quaternions: torch.Tensor
    root: torch.Tensor
    bone_lengths: np.ndarray
    fit_mm: float
    inliers: float
    digits: dict
    iterations: int
    seconds: float
    tries: int
    handedness_margin_mm: float
    warnings: list = field(default_factory=list)
    palm_width: float = 1.0

    def summary(self) -> dict:
        """A JSON-able digest for ``keypoints_report.json``."""
        return {"hand": self.hand, "fit_mm": round(self.fit_mm, 4), "inliers": round(self.inliers, 4),
                "digits_mm": {k: round(v, 3) for k, v in self.digits.items()},
                "confidence_min": round(float(self.confidence.min()), 3),
                "confidence_mean": round(float(self.confidence.mean()), 3),
                "iterations": self.iterations, "seconds": round(self.seconds, 2), "placements_tried": self.tries,
                "handedness_margin_mm": round(self.handedness_margin_mm, 3),
                "bone_lengths_mm": [round(float(x), 3) for x in self.bone_lengths],
                "palm_width": round(self.palm_width, 5), "warnings": self.warnings}  # fmt: skip


def _skin_owner(hand) -> np.ndarray:
    return np.argmax(np.asarray(hand.weights), axis=1)


def joint_support(hand, verts: np.ndarray, scan_tree, inlier_mm: float) -> tuple[np.ndarray, dict]:
    """``(22,)`` per joint the fraction of its skin (vertices whose main weight is on the
    joint or its parent) within ``inlier_mm`` of the scan, and per digit its skin's mean
    distance to the scan (mm, capped at 10)."""
    from dhmlite.register.align import FINGERS
    from dhmlite.rig.hand import DIGITS

    owner = _skin_owner(hand)
    d, _ = scan_tree.query(verts, distance_upper_bound=10.0)
    d = np.minimum(d, 10.0)
    par = np.asarray(hand.parents)
    out = np.zeros(hand.n_joints)
    for j in range(hand.n_joints):
        near = np.isin(owner, [j] + ([par[j]] if par[j] >= 0 else []))
        out[j] = float(np.mean(d[near] <= inlier_mm)) if near.any() else 0.0
    digits = {}
    for name in ("thumb",) + FINGERS:
        m = np.isin(owner, DIGITS[name])
        digits[name] = float(d[m].mean()) if m.any() else float("nan")
    return out, digits


def fit_factor(fit_mm: float, s: ScanKeypointSettings) -> float:
    """1 for a fit up to ``good_fit_mm``, falling linearly to 0 at ``max_fit_mm``."""
    return float(np.clip((s.max_fit_mm - fit_mm) / (s.max_fit_mm - s.good_fit_mm), 0.0, 1.0))


def digit_factors(digits: dict, s: ScanKeypointSettings) -> np.ndarray:
    """``(21,)``: each keypoint's :func:`fit_factor` of its digit's fit (``digits``: name ->
    mm, as :func:`joint_support` gives them); 1 for the wrist."""
    from dhmlite.rig.hand import DIGITS

    out = np.ones(len(KEYPOINT_TO_JOINT))
    for name, joints in DIGITS.items():
        f = digits.get(name, float("nan"))
        fac = fit_factor(f, s) if np.isfinite(f) else 1.0
        out[np.isin(KEYPOINT_TO_JOINT, joints)] = fac
    return out


def _read_off(template, reg, points, mirrored: bool, s: ScanKeypointSettings):
    """``(keypoints (21, 3), confidence (21,), digits)`` of a registration ``reg`` of
    ``template`` to ``points`` (in right-hand space): the joints, mirrored back to the scan's
    frame for a left hand; the confidence as the module docstring says."""
    from scipy.spatial import cKDTree

    support, digits = joint_support(template, reg.verts.numpy(), cKDTree(points), s.inlier_mm)
    g = fit_factor(reg.fit_mm, s)
    conf = np.clip(support[list(KEYPOINT_TO_JOINT)] * g * digit_factors(digits, s), 0.01, 1.0)
    joints = reg.joints.numpy()[list(KEYPOINT_TO_JOINT)]
    return (joints * MIRROR if mirrored else joints), conf, digits


def scan_keypoints(hand, points, normals, settings: ScanKeypointSettings | None = None,
                   where: str = "scan") -> ScanKeypoints:
    """The 21 keypoints of one scan (module docstring).

    Args:
        hand: the rigged right-hand template, mm.
        points: ``(N, 3)`` mm, the scan's points (forearm and all); normals: ``(N, 3)`` unit.
        settings: :class:`ScanKeypointSettings`.
        where: the scan's name in errors and warnings.

    Raises:
        RegistrationError: no placement fits (``max_fit_mm``, ``min_inliers``).
    """
    s = settings or ScanKeypointSettings()
    t0 = time.perf_counter()
    pts = np.asarray(points, np.float64)
    nrm = np.asarray(normals, np.float64)
    placements = align_template(hand, pts, threads=s.threads)
    cands = placements[: s.probes]
    other = [a for a in placements if a.mirrored != placements[0].mirrored]
    if other and all(a.mirrored == placements[0].mirrored for a in cands):
        cands.append(other[0])  # the other hand's best is always probed
    # a short registration of each: its fit ranks the placements far better than a rigid
    # fit does (a flat hand and its mirror image differ little until the digits move)
    clouds = {False: (pts, nrm), True: (pts * MIRROR, nrm * MIRROR)}  # by Alignment.mirrored
    def probe(al):
        P, N = clouds[al.mirrored]
        return register_scan(hand, al.quaternions, al.root, P, N, s.probe, where=where)

    regs = thread_map(probe, cands, s.threads)
    probed = [(pr.fit_mm, al, pr) for al, pr in zip(cands, regs, strict=True)]
    iters = sum(pr.iterations for pr in regs)
    probed.sort(key=lambda t: t[0])
    best, tries = None, 0
    for _, al, pr in probed[: s.tries]:
        P, N = clouds[al.mirrored]
        reg = register_scan(hand, pr.quaternions, pr.root, P, N, s.register, where=where)
        iters += reg.iterations
        reg, _, short_iters = regrid_registration(hand, reg, P, N, s.short, where=where)
        iters += short_iters
        tries += 1
        if best is None or reg.fit_mm < best[0].fit_mm:
            best = (reg, al)
        if best[0].fit_mm <= s.accept_mm:
            break
    reg, al = best
    if reg.fit_mm > s.max_fit_mm or reg.inliers < s.min_inliers:
        raise RegistrationError(
            f"no placement of the hand template fits this scan (best: mean distance {reg.fit_mm:.2f} mm, limit "
            f"{s.max_fit_mm:g}; {100 * reg.inliers:.0f}% of points within {s.inlier_mm:g} mm, at least "
            f"{100 * s.min_inliers:.0f}% needed): not a hand, or one the template cannot reach", where)
    kp, conf, digits = _read_off(hand, reg, clouds[al.mirrored][0], al.mirrored, s)
    warnings = []
    other_fits = [f for f, a, _ in probed if a.mirrored != al.mirrored]
    mine = min(f for f, a, _ in probed if a.mirrored == al.mirrored)
    margin = (min(other_fits) - mine) if other_fits else float("inf")
    if margin < s.ambiguous_mm:
        warnings.append(f"handedness uncertain: the other hand's best probe fits within {margin:.2f} mm")
    if reg.fit_mm > s.good_fit_mm:
        warnings.append(f"loose fit ({reg.fit_mm:.2f} mm): keypoints of lower confidence")
    low = [i for i in range(len(conf)) if conf[i] < 0.3]
    if low:
        warnings.append(f"{len(low)} keypoint(s) with little scan around them (confidence < 0.3)")
    return ScanKeypoints(kp, conf, "left" if al.mirrored else "right", reg.quaternions, reg.root,
                         reg.bone_lengths.numpy(), reg.fit_mm, reg.inliers, digits, iters,
                         time.perf_counter() - t0, tries, margin, warnings, reg.palm_width)  # fmt: skip


def refit(hand, result: ScanKeypoints, points, normals, lengths, settings: ScanKeypointSettings | None = None,
          where: str = "scan", palm_width: float = 1.0) -> ScanKeypoints:
    """``result`` registered again from its pose on the template with the palm
    ``palm_width`` times as wide and bone lengths ``lengths (22,)``, both fixed (the
    subject's), same handedness; the better of the two fits is not chosen here: the
    subject's skeleton is the point."""
    s = settings or ScanKeypointSettings()
    t0 = time.perf_counter()
    template = hand.with_proportions(lengths, palm_width)
    left = result.hand == "left"
    P, N = (np.asarray(points) * MIRROR, np.asarray(normals) * MIRROR) if left else (points, normals)
    reg = register_scan(template, result.quaternions, result.root, P, N,
                        replace(s.short, lengths=False, palm_width=False), where=where)  # fmt: skip
    kp, conf, digits = _read_off(template, reg, P, left, s)
    warnings = [w for w in result.warnings if not w.startswith("loose fit")]
    if reg.fit_mm > s.good_fit_mm:
        warnings.append(f"loose fit with the subject's skeleton ({reg.fit_mm:.2f} mm)")
    return replace(result, keypoints=kp, confidence=conf,
                   quaternions=reg.quaternions, root=reg.root, bone_lengths=np.asarray(lengths, np.float64),
                   palm_width=float(palm_width),
                   fit_mm=reg.fit_mm, inliers=reg.inliers, digits=digits, iterations=result.iterations + reg.iterations,
                   seconds=result.seconds + time.perf_counter() - t0, warnings=warnings)  # fmt: skip


def subject_lengths(results: list[ScanKeypoints], hand, max_fit_mm: float = 1.5) -> np.ndarray:
    """``(22,)`` mm: each bone's median length over the scans whose fit is at most
    ``max_fit_mm`` (all of them where fewer than three are); the fingertips' bones, which
    the registration does not fit, keep the template's. (A median weighted by each joint's
    bend was tried and measured worse: docs/keypoints.md.)"""
    use = _subject_scans(results, max_fit_mm, "bone lengths")
    L = np.median(np.stack([np.asarray(r.bone_lengths, np.float64) for r in use]), axis=0)
    L[0] = 0.0
    return L


def subject_palm_width(results: list[ScanKeypoints], max_fit_mm: float = 1.5) -> float:
    """The palm's median width over the scans, chosen as :func:`subject_lengths` chooses."""
    return float(np.median([r.palm_width for r in _subject_scans(results, max_fit_mm, "palm width")]))


def _subject_scans(results: list[ScanKeypoints], max_fit_mm: float, what: str) -> list[ScanKeypoints]:
    """The scans a subject's proportions come from: those whose fit is at most
    ``max_fit_mm``, or all of them where fewer than three are."""
    if not results:
        raise InputError(f"no scan was registered: no {what} to estimate", "scans")
    good = [r for r in results if r.fit_mm <= max_fit_mm]
    return good if len(good) >= 3 else results
