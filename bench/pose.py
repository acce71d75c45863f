"""Benchmark and accuracy report of the pose solver (21 keypoints -> 22 local rotations).

    python bench/pose.py [--studio DIR] [--real DIR] [--repeats 200] [--threads 1 2] [--skip-timing]
    python bench/pose.py --studio DIR --split val --fit-iterations 2 3 5   # choose the fit's steps

Timing: one frame and 1000 frames batched (float32, CPU), median of ``--repeats`` calls
per thread count, for the full ``Pose`` (rotations, quaternions, joints; the fused path)
and for the step-by-step reference it is tested against (SVD palm fit); the fitted solve
(``PoseSolver(method="fit")``, its default 3 steps) and the closed form beside it at one
frame and 64; wall time, and for one thread also the thread's CPU time (what a call
costs when the shared machine does not preempt it). On a busy machine two intra-op
threads oversubscribe the cores; prefer ``torch.set_num_threads(1)`` there.

Accuracy (if the folders exist):
- ``--studio DIR``: a folder written by ``dhmlite synth DIR [--quick]``; the template is
  DIR/hand_model, the truth DIR/truth/poses.npz. Noise-free keypoints are the true joints;
  noisy ones the studio's keypoints/*.pts. Bones normalised to the mean lengths of the
  keypoints; FK of the recovered rotations on ``template.with_bone_lengths(...)`` is
  compared with the true bones; flexion angles (``flexion_angles``, angle about z) of the
  15 digit joints with the true ones.
- ``--real DIR``: ../shared/data/real (Handy.js 55 poses, Leap sequences), posed on the
  studio template (or the synth module's template when no studio is given): finite
  orthonormal rotations, the largest rotation change of any joint between consecutive
  frames (Leap), bone-direction reproduction error vs the input bones.
- ``--studio DIR`` also: the true hand (``truth/rest.ply`` on the template with the true
  bone lengths, as :mod:`dhmlite.synth.gap` poses it) posed by the poses solved from the
  test frames' keypoints (bone lengths: the mean over the training frames' keypoints, as a
  run's), against the true meshes: mean vertex error, mm, closed form and fit, with all
  keypoints and with 3 of 21 dropped at random per frame (5 draws, seed 0; the same masks
  for every method), and the fit with the training frames' keypoints as its pose library
  (``PoseSolver(library=...)``: missing keypoints filled from the nearest training poses);
  each on the paper's skeleton (the template with the keypoints' mean bone lengths) and on
  the skeleton a default run poses (``fit_skeleton`` of the training keypoints).

The machine may be shared: figures are medians; the JSON line at the end has them all.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from dhmlite.pose.fit import FitSettings
from dhmlite.pose.solver import (
    DIGIT_JOINTS,
    PoseSolver,
    bone_direction_errors,
    flexion_angles,
    mean_bone_lengths,
)
from dhmlite.rig.hand import DIGITS, JOINT_NAMES, KEYPOINT_TO_JOINT, PARENTS, HandModel

DIGIT = [j for d in DIGIT_JOINTS for j in d]  # the 15 joints with a flexion
PALM_BONES = [JOINT_NAMES.index(n) - 1 for n in ("b_r_thumb0", "b_r_thumb1", "b_r_index1", "b_r_middle1",
                                                   "b_r_ring1", "b_r_pinky1")]  # fmt: skip
DIGIT_BONES = [j - 1 for j in range(1, 22) if j - 1 not in PALM_BONES]


def summary(x) -> dict:
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    return {"mean": float(x.mean()), "median": float(np.median(x)), "p95": float(np.percentile(x, 95)),
            "max": float(x.max())}  # fmt: skip


def geodesic_deg(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    q = torch.as_tensor(np.asarray(A.transpose(-1, -2) @ B))
    c = ((q.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    s = torch.linalg.vector_norm(q - q.transpose(-1, -2), dim=(-2, -1)) / (2 * np.sqrt(2))
    return torch.rad2deg(torch.atan2(s, c))


def template_hand(studio: Path | None) -> HandModel:
    if studio is not None and (studio / "hand_model").is_dir():
        from dhmlite.io import load_hand_model

        return load_hand_model(studio / "hand_model")
    from dhmlite.synth.skeleton import template_bind

    return HandModel(np.zeros((0, 3)), np.zeros((0, 3), int), JOINT_NAMES, PARENTS, template_bind(), np.zeros((0, 22)))


def studio_accuracy(folder: Path, bend_range=(20.0, 35.0)) -> dict:
    from dhmlite.io import load_hand_model, load_subject

    hand = load_hand_model(folder / "hand_model")
    truth = np.load(folder / "truth" / "poses.npz")
    ids = [str(i) for i in truth["ids"]]
    R_true = torch.as_tensor(truth["rotations"])
    J_true = torch.as_tensor(truth["joints"])
    subject = load_subject(folder)
    noisy = {f.id: f.keypoints for f in subject.frames}
    solver = PoseSolver(hand, dtype=torch.float64, bend_range=bend_range)
    out = {"frames": len(ids), "bend_range": list(bend_range)}
    for name, kp in (("noise-free", J_true[:, list(KEYPOINT_TO_JOINT)]),
                     ("noisy", torch.as_tensor(np.stack([noisy[i] for i in ids])))):  # fmt: skip
        L = mean_bone_lengths(kp, solver)
        pose = solver(kp, bone_lengths=L)
        bone = bone_direction_errors(pose, hand, J_true, L)  # vs the true bones
        flex = torch.rad2deg(flexion_angles(pose.rotations[:, DIGIT]) - flexion_angles(R_true[:, DIGIT])).abs()
        rot = geodesic_deg(pose.rotations, R_true)
        # the floor set by the keypoints themselves: their bones vs the true bones, and the
        # bend angle between consecutive bones of a digit vs the true bend
        inp = solver.joints_from_keypoints(kp)
        par = list(PARENTS[1:])
        a, b = inp[:, 1:] - inp[:, par], J_true[:, 1:] - J_true[:, par]
        floor_bone = torch.rad2deg(torch.atan2(torch.linalg.vector_norm(torch.cross(a, b, dim=-1), dim=-1), (a * b).sum(-1)))
        floor_bend = (_bends(inp) - _bends(J_true)).abs()
        out[name] = {
            "bone_dir_deg_all": summary(bone), "bone_dir_deg_digits": summary(bone[:, DIGIT_BONES]),
            "bone_dir_deg_palm": summary(bone[:, PALM_BONES]), "flexion_err_deg": summary(flex),
            "rotation_err_deg_digits": summary(rot[:, DIGIT]),
            "rotation_err_deg_per_digit": {d: float(rot[:, list(DIGITS[d][-4:-1])].mean()) for d in DIGITS},
            "flexion_err_deg_per_digit": {d: float(flex[:, 3 * k:3 * k + 3].mean()) for k, d in enumerate(DIGITS)},
            "wrist_rotation_err_deg": summary(rot[:, 0]),
            "input_bone_dir_deg_digits": summary(floor_bone[:, DIGIT_BONES]),
            "input_bend_err_deg": summary(floor_bend),
        }  # fmt: skip
    return out


def _bends(joints: torch.Tensor) -> torch.Tensor:
    """``(B, 15)`` degrees: angle between each digit joint's parent bone and its own bone."""
    j = torch.as_tensor(DIGIT_JOINTS).reshape(-1)
    par = torch.as_tensor(PARENTS)[j]
    u, v = joints[:, j] - joints[:, par], joints[:, j + 1] - joints[:, j]
    return torch.rad2deg(torch.atan2(torch.linalg.vector_norm(torch.cross(u, v, dim=-1), dim=-1), (u * v).sum(-1)))


def real_accuracy(real: Path, hand: HandModel) -> dict:
    from dhmlite.io.realdata import load_real_keypoints

    solver = PoseSolver(hand, dtype=torch.float64)
    out = {}
    for path in sorted((real / "keypoints").glob("*.npz")):
        data = load_real_keypoints(path)
        kp = torch.as_tensor(data.keypoints)
        L = mean_bone_lengths(kp, solver)
        pose = solver(kp, bone_lengths=L)
        R = pose.rotations
        eye = torch.eye(3, dtype=R.dtype)
        ortho = float((R.transpose(-1, -2) @ R - eye).abs().max())
        det = float((torch.linalg.det(R) - 1).abs().max())
        bone = bone_direction_errors(pose, hand, pose.joints, L)
        entry = {"frames": len(kp), "source": data.source, "finite": bool(torch.isfinite(R).all()),
                 "orthonormality_err": ortho, "det_err": det, "bone_dir_deg_digits": summary(bone[:, DIGIT_BONES]),
                 "bone_dir_deg_palm": summary(bone[:, PALM_BONES])}  # fmt: skip
        if data.timestamp_us is not None:  # a sequence: rotation change between consecutive frames
            step = geodesic_deg(R[:-1], R[1:])  # (T-1, 22)
            entry["max_step_deg"] = float(step.max())
            entry["p99_step_deg"] = float(np.percentile(step.numpy(), 99))
            entry["max_step_joint"] = JOINT_NAMES[int(step.max(0).values.argmax())]
        out[path.stem] = entry
    return out


def timing(hand: HandModel, repeats: int, threads: list[int]) -> dict:
    solver = PoseSolver(hand)
    rest = torch.as_tensor(hand.joint_positions[list(KEYPOINT_TO_JOINT)], dtype=torch.float32)
    gen = torch.Generator().manual_seed(0)
    out = {}
    for nt in threads:
        torch.set_num_threads(nt)
        for B in (1, 1000):
            kp = rest + torch.randn(B, 21, 3, generator=gen) * 3
            for what, fn in (("pose", lambda kp=kp: solver(kp)),
                             ("reference", lambda kp=kp: _reference(solver, kp))):  # fmt: skip
                _time_into(out, f"{what}_B{B}_threads{nt}", fn, repeats if B == 1 else max(20, repeats // 10), nt)
    return out


def _time_into(out: dict, key: str, fn, n: int, threads: int) -> None:
    """``out[key + "_ms"]``: median wall ms of ``n`` calls of ``fn`` after 10 untimed ones;
    at one thread also ``key + "_cpu_ms"``, this thread's CPU time (what the call costs
    when not preempted)."""
    for _ in range(10):
        fn()
    ts, cs = [], []
    for _ in range(n):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.thread_time() - c0)
    out[f"{key}_ms"] = statistics.median(ts) * 1e3
    if threads == 1:
        out[f"{key}_cpu_ms"] = statistics.median(cs) * 1e3


def fit_timing(hand: HandModel, repeats: int, threads: list[int]) -> dict:
    """Median wall (and 1-thread CPU) ms of the closed form and the fit at batch 1 and 64."""
    solvers = {"closed": PoseSolver(hand), "fit": PoseSolver(hand, method="fit")}
    rest = torch.as_tensor(hand.joint_positions[list(KEYPOINT_TO_JOINT)], dtype=torch.float32)
    L = torch.as_tensor(hand.bone_lengths(), dtype=torch.float32)
    gen = torch.Generator().manual_seed(0)
    out = {}
    for nt in threads:
        torch.set_num_threads(nt)
        for B in (1, 64):
            kp = rest + torch.randn(B, 21, 3, generator=gen) * 2
            for what, s in solvers.items():
                _time_into(out, f"{what}_B{B}_threads{nt}", lambda s=s, kp=kp: s(kp, L),
                           repeats if B == 1 else max(20, repeats // 4), nt)  # fmt: skip
    return out


def studio_vertex_error(folder: Path, drop: int = 3, seed: int = 0, draws: int = 5, split: str = "test",
                        fit: FitSettings | None = None) -> dict:  # fmt: skip
    """The true hand posed by the solved poses of the ``split`` frames (``"test"``, or
    ``"val"`` to choose settings) vs the true meshes (mean vertex error, mm): closed form,
    fit (settings ``fit``, default FitSettings()), and fit with the subject's training
    keypoints as its pose library; all keypoints, and ``drop`` of 21 dropped at random per
    frame in each of ``draws`` draws (seed ``seed``; the same masks for every method)."""
    from dhmlite.io import load_hand_model, load_mesh, load_subject
    from dhmlite.pose import fit_skeleton
    from dhmlite.rig.kinematics import pose_mesh
    from dhmlite.synth.gap import _posed

    hand = load_hand_model(folder / "hand_model")
    subject = load_subject(folder)
    train, test = subject.split("train"), subject.split(split)
    L = mean_bone_lengths(torch.as_tensor(np.stack([f.keypoints for f in train])), hand,
                          valid=np.stack([f.valid for f in train]))  # fmt: skip
    library = np.stack([f.keypoints for f in train if np.all(f.valid)])
    _, t, R_true, root_true, rest_true = _posed(folder, [f.id for f in test])
    truth = np.stack([load_mesh(f.truth)[0] for f in test])
    rest = torch.as_tensor(rest_true)
    kp = torch.as_tensor(np.stack([f.keypoints for f in test]))
    rng = np.random.default_rng(seed)
    masks = []
    for _ in range(draws):
        valid = np.ones((len(test), 21), bool)
        for b in range(len(test)):
            valid[b, rng.choice(21, drop, replace=False)] = False
        masks.append(torch.as_tensor(valid))

    def err(R, root):
        return float(np.linalg.norm(pose_mesh(t, R, root, verts=rest).numpy() - truth, axis=-1).mean())

    out = {"frames": len(test), "split": split, "dropped": drop, "draws": draws, "library_poses": len(library),
           "fit_iterations": (fit or FitSettings()).iterations,
           "true_poses": err(R_true, root_true)}  # fmt: skip
    # the skeleton a run poses (train's default skeleton = "fit": the template's joints fitted
    # to the training keypoints, dhmlite.pose.fit_skeleton), beside the paper's mean lengths
    fitted, _ = fit_skeleton(np.stack([f.keypoints for f in train]), hand, valid=np.stack([f.valid for f in train]))
    Lf = torch.as_tensor(fitted.bone_lengths(), dtype=torch.float64)
    rows = (("closed", "closed", None, hand, L), ("fit", "fit", None, hand, L),
            ("fit+library", "fit", library, hand, L), ("closed, fitted skeleton", "closed", None, fitted, Lf),
            ("fit, fitted skeleton", "fit", None, fitted, Lf),
            ("fit+library, fitted skeleton", "fit", library, fitted, Lf))  # fmt: skip
    for name, method, lib, h, bl in rows:
        s = PoseSolver(h, dtype=torch.float64, method=method, library=lib, fit=fit)
        full = s(kp, bl)
        dropped = [s(kp, bl, valid=v) for v in masks]
        out[name] = {"full": err(full.rotations, full.root),
                     "dropped": float(np.mean([err(p.rotations, p.root) for p in dropped]))}  # fmt: skip
    return out


def _reference(solver: PoseSolver, kp: torch.Tensor):
    """The step-by-step construction the fused solver is tested against (SVD palm fit)."""
    with torch.inference_mode():
        return solver._solve_reference(kp, None, False)


def print_timing(t: dict, title: str) -> None:
    """One row per ``<what>_b<frames>_threads<n>_ms`` key, with its ``_cpu_ms`` beside it."""
    print(title)
    print(f"{'what':10s} {'frames':>6s} {'threads':>7s} {'wall ms':>9s} {'cpu ms':>9s}")
    for k, v in t.items():
        if k.endswith("_cpu_ms"):
            continue
        what, b, th, _ = k.split("_")
        cpu = t.get(k.replace("_ms", "_cpu_ms"))
        print(f"{what:10s} {b[1:]:>6s} {th[7:]:>7s} {v:9.3f} {'' if cpu is None else f'{cpu:9.3f}'}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    root = Path(__file__).resolve().parents[1]
    ap.add_argument("--studio", type=Path, default=None, help="a `dhmlite synth` folder")
    ap.add_argument("--real", type=Path, default=root.parent / "shared" / "data" / "real")
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--skip-timing", action="store_true")
    ap.add_argument("--bend-range", type=float, nargs=2, default=(20.0, 35.0), help="degrees, PoseSolver's")
    ap.add_argument("--split", choices=("test", "val"), default="test",
                    help="the studio frames of the vertex-error table (val: for choosing settings)")
    ap.add_argument("--fit-iterations", type=int, nargs="+", default=None, metavar="N",
                    help="the fit's Levenberg-Marquardt steps; several: one table each (default: FitSettings')")
    args = ap.parse_args(argv)
    result = {}
    hand = template_hand(args.studio)
    if not args.skip_timing:
        result["timing"] = t = timing(hand, args.repeats, args.threads)
        print_timing(t, "timing (median ms, float32, CPU; shared machine)")
        print(f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
        result["fit_timing"] = t = fit_timing(hand, args.repeats, args.threads)
        print_timing(t, "\nclosed form vs fit (median ms, float32, CPU, bone lengths given)")
    if args.studio is not None:
        result["studio"] = s = studio_accuracy(args.studio, tuple(args.bend_range))
        print(f"\nstudio truth ({s['frames']} frames)           mean   median    p95     max  (degrees)")
        for name in ("noise-free", "noisy"):
            for key in ("bone_dir_deg_all", "bone_dir_deg_digits", "bone_dir_deg_palm", "flexion_err_deg",
                        "rotation_err_deg_digits", "wrist_rotation_err_deg", "input_bone_dir_deg_digits",
                        "input_bend_err_deg"):  # fmt: skip
                m = s[name][key]
                print(f"{name:10s} {key:24s} {m['mean']:7.3f} {m['median']:7.3f} {m['p95']:7.3f} {m['max']:7.3f}")
            print(f"{name:10s} rotation err per digit  " + "  ".join(
                f"{d} {v:.2f}" for d, v in s[name]["rotation_err_deg_per_digit"].items()))  # fmt: skip
    has_truth = args.studio is not None and (args.studio / "truth" / "rest.ply").exists()
    for n in (args.fit_iterations or [None]) if has_truth else ():
        v = studio_vertex_error(args.studio, split=args.split, fit=None if n is None else FitSettings(iterations=n))
        if args.fit_iterations:
            result.setdefault("vertex_error_by_iterations", {})[n] = v
        else:
            result["vertex_error"] = v
        print(f"\ntrue hand at the solved poses vs its true meshes ({v['frames']} {args.split} frames; "
              f"fit: {v['fit_iterations']} steps), mean mm")
        print(f"at the true poses: {v['true_poses']:.3f}")
        print(f"(3 dropped: the mean over {v['draws']} random draws; the library: "
              f"{v['library_poses']} training frames' keypoints)")
        print(f"{'method':30s} {'all 21':>8s} {'3 dropped':>10s} {'ratio':>6s}")
        for m in ("closed", "fit", "fit+library", "closed, fitted skeleton", "fit, fitted skeleton",
                  "fit+library, fitted skeleton"):  # fmt: skip
            print(f"{m:30s} {v[m]['full']:8.3f} {v[m]['dropped']:10.3f} {v[m]['dropped'] / v[m]['full']:6.3f}")
    if args.real is not None and (args.real / "keypoints").is_dir():
        result["real"] = r = real_accuracy(args.real, hand)
        print("\nreal keypoints                        frames  finite  ortho_err  bone_digits_mean  bone_palm_mean  max_step")
        for k, e in r.items():
            step = f"{e['max_step_deg']:.1f} ({e['max_step_joint']})" if "max_step_deg" in e else "-"
            print(f"{k:36s} {e['frames']:6d}  {e['finite']!s:6s}  {e['orthonormality_err']:.1e}  "
                  f"{e['bone_dir_deg_digits']['mean']:16.4f}  {e['bone_dir_deg_palm']['mean']:14.2f}  {step}")  # fmt: skip
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
