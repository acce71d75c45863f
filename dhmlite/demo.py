"""``dhmlite demo [OUT]``: the whole pipeline on the embedded synthetic subject, end to end.

Stages (each the library function its command calls; no subprocesses):

1. ``synth``: the studio's quick subject (:func:`dhmlite.synth.make_studio`) -> ``OUT/studio``
2. ``select``: the training poses (:func:`dhmlite.curate.selection.select_subject`) ->
   ``selection.json``
3. ``clean``: the raw scans of the frames the later stages use (the selected and the test
   frames; :func:`dhmlite.curate.clean.clean_folder`) -> ``scans/clean/<id>.ply``
4. ``render``: their depth view banks (:func:`dhmlite.render.subject.render_subject`) ->
   ``views/<id>.npz``
5. ``train``: ``train --quick``'s settings (:func:`dhmlite.model.train.train`) -> ``OUT/run``
6. ``evaluate``: the paper's protocol (:func:`dhmlite.evaluate.protocol.evaluate_run`) ->
   ``OUT/run/eval/report.md``

Selection needs only keypoints, so it runs before cleaning, and only the scans that the
view bank renders are cleaned: the same results as cleaning every scan, in less time.

Restartable: ``OUT/demo.json`` records the finished stages; a rerun skips them (and the
stages themselves skip what exists: scans already written, scans already cleaned, frames
already rendered; an interrupted training resumes from its last checkpoint).
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from dhmlite.errors import InputError

log = logging.getLogger(__name__)

STAGES = ("synth", "select", "clean", "render", "train", "evaluate")
STATE = "demo.json"


@dataclass(frozen=True)
class DemoSettings:
    """The demo's settings (defaults: at most 5 minutes on 2 CPU cores).

    Attributes:
        seed: the studio's seed.
        n_select: training poses to select (the paper's 24).
        views: random views per frame in the view bank (training draws ``train``'s
            ``views`` of them per step); the 4 fixed views come on top.
        size: view bank image side, pixels (256, DeepHandMesh's; ``train --quick`` uses
            every second pixel).
        train: overrides of ``train --quick``'s settings (:class:`~dhmlite.model.config.TrainConfig`
            fields); none by default.
        synth: overrides of the quick studio's settings, by section
            (``{"poses": {"n_train": 40}}``), for tests.
        eval_stride: pixel stride of the evaluation (1: the view bank's full size).
        timing_frames: decodes timed by the evaluation.
        workers: processes for the scans and their cleaning (0: one per CPU core).
    """

    seed: int = 0
    n_select: int = 24
    views: int = 12
    size: int = 256
    train: dict = field(default_factory=dict)
    synth: dict = field(default_factory=dict)
    eval_stride: int = 1
    timing_frames: int = 64
    workers: int = 0


def _apply_nested(obj, values: dict, where: str) -> None:
    for key, val in values.items():
        if not hasattr(obj, key):
            raise InputError(f"unknown setting {key!r}", where)
        if isinstance(val, dict):
            _apply_nested(getattr(obj, key), val, f"{where}.{key}")
        else:
            setattr(obj, key, val)


@dataclass
class DemoResult:
    """What :func:`run_demo` made: the folders, the evaluation, and per-stage seconds."""

    out: Path
    subject: Path
    run: Path
    report: Path
    summary: str
    metrics: dict
    seconds: dict
    skipped: list

    @property
    def total_seconds(self) -> float:
        return float(sum(self.seconds.values()))


class _State:
    """``OUT/demo.json``: the stages finished, their seconds, the settings they used."""

    def __init__(self, out: Path, settings: DemoSettings):
        self.path = out / STATE
        self.data = {"stages": {}, "settings": asdict(settings)}
        if self.path.exists():
            try:
                old = json.loads(self.path.read_text(encoding="utf-8"))
            except json.JSONDecodeError:
                old = {}
            if old.get("settings") == asdict(settings):
                self.data["stages"] = dict(old.get("stages", {}))
            elif old:
                log.warning("%s: other settings than last time: every stage runs again (each still "
                            "keeps what it can)", self.path)

    def done(self, stage: str) -> bool:
        return bool(self.data["stages"].get(stage, {}).get("done"))

    def mark(self, stage: str, seconds: float, **info) -> None:
        from dhmlite.io.atomic import write_json

        self.data["stages"][stage] = {"done": True, "seconds": round(seconds, 2), **info}
        write_json(self.path, self.data)

    def seconds(self, stage: str) -> float:
        return float(self.data["stages"].get(stage, {}).get("seconds", 0.0))


def needed_frames(subject) -> list[str]:
    """The frames the view bank needs: the selection's, the validation and the test frames
    (subject order)."""
    from dhmlite.render.subject import frames_to_render

    return frames_to_render(subject)


def run_demo(out: str | os.PathLike = "demo", settings: DemoSettings = DemoSettings(), quiet: bool = False,
             force: bool = False, echo=print) -> DemoResult:
    """Run the demo's stages into ``out`` (see the module docstring).

    Args:
        out: the demo folder (``studio/``, ``run/``, ``demo.json``).
        settings: :class:`DemoSettings`.
        quiet: no progress bars and no stage lines.
        force: run every stage again (each still keeps what it can reuse).
        echo: where stage lines go (``print``; ignored when ``quiet``).

    Returns:
        :class:`DemoResult` (``report``: the evaluation's ``report.md``).
    """
    from dhmlite.model.config import load_config as load_train_config
    from dhmlite.model.config import preset

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", out)
    out.mkdir(parents=True, exist_ok=True)
    subject, run = out / "studio", out / "run"
    state = _State(out, settings)
    if force:
        state.data["stages"] = {}
    say = (lambda msg: None) if quiet else echo
    # settings first, so that a bad override fails before minutes of work
    train_cfg = load_train_config(preset("quick")).replace(**settings.train)
    skipped: list[str] = []
    seconds: dict[str, float] = {}

    def stage(k: int, name: str, what: str, outputs_ok) -> bool:
        if state.done(name) and outputs_ok():
            say(f"[{k}/{len(STAGES)}] {name}: done already ({state.seconds(name):.0f} s last time), skipped")
            skipped.append(name)
            seconds[name] = 0.0
            return False
        say(f"[{k}/{len(STAGES)}] {name}: {what}")
        return True

    def finish(name: str, t0: float, **info) -> None:
        seconds[name] = time.perf_counter() - t0
        state.mark(name, seconds[name], **info)
        say(f"      {name}: {seconds[name]:.0f} s")

    # 1. synth
    if stage(1, "synth", f"the studio's quick subject -> {subject}", lambda: (subject / "manifest.json").exists()):
        from dhmlite.synth.config import load_config as load_synth_config
        from dhmlite.synth.config import validate_config
        from dhmlite.synth.studio import make_studio

        t0 = time.perf_counter()
        cfg = load_synth_config(None, quick=True, seed=settings.seed)
        _apply_nested(cfg, settings.synth, "synth")
        cfg.workers = settings.workers
        validate_config(cfg)
        info = make_studio(subject, cfg, progress=not quiet)
        finish("synth", t0, frames=info["frames"], train=info["train"], val=info["val"], test=info["test"])

    # 2. select
    if stage(2, "select", f"{settings.n_select} training poses that cover the library",
             lambda: (subject / "selection.json").exists()):
        from dhmlite.curate.select import SelectSettings
        from dhmlite.curate.selection import select_subject

        t0 = time.perf_counter()
        sel = select_subject(subject, SelectSettings(n=settings.n_select, seed=settings.seed), quiet=quiet)
        finish("select", t0, mean_mm=sel["scores"]["mean"], random_mean_mm=sel["random_baseline"]["mean"])

    from dhmlite.io import load_subject

    subj = load_subject(subject)
    ids = needed_frames(subj)

    # 3. clean (the frames the view bank needs)
    clean_dir = subject / "scans" / "clean"
    if stage(3, "clean", f"{len(ids)} raw scans (selected, validation and test frames) -> scans/clean",
             lambda: all((clean_dir / f"{i}.ply").exists() for i in ids)):
        from dhmlite.curate.clean import CleanSettings, clean_folder

        t0 = time.perf_counter()
        scans = [Path(subj.frame(i).scan) for i in ids]
        rep = clean_folder(scans, clean_dir, CleanSettings(), workers=settings.workers, quiet=quiet)
        finish("clean", t0, cleaned=rep["totals"]["cleaned"])

    # 4. render
    if stage(4, "render", f"depth view banks, {settings.views}+4 views of {settings.size} px, {len(ids)} frames",
             lambda: all((subject / "views" / f"{i}.npz").exists() for i in ids)):
        from dhmlite.render.subject import RenderSettings, render_subject

        t0 = time.perf_counter()
        info = render_subject(subject, RenderSettings(views=settings.views, size=settings.size,
                                                      seed=settings.seed), progress=not quiet)
        finish("render", t0, frames=info["frames"])

    # 5. train
    if stage(5, "train", f"`train --quick` ({train_cfg.epochs} epochs, {train_cfg.views} views per pose) -> {run}",
             lambda: (run / "checkpoints" / "best.pt").exists()):
        from dhmlite.model.run import read_run_json
        from dhmlite.model.train import train

        t0 = time.perf_counter()
        resume = False
        if (run / "checkpoints" / "last.pt").exists() and (run / "run.json").exists():
            try:
                meta = read_run_json(run)
                resume = meta.get("config") == train_cfg.to_dict()
            except InputError:
                resume = False
        res = train(subject, train_cfg, run, resume=resume, overwrite=not resume, quiet=quiet)
        finish("train", t0, best=res.best, best_epoch=res.best_epoch, baselines=res.baselines)

    # 6. evaluate
    report = run / "eval" / "report.md"
    from dhmlite.evaluate.protocol import EvalSettings, evaluate_run

    if stage(6, "evaluate", "test frames at the 4 fixed views, vertex error, figures -> run/eval",
             lambda: report.exists() and (run / "eval" / "metrics.json").exists()):
        t0 = time.perf_counter()
        ev = evaluate_run(run, subject, run / "eval",
                          EvalSettings(stride=settings.eval_stride, timing_frames=settings.timing_frames),
                          quiet=quiet)
        finish("evaluate", t0)
        metrics, summary = ev.metrics, ev.summary()
    else:
        metrics = json.loads((run / "eval" / "metrics.json").read_text(encoding="utf-8"))
        summary = summary_line(metrics)
    return DemoResult(out, subject, run, report, summary, metrics, seconds, skipped)


def summary_line(metrics: dict) -> str:
    """:meth:`dhmlite.evaluate.protocol.Evaluation.summary` from a ``metrics.json`` dict."""
    from dhmlite.evaluate.protocol import Evaluation

    return Evaluation(metrics, [], [], None, None).summary()


DESCRIPTION = """\
Run the whole pipeline on the embedded synthetic subject, end to end, in a few minutes on
a laptop CPU: synth --quick -> curate select -> curate clean -> curate render ->
train --quick -> evaluate. Ends with the path of report.md (metrics, the paper's
Figure 4 and 5, per-vertex error on the template) and a one-line summary.

Restartable: finished stages are skipped (OUT/demo.json); --force runs them again.

Writes OUT/studio (the subject), OUT/run (the trained run), OUT/run/eval (the report).

Example:
  dhmlite demo            # into ./demo
  dhmlite demo /tmp/demo
"""


def register(sub, formatter):
    p = sub.add_parser("demo", help="the whole pipeline on the synthetic subject, in minutes",
                       description=DESCRIPTION, formatter_class=formatter)
    p.add_argument("out", nargs="?", type=Path, default=Path("demo"), help="demo folder")
    p.add_argument("--seed", type=int, default=0, help="the studio's seed")
    p.add_argument("--force", action="store_true", help="run every stage again")
    p.add_argument("--workers", type=int, default=0, help="processes for scans and cleaning (0: one per core)")
    p.set_defaults(func=run_demo_cmd)


def run_demo_cmd(args) -> int:
    from dhmlite.checks import check_positive_int

    workers = check_positive_int(args.workers, "--workers", minimum=0)
    quiet = getattr(args, "quiet", False)
    t0 = time.perf_counter()
    res = run_demo(args.out, DemoSettings(seed=args.seed, workers=workers), quiet=quiet, force=args.force)
    wall = time.perf_counter() - t0
    print(f"report: {res.report}")
    print(f"demo ({wall:.0f} s): {res.summary}")
    return 0


__all__ = ["STAGES", "DemoResult", "DemoSettings", "needed_frames", "register", "run_demo", "summary_line"]
