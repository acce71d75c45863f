"""The viewer's live path: frames per second of ``dhmlite view RUN --keypoints -``'s loop
(:func:`dhmlite.view.scene.feed_lines`): parse a JSON line, check it, decode it
(FastDecoder, batch 1) and send the mesh and skeleton to the page (viser), frame after
frame, as fast as it goes.

    python bench/view.py /tmp/k            # a studio subject folder (template by skinning alone)
    python bench/view.py RUN --frames 600 --threads 2

Rows: ``decode only`` (the stream's ``decode_line``, no viewer), ``decode + send, no
page`` (viser serialises and queues the messages for no client) and ``decode + send,
page open`` (a headless Chromium connected, rendering; skipped without one). The
keypoint lines are the real captures of ../shared/data/real/keypoints where present,
else the subject's keypoints. Prints a table and one JSON line; the CPU model is in it.
Timings on a shared machine are noisy: compare rows of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the dhmlite command sets it


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def lines_for(fast, path: Path, n: int) -> list[str]:
    import numpy as np

    from dhmlite.io.realdata import load_real_keypoints, real_data_dir
    from dhmlite.runtime.stream import read_frames

    real = real_data_dir(Path(__file__).resolve().parents[1])
    files = sorted((real / "keypoints").glob("*.npz")) if real else []
    kp = np.concatenate([load_real_keypoints(f).keypoints for f in files]) if files else None
    if kp is None:
        kp = read_frames(path / "keypoints")[0]
    kp = np.resize(kp, (n, 21, 3))
    return [json.dumps({"keypoints": k.tolist(), "units": "mm"}) for k in kp]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("path", help="run folder, or hand_model/subject folder")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args()

    import torch

    from dhmlite.runtime.fast import FastDecoder
    from dhmlite.runtime.stream import StreamDecoder, load_model
    from dhmlite.view import browser
    from dhmlite.view.scene import HandScene, feed_lines

    if args.threads:
        torch.set_num_threads(args.threads)
    fast = FastDecoder.from_decoder(load_model(args.path))
    lines = lines_for(fast, Path(args.path), args.frames)
    rows = {}

    stream = StreamDecoder(fast, "jsonl")
    for line in lines[:20]:
        stream.decode_line(line, 0)  # warm-up: traced solve graph, workspaces
    t0 = time.perf_counter()
    bad = sum(stream.decode_line(line, i)[1] is not None for i, line in enumerate(lines))
    rows["decode only"] = (len(lines) - bad, time.perf_counter() - t0)

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    scene = HandScene(fast, port=port)
    try:
        feed_lines(StreamDecoder(fast, "jsonl"), scene, lines[:20])
        t0 = time.perf_counter()
        shown = feed_lines(StreamDecoder(fast, "jsonl"), scene, lines)
        rows["decode + send, no page"] = (shown, time.perf_counter() - t0)
        if browser.find_chromium():
            with browser.HeadlessBrowser(f"http://127.0.0.1:{scene.server.get_port()}/", (800, 600)):
                client = browser.wait_for_client(scene.server)
                scene.aim(client)
                time.sleep(3.0)  # the page loads the scene
                t0 = time.perf_counter()
                shown = feed_lines(StreamDecoder(fast, "jsonl"), scene, lines)
                rows["decode + send, page open"] = (shown, time.perf_counter() - t0)
    finally:
        scene.stop()

    cpu = cpu_model()
    print(f"\n{fast.n_verts} vertices, {len(lines)} frames, torch threads {torch.get_num_threads()}, "
          f"{os.cpu_count()} CPUs: {cpu}", file=sys.stderr)
    print(f"{'path':28s} {'frames':>7s} {'ms/frame':>9s} {'frames/s':>9s}", file=sys.stderr)
    out = {"verts": fast.n_verts, "cpu": cpu, "cpus": os.cpu_count(), "threads": torch.get_num_threads()}
    for name, (n, dt) in rows.items():
        print(f"{name:28s} {n:7d} {1e3 * dt / max(n, 1):9.2f} {n / dt:9.1f}", file=sys.stderr)
        out[name.replace(" ", "_").replace(",", "").replace("+", "and")] = round(n / dt, 1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
