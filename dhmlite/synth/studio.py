"""``dhmlite synth``: write a synthetic subject folder whose truth is known.

Stages (each seeded from ``(seed, stage)``, so parallel work stays deterministic):
template (cached) -> hidden subject -> poses (grasp library + test sequences +
validation sequences) -> truth meshes and joints -> keypoints (+ noise) -> raw scans
(parallel workers) -> manifest.
A rerun with the same settings into the same folder keeps the scans already written.

Splits (``manifest.json``): ``train`` (``train_NNNN``, the grasp library), ``test``
(``test_SS_KKK``, sequences ``seqSS_<grasp>``) and ``val`` (``val_SS_KKK``, sequences
``valSS_<grasp>``): rest -> target -> rest sequences like the test ones, drawn from a
stage of their own, with targets far from every training pose, so that ``train`` can
choose epochs and checkpoints without ever seeing a test frame. The validation frames
come last, so the train and test frames are those a studio without them has (the same
seeds, the same scans).

Full-rate sequences (keypoints only, no scans): every frame of the test and validation
sequences, not only the kept ones, in ``truth/sequences.npz`` and ``keypoints/sequences/``
(:func:`write_sequences`), for stream filters; their keypoint noise comes from a stage of
its own, so every other file is what a studio without them has. :func:`write_sequences`
also adds them to a studio written before they existed, re-deriving every draw from its
stored config (``dhmlite synth DIR --sequences-only``).
"""

from __future__ import annotations

import json
import logging
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dhmlite.errors import InputError
from dhmlite.io import save_hand_model, save_manifest, save_mesh, save_npz, write_json, write_pts
from dhmlite.io.atomic import atomic_path
from dhmlite.io.meshes import load_mesh
from dhmlite.rig.hand import KEYPOINT_TO_JOINT, PARENTS
from dhmlite.rig.kinematics import forward_kinematics
from dhmlite.synth import poses as P
from dhmlite.synth.config import StudioConfig
from dhmlite.synth.scans import make_scan
from dhmlite.synth.subject import TrueSubject, make_subject
from dhmlite.synth.template import FINGER_RADII, THUMB_RADII, build_template
from dhmlite.threads import torch_threads

log = logging.getLogger(__name__)
STATE = ".synth.json"
#: bumped when the generator's output changes for the same settings (restarts then redo all)
GENERATOR_VERSION = 4

#: the seeds of each stage: np.random.default_rng([seed, STAGE])
SUBJECT, TRAIN, TEST, GLOBAL, KEYPOINTS, SCANS, VAL = range(1, 8)
#: the full-rate sequences' keypoint noise: a stage of its own (``[seed, 8, split, s]``,
#: split 0 test, 1 val), so that every other draw stays what it was
SEQUENCE_KEYPOINTS = 8
#: the frame rate the full-rate sequences are meant to be played at (the studio has no
#: clock: this is the rate a filter is told, ``dhmlite decode --fps``'s default)
SEQUENCE_FPS = 30.0
SEQUENCE_TRUTH = Path("truth") / "sequences.npz"
SEQUENCE_DIR = Path("keypoints") / "sequences"


@dataclass
class PoseSet:
    """Frames to generate: ``ids (N,)``, ``angles (N, 21)`` deg, ``rotations (N, 22, 3, 3)``
    local (wrist included), ``root (N, 3)`` mm, ``split``, ``sequence`` (N,) names."""

    ids: list
    angles: np.ndarray
    rotations: np.ndarray
    root: np.ndarray
    split: list
    sequence: list


def _rng(cfg: StudioConfig, stage: int, *more: int) -> np.random.Generator:
    return np.random.default_rng([cfg.seed, stage, *more])


def subject_capsules(subject: TrueSubject) -> P.Capsules:
    th = subject.params["digit_thickness_scale"]
    return P.hand_capsules(subject.joints, FINGER_RADII, THUMB_RADII, thickness=th)


def sample_free_poses(rng, n, subject: TrueSubject, cfg, names=None, max_rounds: int = 20):
    """``n`` library poses whose capsule interpenetration is within the tolerance:
    ``(angles (n, 21), grasp names (n,))``; over-samples and rejects."""
    caps = subject_capsules(subject)
    pairs = P.capsule_pairs(caps)
    names = list(P.GRASPS) if names is None else list(names)
    got_a, got_g = [], []
    need = n
    for _ in range(max_rounds):
        m = int(need * 1.6) + len(names)
        a, g, _ = P.sample_grasps(rng, m, names, cfg.poses.jitter_deg)
        a = P.close_contacts(a, [names[k] for k in g], subject.bind, thumb_twist=cfg.poses.thumb_twist)
        a = P.resolve_penetration(a, subject.bind, caps, cfg.poses.penetration_tol_mm, pairs,
                                  thumb_twist=cfg.poses.thumb_twist)
        R = P.angles_to_rotations(a, cfg.poses.thumb_twist)
        ok = (P.penetration_depth(R, subject.bind, caps, pairs) <= cfg.poses.penetration_tol_mm).numpy()
        got_a.append(a[ok])
        got_g.append(g[ok])
        need -= int(ok.sum())
        if need <= 0:
            break
    a, g = np.concatenate(got_a), np.concatenate(got_g)
    if len(a) < n:
        raise InputError(f"only {len(a)} of {n} poses passed the penetration test "
                         "(raise poses.penetration_tol_mm or jitter less)", "studio config")
    # keep the grasps balanced: take them in turn (the k-th pose of every grasp, then k+1 ...)
    rank = np.zeros(len(g), dtype=int)
    for k in np.unique(g):
        rank[g == k] = np.arange((g == k).sum())
    order = np.lexsort((g, rank))
    return a[order][:n], [names[k] for k in g[order][:n]]


@dataclass
class SequencePlan:
    """The held-out sequences of one split as drawn: ``split`` (``"test"`` or ``"val"``),
    ``names (n,)`` sequence names (``seqSS_<grasp>``, ``valSS_<grasp>``), ``targets (n,
    21)`` deg, ``lengths (n,)`` full-rate frames per sequence."""

    split: str
    names: list
    targets: np.ndarray
    lengths: list


def plan_sequences(rng, n: int, offset: int, split: str, subject: TrueSubject, cfg: StudioConfig,
                   train_a: np.ndarray) -> SequencePlan:
    """Draw ``n`` rest -> target -> rest sequences of the held-out split ``split`` from
    ``rng``: targets are grasps in turn (the ``offset + 5 s``-th, cycled), each at least
    ``poses.min_test_distance_deg`` (RMS) from every training pose ``train_a (N, 21)``,
    then each sequence's length in ``poses.sequence_frames``. The draws (and so ``rng``'s
    state after) are those :func:`held_out_sequences` has always made."""
    pc = cfg.poses
    grasps = [list(P.GRASPS)[(offset + 5 * s) % len(P.GRASPS)] for s in range(n)]
    targets = []
    for name in grasps:
        for _ in range(50):
            a, _ = sample_free_poses(rng, 1, subject, cfg, [name])
            dist = np.sqrt(((train_a - a) ** 2).mean(1)).min()
            if dist >= pc.min_test_distance_deg:
                break
        else:
            raise InputError(f"no {split} target for {name!r} far enough from the training poses "
                             "(lower poses.min_test_distance_deg)", "studio config")
        targets.append(a[0])
    lengths = [int(rng.integers(pc.sequence_frames[0], pc.sequence_frames[1] + 1)) for _ in range(n)]
    prefix = "seq" if split == "test" else split
    names = [f"{prefix}{s:02d}_{g}" for s, g in enumerate(grasps)]
    return SequencePlan(split, names, np.asarray(targets).reshape(n, P.N_ANGLES), lengths)


def sequence_frames(plan: SequencePlan, keep_every: int) -> tuple[list, list, list, list, list]:
    """The frames of ``plan``'s sequences, every ``keep_every``-th of each (1: all, the
    full frame rate): ``ids`` (``<split>_SS_KKK``, K the full-rate frame number), ``angles
    (21,)`` each, sequence names, sequence index, frame number ``K``."""
    ids, angles, seq, index, number = [], [], [], [], []
    for s, (tgt, name, T) in enumerate(zip(plan.targets, plan.names, plan.lengths, strict=True)):
        t = np.arange(0, T, keep_every)
        alpha = 0.5 - 0.5 * np.cos(2 * np.pi * t / (T - 1))  # rest -> target -> rest
        for k, al in zip(t, alpha, strict=True):
            ids.append(f"{plan.split}_{s:02d}_{k:03d}")
            angles.append(al * tgt)
            seq.append(name)
            index.append(s)
            number.append(int(k))
    return ids, angles, seq, index, number


def held_out_sequences(rng, n: int, offset: int, split: str, subject: TrueSubject, cfg: StudioConfig,
                       train_a: np.ndarray) -> tuple[list, list, list, list]:
    """``n`` rest -> target -> rest sequences of the held-out split ``split`` (``"test"``
    or ``"val"``), drawn from ``rng`` (:func:`plan_sequences`); every ``keep_every``-th
    frame of a sequence of ``sequence_frames`` frames is kept. Returns ``ids, angles (21,)
    each, sequence names, sequence index`` per frame."""
    plan = plan_sequences(rng, n, offset, split, subject, cfg, train_a)
    return sequence_frames(plan, cfg.poses.keep_every)[:4]


@dataclass
class PosePlan:
    """Every pose draw of a studio: the training library ``train_angles (N, 21)`` deg and
    its grasp names, the test and validation :class:`SequencePlan`, and the global
    placement of each group (training pose, test sequence, validation sequence, in that
    order): ``wrist (G, 3, 3)`` world rotations, ``roots (G, 3)`` mm."""

    train_angles: np.ndarray
    train_names: list
    test: SequencePlan
    val: SequencePlan
    wrist: np.ndarray
    roots: np.ndarray


def plan_poses(cfg: StudioConfig, subject: TrueSubject) -> PosePlan:
    """Draw the training library, the test and validation sequences and the placements,
    each from its stage's generator."""
    pc = cfg.poses
    train_a, train_names = sample_free_poses(_rng(cfg, TRAIN), pc.n_train, subject, cfg)
    test = plan_sequences(_rng(cfg, TEST), pc.n_test_sequences, 3, "test", subject, cfg, train_a)
    rng_v = _rng(cfg, VAL)
    val = plan_sequences(rng_v, pc.n_val_sequences, 1, "val", subject, cfg, train_a)
    # one global placement per training pose and per sequence; the validation sequences'
    # from their own stage, so that the others' are those of a studio without them
    n_groups = pc.n_train + pc.n_test_sequences
    rng_g = _rng(cfg, GLOBAL)
    W = P.random_rotations(rng_g, n_groups, pc.wrist_rotation_deg)
    roots = rng_g.uniform(-pc.root_jitter_mm, pc.root_jitter_mm, size=(n_groups, 3))
    W = np.concatenate([W, P.random_rotations(rng_v, pc.n_val_sequences, pc.wrist_rotation_deg)])
    roots = np.concatenate([roots, rng_v.uniform(-pc.root_jitter_mm, pc.root_jitter_mm, (pc.n_val_sequences, 3))])
    return PosePlan(train_a, list(train_names), test, val, W, roots)


def make_poses(cfg: StudioConfig, subject: TrueSubject, plan: PosePlan | None = None) -> PoseSet:
    """The training library, the test sequences and the validation sequences (every
    ``keep_every``-th frame of each sequence), from ``plan`` (default: :func:`plan_poses`)."""
    pc = cfg.poses
    plan = plan_poses(cfg, subject) if plan is None else plan
    test = sequence_frames(plan.test, pc.keep_every)
    val = sequence_frames(plan.val, pc.keep_every)
    train_a, train_names = plan.train_angles, plan.train_names
    ids = [f"train_{i:04d}" for i in range(pc.n_train)] + test[0] + val[0]
    angles = np.stack([*train_a, *test[1], *val[1]])
    split = ["train"] * pc.n_train + ["test"] * len(test[0]) + ["val"] * len(val[0])
    seq = list(train_names) + test[2] + val[2]
    R = P.angles_to_rotations(angles, pc.thumb_twist)
    n_groups = pc.n_train + pc.n_test_sequences
    group = np.concatenate([np.arange(pc.n_train), pc.n_train + np.asarray(test[3], dtype=int),
                            n_groups + np.asarray(val[3], dtype=int)]).astype(int)
    R = P.with_wrist(R, plan.wrist[group], subject.bind)
    return PoseSet(ids, angles, R.numpy(), plan.roots[group], split, seq)


def sequence_poses(cfg: StudioConfig, subject: TrueSubject, plan: PosePlan) -> tuple[PoseSet, np.ndarray]:
    """Every frame of the test and validation sequences at the full frame rate (keypoints
    only, no scans): the :class:`PoseSet` (test frames first, then val; the same ids,
    placements and rotations as :func:`make_poses` gives the kept ones) and ``(N,)`` each
    frame's number within its sequence."""
    pc = cfg.poses
    test = sequence_frames(plan.test, 1)
    val = sequence_frames(plan.val, 1)
    ids = test[0] + val[0]
    angles = np.asarray([*test[1], *val[1]], dtype=np.float64).reshape(len(ids), P.N_ANGLES)
    R = P.angles_to_rotations(angles, pc.thumb_twist)
    n_groups = pc.n_train + pc.n_test_sequences
    group = np.concatenate([pc.n_train + np.asarray(test[3], dtype=int),
                            n_groups + np.asarray(val[3], dtype=int)]).astype(int)
    R = P.with_wrist(R, plan.wrist[group], subject.bind)
    split = ["test"] * len(test[0]) + ["val"] * len(val[0])
    ps = PoseSet(ids, angles, R.numpy(), plan.roots[group], split, test[2] + val[2])
    return ps, np.asarray(test[4] + val[4], dtype=np.int64)


def pose_joints(subject: TrueSubject, rotations, root) -> np.ndarray:
    """``(N, 22, 3)`` mm: the true joints of the poses ``rotations (N, 22, 3, 3)``, ``root
    (N, 3)`` (forward kinematics on the subject's skeleton, as :meth:`TrueSubject.pose`
    places them; no mesh)."""
    R = torch.as_tensor(rotations, dtype=torch.float64)
    root = torch.as_tensor(root, dtype=torch.float64)
    bind = torch.as_tensor(subject.bind)
    out = np.zeros((len(R), len(bind), 3))
    for s in range(0, len(R), 128):
        out[s:s + 128] = forward_kinematics(R[s:s + 128], bind, PARENTS, root[s:s + 128])[:, :, :3, 3].numpy()
    return out


def pose_truth(subject: TrueSubject, ps: PoseSet):
    """The truth of every frame: ``(verts (N, V, 3), joints (N, 22, 3), wrist (N, 4, 4))``."""
    N = len(ps.ids)
    R = torch.as_tensor(ps.rotations)
    root = torch.as_tensor(ps.root)
    verts = np.zeros((N, len(subject.rest), 3))
    joints = np.zeros((N, 22, 3))
    wrist = np.zeros((N, 4, 4))
    bind = torch.as_tensor(subject.bind)
    for s in range(0, N, 128):  # chunks bound the memory
        v, j = subject.pose(R[s:s + 128], root[s:s + 128])
        verts[s:s + 128], joints[s:s + 128] = v.numpy(), j.numpy()
        wrist[s:s + 128] = forward_kinematics(R[s:s + 128], bind, PARENTS, root[s:s + 128])[:, 0].numpy()
    return verts, joints, wrist


def _scan_job(args):
    """Worker: one frame's truth mesh and raw scan, written atomically. Returns ``(id, stats)``."""
    fid, verts, faces, wrist, seed, stage, index, scan_cfg, truth_path, scan_path, nthreads = args
    save_mesh(truth_path, verts.astype(np.float32), faces)
    if not scan_cfg.enabled:
        return fid, None
    rng = np.random.default_rng([seed, stage, index])
    v, f, stats = make_scan(verts, faces, wrist, rng, scan_cfg, nthreads)
    save_mesh(scan_path, v.astype(np.float32), f)
    return fid, stats


def make_studio(out: str | os.PathLike, cfg: StudioConfig, progress: bool = True) -> dict:
    """Write the subject folder ``out`` (see the module docstring); returns a summary."""
    from tqdm import tqdm

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", out)
    out.mkdir(parents=True, exist_ok=True)
    digest = f"{cfg.digest()}-v{GENERATOR_VERSION}"
    state_path = out / STATE
    old = json.loads(state_path.read_text()) if state_path.exists() else {}
    resume = old.get("digest") == digest
    template = build_template(cfg.template)
    with torch_threads(1):
        subject = make_subject(template, cfg.subject, _rng(cfg, SUBJECT))
        plan = plan_poses(cfg, subject)
        ps = make_poses(cfg, subject, plan)
        verts, joints, wrist = pose_truth(subject, ps)
    N = len(ps.ids)
    save_hand_model(template, out / "hand_model")
    truth = out / "truth"
    save_mesh(truth / "rest.ply", subject.rest, subject.faces)
    _save_npy(truth / "bone_lengths.npy", subject.bone_lengths())
    save_npz(truth / "poses.npz", ids=np.array(ps.ids), rotations=ps.rotations, root=ps.root, joints=joints,
             angles=ps.angles, angle_names=np.array(P.ANGLE_NAMES))
    write_json(truth / "subject.json", {"params": subject.params, "config": cfg.to_dict()})
    kp_rng = _rng(cfg, KEYPOINTS)
    noise = kp_rng.normal(0.0, cfg.keypoints.noise_mm, size=(N, 21, 3))
    frames = []
    for i, fid in enumerate(ps.ids):
        write_pts(out / "keypoints" / f"{fid}.pts", joints[i][list(KEYPOINT_TO_JOINT)] + noise[i])
        frames.append({"id": fid, "sequence": ps.sequence[i], "split": ps.split[i],
                       "keypoints": f"keypoints/{fid}.pts",
                       "scan": f"scans/raw/{fid}.ply" if cfg.scans.enabled else None,
                       "truth": f"truth/meshes/{fid}.ply"})
    with torch_threads(1):  # the held-out sequences at the full frame rate (keypoints only)
        _write_sequences(out, cfg, subject, plan, {fid: (ps.rotations[i], ps.root[i], joints[i])
                                                   for i, fid in enumerate(ps.ids) if ps.split[i] != "train"})
    # truth meshes and scans (the cost): parallel workers, resumable
    stats_path = truth / "scans.json"
    stats = json.loads(stats_path.read_text()) if (resume and stats_path.exists()) else {}
    todo = [i for i, fid in enumerate(ps.ids)
            if not (fid in stats and (truth / "meshes" / f"{fid}.ply").exists()
                    and (not cfg.scans.enabled or (out / "scans" / "raw" / f"{fid}.ply").exists()))]
    workers = cfg.workers or os.cpu_count() or 1
    nthreads = 1 if workers > 1 else 0
    jobs = [(ps.ids[i], verts[i], template.faces, wrist[i], cfg.seed, SCANS, i, cfg.scans,
             truth / "meshes" / f"{ps.ids[i]}.ply", out / "scans" / "raw" / f"{ps.ids[i]}.ply", nthreads)
            for i in todo]
    write_json(state_path, {"digest": digest})
    bar = tqdm(total=N, initial=N - len(todo), desc="truth + scans", disable=not progress, unit="frame")
    done = 0

    def record(fid, st):
        nonlocal done
        stats[fid] = st
        done += 1
        bar.update()
        if done % 50 == 0:
            write_json(stats_path, stats)

    if workers > 1 and len(jobs) > 1:
        import multiprocessing as mp

        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            for fid, st in ex.map(_scan_job, jobs, chunksize=4):
                record(fid, st)
    else:
        for job in jobs:
            record(*_scan_job(job))
    bar.close()
    if cfg.scans.enabled:
        write_json(stats_path, {k: stats[k] for k in ps.ids})
    save_manifest(out, frames, name=cfg.name, generator="dhmlite synth", seed=cfg.seed,
                  config_digest=digest)
    n = {s: sum(x == s for x in ps.split) for s in ("train", "val", "test")}
    return {"folder": str(out), "frames": N, **n, "template_verts": template.n_verts, "digest": digest}


def _save_npy(path: Path, arr) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, arr)


# ---------------------------------------------------------------- full-rate sequences
#: how far re-derived values may be from a studio's (mm, degrees, rotation entries) and
#: still count as the same: rounding, e.g. another CPU's vectorised sin and cos, moves
#: them by ulps; anything else (another seed, config or generator) by far more
REDERIVE_ATOL = 1e-9


def _mismatch(what: str, got: np.ndarray, want: np.ndarray, ids, where) -> float:
    """The largest difference of ``got`` from ``want``; :class:`InputError` where it is
    beyond :data:`REDERIVE_ATOL` (naming the frame and by how much), a warning where it is
    not zero."""
    got, want = np.asarray(got), np.asarray(want)
    if got.shape != want.shape:
        raise InputError(f"the re-derived {what} have shape {got.shape}, the studio's {want.shape}: this "
                         "folder was not made by this generator with its stored config", where)
    if got.size == 0 or np.array_equal(got, want):
        return 0.0
    diff = np.abs(got - want).reshape(len(got), -1).max(1)
    k = int(diff.argmax())
    if not diff[k] <= REDERIVE_ATOL:
        raise InputError(f"the re-derived {what} differ from the studio's at {int((diff > 0).sum())} frame(s), "
                         f"by up to {diff[k]:.3g} (frame {ids[k]}): this folder was not made by this generator "
                         "with its stored config", where)
    log.warning("%s: the re-derived %s differ from the studio's by rounding (up to %.2g at %s); the kept frames' "
                "rows are the studio's", where, what, diff[k], ids[k])
    return float(diff[k])


def _write_sequences(out: Path, cfg: StudioConfig, subject: TrueSubject, plan: PosePlan, kept: dict) -> dict:
    """Write the full-rate test and validation sequences into the studio folder ``out``:
    ``truth/sequences.npz`` and ``keypoints/sequences/`` (see :func:`write_sequences`).
    ``kept``: id -> ``(rotations (22, 3, 3), root (3,), joints (22, 3))`` of the studio's
    kept frames; the re-derived frames with those ids must equal them (:func:`_mismatch`),
    and their rows are written as ``kept`` has them."""
    fr, number = sequence_poses(cfg, subject, plan)
    joints = pose_joints(subject, fr.rotations, fr.root)
    rows = [i for i, fid in enumerate(fr.ids) if fid in kept]
    missing = sorted(set(kept) - set(fr.ids))
    if missing:
        raise InputError(f"{len(missing)} held-out frame(s) of the studio (e.g. {missing[0]}) are not among "
                         "the re-derived sequences' frames", out / "truth" / "poses.npz")
    ids = [fr.ids[i] for i in rows]
    where = out / "truth" / "poses.npz"
    for k, (what, arr) in enumerate((("rotations", fr.rotations), ("roots", fr.root), ("joints", joints))):
        want = np.stack([kept[i][k] for i in ids])
        _mismatch(f"{what} of the kept frames", arr[rows], want, ids, where)
        arr[rows] = want  # the studio's own rows, bit for bit
    is_kept = np.zeros(len(fr.ids), dtype=bool)
    is_kept[rows] = True
    save_npz(out / SEQUENCE_TRUTH, ids=np.array(fr.ids), split=np.array(fr.split), sequence=np.array(fr.sequence),
             frame=number, kept=is_kept, rotations=fr.rotations, root=fr.root, joints=joints, angles=fr.angles,
             angle_names=np.array(P.ANGLE_NAMES), fps=np.float64(SEQUENCE_FPS))
    folder = out / SEQUENCE_DIR
    index = {}
    seq = np.asarray(fr.sequence)
    for split, sp in ((0, plan.test), (1, plan.val)):
        for s, name in enumerate(sp.names):
            sel = np.flatnonzero(seq == name)
            rng = _rng(cfg, SEQUENCE_KEYPOINTS, split, s)
            kp = joints[sel][:, list(KEYPOINT_TO_JOINT)] + rng.normal(0.0, cfg.keypoints.noise_mm,
                                                                      size=(len(sel), len(KEYPOINT_TO_JOINT), 3))
            _save_npy(folder / f"{name}.npy", kp)
            with atomic_path(folder / f"{name}.jsonl") as tmp, open(tmp, "w") as f:
                for i, k in zip(sel, kp, strict=True):
                    f.write(json.dumps({"id": fr.ids[i], "t": int(number[i]) / SEQUENCE_FPS, "units": "mm",
                                        "keypoints": k.tolist()}, separators=(",", ":")) + "\n")
            index[name] = {"split": sp.split, "frames": len(sel), "keypoints": f"{SEQUENCE_DIR.as_posix()}/{name}.npy",
                           "stream": f"{SEQUENCE_DIR.as_posix()}/{name}.jsonl",
                           "kept": [int(number[i]) for i in sel if is_kept[i]]}
    write_json(folder / "index.json", {"fps": SEQUENCE_FPS, "noise_mm": cfg.keypoints.noise_mm,
                                       "truth": SEQUENCE_TRUTH.as_posix(), "sequences": index})
    return {"sequences": len(index), "frames": len(fr.ids), "kept": len(rows)}


def write_sequences(folder: str | os.PathLike) -> dict:
    """Write the full-rate test and validation sequences into an already generated studio
    ``folder``, without touching anything it holds.

    Everything is re-derived from the config stored in ``truth/subject.json`` (the
    template, the hidden subject, every pose draw, each seeded by ``(seed, stage)``) and
    checked before anything is written: the config's digest against the manifest's, the
    subject's drawn parameters against ``truth/subject.json``, and the ids, angles,
    rotations and roots of every frame and the joints of the kept held-out frames against
    ``truth/poses.npz``: bit for bit on the machine that made the studio; within
    :data:`REDERIVE_ATOL` (rounding, with a warning) elsewhere; :class:`InputError` naming
    the frame and the difference otherwise. The kept frames' rows of
    ``truth/sequences.npz`` are the studio's own.

    Writes ``truth/sequences.npz`` (per full-rate frame: ``ids`` (``<split>_SS_KKK``, the
    kept frames' ids among them), ``split``, ``sequence``, ``frame`` (K, the number within
    its sequence), ``kept`` (whether the studio has the frame, with a scan), ``rotations
    (N, 22, 3, 3)`` local, ``root (N, 3)`` mm, ``joints (N, 22, 3)`` mm, ``angles (N,
    21)`` deg, ``angle_names``, ``fps``) and ``keypoints/sequences/``: per sequence
    ``<name>.npy`` ``(T, 21, 3)`` mm (the true joints at the keypoints plus iid Gaussian
    noise of ``keypoints.noise_mm`` per coordinate, drawn from stage
    :data:`SEQUENCE_KEYPOINTS`: not the noise of the kept frames' ``.pts`` files) and
    ``<name>.jsonl`` (the same frames as ``dhmlite decode --keypoints -`` reads them, with
    ``"t"`` = K / :data:`SEQUENCE_FPS` seconds), and ``index.json``. Returns a summary.
    """
    from dhmlite.io.files import read_json
    from dhmlite.synth.config import config_from_dict

    out = Path(folder)
    subject_json = out / "truth" / "subject.json"
    if not subject_json.exists() or not (out / "truth" / "poses.npz").exists():
        raise InputError("not a studio folder (no truth/subject.json and truth/poses.npz: run `dhmlite synth` "
                         "first)", out)
    stored = read_json(subject_json)
    cfg = config_from_dict(stored["config"], str(subject_json))
    manifest = read_json(out / "manifest.json") if (out / "manifest.json").exists() else {}
    digest = manifest.get("config_digest")
    if digest is None and (out / STATE).exists():
        digest = read_json(out / STATE).get("digest")
    want = f"{cfg.digest()}-v{GENERATOR_VERSION}"
    if digest != want:
        raise InputError(f"the studio's digest is {digest!r}, its stored config with this generator gives "
                         f"{want!r}: regenerate it with `dhmlite synth`", out / "manifest.json")
    template = build_template(cfg.template)
    with torch_threads(1):
        subject = make_subject(template, cfg.subject, _rng(cfg, SUBJECT))
        if json.loads(json.dumps(subject.params)) != stored["params"]:
            raise InputError("the re-derived subject's parameters differ from truth/subject.json's: this folder "
                             "was not made by this generator with its stored config", subject_json)
        plan = plan_poses(cfg, subject)
        ps = make_poses(cfg, subject, plan)
        with np.load(out / "truth" / "poses.npz") as z:
            truth = {k: z[k] for k in ("ids", "angles", "rotations", "root", "joints")}
        ids = [str(i) for i in truth["ids"]]
        where = out / "truth" / "poses.npz"
        if ids != ps.ids:
            raise InputError(f"the re-derived frames ({len(ps.ids)}) are not the studio's ({len(ids)}): this folder "
                             "was not made by this generator with its stored config", where)
        _mismatch("angles", ps.angles, truth["angles"], ids, where)
        _mismatch("rotations", ps.rotations, truth["rotations"], ids, where)
        _mismatch("roots", ps.root, truth["root"], ids, where)
        kept = {fid: (truth["rotations"][i], truth["root"][i], truth["joints"][i])
                for i, fid in enumerate(ids) if ps.split[i] != "train"}
        summary = _write_sequences(out, cfg, subject, plan, kept)
    return {"folder": str(out), **summary}


def load_truth(folder: str | os.PathLike) -> dict:
    """The ``truth/`` of a studio folder: ``ids``, ``rotations (N, 22, 3, 3)``, ``root (N, 3)``,
    ``joints (N, 22, 3)``, ``bone_lengths (22,)``, ``rest (V, 3)``, ``meshes`` (id -> path)."""
    folder = Path(folder)
    z = np.load(folder / "truth" / "poses.npz")
    rest, _ = load_mesh(folder / "truth" / "rest.ply")
    ids = [str(i) for i in z["ids"]]
    return {"ids": ids, "rotations": z["rotations"], "root": z["root"], "joints": z["joints"],
            "bone_lengths": np.load(folder / "truth" / "bone_lengths.npy"), "rest": rest,
            "meshes": {i: folder / "truth" / "meshes" / f"{i}.ply" for i in ids}}
