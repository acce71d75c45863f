"""Pose selection: pick the N frames whose poses best cover a subject's pose library.

The paper hand-picked 24 grasping poses and names a RANSAC-like selection as future work;
this module does it. Poses are the 22 local joint rotations as unit quaternions
(w, x, y, z), ``(N, 22, 4)`` (``dhmlite.model.keypoints_to_pose``).

Distance in pose space (:func:`pose_distance`): the per-joint geodesic rotation angle
``theta_j = 2 acos |<q_a, q_b>|`` (radians), summed with weights ``w_j`` (mm):

    d(a, b) = sum_j w_j theta_j(a, b)        (mm)

``w_j`` is the joint's lever arm (:func:`lever_weights`): the summed length of the bones
its rotation moves (the bone from ``j`` to its child and every bone below). A rotation by a
small angle theta moves a point at distance r from the joint by about r theta, so ``d`` is
an upper bound on how far, in mm, the digits' joints move between two poses, and a degree
at a knuckle counts more than a degree at a fingertip joint. The root (the hand's global
orientation, which the random view bank covers anyway), ``b_r_thumb0`` (fixed at its bind
orientation) and the ``_null`` tips (they move nothing) get weight 0.

Scores of a subset S of the library L (:func:`coverage`):

- ``mean``/``max``: over every pose of L, the distance to its nearest pose in S (mm); the
  mean is weighted by the optional grasp emphasis (:attr:`SelectSettings.grasp_weight`).
- ``rom_coverage``: per joint and per axis of the joint's rotation vector, the library's
  range cut into :attr:`SelectSettings.rom_bins` bins; the fraction of the bins the
  library occupies that S occupies too, averaged over the (joint, axis) pairs whose
  library range exceeds 2 degrees.

Methods (:func:`select_poses`):

- ``fps``: farthest-point sampling from the library's medoid (a 2-approximation of the
  smallest ``max``).
- ``ransac``: many randomised candidate subsets (D^2 sampling, as k-means++ seeds, plus
  the fps subset), each refined by swaps (a subset pose against a random sample of library
  poses; a swap is kept when it lowers ``mean/mean_random + beta * max/max_random``), the
  candidate with the best combined score (that objective plus ``gamma * (1 - rom)``)
  wins. Its candidates include fps's, so it never scores below fps.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from dhmlite.checks import check_finite, check_positive_int, check_shape
from dhmlite.errors import InputError
from dhmlite.rig.hand import JOINT_NAMES, N_JOINTS, PARENTS

METHODS = ("fps", "ransac")


@dataclass
class SelectSettings:
    """Settings of :func:`select_poses` (defaults in brackets).

    Attributes:
        n: how many poses to select [24, the paper's count].
        method: ``"ransac"`` or ``"fps"`` ["ransac"].
        seed: random seed [0].
        candidates: randomised candidate subsets tried by ``ransac`` [16].
        swap_rounds: swap passes over each candidate [3].
        swap_sample: library poses tried per swap [192].
        beta: weight of the max distance in the objective, relative to the mean [0.5].
        gamma: weight of ``1 - rom_coverage`` when ranking candidates [0.5].
        grasp_weight: extra weight of grasping poses in the mean distance; a pose's grasp
            score is its mean finger flexion over 90 degrees, clipped to [0, 1]; its weight
            is ``1 + grasp_weight * score`` [0: every pose counts the same].
        rom_bins: bins per joint axis for the range-of-motion coverage [8].
        random_draws: random subsets of size n for the baseline [32, at least 20].
    """

    n: int = 24
    method: str = "ransac"
    seed: int = 0
    candidates: int = 16
    swap_rounds: int = 3
    swap_sample: int = 192
    beta: float = 0.5
    gamma: float = 0.5
    grasp_weight: float = 0.0
    rom_bins: int = 8
    random_draws: int = 32

    def check(self, library_size: int) -> SelectSettings:
        check_positive_int(self.n, "--n")
        if self.n > library_size:
            raise InputError(
                f"asked for {self.n} poses but the library holds only {library_size} frames", "--n"
            )
        if self.method not in METHODS:
            raise InputError(f"unknown method {self.method!r} (use {' or '.join(METHODS)})", "--method")
        check_positive_int(self.candidates, "candidates")
        check_positive_int(self.swap_rounds, "swap_rounds", minimum=0)
        check_positive_int(self.swap_sample, "swap_sample")
        check_positive_int(self.rom_bins, "rom_bins", minimum=2)
        check_positive_int(self.random_draws, "random_draws", minimum=20)
        for name in ("beta", "gamma", "grasp_weight"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise InputError(f"expected a number >= 0, got {v!r}", name)
        return self


@dataclass
class Selection:
    """The result of :func:`select_poses`: ``indices (n,)`` into the library, scores."""

    indices: np.ndarray
    method: str
    seed: int
    scores: dict
    random_baseline: dict
    settings: dict

    def to_json(self, ids) -> dict:
        """``selection.json`` content, frame ids taken from ``ids`` (library order)."""
        return {
            "frames": [str(ids[i]) for i in self.indices],
            "method": self.method,
            "seed": int(self.seed),
            "n": len(self.indices),
            "scores": self.scores,
            "random_baseline": self.random_baseline,
            "settings": self.settings,
        }


# ------------------------------------------------------------------ distance
def lever_weights(bone_lengths=None, parents=PARENTS) -> np.ndarray:
    """``(J,)`` lever arm of each joint, mm: the summed length of the bones below it.

    ``bone_lengths (J,)`` mm, each joint's distance to its parent (``HandModel.bone_lengths``);
    None uses unit bones (then the weight counts the bones a joint moves). The root and
    ``b_r_thumb0`` get 0 (see the module docstring).
    """
    parents = np.asarray(parents, dtype=np.int64)
    J = len(parents)
    lengths = np.ones(J) if bone_lengths is None else np.asarray(bone_lengths, dtype=np.float64)
    check_shape(lengths, (J,), "bone_lengths")
    check_finite(lengths, "bone_lengths")
    # below[j] = sum of lengths of all descendants of j (each descendant's bone to its parent)
    below = np.zeros(J)
    depth = np.zeros(J, dtype=np.int64)
    for j in range(J):  # J = 22: a loop over the skeleton once, not a hot path
        p, d = parents[j], 0
        while p >= 0:
            p, d = parents[p], d + 1
        depth[j] = d
    for j in np.argsort(-depth, kind="stable"):
        if parents[j] >= 0:
            below[parents[j]] += below[j] + lengths[j]
    w = below.copy()
    w[parents < 0] = 0.0
    if J == N_JOINTS:
        w[JOINT_NAMES.index("b_r_thumb0")] = 0.0
    return w


def _as_quaternions(q, name: str = "quaternions") -> np.ndarray:
    q = np.asarray(q.detach().cpu().numpy() if hasattr(q, "detach") else q, dtype=np.float64)
    check_shape(q, ("N", "J", 4), name)
    check_finite(q, name)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if (n < 1e-6).any():
        raise InputError("holds a zero quaternion", name)
    return q / n


def geodesic_angles(qa, qb) -> np.ndarray:
    """Per-joint rotation angle between every pair: ``(A, J, 4), (B, J, 4) -> (A, B, J)`` rad.

    ``theta = 2 acos |<q_a, q_b>|`` in [0, pi]; q and -q are the same rotation.
    """
    qa, qb = _as_quaternions(qa, "qa"), _as_quaternions(qb, "qb")
    dots = np.matmul(qa.transpose(1, 0, 2), qb.transpose(1, 2, 0))  # (J, A, B)
    theta = 2.0 * np.arccos(np.clip(np.abs(dots), 0.0, 1.0))
    return theta.transpose(1, 2, 0)


def pose_distance(qa, qb, weights, chunk: int = 256, single: bool = False) -> np.ndarray:
    """Weighted geodesic pose distance ``(A, J, 4), (B, J, 4), (J,) -> (A, B)``, in the units
    of ``weights`` (mm with :func:`lever_weights`): ``sum_j w_j theta_j``.

    Joints of weight 0 are skipped; rows are processed ``chunk`` at a time. ``single``
    computes in float32 (twice as fast; angle error below 1e-3 rad, 0.06 mm at a 60 mm
    lever), as :func:`select_poses` does.
    """
    qa, qb = _as_quaternions(qa, "qa"), _as_quaternions(qb, "qb")
    w = np.asarray(weights, dtype=np.float64)
    check_shape(w, (qa.shape[1],), "weights")
    if qb.shape[1] != qa.shape[1]:
        raise InputError(f"expected {qa.shape[1]} joints, got {qb.shape[1]}", "qb")
    used = np.flatnonzero(w != 0)
    qa, qb, w = qa[:, used], qb[:, used], w[used]
    dt = np.float32 if single else np.float64
    qat = np.ascontiguousarray(qa.transpose(1, 0, 2), dtype=dt)  # (J, A, 4)
    qbt = np.ascontiguousarray(qb.transpose(1, 2, 0), dtype=dt)  # (J, 4, B)
    out = np.empty((len(qa), len(qb)))
    for s in range(0, len(qa), chunk):  # chunks of rows bound the (J, chunk, B) buffer
        dots = np.matmul(qat[:, s:s + chunk], qbt)
        theta = 2.0 * np.arccos(np.minimum(np.abs(dots), 1.0))
        out[s:s + chunk] = np.tensordot(w.astype(dt), theta, axes=(0, 0))
    return out


def rotation_vectors(q) -> np.ndarray:
    """``(N, J, 4)`` quaternions (w, x, y, z) -> ``(N, J, 3)`` rotation vectors (rad)."""
    q = _as_quaternions(q)
    q = np.where(q[..., :1] < 0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 2.0)
    return q[..., 1:] * scale


def grasp_scores(q, digit_joints=None) -> np.ndarray:
    """``(N,)`` in [0, 1]: mean flexion (rotation about each joint's z) of the finger
    joints over 90 degrees. Flexion of a closing finger is positive about z in the joint
    frames of docs/contracts.md; the sign of a library's flexion is taken from the data
    (the direction in which most of its flexion goes), so either convention works."""
    rv = rotation_vectors(q)
    if digit_joints is None:
        digit_joints = [JOINT_NAMES.index(f"b_r_{d}{k}") for d in ("index", "middle", "ring", "pinky")
                        for k in (1, 2, 3)]  # fmt: skip
    flex = rv[:, digit_joints, 2]
    sign = 1.0 if np.median(flex) >= 0 else -1.0
    return np.clip(np.mean(sign * flex, axis=1) / (np.pi / 2), 0.0, 1.0)


# ------------------------------------------------------------------ scores
def _rom_bins(rv: np.ndarray, weights: np.ndarray, bins: int, min_range: float = np.radians(2)):
    """Bin index of each library pose per (joint, axis) with a real range: ``(N, K)`` ints."""
    flat = rv[:, weights > 0].reshape(len(rv), -1)
    lo, hi = flat.min(0), flat.max(0)
    keep = (hi - lo) > min_range
    flat, lo, hi = flat[:, keep], lo[keep], hi[keep]
    idx = np.floor((flat - lo) / np.maximum(hi - lo, 1e-12) * bins).astype(np.int64)
    return np.clip(idx, 0, bins - 1)


def rom_coverage(bin_index: np.ndarray, subset, bins: int) -> float:
    """Fraction of the (joint axis, bin) cells the library occupies that ``subset`` occupies,
    averaged over the joint axes. ``bin_index (N, K)`` from the library's rotation vectors."""
    N, K = bin_index.shape
    if K == 0:
        return 1.0
    cells = bin_index + bins * np.arange(K)[None]
    lib = np.zeros(K * bins, dtype=bool)
    lib[cells.ravel()] = True
    sel = np.zeros(K * bins, dtype=bool)
    sel[cells[np.asarray(subset)].ravel()] = True
    per_axis = sel.reshape(K, bins).sum(1) / lib.reshape(K, bins).sum(1)
    return float(per_axis.mean())


def _nn(D: np.ndarray, subset) -> np.ndarray:
    return D[np.asarray(subset)].min(axis=0)


def coverage(D: np.ndarray, subset, importance=None, bin_index=None, bins: int = 8) -> dict:
    """Scores of ``subset`` (indices) of a library with distance matrix ``D (N, N)``:
    ``mean`` (weighted by ``importance (N,)``), ``max`` of the nearest-selected distance,
    and ``rom_coverage`` when ``bin_index`` is given."""
    nn = _nn(D, subset)
    u = np.ones(len(nn)) if importance is None else importance
    out = {"mean": float(np.sum(u * nn) / np.sum(u)), "max": float(nn.max())}
    if bin_index is not None:
        out["rom_coverage"] = rom_coverage(bin_index, subset, bins)
    return out


def random_baseline(D, n, rng, draws, importance=None, bin_index=None, bins=8) -> dict:
    """Mean (and spread) of the scores of ``draws`` random subsets of size ``n``."""
    N = len(D)
    rows = [coverage(D, rng.choice(N, n, replace=False), importance, bin_index, bins)
            for _ in range(draws)]  # fmt: skip
    out = {"draws": draws}
    for k in rows[0]:
        vals = np.array([r[k] for r in rows])
        out[k] = float(vals.mean())
        out[f"{k}_std"] = float(vals.std())
    return out


# ---------------------------------------------------------------- search
def farthest_point_sampling(D: np.ndarray, n: int, start: int | None = None) -> np.ndarray:
    """Greedy farthest-point sampling on ``D (N, N)``: ``(n,)`` indices. ``start`` defaults
    to the medoid (the pose of least summed distance)."""
    first = int(np.argmin(D.sum(1))) if start is None else int(start)
    chosen = [first]
    nn = D[first].copy()
    for _ in range(n - 1):  # n steps, each vectorised over the library
        nxt = int(np.argmax(nn))
        chosen.append(nxt)
        nn = np.minimum(nn, D[nxt])
    if len(set(chosen)) < n:  # a library with repeated poses: fill with unused ones
        rest = [i for i in np.argsort(-nn) if i not in set(chosen)]
        chosen = list(dict.fromkeys(chosen)) + rest[: n - len(set(chosen))]
    return np.asarray(chosen[:n], dtype=np.int64)


def _d2_seed(D: np.ndarray, n: int, rng) -> np.ndarray:
    """k-means++-style seeding: each next pose drawn with probability ~ distance^2."""
    N = len(D)
    chosen = [int(rng.integers(N))]
    nn = D[chosen[0]].copy()
    for _ in range(n - 1):
        p = nn**2
        tot = p.sum()
        nxt = int(rng.choice(N, p=p / tot)) if tot > 0 else int(rng.integers(N))
        chosen.append(nxt)
        nn = np.minimum(nn, D[nxt])
    return np.asarray(chosen, dtype=np.int64)


def _objective(nn, u, beta, m0, M0):
    """``(..., N)`` nearest distances -> ``(...,)`` objective (lower is better)."""
    return (nn @ u) / u.sum() / m0 + beta * nn.max(-1) / M0


def refine_by_swaps(D, subset, rng, rounds, sample, importance, beta, m0, M0) -> np.ndarray:
    """Local search: for each pose of the subset, try swapping it with ``sample`` random
    library poses (all evaluated at once with the first/second nearest trick); keep the best
    swap when it lowers the objective. ``rounds`` passes over the subset."""
    S = np.array(subset, dtype=np.int64)
    N = len(D)
    u = importance
    best = _objective(_nn(D, S), u, beta, m0, M0)
    for _ in range(rounds):
        improved = False
        for k in rng.permutation(len(S)):  # over the n subset slots, each vectorised over N
            rows = D[S]
            nearest = rows.argmin(0)  # nearest slot per pose, and the two smallest distances
            if len(S) > 1:
                part = np.partition(rows, 1, axis=0)
                d1, d2 = part[0], part[1]
            else:
                d1, d2 = rows[0], np.full(N, np.inf)
            base = np.where(nearest == k, d2, d1)  # nearest distance once slot k is removed
            cand = rng.choice(N, min(sample, N), replace=False)
            cand = cand[~np.isin(cand, S)]
            if len(cand) == 0:
                continue
            nn = np.minimum(base[None], D[cand])  # (C, N)
            obj = _objective(nn, u, beta, m0, M0)
            j = int(np.argmin(obj))
            if obj[j] < best - 1e-12:
                S[k], best, improved = cand[j], obj[j], True
        if not improved:
            break
    return S


def select_poses(quaternions, settings: SelectSettings | None = None, bone_lengths=None,
                 progress=None) -> Selection:
    """Select ``settings.n`` poses covering the library ``quaternions (N, 22, 4)``.

    ``bone_lengths (22,)`` mm (the template's) set the lever-arm weights; None uses unit
    bones. ``progress``: optional callable ``(done, total)`` for a progress bar. Returns a
    :class:`Selection` whose ``indices`` index the library.
    """
    q = _as_quaternions(quaternions)
    s = (settings or SelectSettings()).check(len(q))
    J = q.shape[1]
    w = lever_weights(bone_lengths, PARENTS if J == N_JOINTS else None)
    D = pose_distance(q, q, w, single=True)
    np.fill_diagonal(D, 0.0)
    importance = 1.0 + s.grasp_weight * grasp_scores(q) if s.grasp_weight > 0 else np.ones(len(q))
    bins = _rom_bins(rotation_vectors(q), w, s.rom_bins)
    rng = np.random.default_rng(s.seed)
    base = random_baseline(D, s.n, rng, s.random_draws, importance, bins, s.rom_bins)
    m0, M0 = max(base["mean"], 1e-12), max(base["max"], 1e-12)

    def total(S):
        sc = coverage(D, S, importance, bins, s.rom_bins)
        return (sc["mean"] / m0 + s.beta * sc["max"] / M0 + s.gamma * (1 - sc["rom_coverage"])), sc

    fps = farthest_point_sampling(D, s.n)
    best_S, (best_score, best_sc) = fps, total(fps)
    if s.method == "ransac":
        starts = [fps] + [_d2_seed(D, s.n, rng) for _ in range(s.candidates - 1)]
        for i, S0 in enumerate(starts):
            S = refine_by_swaps(D, S0, rng, s.swap_rounds, s.swap_sample, importance, s.beta, m0, M0)
            score, sc = total(S)
            if score < best_score:
                best_S, best_score, best_sc = S, score, sc
            if progress is not None:
                progress(i + 1, len(starts))
    best_sc["objective"] = float(best_score)
    return Selection(indices=np.asarray(best_S), method=s.method, seed=s.seed, scores=best_sc,
                     random_baseline=base, settings=asdict(s))  # fmt: skip
