"""Benchmark: forward + backward of L_DM (render + wrist mask + smooth-L1) and the wrist
mask's morphological opening (kornia vs two exact equivalents: separable max-pool and
boolean window doubling).

    python bench/losses.py [--subject DIR] [--batch 8] [--views 60] [--size 256] [--repeats 3]
                           [--allocator keep|glibc]

The meshes are the studio's true posed meshes (template topology, ~12.5k vertices; made
with `dhmlite synth DIR --quick` when DIR has none), the ground truth their raw scans'
Open3D depth (forearm included, so the wrist mask has work), the prediction the true
mesh moved by 1.5 mm of smooth noise. Prints a table of medians and a JSON line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch


def load_batch(subject: Path, batch: int, views: int, size: int):
    from dhmlite.io import load_mesh, load_subject
    from dhmlite.render import hand_cameras, raycast_depth

    if not (subject / "manifest.json").exists():
        subprocess.run([sys.executable, "-m", "dhmlite", "-q", "synth", str(subject), "--quick"], check=True)
    sub = load_subject(subject)
    frames = [f for f in sub.frames if f.truth is not None][:batch]
    verts, K, R, t, gt = [], [], [], [], []
    for i, fr in enumerate(frames):
        v, f = load_mesh(fr.truth)
        cams, _ = hand_cameras(fr.keypoints, views - 4, size, seed=i)
        sv, sf = load_mesh(fr.scan)
        gt.append(raycast_depth(sv, sf, cams))
        verts.append(v)
        K.append(cams.K), R.append(cams.R), t.append(cams.t)
    faces = torch.as_tensor(f)
    as_t = lambda x: torch.as_tensor(np.stack(x), dtype=torch.float32)  # noqa: E731
    return as_t(verts), faces, as_t(K), as_t(R), as_t(t), as_t(gt)


def smooth_noise(verts: torch.Tensor, mm: float, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(verts.shape[0], 1, 3, generator=g) * mm
    w = torch.sin(verts[..., :1] / 15.0) * torch.cos(verts[..., 1:2] / 11.0)
    return verts + d * w


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subject", type=Path, default=Path("/tmp/dhmlite_bench_studio"))
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--views", type=int, default=60)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--kornia-repeats", type=int, default=1, help="kornia's opening is slow")
    ap.add_argument("--allocator", choices=("keep", "glibc"), default="keep",
                    help="keep: freed memory stays in the process, as `train` runs (dhmlite.memory); "
                    "glibc: its default, large blocks mmapped and returned on every free")
    args = ap.parse_args()
    if args.allocator == "keep":
        from dhmlite.memory import keep_freed_memory

        keep_freed_memory()

    from dhmlite.model.losses import DepthLossSettings, binary_opening, depth_loss
    from dhmlite.render import DiffRenderSettings, render

    verts, faces, K, R, t, gt = load_batch(args.subject, args.batch, args.views, args.size)
    B, N = K.shape[:2]
    H = W = args.size
    pred0 = smooth_noise(verts, 1.5)
    rows = {k: [] for k in ("visibility", "depth", "antialias", "loss", "backward", "total")}
    for _ in range(args.repeats + 1):
        x = pred0.clone().requires_grad_(True)
        t0 = time.perf_counter()
        out = render(x, faces, K, R, t, H, W, DiffRenderSettings())
        t1 = time.perf_counter()
        loss = depth_loss(out.depth, gt, DepthLossSettings())
        t2 = time.perf_counter()
        loss.backward()
        t3 = time.perf_counter()
        for k in ("visibility", "depth", "antialias"):
            rows[k].append(out.timings[k])
        rows["loss"].append(t2 - t1)
        rows["backward"].append(t3 - t2)
        rows["total"].append(t3 - t0)
    med = {k: statistics.median(v[1:]) for k, v in rows.items()}  # the first run warms up
    # the machine's speed now: Embree alone on as many rays (hit and miss) as visibility cast
    import open3d as o3d

    from dhmlite.render.cameras import Cameras
    from dhmlite.render.raycast import camera_rays, make_scene

    cams0 = Cameras(K[0].double().numpy(), R[0].double().numpy(), t[0].double().numpy(), H, W)
    rays0 = o3d.core.Tensor.from_numpy(camera_rays(cams0))
    scene0 = make_scene(verts[0].numpy(), faces.numpy())
    scene0.cast_rays(rays0)
    t0 = time.perf_counter()
    scene0.cast_rays(rays0)
    embree_rate = N * H * W / (time.perf_counter() - t0)
    hit = float(out.mask.float().mean())

    # wrist mask opening: kornia vs separable max-pool vs boolean doubling, on B*N maps
    gm = gt.reshape(-1, H, W) > 0
    pm = out.mask.reshape(-1, H, W)
    m = gm & ~pm
    times = {"kornia": [], "maxpool": [], "doubling": []}
    results = {}
    for i in range(args.repeats):
        for eng in times:
            if eng == "kornia" and i >= args.kornia_repeats:
                continue
            t0 = time.perf_counter()
            results[eng] = binary_opening(m, 13, eng)
            times[eng].append(time.perf_counter() - t0)
    same = bool(torch.equal(results["kornia"], results["maxpool"])
                and torch.equal(results["kornia"], results["doubling"]))
    om = {k: statistics.median(v) for k, v in times.items()}

    print(f"L_DM forward+backward: {B} meshes x {N} views x {H}x{W}, {verts.shape[1]} vertices, "
          f"{torch.get_num_threads()} threads, allocator {args.allocator}, median of {args.repeats}")  # fmt: skip
    print(f"  pixels seen: {hit:.1%} of {B * N * H * W:,}; Embree alone now: {embree_rate / 1e6:.1f} Mrays/s "
          f"(all {B * N * H * W / 1e6:.1f}M pixels would take {B * N * H * W / embree_rate:.2f} s)")
    for k in ("visibility", "depth", "antialias", "loss", "backward", "total"):
        print(f"  {k:<11} {med[k]:7.3f} s")
    print(f"wrist-mask opening 13x13 on {len(m)} maps {H}x{W}:")
    for k, v in om.items():
        print(f"  {k:<11} {v:7.3f} s")
    print(f"  identical masks (all three): {same}; doubling is {om['kornia'] / om['doubling']:.1f}x "
          f"faster than kornia, {om['maxpool'] / om['doubling']:.1f}x than max-pool")
    print(json.dumps({"bench": "losses", "allocator": args.allocator, "batch": B, "views": N, "size": H, "verts": int(verts.shape[1]),
                      **{f"{k}_s": round(v, 4) for k, v in med.items()},
                      **{f"opening_{k}_s": round(v, 4) for k, v in om.items()},
                      "opening_identical": same, "embree_mrays_per_s": round(embree_rate / 1e6, 2)}))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
