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
"""

from __future__ import annotations

import contextlib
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

log = logging.getLogger(__name__)
STATE = ".synth.json"
#: bumped when the generator's output changes for the same settings (restarts then redo all)
GENERATOR_VERSION = 4

#: the seeds of each stage: np.random.default_rng([seed, STAGE])
SUBJECT, TRAIN, TEST, GLOBAL, KEYPOINTS, SCANS, VAL = range(1, 8)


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


@contextlib.contextmanager
def torch_threads(n: int):
    """Run a block with ``n`` torch intra-op threads (restored after). The studio's tensors
    are small: on a shared machine, more threads mostly spin (a 30x slowdown was seen)."""
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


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


def held_out_sequences(rng, n: int, offset: int, split: str, subject: TrueSubject, cfg: StudioConfig,
                       train_a: np.ndarray) -> tuple[list, list, list, list]:
    """``n`` rest -> target -> rest sequences of the held-out split ``split`` (``"test"``
    or ``"val"``), drawn from ``rng``: targets are grasps in turn (the ``offset + 5 s``-th,
    cycled), each at least ``poses.min_test_distance_deg`` (RMS) from every training pose
    ``train_a (N, 21)``; every ``keep_every``-th frame of a sequence of
    ``sequence_frames`` frames is kept. Returns ``ids, angles (21,) each, sequence names,
    sequence index`` per frame."""
    pc = cfg.poses
    seq_names = [list(P.GRASPS)[(offset + 5 * s) % len(P.GRASPS)] for s in range(n)]
    targets = []
    for name in seq_names:
        for _ in range(50):
            a, _ = sample_free_poses(rng, 1, subject, cfg, [name])
            dist = np.sqrt(((train_a - a) ** 2).mean(1)).min()
            if dist >= pc.min_test_distance_deg:
                break
        else:
            raise InputError(f"no {split} target for {name!r} far enough from the training poses "
                             "(lower poses.min_test_distance_deg)", "studio config")
        targets.append(a[0])
    seq_prefix = "seq" if split == "test" else split
    ids, angles, seq, index = [], [], [], []
    for s, (tgt, name) in enumerate(zip(targets, seq_names, strict=True)):
        T = int(rng.integers(pc.sequence_frames[0], pc.sequence_frames[1] + 1))
        t = np.arange(0, T, pc.keep_every)
        alpha = 0.5 - 0.5 * np.cos(2 * np.pi * t / (T - 1))  # rest -> target -> rest
        for k, al in zip(t, alpha, strict=True):
            ids.append(f"{split}_{s:02d}_{k:03d}")
            angles.append(al * tgt)
            seq.append(f"{seq_prefix}{s:02d}_{name}")
            index.append(s)
    return ids, angles, seq, index


def make_poses(cfg: StudioConfig, subject: TrueSubject) -> PoseSet:
    """The training library, the test sequences and the validation sequences."""
    pc = cfg.poses
    rng = _rng(cfg, TRAIN)
    train_a, train_names = sample_free_poses(rng, pc.n_train, subject, cfg)
    test = held_out_sequences(_rng(cfg, TEST), pc.n_test_sequences, 3, "test", subject, cfg, train_a)
    rng_v = _rng(cfg, VAL)
    val = held_out_sequences(rng_v, pc.n_val_sequences, 1, "val", subject, cfg, train_a)
    ids = [f"train_{i:04d}" for i in range(pc.n_train)] + test[0] + val[0]
    angles = np.stack([*train_a, *test[1], *val[1]])
    split = ["train"] * pc.n_train + ["test"] * len(test[0]) + ["val"] * len(val[0])
    seq = list(train_names) + test[2] + val[2]
    R = P.angles_to_rotations(angles, pc.thumb_twist)
    # one global placement per training pose and per sequence; the validation sequences'
    # from their own stage, so that the others' are those of a studio without them
    n_groups = pc.n_train + pc.n_test_sequences
    rng_g = _rng(cfg, GLOBAL)
    W = P.random_rotations(rng_g, n_groups, pc.wrist_rotation_deg)
    roots = rng_g.uniform(-pc.root_jitter_mm, pc.root_jitter_mm, size=(n_groups, 3))
    W = np.concatenate([W, P.random_rotations(rng_v, pc.n_val_sequences, pc.wrist_rotation_deg)])
    roots = np.concatenate([roots, rng_v.uniform(-pc.root_jitter_mm, pc.root_jitter_mm, (pc.n_val_sequences, 3))])
    group = np.concatenate([np.arange(pc.n_train), pc.n_train + np.asarray(test[3], dtype=int),
                            n_groups + np.asarray(val[3], dtype=int)]).astype(int)
    R = P.with_wrist(R, W[group], subject.bind)
    return PoseSet(ids, angles, R.numpy(), roots[group], split, seq)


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
        ps = make_poses(cfg, subject)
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
