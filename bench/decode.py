"""Decode latency: 21 keypoints -> pose solve -> decoder -> vertices, on the fast path.

    python bench/decode.py                 # random-weight decoder on the studio template
    python bench/decode.py --run RUN       # a trained run
    python bench/decode.py --threads 1,2 --repeats 500

For each thread count it times, round-robin in one loop (so that load from other
processes falls on all of them alike, and no path finds its weights in cache because it
just ran), after a warm-up:

- ``gemv``: a bare float32 matrix-vector product with the pose MLP's last weight
  (256 x 3V: 256 x 37,536 for the studio's 12,512 vertices), ``torch.mv``; the floor
  that one batch-1 decode has to read;
- ``e2e b1``: keypoints (1, 21, 3) -> vertices (1, V, 3), FastDecoder.from_keypoints with a
  preallocated output; and its two halves, ``pose b1`` (the pose solver, eager; ``pose
  graph b1`` the traced graph that ``from_keypoints`` runs) and ``decode b1`` (quaternions ->
  vertices);
- ``torch b1``: the plain Decoder (quaternions -> vertices), for comparison;
- ``e2e fit b1``: the end-to-end path with the fitted pose solve (``pose_solve="fit"``,
  float32) beside the closed form's ``e2e b1``;
- ``onnx b1``: the exported decoder (the fast graph) in onnxruntime (quaternions ->
  vertices), and ``onnx e2e b1`` the keypoints -> vertices graph (pose solve included);
- the same at batch 64 (per frame), and the bf16, int8 and int8w variants (the pose MLP's
  last layer in bfloat16; int8 per output channel with uint8 activations, fbgemm; the
  same int8 weights with bfloat16 activations, ``torch._weight_int8pack_mm``) at both
  sizes.

Then, "hot": the gemv and each batch-1 end-to-end path alone, call after call, so its
weights stay in cache (an application that decodes every frame and does little else).

Prints a table (median and p99 in ms) and ends with one JSON line: ``batch1_ms_median``,
``batch1_ms_p99``, ``batch64_ms_per_frame``, ``gemv_ms``, ``threads``: the headline is
the fastest end-to-end configuration (thread count x precision) among the precisions that
move this model's vertices by less than 0.05 mm against float32 (``batch1_precision``,
``batch64_precision``; ``gemv_ms`` the fastest bare gemv of the run, ``gemv_threads``;
CPU times at one thread only count fully; ``batch1_hot_*`` and ``gemv_hot_ms`` the
same from the hot loops), with the float32
figures beside it (``batch1_fp32_ms_median``, ...), then the rest (``by_threads``,
errors).
Timings on a shared machine are noisy: compare ratios measured in the same run. On an
oversubscribed machine spinning OpenMP workers steal the main thread's core (a 2-thread
batch-1 decode measured 166 ms spinning against 7 ms passive at a load of 14 on 2 cores),
so the benchmark, like the ``dhmlite`` command, sets ``OMP_WAIT_POLICY=PASSIVE`` unless
the environment says otherwise (``OMP_WAIT_POLICY=ACTIVE python bench/decode.py`` for
torch's default).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

# as dhmlite.cli does: effective only before torch is first imported; the environment wins
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

MAX_ERR_MM = 0.05  # issue 9: reduced precision only where the vertices move less than this


def _template():
    try:
        from dhmlite.synth.template import build_template

        return build_template(), "studio"
    except ImportError:
        from dhmlite.runtime.fast import stand_in_hand

        return stand_in_hand(12553), "stand-in"


def _decoder(args):
    from dhmlite.model.decoder import Decoder

    if args.run:
        from dhmlite.runtime.stream import load_model

        return load_model(args.run), str(args.run)
    hand, name = _template()
    # random weights: init_scale 0.05 gives pose correctives of a few mm (the real case)
    return Decoder(hand, init_scale=0.05, seed=0).eval(), f"random weights on the {name} template"


def _keypoints(decoder, n: int, seed: int) -> torch.Tensor:
    from dhmlite.rig.hand import KEYPOINT_TO_JOINT
    from dhmlite.rig.kinematics import forward_kinematics, quaternion_to_matrix
    from dhmlite.runtime.fast import random_quaternions

    gen = torch.Generator().manual_seed(seed)
    q = random_quaternions(n, decoder.n_joints, 0.5, gen)
    root = decoder.bind[0, :3, 3] + torch.randn(n, 3, generator=gen) * 20
    G = forward_kinematics(quaternion_to_matrix(q), decoder.bind, decoder.parents, root)
    return G[:, list(KEYPOINT_TO_JOINT), :3, 3].float().contiguous()


def _time_round_robin(fns: dict, repeats: dict, warmup: int) -> dict:
    """Median and p99 (ms) of each callable, interleaved: wall time and the calling thread's
    CPU time (what a call costs when the machine does not preempt it; at one thread the
    whole cost, at more it leaves out the workers)."""
    times = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(warmup):
        for f in fns.values():
            f()
    n = max(repeats.values())
    for i in range(n):
        for k, f in fns.items():
            if i < repeats[k]:
                c0, t0 = time.thread_time(), time.perf_counter()
                f()
                times[k].append(time.perf_counter() - t0)
                cpu[k].append(time.thread_time() - c0)
    return {k: (float(np.median(v) * 1e3), float(np.percentile(v, 99) * 1e3), float(np.median(cpu[k]) * 1e3),
                float(np.percentile(cpu[k], 99) * 1e3)) for k, v in times.items()}  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default=None, help="a run folder / checkpoint / hand_model (default: random weights)")
    ap.add_argument("--threads", default="1,2", help="comma-separated torch thread counts")
    ap.add_argument("--repeats", type=int, default=400, help="timed calls at batch 1 (batch 64: a tenth)")
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--no-onnx", action="store_true", help="skip the onnxruntime timings")
    args = ap.parse_args(argv)

    from dhmlite.runtime.fast import (
        FastDecoder,
        int8_weight_kernel,
        precision_error,
        random_quaternions,
    )

    decoder, what = _decoder(args)
    V = decoder.n_verts
    fast = FastDecoder.from_decoder(decoder)
    fast16 = FastDecoder.from_decoder(decoder, "bf16")
    fast8 = FastDecoder.from_decoder(decoder, "int8")
    fast8w = FastDecoder.from_decoder(decoder, "int8w") if int8_weight_kernel() else None
    fastfit = FastDecoder.from_decoder(decoder, pose_solve="fit")  # the fitted solve, fp32
    W = decoder.pose_mlp[2].weight.detach().contiguous()  # (3V, 256)
    h = torch.relu(torch.randn(W.shape[1]))
    kp1, kp64 = _keypoints(decoder, 1, 1), _keypoints(decoder, 64, 2)
    q1, q64 = random_quaternions(1, generator=torch.Generator().manual_seed(3)), random_quaternions(64)
    out1, out64 = torch.empty(1, V, 3), torch.empty(64, V, 3)

    with torch.inference_mode():  # exactness of the fast path on these inputs
        ref = decoder(q64)
        fast_err = float((fast(q64) - ref).abs().max())
        pose = fast.solve(kp64)
        e2e_err = float((fast.from_keypoints(kp64) - decoder(pose.quaternions, pose.root)).abs().max())
    bf16 = precision_error(decoder, "bf16", n=64)
    int8 = precision_error(decoder, "int8", n=64)
    int8w = precision_error(decoder, "int8w", n=64) if fast8w is not None else None
    # the precisions whose vertices stay within the 0.05 mm of float32 on this model
    allowed = ["fp32"] + [p for p, e in (("bf16", bf16), ("int8", int8), ("int8w", int8w))
                          if e is not None and e["max_mm"] < MAX_ERR_MM]  # fmt: skip

    onnx_path = onnx_diff = onnx_kp_path = onnx_kp_diff = None
    if not args.no_onnx:
        try:
            import onnxruntime as ort

            from dhmlite.runtime.export import export_keypoints_onnx, export_onnx

            tmpdir = Path(tempfile.mkdtemp(prefix="dhm_bench_"))
            onnx_path = tmpdir / "decoder.onnx"
            onnx_diff = export_onnx(decoder, onnx_path)["max_diff_mm"]  # the fast graph
            kinfo = export_keypoints_onnx(decoder, tmpdir / "keypoints.onnx", kp1)
            onnx_kp_path = Path(kinfo["path"]) if kinfo["path"] else None
            onnx_kp_diff = kinfo.get("max_diff_mm")
        except ImportError:
            onnx_path = None

    by_threads = {}
    rows = []
    root1 = decoder.bind[0, :3, 3][None].numpy()
    root64 = decoder.bind[0, :3, 3].expand(64, 3).contiguous().numpy()
    for th in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(th)
        sess = None
        if onnx_path is not None:
            so = ort.SessionOptions()
            so.intra_op_num_threads = th
            so.inter_op_num_threads = 1
            # onnxruntime's workers spin between runs by default; in the interleaved loop they
            # took a core from torch's 2-thread calls (p99 of 25 to 48 ms at batch 1)
            so.add_session_config_entry("session.intra_op.allow_spinning", "0")
            sess = ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
            ksess = (ort.InferenceSession(str(onnx_kp_path), so, providers=["CPUExecutionProvider"])
                     if onnx_kp_path else None)  # fmt: skip
        r1, r64 = args.repeats, max(10, args.repeats // 10)
        b1 = {  # batch 1: one group, interleaved
            "gemv": lambda: torch.mv(W, h),
            "e2e b1": lambda: fast.from_keypoints(kp1, out=out1),
            "pose b1": lambda: fast.solve(kp1),
            "pose graph b1": lambda: fast.solve_graph(1)(kp1),
            "decode b1": lambda: fast(q1, out=out1),
            "decode bf16 b1": lambda: fast16(q1, out=out1),
            "e2e bf16 b1": lambda: fast16.from_keypoints(kp1, out=out1),
            "decode int8 b1": lambda: fast8(q1, out=out1),
            "e2e int8 b1": lambda: fast8.from_keypoints(kp1, out=out1),
            "torch b1": lambda: decoder(q1),
            "e2e fit b1": lambda: fastfit.from_keypoints(kp1, out=out1),
        }
        if fast8w is not None:
            b1["decode int8w b1"] = lambda: fast8w(q1, out=out1)
            b1["e2e int8w b1"] = lambda: fast8w.from_keypoints(kp1, out=out1)
        b64 = {
            "e2e b64": lambda: fast.from_keypoints(kp64, out=out64),
            "pose b64": lambda: fast.solve(kp64),
            "pose graph b64": lambda: fast.solve_graph(64)(kp64),
            "decode b64": lambda: fast(q64, out=out64),
            "decode bf16 b64": lambda: fast16(q64, out=out64),
            "e2e bf16 b64": lambda: fast16.from_keypoints(kp64, out=out64),
            "decode int8 b64": lambda: fast8(q64, out=out64),
            "e2e int8 b64": lambda: fast8.from_keypoints(kp64, out=out64),
            "torch b64": lambda: decoder(q64),
            "e2e fit b64": lambda: fastfit.from_keypoints(kp64, out=out64),
        }
        if fast8w is not None:
            b64["decode int8w b64"] = lambda: fast8w(q64, out=out64)
            b64["e2e int8w b64"] = lambda: fast8w.from_keypoints(kp64, out=out64)
        if sess is not None:
            b1["onnx b1"] = lambda s=sess: s.run(None, {"quaternions": q1.numpy(), "root": root1})
            b64["onnx b64"] = lambda s=sess: s.run(None, {"quaternions": q64.numpy(), "root": root64})
            if ksess is not None:
                b1["onnx e2e b1"] = lambda s=ksess: s.run(None, {"keypoints": kp1.numpy()})
        with torch.inference_mode():
            t = _time_round_robin(b1, {k: (min(r1, 100) if k == "torch b1" else r1) for k in b1}, args.warmup)
            t64 = _time_round_robin(b64, {k: (min(r64, 10) if k == "torch b64" else r64) for k in b64},
                                    max(2, args.warmup // 5))  # fmt: skip
            # hot: each batch-1 path alone, call after call (its weights stay in cache, as
            # in an application that decodes every frame and does little else between)
            hot = {"gemv hot": b1["gemv"], "e2e b1 hot": b1["e2e b1"]}
            hot.update({f"e2e {p} b1 hot": b1[f"e2e {p} b1"] for p in allowed if p != "fp32"})
            for k, f in hot.items():
                t.update(_time_round_robin({k: f}, {k: r1}, args.warmup))
        per = dict(t)
        per.update({k: tuple(x / 64 for x in v) for k, v in t64.items()})
        by_threads[th] = {k: {"median_ms": round(m, 4), "p99_ms": round(p, 4), "cpu_median_ms": round(cm, 4),
                              "cpu_p99_ms": round(cp, 4)} for k, (m, p, cm, cp) in per.items()}  # fmt: skip
        for k, v in per.items():
            rows.append((th, k, *v))

    print(f"decode latency: {what}; V={V}; pose MLP last layer {W.shape[1]} x {W.shape[0]}; "
          f"torch {torch.__version__}; {os.cpu_count()} CPUs")
    print(f"{'threads':>7}  {'what':<16} {'median ms':>10} {'p99 ms':>9} {'cpu med':>9} {'cpu p99':>9}"
          "   (b64 rows: per frame; cpu: the calling thread's CPU time)")  # fmt: skip
    for th, k, m, p, cm, cp in rows:
        print(f"{th:>7}  {k:<16} {m:>10.4f} {p:>9.4f} {cm:>9.4f} {cp:>9.4f}")
    # headline: the fastest configuration (threads x allowed precision), fp32 beside it
    def best(size):
        keys = [(th, p, f"e2e b{size}" if p == "fp32" else f"e2e {p} b{size}") for th in by_threads for p in allowed]
        return min(keys, key=lambda k: by_threads[k[0]][k[2]]["median_ms"])

    def best_hot():
        keys = [(th, p, "e2e b1 hot" if p == "fp32" else f"e2e {p} b1 hot") for th in by_threads for p in allowed]
        return min(keys, key=lambda k: by_threads[k[0]][k[2]]["median_ms"])

    th1, p1, k1 = best(1)
    thh, ph, kh = best_hot()
    th64, p64, k64 = best(64)
    head = th1
    b = by_threads[head]
    thg = min(by_threads, key=lambda th: by_threads[th]["gemv"]["median_ms"])  # the fastest gemv
    g = by_threads[thg]["gemv"]
    summary = {
        "batch1_ms_median": b[k1]["median_ms"],
        "batch1_ms_p99": b[k1]["p99_ms"],
        "batch64_ms_per_frame": by_threads[th64][k64]["median_ms"],
        "gemv_ms": g["median_ms"],
        "threads": head,
        "gemv_threads": thg,
        "batch1_precision": p1,
        "batch1_hot_ms_median": by_threads[thh][kh]["median_ms"],
        "batch1_hot_ms_p99": by_threads[thh][kh]["p99_ms"],
        "batch1_hot_precision": ph,
        "batch1_hot_threads": thh,
        "gemv_hot_ms": min(by_threads[th]["gemv hot"]["median_ms"] for th in by_threads),
        "batch64_precision": p64,
        "batch64_threads": th64,
        "batch1_over_gemv": round(b[k1]["median_ms"] / g["median_ms"], 3),
        "batch1_cpu_ms_median": b[k1]["cpu_median_ms"],
        "gemv_cpu_ms": g["cpu_median_ms"],
        "batch1_over_gemv_cpu": round(b[k1]["cpu_median_ms"] / g["cpu_median_ms"], 3),
        "batch64_cpu_ms_per_frame": by_threads[th64][k64]["cpu_median_ms"],
        "batch1_fp32_ms_median": b["e2e b1"]["median_ms"],
        "batch1_fp32_ms_p99": b["e2e b1"]["p99_ms"],
        "batch64_fp32_ms_per_frame": b["e2e b64"]["median_ms"],
        "fit_over_closed_batch1": {th: round(v["e2e fit b1"]["median_ms"] / v["e2e b1"]["median_ms"], 2)
                                   for th, v in by_threads.items()},
        "fit_over_closed_batch64": {th: round(v["e2e fit b64"]["median_ms"] / v["e2e b64"]["median_ms"], 2)
                                    for th, v in by_threads.items()},
        "decode_batch1_ms": b["decode b1"]["median_ms"],
        "pose_batch1_ms": b["pose b1"]["median_ms"],
        "pose_graph_batch1_ms": b["pose graph b1"]["median_ms"],
        "decode_batch64_ms_per_frame": b["decode b64"]["median_ms"],
        "pose_batch64_ms_per_frame": b["pose b64"]["median_ms"],
        "bf16_batch64_ms_per_frame": b["e2e bf16 b64"]["median_ms"],
        "bf16_max_err_mm": round(bf16["max_mm"], 5),
        "bf16_corrective_max_mm": round(bf16["corrective_max_mm"], 3),
        "int8_batch1_ms": b["e2e int8 b1"]["median_ms"],
        "int8_batch64_ms_per_frame": b["e2e int8 b64"]["median_ms"],
        "int8_max_err_mm": round(int8["max_mm"], 5),
        "int8_mean_err_mm": round(int8["mean_mm"], 5),
        "int8w_batch1_ms": b.get("e2e int8w b1", {}).get("median_ms"),
        "int8w_batch64_ms_per_frame": b.get("e2e int8w b64", {}).get("median_ms"),
        "int8w_max_err_mm": None if int8w is None else round(int8w["max_mm"], 5),
        "int8w_mean_err_mm": None if int8w is None else round(int8w["mean_mm"], 5),
        "precisions_within_0_05_mm": allowed,
        "torch_decoder_batch1_ms": b["torch b1"]["median_ms"],
        "onnx_batch1_ms": b.get("onnx b1", {}).get("median_ms"),
        "onnx_batch64_ms_per_frame": b.get("onnx b64", {}).get("median_ms"),
        "onnx_max_diff_mm": onnx_diff,
        "onnx_keypoints_batch1_ms": b.get("onnx e2e b1", {}).get("median_ms"),
        "onnx_keypoints_max_diff_mm": onnx_kp_diff,
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "fast_vs_torch_max_diff_mm": fast_err,
        "e2e_vs_solver_then_decoder_max_diff_mm": e2e_err,
        "verts": V,
        "model": what,
        "by_threads": by_threads,
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
