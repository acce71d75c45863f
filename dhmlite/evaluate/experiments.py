"""The paper's comparisons as one command (``dhmlite experiments SUBJECT``).

Each *arm* is a training configuration (a set of :class:`~dhmlite.model.config.TrainConfig`
overrides on a base: ``train``'s default configuration, or ``train --quick``'s with ``quick``),
trained into ``EXP/arms/<key>/`` and scored by :func:`dhmlite.evaluate.protocol.evaluate_run`
(all test frames, the 4 fixed views, the paper's L_DM whatever the arm trained with, and
the vertex error where there is truth) into ``EXP/arms/<key>/eval/metrics.json``:

==== =====================================================================================
a    ours: the selected poses, silhouette-aware (union) depth loss with the wrist mask
b    LBS only: the template posed by skinning alone (no training; (a)'s baseline numbers)
c    ours with DeepHandMesh's intersection-only depth mask
d    all training frames (the "DeepHandMesh on all poses" analogue); ``repeats = 1`` and
     as many epochs as give (a)'s number of items seen times ``d_budget`` (a CPU cannot
     afford 25 epochs of 1,070 poses x 3); without pose refinement even where the base
     has it. Adam's first step on a correction that has had no gradient is about 3x its
     learning rate, and momentum carries it some 10x further after its frame has left
     the batch. A frame seen once per epoch gets no later gradient to pull it back. On the
     studio, ``--config refined``'s (d) diverged: its training L_DM went from 17 to 50
     within the first epoch, with root corrections of 14.6 mm on average (29 mm at most;
     (a): 1.4 mm) and joint turns of 9.8 degrees
e1.. ``draws`` random draws of as many poses as (a) selects (``frames = "random"``,
     ``seed`` = 1, 2, ...: the draw and the initialisation change together)
f_*  views per pose x learning rate: (6, 20, 60) x (1e-4, 3e-4, 1e-3) on the full
     configuration, (v / 3, v, 2 v) x (lr / 10, lr) around ``quick``'s; the arm equal to (a) is (a)
==== =====================================================================================

Results go to ``EXP/experiments.json`` and ``EXP/experiments.md`` with the paper's
real-data figures beside (DeepHandMesh-Lite: 17.856; DeepHandMesh: 21.381 with the same
joint poses, 20.468 with its own encoder). Restartable: an arm whose ``metrics.json``
exists is skipped; an arm interrupted in training resumes from its last checkpoint.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from dhmlite.errors import InputError
from dhmlite.evaluate.protocol import EvalSettings, evaluate_run
from dhmlite.io import load_subject
from dhmlite.io.atomic import atomic_open, write_json
from dhmlite.model.config import TrainConfig, load_config, preset
from dhmlite.model.data import training_frame_ids
from dhmlite.model.train import train
from dhmlite.render.cameras import Framing
from dhmlite.render.subject import RenderSettings, render_subject
from dhmlite.render.viewbank import load_views

log = logging.getLogger(__name__)

#: The paper's real-data test depth losses (Table / section 5 of DeepHandMesh-Lite).
PAPER = {
    "ours": 17.856,
    "deephandmesh_same_joint_poses": 21.381,
    "deephandmesh_own_encoder": 20.468,
}

#: The targets of issue 8 on the studio subject in the full configuration.
TARGETS = {
    "a_beats_b_pct": 40.0,  # (a) at least 40% below (b), depth loss and vertex error
    "a_within_d_pct": 15.0,  # (a) within 15% of (d)
}


@dataclass(frozen=True)
class Arm:
    """One training configuration of the comparison.

    Attributes:
        key: folder name and table label (``"a"``, ``"e2"``, ``"f_v20_lr0.0001"``).
        group: ``"a"`` .. ``"f"``.
        label: what it is, for the table.
        overrides: TrainConfig fields changed from the base configuration.
        train: False for (b), which needs no training.
        same_as: the key of the arm whose results it shares (a sweep point equal to (a)).
    """

    key: str
    group: str
    label: str
    overrides: dict = field(default_factory=dict)
    train: bool = True
    same_as: str | None = None


@dataclass(frozen=True)
class ExperimentSettings:
    """How :func:`run_experiments` runs the comparison.

    Attributes:
        quick: base on ``train --quick``'s settings and sweep a smaller grid.
        arms: keys (or groups, e.g. ``"e"``, ``"f"``) to run; None: all. (a) is always run
            when another arm needs it for comparison.
        draws: random draws of (e).
        d_budget: items seen by (d), as a multiple of (a)'s.
        overrides: TrainConfig fields changed in every arm (after the base, before the arm's own).
        eval_stride: pixel stride of the evaluation.
        figures: draw the evaluation figures of every arm (else of (a) only).
    """

    quick: bool = False
    arms: tuple | None = None
    draws: int = 3
    d_budget: float = 1.0
    overrides: dict = field(default_factory=dict)
    eval_stride: int = 1
    figures: bool = False

    def __post_init__(self):
        if not isinstance(self.draws, int) or self.draws < 1:
            raise InputError(f"expected an integer >= 1, got {self.draws!r}", "draws")
        if not self.d_budget > 0:
            raise InputError(f"expected a number > 0, got {self.d_budget!r}", "d_budget")


def base_config(settings: ExperimentSettings):
    """The configuration every arm starts from (paper or quick, with ``settings.overrides``)."""
    base = load_config(preset("quick")) if settings.quick else TrainConfig()
    return base.replace(**settings.overrides) if settings.overrides else base


def plan_arms(subject: str | os.PathLike, settings: ExperimentSettings = ExperimentSettings()) -> list[Arm]:
    """The arms to run on ``subject`` (see the module docstring), in table order."""
    base = base_config(settings)
    subj = load_subject(subject)
    n_sel = len(training_frame_ids(subj, base))
    n_all = len(subj.split("train"))
    items_a = base.epochs * n_sel * base.repeats
    d_epochs = max(1, math.ceil(settings.d_budget * items_a / max(n_all, 1)))
    d_over = {"frames": "all", "repeats": 1, "epochs": d_epochs}
    d_note = ""
    if base.refine_pose != "none":  # see the module docstring
        d_over.update(refine_pose="none", refine_warmup=0)
        d_note = f"; no pose refinement: each frame is seen only {d_epochs} times"
    arms = [
        Arm("a", "a", f"ours: {n_sel} selected poses, union depth mask + wrist mask"),
        Arm("b", "b", "LBS only (template posed by skinning, no correctives, no training)", train=False),
        Arm("c", "c", "ours with DeepHandMesh's intersection-only depth mask", {"depth_mask": "intersection"}),
        Arm("d", "d", f"all {n_all} training frames ({d_epochs} epochs x 1 repeat: "
                      f"{d_epochs * n_all} items vs (a)'s {items_a}{d_note})", d_over),
    ]  # fmt: skip
    for k in range(1, settings.draws + 1):
        arms.append(Arm(f"e{k}", "e", f"{n_sel} random poses, draw {k} (seed {base.seed + k})",
                        {"frames": "random", "n_random": n_sel, "seed": base.seed + k}))
    views = (max(1, base.views // 3), base.views, 2 * base.views) if settings.quick else (6, 20, 60)
    lrs = (base.lr / 10, base.lr) if settings.quick else (1e-4, 3e-4, 1e-3)
    for v in views:
        for lr in lrs:
            same = "a" if (v == base.views and math.isclose(lr, base.lr)) else None
            arms.append(Arm(f"f_v{v}_lr{lr:g}", "f", f"{v} views per pose, lr {lr:g}", {"views": v, "lr": lr},
                            same_as=same))
    if settings.arms:
        want = set(settings.arms)
        known = {a.key for a in arms} | {a.group for a in arms}
        bad = sorted(want - known)
        if bad:
            raise InputError(f"unknown arm(s) {bad} (known: {', '.join(a.key for a in arms)})", "arms")
        arms = [a for a in arms if a.key in want or a.group in want or a.key == "a"]
    return arms


def _finished(folder: Path, epochs: int) -> bool:
    try:
        meta = json.loads((folder / "run.json").read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        return False
    return int(meta.get("progress", {}).get("epoch", 0)) >= epochs and (folder / "checkpoints" / "best.pt").exists()


def run_arm(subject: Path, arm: Arm, folder: Path, base, settings: ExperimentSettings,
            quiet: bool = False) -> dict:
    """Train (or resume) and evaluate one arm; returns its ``metrics.json`` dict.
    Skips what is done: a finished evaluation is read back, a finished training is not redone."""
    metrics_path = folder / "eval" / "metrics.json"
    if metrics_path.exists():
        return json.loads(metrics_path.read_text(encoding="utf-8"))
    config = base.replace(**arm.overrides)
    if not _finished(folder, config.epochs):
        resume = (folder / "checkpoints" / "last.pt").exists() and (folder / "run.json").exists()
        train(subject, config, folder, resume=resume, overwrite=not resume, quiet=quiet)
    ev = evaluate_run(folder, subject, folder / "eval",
                      EvalSettings(stride=settings.eval_stride, figures=settings.figures or arm.key == "a",
                                   timing_frames=16), quiet=quiet)  # fmt: skip
    return ev.metrics


def _row(arm: Arm, m: dict, lbs: bool = False, coverage: dict | None = None) -> dict:
    p = "baseline_lbs_" if lbs else "test_"
    row = {"arm": arm.key, "group": arm.group, "label": arm.label, "overrides": arm.overrides,
           "depth_loss": m[f"{p}depth_loss"] if not lbs else m["baseline_lbs_depth_loss"],
           "vertex_error_mm_mean": m[f"{p}vertex_error_mm_mean"],
           "vertex_error_mm_max": m[f"{p}vertex_error_mm_max"],
           "n_test_frames": m["n_test_frames"]}  # fmt: skip
    per_frame = m.get(f"{p}vertex_error_true_pose_mm_per_frame")
    row["true_pose_vertex_mm"] = m.get(f"{p}vertex_error_true_pose_mm_mean")
    row["true_pose_surface_mm"] = m.get(f"{p}surface_distance_true_pose_mm_mean")
    if coverage is not None and per_frame:
        own = coverage["arms"].get(arm.same_as or arm.key)
        row["true_pose_vertex_far_library_mm"] = float(np.mean([per_frame[i] for i in coverage["far_library"]]))
        if own is not None:
            row["true_pose_vertex_far_own_mm"] = float(np.mean([per_frame[i] for i in own["far"]]))
            lbs = m.get("baseline_lbs_vertex_error_true_pose_mm_per_frame")
            if lbs:  # how hard those frames are in themselves: the LBS baseline's error on them
                row["lbs_true_pose_vertex_far_own_mm"] = float(np.mean([lbs[i] for i in own["far"]]))
            row["pose_distance_to_training_mm_mean"] = own["nearest_mean"]
            row["pose_distance_to_training_mm_max"] = own["nearest_max"]
    return row


#: Row fields of the selection comparison: each is averaged over (e)'s draws, with its spread.
SELECTION_FIELDS = ("true_pose_vertex_mm", "true_pose_surface_mm", "true_pose_vertex_far_library_mm",
                    "true_pose_vertex_far_own_mm", "lbs_true_pose_vertex_far_own_mm",
                    "pose_distance_to_training_mm_mean", "pose_distance_to_training_mm_max")


def pose_coverage(subject: Path, arms: list[Arm], base, fraction: float = 0.1) -> dict | None:
    """How far the test poses are from each arm's training poses, and which test frames
    are the farthest: the studio's true poses (``truth/poses.npz``), the lever-weighted
    geodesic pose distance of ``curate select`` (mm).

    Returns ``{"far_library": ids, "arms": {key: {"far": ids, "nearest_mean", "nearest_max"}}}``,
    where ``far_library`` is the ``fraction`` of test frames farthest from every pose of the
    training library (the same frames for every arm) and an arm's ``far`` those farthest from
    its own training poses; None without true poses.
    """
    from dhmlite.curate.select import lever_weights, pose_distance
    from dhmlite.curate.selection import library_poses

    subj = load_subject(subject)
    try:
        test_ids, q_test = library_poses(subj, "truth", "test")
        lib_ids, q_lib = library_poses(subj, "truth", "train")
    except InputError:
        return None
    D = pose_distance(q_test, q_lib, lever_weights(subj.hand.bone_lengths()), single=True)  # (T, L)
    n_far = max(1, round(fraction * len(test_ids)))
    column = {i: k for k, i in enumerate(lib_ids)}

    def farthest(d):
        return [test_ids[k] for k in np.argsort(-d, kind="stable")[:n_far]]

    out = {"fraction": fraction, "n_far": n_far, "far_library": farthest(D.min(1)), "arms": {}}
    for arm in arms:
        if arm.train and arm.same_as is None:
            cols = [column[i] for i in training_frame_ids(subj, base.replace(**arm.overrides)) if i in column]
            d = D[:, cols].min(1)
            out["arms"][arm.key] = {"far": farthest(d), "nearest_mean": float(d.mean()), "nearest_max": float(d.max())}
    return out


def _pct(x, ref):
    if x is None or ref is None or ref == 0:
        return None
    return 100.0 * (x - ref) / ref


def summarise(rows: list[dict]) -> tuple[list[dict], list[str], dict]:
    """Add ``vs (a)`` percentages; aggregate (e) and check the targets.

    Returns ``(rows, target lines, target dict)``."""
    by = {r["arm"]: r for r in rows}
    a = by.get("a")
    for r in rows:
        r["depth_vs_a_pct"] = _pct(r["depth_loss"], a and a["depth_loss"])
        r["vertex_vs_a_pct"] = _pct(r["vertex_error_mm_mean"], a and a["vertex_error_mm_mean"])
    e = [r for r in rows if r["group"] == "e"]
    if e:
        d = np.array([r["depth_loss"] for r in e])
        v = [r["vertex_error_mm_mean"] for r in e]
        v = None if any(x is None for x in v) else np.array(v)
        agg = {"arm": "e", "group": "e", "label": f"random poses: mean +- std of {len(e)} draws",
               "overrides": {}, "depth_loss": float(d.mean()), "depth_loss_std": float(d.std(ddof=1)) if len(d) > 1 else 0.0,
               "vertex_error_mm_mean": None if v is None else float(v.mean()),
               "vertex_error_mm_mean_std": None if v is None or len(v) < 2 else float(v.std(ddof=1)),
               "vertex_error_mm_max": max((r["vertex_error_mm_max"] or 0) for r in e) if v is not None else None,
               "n_test_frames": e[0]["n_test_frames"]}  # fmt: skip
        for key in SELECTION_FIELDS:
            x = [r.get(key) for r in e]
            if all(v is not None for v in x):
                agg[key] = float(np.mean(x))
                agg[f"{key}_std"] = float(np.std(x, ddof=1)) if len(x) > 1 else 0.0
        agg["depth_vs_a_pct"] = _pct(agg["depth_loss"], a and a["depth_loss"])
        agg["vertex_vs_a_pct"] = _pct(agg["vertex_error_mm_mean"], a and a["vertex_error_mm_mean"])
        last = max(i for i, r in enumerate(rows) if r["group"] == "e")
        rows = rows[:last + 1] + [agg] + rows[last + 1:]  # the mean right after its draws
        by["e"] = agg
    lines, targets = [], {}
    if a is None:
        return rows, ["(a) was not run: no targets checked"], targets

    def check(name, ok, text):
        targets[name] = {"met": bool(ok), "text": text}
        lines.append(("met:    " if ok else "MISSED: ") + text)

    if "b" in by:
        b = by["b"]
        dd = 100 * (1 - a["depth_loss"] / b["depth_loss"])
        check("a_beats_b_depth", dd >= TARGETS["a_beats_b_pct"],
              f"(a) beats (b) by >= 40% in depth loss: {dd:.1f}% ({a['depth_loss']:.3f} vs {b['depth_loss']:.3f})")
        if a["vertex_error_mm_mean"] is not None and b["vertex_error_mm_mean"]:
            dv = 100 * (1 - a["vertex_error_mm_mean"] / b["vertex_error_mm_mean"])
            check("a_beats_b_vertex", dv >= TARGETS["a_beats_b_pct"],
                  f"(a) beats (b) by >= 40% in vertex error: {dv:.1f}% ({a['vertex_error_mm_mean']:.2f} vs "
                  f"{b['vertex_error_mm_mean']:.2f} mm)")
    for k, what in (("c", "the intersection-only mask"), ("e", "random poses")):
        if k in by:
            r = by[k]
            check(f"a_beats_{k}", a["depth_loss"] < r["depth_loss"],
                  f"(a) beats ({k}) {what} in depth loss: {a['depth_loss']:.3f} vs {r['depth_loss']:.3f}"
                  + (f" (vertex {a['vertex_error_mm_mean']:.2f} vs {r['vertex_error_mm_mean']:.2f} mm)"
                     if a["vertex_error_mm_mean"] is not None and r["vertex_error_mm_mean"] is not None else ""))
    if "d" in by:
        r = by["d"]
        gap = 100 * (a["depth_loss"] - r["depth_loss"]) / r["depth_loss"]
        check("a_within_d", gap <= TARGETS["a_within_d_pct"],
              f"(a) within 15% of (d) all poses in depth loss: {gap:+.1f}% ({a['depth_loss']:.3f} vs "
              f"{r['depth_loss']:.3f})")
    return rows, lines, targets


def _f(v, nd=3):
    return "–" if v is None else f"{v:.{nd}f}"


def _p(v):
    return "–" if v is None else f"{v:+.1f}%"


def selection_table(rows: list[dict], info: dict) -> list[str]:
    """Markdown lines: does selection matter? (a), (e)'s draws and their mean +- spread, and
    LBS, at the true poses: on every test frame, on the frames farthest from the training
    library and from each arm's own training poses, and how far the test poses are from
    the training poses. Empty where the arms have no true-pose figures."""
    keep = [r for r in rows if r["group"] in ("a", "e", "b") and r.get("true_pose_vertex_mm") is not None]
    if not any(r["group"] == "e" for r in keep):
        return []
    cov = info.get("coverage") or {}
    n_far = cov.get("n_far", "–")

    def cell(r, key, nd=3):
        v = r.get(key)
        if v is None:
            return "–"
        sd = r.get(f"{key}_std")
        return f"{v:.{nd}f}" + ("" if sd is None else f" +- {sd:.{nd}f}")

    md = ["", "## Does selection matter?", "",
          f"At the true poses (the shape the pose corrective learns, without the keypoints' noise): the "
          f"vertex error on every test frame, on the {n_far} test frames farthest from every pose of the "
          f"training library (the same frames for every arm), and on the {n_far} farthest from the arm's own "
          "training poses, beside the LBS baseline's error on those same frames (how hard they are in "
          "themselves); the surface distance; and the distance from a test pose to the nearest training "
          "pose of the arm (`curate select`'s lever-weighted geodesic distance, mm; mean and worst).", "",
          "| arm | vertex, all | vertex, far from the library | vertex, far from its own poses | LBS there | "
          "surface | pose distance, mean | pose distance, worst |",
          "| --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    keys = ("true_pose_vertex_mm", "true_pose_vertex_far_library_mm", "true_pose_vertex_far_own_mm",
            "lbs_true_pose_vertex_far_own_mm", "true_pose_surface_mm", "pose_distance_to_training_mm_mean",
            "pose_distance_to_training_mm_max")  # fmt: skip
    for r in keep:
        cells = [cell(r, k, 1 if k.startswith("pose_distance") else 3) for k in keys]
        md.append(f"| ({r['arm']}) {r['label']} | " + " | ".join(cells) + " |")
    return md


def write_tables(out: Path, rows: list[dict], lines: list[str], targets: dict, info: dict) -> dict:
    """``experiments.json`` and ``experiments.md``; returns their paths."""
    paper_col = {
        "a": f"{PAPER['ours']} (DeepHandMesh-Lite)",
        "c": "–",
        "d": f"{PAPER['deephandmesh_same_joint_poses']} (DeepHandMesh, same joint poses); "
             f"{PAPER['deephandmesh_own_encoder']} (its own encoder)",
    }  # fmt: skip
    md = ["# The paper's comparisons", "",
          f"Subject `{info['subject']}`, base configuration: {info['base']}; {info['n_test_frames']} test "
          "frames, each at the 4 fixed views; depth loss = the paper's L_DM (union, wrist mask) for every "
          "arm, whatever it trained with; vertex error to the studio's true meshes.", "",
          "| arm | what | test depth loss | vs (a) | vertex error mean, mm | vs (a) | vertex error max, mm | "
          "paper, real data (depth loss) |",
          "| --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for r in rows:
        d = _f(r["depth_loss"]) + (f" +- {r['depth_loss_std']:.3f}" if "depth_loss_std" in r else "")
        v = _f(r["vertex_error_mm_mean"], 2) + (f" +- {r['vertex_error_mm_mean_std']:.2f}"
                                                if r.get("vertex_error_mm_mean_std") is not None else "")
        md.append(f"| ({r['arm']}) | {r['label']} | {d} | {_p(r['depth_vs_a_pct'])} | {v} | "
                  f"{_p(r['vertex_vs_a_pct'])} | {_f(r['vertex_error_mm_max'], 1)} | {paper_col.get(r['arm'], '–')} |")
    ratio = PAPER["ours"] / PAPER["deephandmesh_same_joint_poses"]
    md += ["", f"The paper's test depth loss on real scans: DeepHandMesh-Lite {PAPER['ours']}, DeepHandMesh "
           f"{PAPER['deephandmesh_same_joint_poses']} with the same joint poses and "
           f"{PAPER['deephandmesh_own_encoder']} with its own encoder.",
           f"Those are on real scans and the paper's own pixel counts, so only ratios compare: "
           f"the paper's ours / DeepHandMesh = {ratio:.3f} (same joint poses), "
           f"{PAPER['ours'] / PAPER['deephandmesh_own_encoder']:.3f} (its own encoder)."]
    by = {r["arm"]: r for r in rows}
    if "a" in by and "d" in by:
        here = [f"(a) / ({k}) = {by['a']['depth_loss'] / by[k]['depth_loss']:.3f}" for k in ("d", "c") if k in by]
        md.append("Here " + "; ".join(here) + ".")
    md += selection_table(rows, info)
    md += ["", "## Targets (issue 8, for the full configuration)", ""] + [f"- {x}" for x in lines]
    md += ["", f"Wall time: {info['seconds']:.0f} s for the arms run this time ({', '.join(info['ran']) or 'none'}); "
           f"skipped as finished: {', '.join(info['skipped']) or 'none'}.", ""]
    write_json(out / "experiments.json", {"rows": rows, "targets": targets, "paper": PAPER, **info})
    with atomic_open(out / "experiments.md", "w", encoding="utf-8") as f:
        f.write("\n".join(md))
    return {"json": out / "experiments.json", "markdown": out / "experiments.md"}


def run_experiments(subject: str | os.PathLike, out: str | os.PathLike | None = None,
                    settings: ExperimentSettings = ExperimentSettings(), quiet: bool = False) -> dict:
    """Run the arms of :func:`plan_arms` on a curated subject and write the tables.

    Args:
        subject: the subject folder (``selection.json`` and a view bank from ``curate
            render``; the training frames of (d) and (e) that lack views are rendered
            first, with the bank's settings).
        out: the experiment folder (default ``runs/experiments-<subject name>``).
        settings: :class:`ExperimentSettings`.
        quiet: no progress bars.

    Returns:
        ``{"rows", "targets", "targets_text", "json", "markdown"}``.
    """
    subject = Path(subject)
    if not subject.is_dir():
        raise InputError("subject folder not found", subject)
    out = Path(out) if out is not None else Path("runs") / f"experiments-{subject.resolve().name}"
    arms = plan_arms(subject, settings)
    base = base_config(settings)
    ensure_views(subject, arms, base, quiet)
    rows, ran, skipped, metrics = [], [], [], {}
    coverage = pose_coverage(subject, arms, base)
    t0 = time.perf_counter()
    for arm in [a for a in arms if a.train and a.same_as is None]:
        folder = out / "arms" / arm.key
        done = (folder / "eval" / "metrics.json").exists()
        if not quiet:
            log.info("experiments: (%s) %s%s", arm.key, arm.label, " (finished: skipped)" if done else "")
        metrics[arm.key] = run_arm(subject, arm, folder, base, settings, quiet)
        (skipped if done else ran).append(arm.key)
    for arm in arms:
        if not arm.train:
            rows.append(_row(arm, metrics["a"], lbs=True, coverage=coverage))
        else:
            rows.append(_row(arm, metrics[arm.same_as or arm.key], coverage=coverage))
    rows, lines, targets = summarise(rows)
    changed = ", ".join(f"{k}={v!r}" for k, v in settings.overrides.items())
    base_name = "train --quick's" if settings.quick else "train's default"
    info = {"subject": str(subject.resolve()), "base": f"{base_name} with {changed}" if changed else base_name,
            "coverage": coverage,
            "settings": asdict(settings), "n_test_frames": metrics["a"]["n_test_frames"],
            "seconds": time.perf_counter() - t0, "ran": ran, "skipped": skipped}  # fmt: skip
    paths = write_tables(out, rows, lines, targets, info)
    return {"rows": rows, "targets": targets, "targets_text": lines, **paths}


def ensure_views(subject: Path, arms: list[Arm], base, quiet: bool = False) -> list[str]:
    """Render the view banks that the arms' training frames lack ((d) and (e) train on
    frames outside the selection), with the settings of the subject's existing bank.
    Returns the ids rendered."""
    subj = load_subject(subject)
    need: list[str] = []
    for arm in arms:
        if arm.train and not arm.same_as:
            need += training_frame_ids(subj, base.replace(**arm.overrides))
    missing = [i for i in dict.fromkeys(need) if not (subject / "views" / f"{i}.npz").exists()]
    if not missing:
        return []
    existing = sorted((subject / "views").glob("*.npz")) if (subject / "views").is_dir() else []
    if not existing:
        raise InputError("no view bank (views/): run `curate render SUBJECT` first", subject)
    bank = load_views(existing[0])
    st = dict(bank.settings or {})
    settings = RenderSettings(views=int(st.get("views", len(bank.random))), size=int(st.get("size", bank.image_size[0])),
                              seed=int(st.get("seed", 0)), framing=Framing(**st.get("framing", {})))  # fmt: skip
    log.info("experiments: rendering %d more frames for (d)/(e) (%d+4 views of %d px)", len(missing),
             settings.views, settings.size)
    listing = subject / "views" / ".experiments_frames.json"
    write_json(listing, {"frames": missing})
    try:
        render_subject(subject, settings, frames_file=listing, with_test=False, progress=not quiet)
    finally:
        listing.unlink(missing_ok=True)
    return missing


__all__ = ["PAPER", "SELECTION_FIELDS", "TARGETS", "Arm", "ExperimentSettings", "base_config", "plan_arms",
           "pose_coverage", "run_arm", "ensure_views", "selection_table", "run_experiments", "summarise", "write_tables"]
