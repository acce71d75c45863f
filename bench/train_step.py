"""Benchmark one training step of the paper's configuration on a curated subject.

    python bench/train_step.py SUBJECT [--views 60] [--batch-size 8] [--stride 1] [--repeats 5]
                               [--allocator keep|glibc]

Times, per step (median of ``--repeats`` after one warm-up): loading the batch, decoding
(the decoder's forward), the objective (rendering + L_DM + L_P + L_L), the backward pass
and the Adam update; and one validation pass over the held-out frames' fixed views. Ends
with a JSON line. Not a test: the machine may be shared, so read medians with care.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from dhmlite.model.config import TrainConfig
from dhmlite.model.data import prepare
from dhmlite.model.train import evaluate, item_views


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("subject")
    ap.add_argument("--views", type=int, default=60)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--allocator", choices=("keep", "glibc"), default="keep",
                    help="keep: freed memory stays in the process, as `train` runs (dhmlite.memory)")
    args = ap.parse_args()
    if args.allocator == "keep":
        from dhmlite.memory import keep_freed_memory

        keep_freed_memory()
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = TrainConfig(views=args.views, batch_size=args.batch_size, stride=args.stride)
    setup = prepare(args.subject, cfg, quiet=True)
    dec, src, obj = setup.decoder, setup.source, setup.objective
    opt = torch.optim.Adam(dec.parameters(), lr=cfg.lr)
    times: dict[str, list[float]] = {k: [] for k in ("batch", "decode", "objective", "backward", "adam", "step")}
    rng = np.random.default_rng(0)
    cpu = []
    for r in range(args.repeats + 1):
        c0 = time.process_time()
        t0 = time.perf_counter()
        frames = rng.choice(src.n_frames, args.batch_size, replace=True)
        views = [item_views(0, 0, r, s, src.n_views(int(f)), cfg.views) for s, f in enumerate(frames)]
        batch = src.batch(frames, views, "cpu", torch.float32)
        t1 = time.perf_counter()
        verts = dec(batch.quaternions, batch.root)
        t2 = time.perf_counter()
        terms = obj(verts, batch)
        loss = sum(obj.weights[k] * terms[k] for k in obj.weights).mean()
        t3 = time.perf_counter()
        opt.zero_grad()
        loss.backward()
        t4 = time.perf_counter()
        opt.step()
        t5 = time.perf_counter()
        if r == 0:
            continue  # warm-up
        cpu.append(time.process_time() - c0)
        for k, a, b in (("batch", t0, t1), ("decode", t1, t2), ("objective", t2, t3), ("backward", t3, t4),
                        ("adam", t4, t5), ("step", t0, t5)):
            times[k].append(b - a)
    val_s = []
    if setup.val_source is not None:
        for _ in range(2):
            t0 = time.perf_counter()
            evaluate(dec, setup.val_source, setup.val_objective, batch_size=cfg.batch_size)
            val_s.append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    H, W = src.size
    print(f"train step: {args.batch_size} meshes x {args.views} views x {-(-H // args.stride)}x"
          f"{-(-W // args.stride)}, {dec.n_verts} vertices, torch threads {torch.get_num_threads()}, allocator {args.allocator}")
    print(f"{'part':<12}{'median s':>10}")
    for k, v in med.items():
        print(f"{k:<12}{v:>10.3f}")
    cpu_step = statistics.median(cpu)
    print(f"{'step CPU s':<12}{cpu_step:>10.3f}   (all threads; / {torch.get_num_threads()} = an idle-machine bound)")
    if val_s:
        print(f"{'validation':<12}{statistics.median(val_s):>10.3f}   ({setup.val_source.n_frames} frames x 4 views)")
    steps = 9 * cfg.epochs
    est = steps * med["step"] + cfg.epochs * (statistics.median(val_s) if val_s else 0)
    print(f"paper run estimate: {steps} steps + {cfg.epochs} validations = {est / 60:.1f} min")
    print(json.dumps({"bench": "train_step", "batch_size": args.batch_size, "views": args.views,
                      "image": [H // args.stride, W // args.stride], "verts": dec.n_verts,
                      "threads": torch.get_num_threads(), "median_s": med, "step_cpu_s": cpu_step,
                      "validation_s": statistics.median(val_s) if val_s else None,
                      "paper_run_estimate_min": est / 60}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
