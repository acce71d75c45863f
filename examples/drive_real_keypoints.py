"""Drive the hand with real captured keypoints and write an animation.

    python examples/drive_real_keypoints.py                     # random-weight decoder
    python examples/drive_real_keypoints.py --run RUN           # a trained run
    python examples/drive_real_keypoints.py --capture leap_wave_right21.npz --every 2

Reads a capture from ../shared/data/real/keypoints (Leap Motion sequences in Leap's
21-point order, Handy.js poses in WebXR's 25-joint order; mapped to DeepHandMesh's 21
keypoints by :mod:`dhmlite.io.realdata`), solves the pose of every frame and decodes it on
the fast path (FastDecoder.from_keypoints), then writes to OUT (default out/drive_real/):

- ``<capture>/frame_0000.ply ...``: the posed meshes (mm, the capture's frame);
- ``<capture>.gif``: the animation, shaded (Open3D raycast), the view fixed over the
  sequence, along the mean palm normal; ``<capture>_strip.png``: 8 frames;
- ``<capture>.json``: frames, decode time per frame, the largest joint flip between frames.

Without the real-data folder it says so and exits 0 (nothing to do).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def real_keypoints_dir() -> Path | None:
    folder = ROOT.parent / "shared" / "data" / "real" / "keypoints"
    return folder if folder.is_dir() else None


def load_decoder(run: str | None):
    from dhmlite.model.decoder import Decoder

    if run:
        from dhmlite.runtime.stream import load_model

        return load_model(run)
    try:
        from dhmlite.synth.template import build_template

        hand = build_template()
    except ImportError:
        from dhmlite.runtime.fast import stand_in_hand

        hand = stand_in_hand()
    # an untrained decoder: random weights whose correctives start near zero (< 0.1 mm)
    return Decoder(hand).eval()


def palm_normal_view(kp: np.ndarray) -> np.ndarray:
    """A viewing direction along the mean palm normal (wrist, index and pinky MCPs) of
    ``kp (T, 21, 3)``: ``(3,)`` unit vector; the camera faces the palm or the back."""
    from dhmlite.rig.hand import KEYPOINT_NAMES

    w, i, p = (KEYPOINT_NAMES.index(n) for n in ("b_r_wrist", "b_r_index1", "b_r_pinky1"))
    n = np.cross(kp[:, i] - kp[:, w], kp[:, p] - kp[:, w]).mean(0)
    return -n / np.linalg.norm(n)


def render_frames(verts: np.ndarray, faces: np.ndarray, direction, size: int = 240) -> list:
    """Shade each of ``verts (T, V, 3)`` with one view and one scale for the sequence."""
    from dhmlite.synth.pictures import look_rotation, shade

    centre = verts.reshape(-1, 3).mean(0)
    R = look_rotation(direction)
    extent = np.abs((verts.reshape(-1, 3) - centre) @ R)[:, :2].max() * 1.05
    return [shade(v, faces, direction, size=size, extent=extent, centre=centre) for v in verts]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default=None, help="run folder / checkpoint / hand_model (default: random weights)")
    ap.add_argument("--capture", default="leap_grab_right21.npz", help="file in ../shared/data/real/keypoints")
    ap.add_argument("--every", type=int, default=4, help="use every k-th frame")
    ap.add_argument("--max-frames", type=int, default=60)
    ap.add_argument("--out", default=str(ROOT / "out" / "drive_real"))
    ap.add_argument("--size", type=int, default=240, help="GIF frame size in pixels")
    ap.add_argument("--fps", type=float, default=0, help="GIF frame rate (default: the capture's)")
    args = ap.parse_args(argv)

    folder = real_keypoints_dir()
    if folder is None:
        print("real keypoints not found (../shared/data/real/keypoints); nothing to do")
        return 0
    from dhmlite.io.realdata import load_real_keypoints
    from dhmlite.runtime.fast import FastDecoder
    from dhmlite.runtime.stream import frame_error

    cap = load_real_keypoints(folder / args.capture)
    kp = cap.keypoints[:: args.every][: args.max_frames]
    names = None if cap.names is None else cap.names[:: args.every][: args.max_frames]
    ok = np.array([frame_error(k, np.ones(21, bool)) is None for k in kp])
    kp = kp[ok]
    names = None if names is None else names[ok]
    decoder = load_decoder(args.run)
    fast = FastDecoder.from_decoder(decoder)
    k = torch.as_tensor(kp, dtype=torch.float32)
    fast.from_keypoints(k[:2])  # warm-up
    out1 = torch.empty(1, fast.n_verts, 3)
    t0 = time.perf_counter()
    for i in range(len(k)):  # frame by frame, as a live loop would
        fast.from_keypoints(k[i : i + 1], out=out1)
    per_frame = (time.perf_counter() - t0) / len(k) * 1e3
    verts = fast.from_keypoints(k).numpy()
    pose = fast.solve(k)
    # largest joint rotation change between consecutive frames (degrees)
    q = pose.quaternions.double()
    dots = (q[1:] * q[:-1]).sum(-1).abs().clamp(max=1.0)
    flip = float(torch.rad2deg(2 * torch.arccos(dots)).max()) if len(q) > 1 else 0.0

    from dhmlite.io import save_mesh
    from dhmlite.io.atomic import atomic_path, write_json

    name = Path(args.capture).stem
    out = Path(args.out)
    faces = fast.faces.numpy()
    for i, v in enumerate(verts):
        save_mesh(out / name / f"frame_{i:04d}.ply", v, faces)
    imgs = render_frames(verts, faces, palm_normal_view(kp), args.size)

    import matplotlib

    matplotlib.use("Agg")
    from PIL import Image

    frames = [Image.fromarray((np.clip(im[..., :3], 0, 1) * 255).astype(np.uint8)) for im in imgs]
    if args.fps:
        fps = args.fps
    elif cap.timestamp_us is not None:
        fps = 1e6 / (np.median(np.diff(cap.timestamp_us)) * args.every)
    else:
        fps = 2.0
    with atomic_path(out / f"{name}.gif") as tmp:
        frames[0].save(tmp, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    import matplotlib.pyplot as plt

    pick = np.linspace(0, len(imgs) - 1, min(8, len(imgs))).round().astype(int)
    fig, axes = plt.subplots(1, len(pick), figsize=(1.6 * len(pick), 1.8))
    for ax, i in zip(np.atleast_1d(axes), pick, strict=True):
        ax.imshow(imgs[i])
        title = str(names[i]).encode("ascii", "ignore").decode().strip(" ,") if names is not None else ""
        ax.set_title(title or f"frame {i}", fontsize=7)
        ax.axis("off")
    fig.tight_layout()
    with atomic_path(out / f"{name}_strip.png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    summary = {"capture": args.capture, "source": cap.source, "frames": len(verts), "verts": fast.n_verts,
               "decode_ms_per_frame_batch1": round(per_frame, 3), "max_joint_change_deg": round(flip, 2),
               "model": args.run or "random weights", "gif": str(out / f"{name}.gif")}  # fmt: skip
    write_json(out / f"{name}.json", summary)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
