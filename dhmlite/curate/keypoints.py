"""``curate keypoints``: the 21 keypoints of each scan from the scan alone, for people who
have a scanner and no motion capture (beyond the paper).

Per scan (:func:`prepare_scan`, then :func:`dhmlite.register.scan_keypoints.scan_keypoints`):
the raw mesh is read (raw inputs are never modified), refused if its size says metres or
centimetres, or if it holds two hand-sized parts; floating fragments are dropped (the
cleaning step's rule: components under a quarter of the largest one's diagonal); a second
part at least 150 mm and 70% of the largest one's diagonal across is a second hand. Then the
template is placed, registered with its bone lengths and palm width free, and its joints
read off.

Over the scans of one subject: each bone's length and the palm's width are the medians over
the scans that fitted, and every scan is registered again with that skeleton (``--independent`` skips
this, for scans of different people). Only then are the keypoint files written:
``<id>.pts`` (DeepHandMesh's format: rows 0-20 a right hand, rows 21-41 a left one, the
score column the keypoint's confidence) and ``keypoints_report.json`` (per scan: the hand,
the fit, per-digit distances, iterations, seconds, warnings, or the error). Files are
written under temporary names and renamed; the report is written after every scan, and a
run that stops resumes from it.
"""

from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from dhmlite.errors import InputError
from dhmlite.io import load_mesh, write_json
from dhmlite.io.files import read_json
from dhmlite.io.keypoints import write_pts
from dhmlite.io.meshes import MESH_SUFFIXES
from dhmlite.io.units import to_mm

log = logging.getLogger(__name__)

REPORT = "keypoints_report.json"
#: a part this large (bounding-box diagonal, mm) is a hand, or a hand with its forearm
HAND_DIAGONAL = 150.0


def prepare_scan(path) -> tuple[np.ndarray, np.ndarray, dict]:
    """A raw scan's ``points (N, 3)`` mm and unit ``normals``, ready for registration, and
    notes (``fragments_dropped``, ``diagonal_mm``).

    Raises:
        InputError: naming the file: not a mesh, not in mm, no hand-sized part, or two.
    """
    from dhmlite.curate.clean import component_diagonals
    from dhmlite.register import scan_from_mesh

    verts, faces = load_mesh(path)
    to_mm(verts, where=path, refuse=True)
    labels, diag = component_diagonals(verts, faces)
    order = np.argsort(diag)[::-1]
    if diag[order[0]] < 60.0:
        raise InputError(f"the largest part of the scan spans {diag[order[0]]:.0f} mm: too small for a hand "
                         f"(about 200 mm with the wrist)", path)  # fmt: skip
    # a second part as large as a hand (and near the largest's size: a forearm cut off at
    # the wrist is smaller) is a second hand
    big = [int(k) for k in order if diag[k] >= HAND_DIAGONAL and diag[k] >= 0.7 * diag[order[0]]]
    if len(big) > 1:
        raise InputError(f"{len(big)} hand-sized parts ({', '.join(f'{diag[k]:.0f}' for k in big[:3])} mm across): "
                         f"one hand per scan, please (crop the scan to one hand)", path)  # fmt: skip
    keep = np.flatnonzero(diag >= 0.25 * diag[order[0]])
    f = faces[np.isin(labels, keep)]
    points, normals = scan_from_mesh(verts, f)
    return points, normals, {"fragments_dropped": int(len(diag) - len(keep)), "diagonal_mm": float(diag[order[0]])}


def _pose_dict(r) -> dict:
    return {"quaternions": r.quaternions.tolist(), "root": r.root.tolist(),
            "bone_lengths": np.asarray(r.bone_lengths).tolist(), "palm_width": float(r.palm_width),
            "keypoints": r.keypoints.tolist(),
            "confidence": r.confidence.tolist()}  # fmt: skip


def _write(path: Path, r) -> None:
    """One scan's keypoints as a ``.pts`` file (a left hand in rows 21-41)."""
    write_pts(path, r.keypoints, scores=r.confidence, hand=r.hand)


def _fit_job(job) -> tuple[str, dict]:
    """One scan's first fit: ``(id, report entry)``, ``status`` "fitted" or "failed"."""
    from dhmlite.register.articulated import RegistrationError
    from dhmlite.register.scan_keypoints import scan_keypoints

    hand, fid, scan, settings = job
    t0 = time.perf_counter()
    try:
        points, normals, notes = prepare_scan(scan)
        r = scan_keypoints(hand, points, normals, settings, where=str(scan))
    except (InputError, RegistrationError) as err:
        log.warning("keypoints: %s", err)
        return fid, {"scan": str(scan), "status": "failed", "error": str(err),
                     "seconds": round(time.perf_counter() - t0, 2)}  # fmt: skip
    return fid, {"scan": str(scan), "status": "fitted", **notes, **r.summary(), "pose": _pose_dict(r)}


def _refit_job(job) -> tuple[str, dict]:
    """One fitted scan registered again with the subject's skeleton (``lengths``; None:
    its own), its keypoint file written: ``(id, report entry)``, "done" or "failed"."""
    from dhmlite.register.articulated import RegistrationError
    from dhmlite.register.scan_keypoints import refit

    hand, fid, scan, out, e, (lengths, palm), subject_mm, settings = job
    r = _from_entry(e)  # the scan's own fit, whether from this run or a stopped one
    if lengths is not None:
        points, normals, _ = prepare_scan(scan)
        try:
            r = refit(hand, r, points, normals, lengths, settings, where=str(scan), palm_width=palm)
        except RegistrationError as err:
            log.warning("keypoints: %s", err)
            return fid, {**e, "status": "failed", "error": f"with the subject's skeleton: {err}"}
    _write(out, r)
    return fid, {"scan": str(scan), "status": "done", "keypoints": str(out),
                 **{k: v for k, v in e.items() if k in ("fragments_dropped", "diagonal_mm")},
                 **r.summary(), "pose": _pose_dict(r), "scan_pose": e.get("scan_pose", e["pose"]),
                 "subject_bone_lengths_mm": subject_mm, "subject_palm_width": None if lengths is None else palm}  # fmt: skip


def _worker_init() -> None:
    """A worker process of :func:`_map`: one core's worth of threads (torch's, and the k-d
    tree queries'; the jobs' settings run the placements and probes on one thread), and
    glibc's allocator told to keep freed memory (:func:`_keep_freed_memory`)."""
    import dhmlite.surface

    torch.set_num_threads(1)
    dhmlite.surface.QUERY_WORKERS = 1
    _keep_freed_memory()


def _keep_freed_memory() -> None:
    """glibc only (elsewhere nothing): serve the registration's temporaries (a few MB each,
    made and freed a few hundred times a scan) from the heap instead of fresh ``mmap``
    pages, and keep the heap instead of trimming it. Otherwise every temporary costs page
    faults, and two workers fault side by side: a pool of two ran 6 scans in 41.2 s with
    these settings and 45.8 s without (AMD EPYC, 2 cores). Each worker holds a few hundred
    MB more."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return
    M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
    mallopt(M_MMAP_THRESHOLD, 32 << 20)  # glibc's largest on 64-bit
    mallopt(M_TRIM_THRESHOLD, 1 << 30)
    mallopt(M_TOP_PAD, 256 << 20)


@contextlib.contextmanager
def _pool(workers: int, n_jobs: int):
    """``workers`` processes (spawned, each one core: :func:`_worker_init`) for both passes
    over the scans, or None for one at a time here: two single-threaded scans side by
    side use 2 cores better than one scan on both (its small steps leave the second core
    idle)."""
    if workers <= 1 or n_jobs <= 1:
        yield None
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(min(workers, n_jobs), mp_context=mp.get_context("spawn"),
                             initializer=_worker_init) as ex:  # fmt: skip
        yield ex


def _map(fn, jobs: list, pool):
    """``fn(job)`` for each of ``jobs``, yielded as they finish: in ``pool``'s processes,
    one scan at a time each, or here in order (``pool`` None). A scan's work is the same
    wherever it runs."""
    if pool is None:
        for job in jobs:
            yield fn(job)
        return
    from concurrent.futures import as_completed

    for f in as_completed([pool.submit(fn, job) for job in jobs]):
        yield f.result()


def _run_pass(fn, todo: list, entries: dict, pool, save, progress: bool, what: str, total: int,
              initial: int = 0) -> None:  # fmt: skip
    """``fn`` over ``todo`` (:func:`_map`), each result ``(id, entry)`` recorded and the
    report saved after every scan, so that a stopped run resumes from there."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=initial, desc=what, unit="scan")
    for fid, entry in _map(fn, todo, pool):
        entries[fid] = entry
        save()
        if bar:
            bar.update()
    if bar:
        bar.close()


def _fit_pass(jobs, entries: dict, hand, settings, pool, save, progress: bool) -> None:
    """The first pass: every scan not fitted yet (by a stopped run) fitted on its own."""
    todo = []
    for fid, scan, _ in jobs:
        e = entries.get(fid)
        if not (e is not None and e.get("status") in ("fitted", "done") and e.get("scan") == str(scan)):
            todo.append((hand, fid, scan, settings))
    _run_pass(_fit_job, todo, entries, pool, save, progress, "keypoints: fit", len(jobs), len(jobs) - len(todo))


def keypoints_for_scans(jobs: list[tuple[str, Path, Path]], report_path: Path, hand, independent: bool = False,
                        force: bool = False, progress: bool = True, settings=None, workers: int = 1) -> dict:
    """Keypoints of scans ``jobs`` (``(id, scan path, .pts path)``), the report at
    ``report_path`` (module docstring), ``workers`` scans at a time (worker processes on
    one thread each; 1, or a single scan: this process, on ``settings.threads``). Returns
    the report."""
    from dhmlite.register.scan_keypoints import (
        ScanKeypointSettings,
        subject_lengths,
        subject_palm_width,
    )

    old = read_json(report_path) if report_path.exists() and not force else {}
    entries: dict = dict(old.get("scans", {}))
    report = {"format": "dhmlite-keypoints-report", "version": 1, "scans": entries}

    def save():
        report["scans"] = {k: entries[k] for k in sorted(entries)}
        write_json(report_path, report)

    with _pool(workers, len(jobs)) as pool:
        if pool is not None:  # each worker process is one core: the scan's own threads off
            settings = replace(settings or ScanKeypointSettings(), threads=1)
        _fit_pass(jobs, entries, hand, settings, pool, save, progress)
        fitted = [k for k, _, _ in jobs if entries.get(k, {}).get("status") in ("fitted", "done")]
        if not fitted:
            save()
            return report
        lengths, palm = None, 1.0
        if not independent and len(fitted) >= 3:
            own = [_from_entry(entries[k]) for k in fitted]
            lengths, palm = subject_lengths(own, hand), round(subject_palm_width(own), 5)
            report["subject_bone_lengths_mm"] = [round(float(x), 3) for x in lengths]
            report["subject_palm_width"] = palm
        todo = []
        for fid, scan, out in jobs:
            if fid not in fitted:
                continue
            e = entries[fid]
            same = lengths is None or (e.get("subject_bone_lengths_mm") == report.get("subject_bone_lengths_mm")
                                       and e.get("subject_palm_width") == palm)
            if not (e["status"] == "done" and same and out.exists()):
                todo.append((hand, fid, scan, out, e, (lengths, palm), report.get("subject_bone_lengths_mm"), settings))
        what = "keypoints: subject skeleton" if lengths is not None else "keypoints: write"
        _run_pass(_refit_job, todo, entries, pool, save, progress and bool(todo), what, len(todo))
    report["totals"] = _totals(entries)
    save()
    report["path"] = str(report_path)
    return report


def _from_entry(e: dict):
    """A scan's :class:`~dhmlite.register.scan_keypoints.ScanKeypoints` read back from its
    report entry: the pose, bone lengths and keypoints of its own fit (``scan_pose``, as the
    first pass left them), the rest from the entry."""
    from dhmlite.register.scan_keypoints import ScanKeypoints

    p = e.get("scan_pose", e["pose"])
    q = torch.tensor(p["quaternions"], dtype=torch.float64)
    root = torch.tensor(p["root"], dtype=torch.float64)
    return ScanKeypoints(np.asarray(p["keypoints"], np.float64), np.asarray(p["confidence"], np.float64), e["hand"],
                         q, root, np.asarray(p["bone_lengths"], np.float64), e["fit_mm"], e["inliers"],
                         e.get("digits_mm", {}), e["iterations"], e["seconds"], e["placements_tried"],
                         e["handedness_margin_mm"], list(e.get("warnings", [])), float(p.get("palm_width", 1.0)))  # fmt: skip


def _totals(entries: dict) -> dict:
    done = [e for e in entries.values() if e.get("status") == "done"]
    fits = [e["fit_mm"] for e in done]
    return {"scans": len(entries), "done": len(done), "failed": sum(e.get("status") == "failed" for e in entries.values()),
            "left": sum(e.get("hand") == "left" for e in done),
            "with_warnings": sum(bool(e.get("warnings")) for e in done),
            "fit_mm_median": float(np.median(fits)) if fits else None,
            "seconds_median": float(np.median([e["seconds"] for e in done])) if done else None}  # fmt: skip


def keypoints_subject(folder, out=None, independent: bool = False, force: bool = False, progress: bool = True,
                      limit=None, settings=None, workers: int = 1) -> dict:
    """Keypoints for every frame of the subject ``folder`` from its raw scans (the manifest's
    ``scan`` of each frame, or ``scans/raw/*`` without a manifest), written to ``out``
    (default ``SUBJECT/keypoints``); the report at ``out/../keypoints_report.json`` when
    ``out`` is the default, else in ``out``. Existing keypoint files are never replaced
    without ``force``. ``workers``: as :func:`keypoints_for_scans`."""
    from dhmlite.io import load_hand_model

    root = Path(folder)
    if not root.is_dir():
        raise InputError("subject folder not found", root)
    hand = load_hand_model(root / "hand_model")
    frames = _subject_scans(root)
    if limit is not None:
        frames = frames[:limit]
    out_dir = root / "keypoints" if out is None else Path(out)
    report_path = root / REPORT if out is None else out_dir / REPORT
    jobs = [(fid, scan, out_dir / f"{fid}.pts") for fid, scan in frames]
    existing = [p for _, _, p in jobs if p.exists()]
    if existing and not force and not report_path.exists():
        raise InputError(f"{len(existing)} keypoint file(s) exist already (first: {existing[0].name}); keypoints "
                         f"from scans would replace them: write elsewhere with --out DIR, or pass --force",
                         out_dir)  # fmt: skip
    out_dir.mkdir(parents=True, exist_ok=True)
    return keypoints_for_scans(jobs, report_path, hand, independent, force, progress, settings, workers)


def _subject_scans(root: Path) -> list[tuple[str, Path]]:
    from dhmlite.io.subject import MANIFEST, load_manifest

    if (root / MANIFEST).exists():
        frames = [(str(fr["id"]), root / fr["scan"]) for fr in load_manifest(root)["frames"] if fr.get("scan")]
    else:
        raw = root / "scans" / "raw"
        files = sorted(p for p in raw.glob("*") if p.suffix.lower() in MESH_SUFFIXES) if raw.is_dir() else []
        frames = [(p.stem, p) for p in files]
    if not frames:
        raise InputError("no scans: expected scans/raw/* or frames with a 'scan' in manifest.json", root)
    return frames


def keypoints_folder(scans, out, hand_model, independent: bool = False, force: bool = False,
                     progress: bool = True, settings=None, workers: int = 1) -> dict:
    """Keypoints of loose scan files into ``out`` (``<stem>.pts`` and the report), with the
    template at ``hand_model`` (a hand_model/ folder); ``workers``: as
    :func:`keypoints_for_scans`."""
    from dhmlite.io import load_hand_model

    paths = []
    for s in scans:
        s = Path(s)
        if s.is_dir():
            paths += sorted(p for p in s.glob("*") if p.suffix.lower() in MESH_SUFFIXES)
        else:
            paths.append(s)
    if not paths:
        raise InputError("no scan files given", "scans")
    stems = [p.stem for p in paths]
    if len(set(stems)) != len(stems):
        raise InputError("two scans share a file name; their keypoint files would collide", "scans")
    hand = load_hand_model(hand_model)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(p.stem, p, out / f"{p.stem}.pts") for p in paths]
    return keypoints_for_scans(jobs, out / REPORT, hand, independent, force, progress, settings, workers)


