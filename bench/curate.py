"""Curation benchmarks (not tests): pose selection on a studio-sized library, and scan
cleaning's speed and quality on a studio subject.

    python bench/curate.py SUBJECT [--frames 12] [--repeats 3] [--library 1070]
    python bench/curate.py --real-only [--seeds 0 1 2]
    python bench/curate.py SUBJECT --keypoints-only [--frames 8] [--workers 1 2 [--rounds 2]]

SUBJECT: a studio subject folder (`dhmlite synth OUT --quick` makes one). Selection: a
library of ``--library`` grasp poses from the studio's generator (dhmlite.synth.poses),
posed by forward kinematics on SUBJECT's template, keypoints with 2 mm noise, poses from
the keypoints (PoseSolver), then 24 selected (fps and ransac), median wall time of
``--repeats``. Cleaning: ``--frames`` raw scans of SUBJECT cleaned into a temporary folder
(one process), each compared with its true surface including the forearm (rebuilt with the
studio's code, see dhmlite.surface) before and after cleaning. Real meshes (unless
``--skip-real``; alone with ``--real-only``): the artist-made hands of
../shared/data/real/templates spoiled as real scanners do (dhmlite.curate.spoil: a sparse
cap beside dense surface, grazing-angle noise, spikes, fragments, shells, holes) with each
of ``--seeds``, cleaned and measured against the unspoiled mesh. Prints tables, then
one JSON line. The machine may be shared: the load average is printed with the results.

Keypoints from scans (``--keypoints-only``, or with the rest unless ``--skip-keypoints``):
``--frames`` raw scans of SUBJECT (spread over its frames), each timed through `curate
keypoints`' per-scan work (read and prepare, place, register, and the refit with a subject
skeleton, here the first scan's bone lengths), in one process with 2 threads; the first scan
is run twice and its first time dropped (imports). Median and maximum per scan, with the
scans' vertex counts. With ``--workers 1 2``: the command's whole work on the same scans
(``keypoints_for_scans``: fit, subject skeleton, refit, files), once per worker count and
round, alternated: wall seconds per scan, the cost a subject's scans see. Accuracy is
bench/keypoints.py's.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def bench_select(subject: Path, n_library: int, repeats: int, seed: int = 0) -> dict:
    from dhmlite.curate.select import SelectSettings, select_poses
    from dhmlite.io import load_hand_model
    from dhmlite.pose.solver import PoseSolver
    from dhmlite.rig.hand import KEYPOINT_TO_JOINT
    from dhmlite.rig.kinematics import forward_kinematics
    from dhmlite.synth import poses as P

    hand = load_hand_model(subject / "hand_model")
    rng = np.random.default_rng(seed)
    angles, _, _ = P.sample_grasps(rng, n_library)
    R = P.angles_to_rotations(angles).to(torch.float64)
    G = forward_kinematics(R, torch.as_tensor(hand.bind), torch.as_tensor(hand.parents))
    kp = G[:, list(KEYPOINT_TO_JOINT), :3, 3] + torch.as_tensor(rng.normal(0, 2.0, (n_library, 21, 3)))
    solver = PoseSolver(hand).double()
    out = {"library": n_library}
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        q = solver(kp).quaternions.numpy()
        times.append(time.perf_counter() - t)
    out["pose_s"] = statistics.median(times)
    for method in ("fps", "ransac"):
        times, cpu = [], []
        for _ in range(repeats):
            t, c = time.perf_counter(), time.process_time()
            sel = select_poses(q, SelectSettings(n=24, method=method, seed=seed),
                               bone_lengths=hand.bone_lengths())  # fmt: skip
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        out[method] = {"seconds": statistics.median(times), "cpu_seconds": statistics.median(cpu), **sel.scores}
        out["random"] = dict(sel.random_baseline)
    return out


def bench_clean(subject: Path, n_frames: int) -> dict:
    from dhmlite.curate.clean import CleanSettings, clean_scan
    from dhmlite.io import load_mesh
    from dhmlite.surface import compare_surfaces, point_to_surface
    from dhmlite.synth.scans import truth_with_forearm

    planted = json.loads((subject / "truth" / "scans.json").read_text())
    ids = sorted(planted)
    ids = ids[:: max(1, len(ids) // n_frames)][:n_frames]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for fid in ids:
            raw = subject / "scans" / "raw" / f"{fid}.ply"
            rep = clean_scan(raw, Path(tmp) / f"{fid}.ply", CleanSettings())
            tv, tf = truth_with_forearm(subject, fid)
            rv, rf = load_mesh(raw)
            cv, cf = load_mesh(Path(tmp) / f"{fid}.ply")
            r, c = compare_surfaces(rv, rf, tv, tf), compare_surfaces(cv, cf, tv, tf)
            area = r["truth_area_mm2"]
            rows.append({
                "id": fid, "seconds": rep["seconds"],
                "chamfer_raw": r["chamfer"], "chamfer_clean": c["chamfer"],
                "hausdorff_raw": r["hausdorff"], "hausdorff_clean": c["hausdorff"],
                "s2t_max_raw": float(point_to_surface(rv, tv, tf).max()),
                "s2t_max_clean": float(point_to_surface(cv, tv, tf).max()),
                "covered_raw": r["truth_covered"], "covered_clean": c["truth_covered"],
                "wrongly_removed_mm2": float(((r["_t2s"] <= 1.5) & (c["_t2s"] > 1.5)).mean() * area),
                "wrongly_removed_frac": float(((r["_t2s"] <= 1.5) & (c["_t2s"] > 1.5)).mean()),
                "fragments_planted": planted[fid]["fragments"], "fragments_removed": rep["fragments_removed"],
                "hole_area_planted_mm2": planted[fid]["hole_fraction"] * area,
                "hole_area_filled_mm2": rep["hole_area_filled_mm2"],
                "holes_left": rep["holes_left"],
            })  # fmt: skip
    keys = [k for k in rows[0] if k != "id"]
    return {"frames": len(rows), "median": {k: statistics.median(r[k] for r in rows) for k in keys},
            "max": {k: max(r[k] for r in rows) for k in keys},
            "sum": {k: sum(r[k] for r in rows) for k in ("fragments_planted", "fragments_removed",
                                                          "hole_area_planted_mm2", "hole_area_filled_mm2")}}  # fmt: skip


def bench_clean_real(seeds) -> list[dict]:
    """Rows of the real-mesh bench: per mesh and seed, the figures of
    :func:`dhmlite.curate.spoil.measure_clean` and the cleaning time."""
    import warnings

    from dhmlite.curate.clean import clean_mesh
    from dhmlite.curate.spoil import REAL_HANDS, load_real_hand, measure_clean, spoil_real
    from dhmlite.io.realdata import real_data_dir

    root = real_data_dir(Path(__file__).resolve().parents[1])
    rows = []
    for name in REAL_HANDS:
        path = root / "templates" / name if root else None
        if path is None or not path.exists():
            print(f"real mesh {name} not found: skipped")
            continue
        v, f = load_real_hand(path)
        for seed in seeds:
            sp = spoil_real(v, f, seed=seed)
            t = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                cv, cf, rep = clean_mesh(sp.verts, sp.faces)
            rows.append({"mesh": name, "seed": seed, "seconds": time.perf_counter() - t,
                         "spikes_moved": rep["spike_verts_moved"], **measure_clean(cv, cf, sp)})  # fmt: skip
    return rows


def print_real(rows) -> None:
    print("\nclean: real meshes spoiled (dhmlite.curate.spoil) vs the unspoiled mesh; must: mean <= 0.3, "
          "within 2 mm >= 0.99, verts within 3 mm >= 0.999, hole after <= before")
    print(f"{'mesh':30s}{'seed':>5s}{'mean mm':>9s}{'<=2mm':>8s}{'cap<=2':>8s}{'v<=3mm':>9s}{'v max':>7s}"
          f"{'hole in':>8s}{'out':>6s}{'s':>6s}")
    for r in rows:
        print(f"{r['mesh']:30s}{r['seed']:5d}{r['mean']:9.3f}{r['truth_within_2mm']:8.4f}{r['cap_within_2mm']:8.4f}"
              f"{r['verts_within_3mm']:9.5f}{r['vert_max']:7.1f}{r['largest_hole_before_mm']:8.1f}"
              f"{r['largest_hole_after_mm']:6.1f}{r['seconds']:6.1f}")


def _spread(frames: list, n: int) -> list:
    """``n`` of ``frames`` spread evenly over them (every k-th from the first)."""
    return frames[:: max(1, len(frames) // n)][:n]


def bench_keypoints(subject: Path, n_frames: int) -> dict:
    from dhmlite.curate.keypoints import prepare_scan
    from dhmlite.io import load_hand_model, load_manifest, load_mesh
    from dhmlite.register.scan_keypoints import refit, scan_keypoints

    hand = load_hand_model(subject / "hand_model")
    frames = [f for f in load_manifest(subject)["frames"] if f.get("scan")]
    pick = _spread(frames, n_frames)
    rows, lengths, palm = [], None, 1.0
    for k, fr in enumerate([pick[0]] + pick):
        path = subject / fr["scan"]
        t0 = time.perf_counter()
        points, normals, _ = prepare_scan(path)
        r = scan_keypoints(hand, points, normals, where=str(path))
        t1 = time.perf_counter()
        lengths, palm = (r.bone_lengths, r.palm_width) if lengths is None else (lengths, palm)
        refit(hand, r, points, normals, lengths, palm_width=palm)
        t2 = time.perf_counter()
        if k:
            rows.append({"frame": fr["id"], "verts": len(load_mesh(path)[0]), "fit_s": t1 - t0, "refit_s": t2 - t1,
                         "total_s": t2 - t0, "placements": r.tries, "fit_mm": r.fit_mm})  # fmt: skip
    tot = [r["total_s"] for r in rows]
    return {"rows": rows, "median_s": statistics.median(tot), "max_s": max(tot),
            "verts_median": statistics.median(r["verts"] for r in rows)}  # fmt: skip


def bench_keypoints_command(subject: Path, n_frames: int, workers: list[int], rounds: int) -> dict:
    """The command's whole work on ``n_frames`` raw scans (`curate keypoints`' fit, subject
    skeleton and refit, files written to a temporary folder, worker start-up included) per
    ``workers`` setting, the settings alternated ``rounds`` times: wall seconds per scan,
    and the median of the scans' own first-fit seconds (from the report)."""
    from dhmlite.curate.keypoints import keypoints_for_scans
    from dhmlite.io import load_hand_model, load_manifest

    hand = load_hand_model(subject / "hand_model")
    frames = [f for f in load_manifest(subject)["frames"] if f.get("scan")]
    pick = _spread(frames, n_frames)
    runs = {w: [] for w in workers}
    for _ in range(rounds):
        for w in workers:
            with tempfile.TemporaryDirectory() as tmp:
                jobs = [(f["id"], subject / f["scan"], Path(tmp) / f"{f['id']}.pts") for f in pick]
                t0 = time.perf_counter()
                rep = keypoints_for_scans(jobs, Path(tmp) / "report.json", hand, progress=False, workers=w)
                wall = time.perf_counter() - t0
            done = [e for e in rep["scans"].values() if e["status"] == "done"]
            runs[w].append({"per_scan_s": wall / len(pick), "wall_s": wall, "done": len(done),
                            "scan_s_median": statistics.median(e["seconds"] for e in done) if done else None})  # fmt: skip
    return {"frames": len(pick), "rounds": rounds, "runs": {str(w): r for w, r in runs.items()}}


def print_keypoints_command(kc: dict) -> None:
    print(f"\n`curate keypoints` as a whole: {kc['frames']} raw scans, fit + subject skeleton + refit, "
          f"wall seconds per scan (each scan's own fit, median)")
    ws = list(kc["runs"])
    print("| round | " + " | ".join(f"--workers {w}" for w in ws) + " |")
    print("| --- |" + " --- |" * len(ws))
    for k in range(kc["rounds"]):
        cells = [f"{kc['runs'][w][k]['per_scan_s']:.2f} ({kc['runs'][w][k]['scan_s_median']:.1f})" for w in ws]
        print(f"| {k + 1} | " + " | ".join(cells) + " |")


def print_keypoints(kp: dict) -> None:
    print(f"\nkeypoints from scans: {len(kp['rows'])} raw scans, one process, 2 threads (seconds)")
    print("| frame | vertices | place + register | subject refit | total | placements tried |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in kp["rows"]:
        print(f"| {r['frame']} | {r['verts']} | {r['fit_s']:.2f} | {r['refit_s']:.2f} | {r['total_s']:.2f} | "
              f"{r['placements']} |")
    print(f"median {kp['median_s']:.2f} s, max {kp['max_s']:.2f} s a scan (median {kp['verts_median']:.0f} vertices)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("subject", type=Path, nargs="?")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--library", type=int, default=1070)
    ap.add_argument("--skip-clean", action="store_true")
    ap.add_argument("--skip-real", action="store_true", help="no real-mesh cleaning rows")
    ap.add_argument("--real-only", action="store_true", help="only the real-mesh cleaning rows")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="real-mesh spoiling seeds")
    ap.add_argument("--keypoints-only", action="store_true", help="only the keypoints-from-scans timing")
    ap.add_argument("--skip-keypoints", action="store_true", help="no keypoints-from-scans timing")
    ap.add_argument("--workers", type=int, nargs="+", default=None, metavar="N",
                    help="with --keypoints-only: also time the command's whole work (keypoints_for_scans) with "
                         "each of these worker counts, alternated --rounds times")  # fmt: skip
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(min(2, os.cpu_count() or 1))
    if args.keypoints_only:
        if args.subject is None:
            ap.error("SUBJECT is needed for --keypoints-only")
        kp = bench_keypoints(args.subject, args.frames)
        print_keypoints(kp)
        out = {"keypoints": kp}
        if args.workers:
            out["keypoints_command"] = bench_keypoints_command(args.subject, args.frames, args.workers, args.rounds)
            print_keypoints_command(out["keypoints_command"])
        out["load_average"] = os.getloadavg()
        print(f"load average {out['load_average']}")
        print(json.dumps(out))
        return
    if args.real_only:
        rows = bench_clean_real(args.seeds)
        print_real(rows)
        print(json.dumps({"clean_real": rows, "load_average": os.getloadavg()}))
        return
    if args.subject is None:
        ap.error("SUBJECT is needed unless --real-only")
    sel = bench_select(args.subject, args.library, args.repeats)
    print(f"select 24 of {sel['library']} (keypoints -> poses {sel['pose_s']:.3f} s, median of {args.repeats})")
    print(f"{'':10s}{'wall s':>9s}{'cpu s':>9s}{'mean mm':>10s}{'max mm':>10s}{'rom cov':>9s}")
    for m in ("fps", "ransac", "random"):
        s = sel[m]
        print(f"{m:10s}{s.get('seconds', float('nan')):9.2f}{s.get('cpu_seconds', float('nan')):9.2f}"
              f"{s['mean']:10.1f}{s['max']:10.1f}{s['rom_coverage']:9.3f}")
    out = {"select": sel}
    if not args.skip_clean:
        cl = bench_clean(args.subject, args.frames)
        med, mx = cl["median"], cl["max"]
        print(f"\nclean: {cl['frames']} studio scans vs the true surface with forearm (median / max)")
        for k in ("chamfer", "hausdorff", "s2t_max", "covered"):
            print(f"  {k:10s} raw {med[k + '_raw']:8.3f} / {mx[k + '_raw']:8.3f}   "
                  f"clean {med[k + '_clean']:8.3f} / {mx[k + '_clean']:8.3f}")
        print(f"  true surface wrongly removed: {med['wrongly_removed_mm2']:.1f} / {mx['wrongly_removed_mm2']:.1f} mm^2 "
              f"({100 * med['wrongly_removed_frac']:.3f} / {100 * mx['wrongly_removed_frac']:.3f} %)")
        s = cl["sum"]
        print(f"  fragments removed {s['fragments_removed']} (planted {s['fragments_planted']}); hole area filled "
              f"{s['hole_area_filled_mm2']:.0f} mm^2 (planted holes {s['hole_area_planted_mm2']:.0f} mm^2)")
        print(f"  seconds per scan (one process): median {med['seconds']:.2f}")
        out["clean"] = cl
    if not args.skip_keypoints:
        out["keypoints"] = bench_keypoints(args.subject, args.frames)
        print_keypoints(out["keypoints"])
    if not args.skip_real:
        out["clean_real"] = bench_clean_real(args.seeds)
        print_real(out["clean_real"])
    out["load_average"] = os.getloadavg()
    print(f"load average {out['load_average']}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
