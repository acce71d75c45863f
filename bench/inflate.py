"""Where does each training term want the hand's surface? The true meshes of a studio's
selected training frames, at their true poses, moved along their vertex normals by ``d``
mm (``d > 0``: a fatter hand), scored by the terms `train` minimises against the
subject's own data (its view banks, its cleaned scans):

    python bench/inflate.py SUBJECT [--frames 8] [--views 20] [--stride 1] [--json FILE]

Rows: L_DM with the paper's silhouette-aware ``union`` mask (the wrist mask and the
default wrist cut applied, as `train` does), L_DM with the ``agree`` mask (both maps
foreground and within ``depth_agree_mm``; reported as the mean over its pixels), and the
scan term L_S (2,000 points a scan). A term whose minimum lies at ``d = 0`` is unbiased;
one whose minimum lies at ``d > 0`` rewards a fatter hand than the truth. Prints a table
(each term's value at each ``d``, its minimum marked) and a JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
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
    args = ap.parse_args(argv)

    from machine import cpu_name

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
    print(json.dumps(out))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
