"""``dhmlite evaluate`` and ``dhmlite experiments``: argument parsing only; the work is
:func:`dhmlite.evaluate.protocol.evaluate_run` and
:func:`dhmlite.evaluate.experiments.run_experiments`."""

from __future__ import annotations

from pathlib import Path

from dhmlite.pose import POSE_METHODS

EVALUATE = """\
Evaluate a trained run on its subject's test frames, the paper's protocol: every test
frame (the rest -> pose -> rest sequences), posed from its keypoints by the run's pose
solver (as a user's decode: the fitted solve, or with --pose-solve closed the paper's
closed form, as decode --pose-solve closed), rendered at the 4 fixed views of the view
bank (top, bottom, left, right) and scored by L_DM, the training loss; the same for the
template posed by LBS alone (no correctives, the same poses). Where the subject has
true meshes (the studio's truth/meshes), the vertex error in mm too; with the true poses
as well (truth/poses.npz), the vertex error and the symmetric surface-to-surface distance
of both meshes decoded at the true poses.

Writes OUT (default RUN/eval): metrics.json (every key documented in report.md),
frames.csv, report.md, eval_per_frame.png (Figure 4), eval_depth_grid.png (Figure 5),
eval_vertex_error.png (per-vertex error on the template).

Examples:
  dhmlite evaluate runs/studio
  dhmlite evaluate runs/studio --subject studio --out out/eval --checkpoint last
"""

EXPERIMENTS = """\
The paper's comparisons as one command, on one subject, written as a Markdown and a JSON
table (EXP/experiments.md, EXP/experiments.json), each arm trained into EXP/arms/<arm>/
and evaluated by `evaluate`'s protocol:

  (a) ours: the selected poses, silhouette-aware depth loss with the wrist mask
  (b) LBS only: the template posed by skinning alone (no training)
  (c) ours with DeepHandMesh's intersection-only depth mask
  (d) trained on all training frames (the "DeepHandMesh on all poses" analogue), with
      the same optimisation budget (items seen) as (a), times --d-budget
  (e) random poses instead of the selected ones, --draws draws (mean and spread); with
      the studio's truth, a table of (a) against (e) at the true poses: on every test
      frame, and on the 10% of test frames farthest from the training poses
  (f) a sweep of views per pose (6, 20, 60) and learning rate (1e-4, 3e-4, 1e-3)

with the paper's real-data figures quoted beside (ours 17.856 against DeepHandMesh's
21.381 with the same joint poses, 20.468 with its own encoder). Restartable: finished arms
are skipped, an interrupted arm resumes from its last checkpoint.

Every arm starts from `train`'s default configuration (`--config paper` for the
paper's); the full set trains 13 runs (hours on a CPU, about 12 minutes a run on the
full studio on 2 cores); --quick uses `train --quick`'s settings and a smaller sweep.

Examples:
  dhmlite experiments studio --out runs/experiments
  dhmlite experiments studio --quick --arms a,b,c
"""


def register(sub, formatter):
    p = sub.add_parser("evaluate", help="score a run on the test frames: metrics, figures, report.md",
                       description=EVALUATE, formatter_class=formatter)
    p.add_argument("run", type=Path, help="run folder (written by `train`)")
    p.add_argument("--subject", type=Path, default=None, help="subject folder (default: the run's)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default RUN/eval)")
    p.add_argument("--checkpoint", choices=("best", "last"), default="best", help="which checkpoint")
    p.add_argument("--stride", type=int, default=1, help="use every N-th pixel of the view bank (1: full size)")
    p.add_argument("--batch-size", type=int, default=8, help="frames decoded and rendered at a time")
    p.add_argument("--timing-frames", type=int, default=64, help="decodes to time (0: skip timing)")
    p.add_argument("--device", default="cpu", help="where to decode: cpu, cuda, cuda:N")
    p.add_argument("--no-figures", action="store_true", help="metrics and report only")
    p.add_argument("--surface-points", type=int, default=5000,
                   help="points sampled on each surface for the surface distance at the true poses (0: skip)")
    p.add_argument("--pose-solve", choices=POSE_METHODS, default="fit",
                   help="how the test frames' keypoints are solved to poses: fit (least squares with joint "
                        "limits on top of the closed form, as decode does by default) or closed (the paper's "
                        "closed form, decode --pose-solve closed)")
    p.set_defaults(func=run_evaluate)

    q = sub.add_parser("experiments", help="the paper's comparisons (a)-(f) as one table",
                       description=EXPERIMENTS, formatter_class=formatter)
    q.add_argument("subject", type=Path, help="curated subject folder (selection.json, views/)")
    q.add_argument("--out", type=Path, default=None, help="experiment folder (default runs/experiments-<subject>)")
    q.add_argument("--quick", action="store_true", help="train --quick's settings and a small sweep")
    q.add_argument("--arms", default=None, help="comma-separated arms to run (default: all; e.g. a,b,c,e1)")
    q.add_argument("--draws", type=int, default=3, help="(e): random draws")
    q.add_argument("--d-budget", type=float, default=1.0, help="(d): items seen, as a multiple of (a)'s")
    q.add_argument("--config", action="append", metavar="FILE",
                   help="training settings of every arm from a TOML/YAML file or a bundled preset "
                        "(e.g. --config refined); --set wins")
    q.add_argument("--set", action="append", metavar="KEY=VALUE", dest="overrides",
                   help="override a training setting of every arm (e.g. --set epochs=2)")
    q.add_argument("--eval-stride", type=int, default=1, help="evaluate at every N-th pixel of the view bank")
    q.add_argument("--list", action="store_true", help="list the arms and their settings, run nothing")
    q.set_defaults(func=run_experiments_cmd)


def run_evaluate(args) -> int:
    from dhmlite.evaluate.protocol import EvalSettings, evaluate_run

    settings = EvalSettings(stride=args.stride, batch_size=args.batch_size, timing_frames=args.timing_frames,
                            device=args.device, which=args.checkpoint, figures=not args.no_figures,
                            surface_points=args.surface_points, pose_solve=args.pose_solve)
    ev = evaluate_run(args.run, args.subject, args.out, settings, quiet=getattr(args, "quiet", False))
    print(f"{ev.report}: {ev.summary()}")
    return 0


def run_experiments_cmd(args) -> int:
    from dhmlite.evaluate.experiments import ExperimentSettings, plan_arms, run_experiments
    from dhmlite.model.config import (
        TrainConfig,
        apply_values,
        config_path,
        parse_overrides,
        read_config_file,
    )

    overrides = {}
    for path in args.config or []:
        p = config_path(path)
        values = read_config_file(p)
        apply_values(TrainConfig(), values, str(p))  # an unknown key or a wrong type fails here, naming the file
        overrides.update(values)
    overrides.update(parse_overrides(args.overrides))

    settings = ExperimentSettings(
        quick=args.quick, arms=tuple(a.strip() for a in args.arms.split(",") if a.strip()) if args.arms else None,
        draws=args.draws, d_budget=args.d_budget, overrides=overrides,
        eval_stride=args.eval_stride)  # fmt: skip
    if args.list:
        for arm in plan_arms(args.subject, settings):
            what = ("no training" if not arm.train else f"the same run as ({arm.same_as})" if arm.same_as
                    else ", ".join(f"{k}={v}" for k, v in arm.overrides.items()) or "the base settings")
            print(f"({arm.key}) {arm.label}: {what}")
        return 0
    result = run_experiments(args.subject, args.out, settings, quiet=getattr(args, "quiet", False))
    print(f"{result['markdown']}: {len(result['rows'])} arms")
    for line in result["targets_text"]:
        print("  " + line)
    return 0
