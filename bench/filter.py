"""Keypoint filters on the studio's full-rate sequences: how far the filtered keypoints are
from the truth, how much they jitter, and how far the true hand posed from them is from
the true hand at the true poses, per One Euro setting; the defaults are chosen on the
validation sequences and reported on the test sequences.

    python bench/filter.py STUDIO [--min-cutoff 0.1 0.25 0.5 1 2 4] [--beta 0 0.01 0.02 0.05 0.1]
                                  [--solves closed fit] [--vertex-stride 4] [--threads 1]

STUDIO: a folder written by ``dhmlite synth DIR [--quick]`` (with ``truth/sequences.npz``
and ``keypoints/sequences/``; for a studio written before them, ``dhmlite synth DIR
--sequences-only`` adds them). Each sequence is filtered on its own (a fresh filter), at
the frame rate of ``keypoints/sequences/index.json``.

Per setting and split, means over every frame of every sequence:

- ``kp_mm``: distance of the (filtered) keypoints from the true joints at the keypoints;
- ``jitter``: the keypoints' acceleration, ``|x[t+1] - 2 x[t] + x[t-1]|`` mm per frame
  squared (the truth's own is printed beside: the floor a filter can reach);
- ``mesh_<solve>_mm``: the keypoints solved to poses (``PoseSolver(method=solve)``, bone
  lengths the mean over the training frames' keypoints, as a run's), the true hand (the
  true rest mesh on the template with the true bone lengths, linear blend skinning) posed
  by them, against the same hand at the true poses: mean vertex distance (every
  ``--vertex-stride``-th vertex). The pose error in millimetres of skin, without what
  skinning cannot make.

The setting chosen is the one with the lowest ``mesh_closed_mm`` on the validation
sequences (the decode default's solve); the test sequences are scored with it, with the
fit's own choice and with dhmlite's defaults (``dhmlite.runtime.ONE_EURO_*``), never
chosen on them. The machine may be shared: timings are rough.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from machine import cpu_name  # bench/machine.py, beside this script

from dhmlite.io import load_hand_model, load_mesh, load_subject
from dhmlite.pose.solver import PoseSolver, mean_bone_lengths
from dhmlite.rig.hand import KEYPOINT_TO_JOINT
from dhmlite.rig.kinematics import pose_mesh
from dhmlite.runtime import ONE_EURO_BETA, ONE_EURO_MIN_CUTOFF
from dhmlite.runtime.filters import one_euro


def load_sequences(folder: Path) -> tuple[dict, float]:
    """``{split: [(name, noisy (T, 21, 3), true keypoints (T, 21, 3), R (T, 22, 3, 3), root (T, 3))]}``
    and the frame rate."""
    index_path = folder / "keypoints" / "sequences" / "index.json"
    if not index_path.exists():
        raise SystemExit(f"{folder}: no full-rate sequences; run `dhmlite synth {folder} --sequences-only` first")
    index = json.loads(index_path.read_text())
    z = np.load(folder / index["truth"])
    seq = z["sequence"].astype(str)
    out: dict = {}
    for name, entry in index["sequences"].items():
        sel = seq == name
        kp = np.load(folder / entry["keypoints"])
        truth = z["joints"][sel][:, list(KEYPOINT_TO_JOINT)]
        out.setdefault(entry["split"], []).append((name, kp, truth, z["rotations"][sel], z["root"][sel]))
    return out, float(index["fps"])


class Scorer:
    """The true hand (LBS of the true rest mesh on the template with the true bone
    lengths) and the solvers; :meth:`mesh_error` of solved poses against the true ones."""

    def __init__(self, folder: Path, vertex_stride: int):
        template = load_hand_model(folder / "hand_model")
        hand = template.with_bone_lengths(np.load(folder / "truth" / "bone_lengths.npy"))
        t = hand.tensors(dtype=torch.float64)
        rest, _ = load_mesh(folder / "truth" / "rest.ply")
        keep = slice(None, None, vertex_stride)
        self.t = {**t, "verts": t["verts"][keep], "weights": t["weights"][keep]}
        self.rest = torch.as_tensor(rest[keep], dtype=torch.float64)
        train = load_subject(folder).split("train")
        self.lengths = mean_bone_lengths(torch.as_tensor(np.stack([f.keypoints for f in train])), template,
                                         valid=np.stack([f.valid for f in train]))  # fmt: skip
        self.solvers = {m: PoseSolver(template, dtype=torch.float64, method=m) for m in ("closed", "fit")}
        self._true: dict = {}

    def true_verts(self, key, R, root) -> torch.Tensor:
        if key not in self._true:
            self._true[key] = pose_mesh(self.t, torch.as_tensor(R), torch.as_tensor(root), verts=self.rest)
        return self._true[key]

    def mesh_error(self, key, kp: np.ndarray, R, root, solve: str) -> float:
        pose = self.solvers[solve](torch.as_tensor(kp), self.lengths)
        got = pose_mesh(self.t, pose.rotations, pose.root, verts=self.rest)
        return float(torch.linalg.vector_norm(got - self.true_verts(key, R, root), dim=-1).mean())


def jitter(x: np.ndarray) -> np.ndarray:
    """``(T - 2,)`` mean over keypoints of ``|x[t+1] - 2 x[t] + x[t-1]|``, mm per frame^2."""
    return np.linalg.norm(x[2:] - 2 * x[1:-1] + x[:-2], axis=-1).mean(-1)


def score(seqs, scorer: Scorer, setting, fps: float, solves) -> dict:
    """Means over the frames of ``seqs`` for one setting (None: unfiltered)."""
    kp_err, jit, true_jit, frames = [], [], [], 0
    mesh = {s: [] for s in solves}
    for name, kp, truth, R, root in seqs:
        x = kp if setting is None else one_euro(kp, setting[0], setting[1], fps=fps)
        kp_err.append(np.linalg.norm(x - truth, axis=-1).mean(-1))
        jit.append(jitter(x))
        true_jit.append(jitter(truth))
        frames += len(kp)
        for s in solves:
            mesh[s].append(scorer.mesh_error(name, x, R, root, s) * len(kp))
    out = {"kp_mm": float(np.concatenate(kp_err).mean()), "jitter": float(np.concatenate(jit).mean()),
           "truth_jitter": float(np.concatenate(true_jit).mean()), "frames": frames}  # fmt: skip
    for s in solves:
        out[f"mesh_{s}_mm"] = float(sum(mesh[s]) / frames)
    return out


def _row(label: str, r: dict, solves) -> str:
    return (f"{label:>22s} {r['kp_mm']:8.3f} {r['jitter']:8.3f} "
            + " ".join(f"{r[f'mesh_{s}_mm']:10.3f}" for s in solves))  # fmt: skip


def _header(solves) -> str:
    return f"{'setting':>22s} {'kp mm':>8s} {'jitter':>8s} " + " ".join(f"{'mesh ' + s:>10s}" for s in solves)


def _label(setting) -> str:
    return "none" if setting is None else f"fc {setting[0]:g} Hz, beta {setting[1]:g}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("studio", type=Path)
    ap.add_argument("--min-cutoff", type=float, nargs="+", default=[0.1, 0.25, 0.5, 1.0, 2.0, 4.0])
    ap.add_argument("--beta", type=float, nargs="+", default=[0.0, 0.01, 0.02, 0.05, 0.1])
    ap.add_argument("--solves", nargs="+", choices=("closed", "fit"), default=["closed", "fit"])
    ap.add_argument("--vertex-stride", type=int, default=4, help="score every N-th vertex of the true hand")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    seqs, fps = load_sequences(args.studio)
    if "val" not in seqs or "test" not in seqs:
        raise SystemExit(f"{args.studio}: needs validation and test sequences (found {sorted(seqs)})")
    scorer = Scorer(args.studio, args.vertex_stride)
    grid = [(m, b) for m in args.min_cutoff for b in args.beta]
    solves = list(args.solves)

    print(f"{args.studio}: {fps:g} fps; val {len(seqs['val'])} sequences, test {len(seqs['test'])}; "
          f"{cpu_name()}, {torch.get_num_threads()} torch thread(s)")
    val = {None: score(seqs["val"], scorer, None, fps, solves)}
    for setting in grid:
        val[setting] = score(seqs["val"], scorer, setting, fps, solves)
    print(f"\nvalidation sequences ({val[None]['frames']} frames; the truth's own jitter "
          f"{val[None]['truth_jitter']:.3f} mm/frame^2)")
    print(_header(solves))
    for setting, r in val.items():
        print(_row(_label(setting), r, solves))
    chosen = {s: min(grid, key=lambda g, s=s: val[g][f"mesh_{s}_mm"]) for s in solves}
    by_kp = min(grid, key=lambda g: val[g]["kp_mm"])
    print("\nchosen on val: " + "; ".join(f"{s} solve: {_label(g)}" for s, g in chosen.items())
          + f"; by keypoint error: {_label(by_kp)}")

    defaults = (ONE_EURO_MIN_CUTOFF, ONE_EURO_BETA)
    if defaults not in val:
        val[defaults] = score(seqs["val"], scorer, defaults, fps, solves)
    print(_row(_label(defaults) + " *", val[defaults], solves) + "   (* dhmlite's defaults)")
    report = {None: score(seqs["test"], scorer, None, fps, solves)}
    for g in dict.fromkeys([*chosen.values(), defaults]):
        report[g] = score(seqs["test"], scorer, g, fps, solves)
    print(f"\ntest sequences ({report[None]['frames']} frames; the truth's own jitter "
          f"{report[None]['truth_jitter']:.3f} mm/frame^2), with the settings chosen on val and the defaults")
    print(_header(solves))
    for setting, r in report.items():
        print(_row(_label(setting) + (" *" if setting == defaults else ""), r, solves))

    frames = seqs["test"][0][1]
    t0 = time.perf_counter()
    for _ in range(5):
        one_euro(frames, 1.0, 0.01, fps=fps)
    us = 1e6 * (time.perf_counter() - t0) / (5 * len(frames))
    print(f"\nOne Euro filter: {us:.1f} us a frame (21 x 3, NumPy, one call per frame)")
    result = {"studio": str(args.studio), "fps": fps, "machine": cpu_name(), "threads": torch.get_num_threads(),
              "vertex_stride": args.vertex_stride,
              "val": [{"setting": None if g is None else list(g), **r} for g, r in val.items()],
              "chosen": {s: list(g) for s, g in chosen.items()}, "chosen_by_kp": list(by_kp),
              "defaults": list(defaults),
              "test": [{"setting": None if g is None else list(g), **r} for g, r in report.items()],
              "filter_us_per_frame": us, "seconds": time.perf_counter() - t_start}  # fmt: skip
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
