"""Benchmark: the symmetric surface distance of ``evaluate`` (dhmlite.surface.surface_distances)
at the studio's full size: 148 test frames, two candidates (the model and the LBS baseline)
against the truth, all of the template's topology (~12.5k vertices).

    python bench/surface.py [--frames 148] [--points 1000,5000,10000] [--repeats 1]

The truth is the studio's template (``build_template``, cached); the candidates are it
moved by smooth noise of about 1 and 2 mm along the normals. Prints a table (seconds for
all frames, ms per frame, the mean distance of each candidate) and a JSON line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=148)
    ap.add_argument("--points", default="1000,5000,10000")
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args()

    import trimesh

    from dhmlite.surface import surface_distances
    from dhmlite.synth import build_template, load_config

    hand = build_template(load_config().template)
    v, f = np.asarray(hand.verts, np.float64), np.asarray(hand.faces)
    normals = np.asarray(trimesh.Trimesh(v, f, process=False).vertex_normals)
    rng = np.random.default_rng(0)
    centres = v[rng.choice(len(v), 40, replace=False)]
    bumps = np.exp(-((v[:, None] - centres[None]) ** 2).sum(-1) / (2 * 15.0**2)) @ rng.normal(0, 1, 40)
    bumps /= np.abs(bumps).mean()
    truth = np.broadcast_to(v, (args.frames, *v.shape))
    cands = {"model": truth + (1.0 * bumps[:, None] * normals), "lbs": truth + (2.0 * bumps[:, None] * normals)}
    rows = []
    for n in [int(x) for x in args.points.split(",")]:
        secs = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            d = surface_distances(cands, f, truth, f, n=n)
            secs.append(time.perf_counter() - t0)
        s = statistics.median(secs)
        rows.append({"points": n, "frames": args.frames, "verts": len(v), "seconds": s,
                     "ms_per_frame": 1e3 * s / args.frames, "model_mm": float(d["model"].mean()),
                     "lbs_mm": float(d["lbs"].mean())})  # fmt: skip
    print(f"{'points':>8}{'seconds':>10}{'ms/frame':>10}{'model mm':>10}{'lbs mm':>10}")
    for r in rows:
        print(f"{r['points']:>8}{r['seconds']:>10.2f}{r['ms_per_frame']:>10.1f}{r['model_mm']:>10.4f}{r['lbs_mm']:>10.4f}")
    print(json.dumps({"surface": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
