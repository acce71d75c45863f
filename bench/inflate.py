"""Where does each training term want the hand's surface? The true meshes of a studio's
selected training frames, at their true poses, moved along their vertex normals by ``d``
mm (``d > 0``: a fatter hand), scored by the terms `train` minimises against the
subject's own data (its view banks, its cleaned scans):

    python bench/inflate.py SUBJECT [--frames 8] [--views 20] [--stride 1] [--json FILE]
    python bench/inflate.py SUBJECT --run RUN [--views 20] [--json FILE]

Rows: L_DM with the paper's silhouette-aware ``union`` mask (the wrist mask and the
default wrist cut applied, as `train` does), L_DM with the ``agree`` mask (both maps
foreground and within ``depth_agree_mm``; reported as the mean over its pixels), and the
scan term L_S (2,000 points a scan). A term whose minimum lies at ``d = 0`` is unbiased;
one whose minimum lies at ``d > 0`` rewards a fatter hand than the truth. Prints a table
(each term's value at each ``d``, its minimum marked) and a JSON line.

With ``--run``, the mesh moved is a trained run's instead (its best checkpoint), at the
poses it was trained at last (``RUN/poses/reregistered.npz`` where the run registered
again, else ``registered.npz``), on every training frame, and the terms are the run's own
with their weights (``RUN/config.toml``): is the learned surface where its loss wants it?
A term whose minimum lies at ``d < 0`` asks for a thinner hand than the one learned. The
minimum is also given to within the grid, from a parabola through it and its neighbours.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import torch

OFFSETS = (-0.3, -0.2, -0.1, -0.05, 0.0, 0.05, 0.1, 0.2, 0.3)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("subject", type=Path, help="a studio subject folder (synth, clean, select, render)")
    ap.add_argument("--frames", type=int, default=8, help="selected training frames used (the first N)")
    ap.add_argument("--views", type=int, default=20, help="random views a frame (train's default)")
    ap.add_argument("--stride", type=int, default=1, help="depth-map subsampling (train's default 1; --quick 2)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--run", type=Path, default=None,
                    help="move a trained run's mesh at its training poses instead of the truth (the module text)")
    args = ap.parse_args(argv)
    if args.run is not None:
        return run_main(args)

    from machine import cpu_name, emit_json

    from dhmlite.io import load_mesh, load_subject
    from dhmlite.model.config import TrainConfig
    from dhmlite.model.data import (
        DepthObjective,
        ViewBankSource,
        subject_template,
        training_frame_ids,
        true_poses,
    )
    from dhmlite.model.losses import depth_loss
    from dhmlite.surface import vertex_normals

    t0 = time.perf_counter()
    sub = load_subject(args.subject)
    cfg = TrainConfig(stride=args.stride)
    ids = training_frame_ids(sub, cfg)[: args.frames]
    q, root = true_poses(sub, ids)
    source = ViewBankSource(sub, ids, q, root, stride=args.stride, truth=True, scan_points=cfg.scan_points)
    template, _ = subject_template(sub, "mean")
    faces = load_mesh(sub.frame(ids[0]).truth)[1]
    objective = DepthObjective(template, torch.as_tensor(faces), cfg, terms=("depth", "scan"))
    agree = dataclasses.replace(objective.depth_settings, mask="agree", reduction="masked")
    rows = {"L_DM union": np.zeros(len(OFFSETS)), "L_DM agree": np.zeros(len(OFFSETS)),
            "L_S": np.zeros(len(OFFSETS))}  # fmt: skip
    rng = np.random.default_rng(0)
    for i in range(len(ids)):
        n_views = source.n_views(i)
        batch = source.batch([i], [rng.choice(n_views, min(args.views, n_views), replace=False)], "cpu",
                             torch.float32)  # fmt: skip
        v = batch.targets["truth"]
        n = torch.as_tensor(vertex_normals(v[0].numpy(), faces), dtype=torch.float32)[None]
        for j, d in enumerate(OFFSETS):
            with torch.no_grad():
                moved = v + d * n
                terms = objective(moved, batch)
                pred = objective.render(moved, batch)
                excluded = objective.excluded(pred, batch)
                rows["L_DM agree"][j] += float(depth_loss(pred, batch.targets["depth"], agree, excluded))
            rows["L_DM union"][j] += float(terms["depth"].mean())
            rows["L_S"][j] += float(terms["scan"].mean())
    out = {"subject": str(args.subject), "frames": len(ids), "views": args.views, "stride": args.stride,
           "offsets_mm": list(OFFSETS), "cpu": cpu_name(), "seconds": time.perf_counter() - t0, "terms": {}}  # fmt: skip
    print(f"{len(ids)} selected frames of {args.subject}, {args.views} views, stride {args.stride}; "
          f"the true meshes moved d mm along their normals (> 0: fatter)")
    print(f"{'term':12s}" + "".join(f"{d:>+9.2f}" for d in OFFSETS) + "   minimum at d")
    for name, values in rows.items():
        values = values / len(ids)
        k = int(np.argmin(values))
        cells = "".join(f"{x:>8.4f}" + ("*" if j == k else " ") for j, x in enumerate(values))
        print(f"{name:12s}{cells}   {OFFSETS[k]:+.2f}")
        out["terms"][name] = {"values": values.tolist(), "argmin_mm": OFFSETS[k]}
    return emit_json(out, args.json)


RUN_OFFSETS = (-0.15, -0.1, -0.05, 0.0, 0.05, 0.1, 0.15)


def parabola_minimum(offsets, values) -> float:
    """The minimum of the parabola through the grid's lowest value and its two neighbours
    (the grid's end where the lowest value is at an end)."""
    k = int(np.argmin(values))
    if k == 0 or k == len(values) - 1:
        return float(offsets[k])
    (a, b, c), h = values[k - 1 : k + 2], offsets[k + 1] - offsets[k]
    return float(offsets[k] + 0.5 * h * (a - c) / (a + c - 2 * b))


def run_main(args) -> int:
    from machine import cpu_name, emit_json

    from dhmlite.model import data
    from dhmlite.model.config import TrainConfig
    from dhmlite.model.run import load_run, read_run_json
    from dhmlite.surface import vertex_normals

    t0 = time.perf_counter()
    cfg = TrainConfig(**read_run_json(args.run)["config"])
    setup = data.prepare(args.subject, cfg, quiet=True, run=args.run)  # the run's cached registrations
    again = args.run / data.REREGISTERED_POSES
    if again.exists():
        q, root = data.read_reregistered_poses(again, setup.train_ids)
        setup.source.q, setup.source.root = q.to(setup.source.q.dtype), root.to(setup.source.root.dtype)
    decoder = load_run(args.run, "best").eval()
    objective = setup.objective
    faces = decoder.faces.numpy()
    rows = {k: np.zeros(len(RUN_OFFSETS)) for k in objective.terms}
    rng = np.random.default_rng(0)
    n = len(setup.train_ids)
    for i in range(n):
        n_views = setup.source.n_views(i)
        batch = setup.source.batch([i], [rng.choice(n_views, min(args.views, n_views), replace=False)], "cpu",
                                   torch.float32)  # fmt: skip
        with torch.no_grad():
            v = decoder(batch.quaternions, batch.root)
            normals = torch.as_tensor(vertex_normals(v[0].numpy(), faces), dtype=torch.float32)[None]
            for j, d in enumerate(RUN_OFFSETS):
                terms = objective(v + d * normals, batch)
                for k in objective.terms:
                    rows[k][j] += float(terms[k].mean()) * objective.weights[k] / n
    rows["weighted sum"] = sum(rows.values())
    out = {"subject": str(args.subject), "run": str(args.run), "frames": n, "views": args.views,
           "poses": "reregistered" if again.exists() else "registered", "offsets_mm": list(RUN_OFFSETS),
           "cpu": cpu_name(), "seconds": time.perf_counter() - t0, "terms": {}}  # fmt: skip
    zero = RUN_OFFSETS.index(0.0)
    print(f"{args.run}: the learned mesh at its {n} training frames' {out['poses']} poses, {args.views} views, "
          f"moved d mm along its normals (> 0: fatter); each weighted term minus its value at d = 0")
    print(f"{'term':13s}" + "".join(f"{d:>+10.2f}" for d in RUN_OFFSETS) + "   minimum at d")
    for name, values in rows.items():
        k = int(np.argmin(values))
        cells = "".join(f"{x - values[zero]:>+9.5f}" + ("*" if j == k else " ") for j, x in enumerate(values))
        best = parabola_minimum(RUN_OFFSETS, values)
        print(f"{name:13s}{cells}   {best:+.3f}")
        out["terms"][name] = {"values": values.tolist(), "argmin_mm": best}
    return emit_json(out, args.json)


if __name__ == "__main__":
    raise SystemExit(main())
