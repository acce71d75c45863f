"""Benchmark: ground-truth depth (`raycast_depth`) against Open3D's own raycast rate on the
same rays, and the cost of one `curate render` frame.

    python bench/render.py [--subject DIR] [--views 60] [--size 256] [--repeats 5]

`raycast_depth` builds the scene, the rays of every pixel of every view (NumPy) and the
depth maps; "open3d" times `RaycastingScene.cast_rays` alone on the same, prebuilt rays.
The two are interleaved, repeat by repeat, so that a shared machine's load hits both
alike. Prints a table of medians and a JSON line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subject", type=Path, default=Path("/tmp/dhmlite_bench_studio"),
                    help="a subject folder (made with `dhmlite synth DIR --quick` if missing)")  # fmt: skip
    ap.add_argument("--views", type=int, default=60)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    import open3d as o3d

    from dhmlite.io import load_mesh, load_subject
    from dhmlite.render import camera_rays, hand_cameras, raycast_depth
    from dhmlite.render.raycast import make_scene
    from dhmlite.render.subject import RenderSettings, render_views
    from dhmlite.render.viewbank import save_views

    if not (args.subject / "manifest.json").exists():
        import subprocess

        subprocess.run([sys.executable, "-m", "dhmlite", "-q", "synth", str(args.subject), "--quick"], check=True)
    sub = load_subject(args.subject)
    frame = sub.frames[0]
    verts, faces = load_mesh(frame.scan)
    cams, _ = hand_cameras(frame.keypoints, args.views, args.size, seed=0)
    n_rays = len(cams) * args.size * args.size
    scene = make_scene(verts, faces)
    rays = o3d.core.Tensor.from_numpy(camera_rays(cams))
    scene.cast_rays(rays)  # build the BVH once
    ours, theirs, frame_s = [], [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        depth = raycast_depth(verts, faces, cams)
        ours.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        scene.cast_rays(rays)
        theirs.append(time.perf_counter() - t0)
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(max(1, args.repeats // 2)):
            t0 = time.perf_counter()
            v, f = load_mesh(frame.scan)
            bank = render_views(v, f, frame.keypoints, frame.id, RenderSettings(args.views, args.size))
            save_views(Path(tmp) / "f.npz", bank)
            frame_s.append(time.perf_counter() - t0)
            size_mb = (Path(tmp) / "f.npz").stat().st_size / 1e6
    a, b, c = statistics.median(ours), statistics.median(theirs), statistics.median(frame_s)
    ratio = b / a
    print(f"raycast: {len(cams)} views x {args.size}x{args.size} = {n_rays:,} rays, scan of {len(verts):,} "
          f"vertices / {len(faces):,} faces, {float((depth > 0).mean()):.1%} hit; median of {args.repeats}, "
          "shared machine")  # fmt: skip
    print(f"  {'':<28}{'seconds':>9}{'Mrays/s':>10}")
    print(f"  {'raycast_depth (all of it)':<28}{a:9.3f}{n_rays / a / 1e6:10.2f}")
    print(f"  {'open3d cast_rays alone':<28}{b:9.3f}{n_rays / b / 1e6:10.2f}")
    print(f"  ratio: {ratio:.0%} of Open3D's own rate (target >= 70%)")
    print(f"  one curate-render frame (load scan, render, save {size_mb:.1f} MB): {c:.3f} s")
    print(json.dumps({"bench": "render", "views": len(cams), "size": args.size, "rays": n_rays,
                      "raycast_depth_s": round(a, 4), "open3d_cast_s": round(b, 4),
                      "ratio_of_open3d_rate": round(ratio, 3), "frame_s": round(c, 3),
                      "frame_mb": round(size_mb, 2)}))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
