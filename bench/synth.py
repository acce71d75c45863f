"""Benchmark of the studio (``dhmlite synth``): time per stage, and the scan step (the
cost: marching cubes per frame) per scan spacing, with an estimate of the full dataset.

    python bench/synth.py [--frames 6] [--spacings 1.0 1.25 2.0 3.0] [--workers 2] [--full OUT]

Prints a table of medians (wall and CPU seconds per scan) and ends with one JSON line.
``--full OUT`` also runs the whole default dataset into OUT and times it. The machine is
shared: CPU seconds are steadier than wall seconds when others load it.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time

import numpy as np
import torch


def cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime + c.ru_utime + c.ru_stime


def timed(fn, *a, **k):
    t, c = time.perf_counter(), cpu()
    out = fn(*a, **k)
    return out, time.perf_counter() - t, cpu() - c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=6, help="scans timed per spacing")
    ap.add_argument("--spacings", type=float, nargs="+", default=[1.0, 1.25, 2.0, 3.0])
    ap.add_argument("--workers", type=int, default=2, help="workers assumed for the estimate")
    ap.add_argument("--full", metavar="OUT", default=None, help="also run the full dataset into OUT")
    args = ap.parse_args()

    from dhmlite.rig.hand import PARENTS
    from dhmlite.rig.kinematics import forward_kinematics
    from dhmlite.synth import build_template, load_config
    from dhmlite.synth.scans import make_scan
    from dhmlite.synth.studio import SUBJECT, _rng, make_poses
    from dhmlite.synth.subject import make_subject
    from dhmlite.threads import torch_threads

    cfg = load_config()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        old = os.environ.get("DHMLITE_CACHE")
        os.environ["DHMLITE_CACHE"] = tmp
        template, w, c = timed(build_template, cfg.template)
        rows.append(("template (uncached)", w, c))
        if old is None:
            del os.environ["DHMLITE_CACHE"]
        else:
            os.environ["DHMLITE_CACHE"] = old
    template, w, c = timed(build_template, cfg.template)
    rows.append(("template (cached)", w, c))
    with torch_threads(1):  # as make_studio does
        subject, w, c = timed(make_subject, template, cfg.subject, _rng(cfg, SUBJECT))
        rows.append(("hidden subject", w, c))
        ps, w, c = timed(make_poses, cfg, subject)
        rows.append((f"poses ({len(ps.ids)})", w, c))
        R = torch.as_tensor(ps.rotations)
        _, w, c = timed(subject.pose, R[:128], torch.as_tensor(ps.root[:128]))
    n = len(ps.ids)
    rows.append((f"truth posing (per {n} frames)", w * n / 128, c * n / 128))
    pick = np.linspace(0, n - 1, args.frames).round().astype(int)
    v, _ = subject.pose(R[pick], torch.as_tensor(ps.root[pick]))
    G = forward_kinematics(R[pick], torch.as_tensor(subject.bind), PARENTS, torch.as_tensor(ps.root[pick]))
    per_spacing = {}
    for s in args.spacings:
        sc = load_config().scans
        sc.spacing_mm = s
        times, cpus, faces = [], [], []
        for k in range(len(pick)):
            (sv, sf, _), w, c = timed(make_scan, v[k].numpy(), subject.faces, G[k, 0].numpy(),
                                      np.random.default_rng(k), sc, 1)  # one thread, as a worker
            times.append(w)
            cpus.append(c)
            faces.append(len(sf))
        per_spacing[s] = {"wall_s": float(np.median(times)), "cpu_s": float(np.median(cpus)),
                          "faces": int(np.median(faces)),
                          "full_estimate_min": float(np.median(cpus)) * n / args.workers / 60}
    print(f"{'stage':34s} {'wall s':>8s} {'cpu s':>8s}")
    for name, w, c in rows:
        print(f"{name:34s} {w:8.2f} {c:8.2f}")
    print(f"\n{'scan spacing mm':>16s} {'wall s/scan':>12s} {'cpu s/scan':>11s} {'faces':>8s} "
          f"{'full scans on ' + str(args.workers) + ' cores, min':>28s}")
    for s, r in per_spacing.items():
        print(f"{s:16.2f} {r['wall_s']:12.2f} {r['cpu_s']:11.2f} {r['faces']:8d} {r['full_estimate_min']:28.1f}")
    result = {"frames": n, "stages": {name: {"wall_s": w, "cpu_s": c} for name, w, c in rows},
              "scans": per_spacing, "load_avg": os.getloadavg()}
    if args.full:
        from dhmlite.synth import make_studio

        cfg.workers = args.workers
        summary, w, c = timed(make_studio, args.full, cfg, False)
        print(f"\nfull dataset: {summary['frames']} frames, {w / 60:.1f} min wall, {c / 60:.1f} min CPU")
        result["full"] = {"wall_min": w / 60, "cpu_min": c / 60, **summary}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
