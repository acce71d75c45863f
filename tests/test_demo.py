"""``dhmlite demo``: the whole pipeline through the library functions of each stage.

The fast test runs it on the smallest settings (a small studio with coarse scans, one
epoch on a few views); the slow one runs the real demo. Both check the stages' outputs,
the report's numbers against the files they came from, and the restart.

:func:`tiny_demo` is shared: tests/test_notebooks.py uses it to give the results notebook a
demo folder when ``DHMLITE_DEMO`` is not set.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from dhmlite.cli import main

TINY = dict(
    n_select=8, views=4, size=64, timing_frames=4,
    synth={"poses": {"n_train": 24, "n_test_sequences": 1}, "scans": {"spacing_mm": 3.0}},
    train={"epochs": 1, "views": 2, "stride": 1, "repeats": 1, "val_frames": 2, "hidden": 32},
)  # fmt: skip

_BUILT: dict[str, Path] = {}


def tiny_demo(folder: Path, echo=None):
    """Run the demo on the smallest settings into ``folder`` once per test session; later
    calls return the first folder. With ``echo``, returns ``(folder, result)`` of a run
    made in this call (its stage lines sent to ``echo``)."""
    from dhmlite.demo import DemoSettings, run_demo

    if "tiny" not in _BUILT:
        res = run_demo(folder, DemoSettings(**TINY), quiet=echo is None, echo=echo or print)
        _BUILT["tiny"] = Path(folder)
        _BUILT["result"] = res
    return (_BUILT["tiny"], _BUILT["result"]) if echo else _BUILT["tiny"]


def _check_outputs(out: Path, res):
    from dhmlite.demo import STAGES
    from dhmlite.evaluate.protocol import METRIC_KEYS

    studio, run = out / "studio", out / "run"
    manifest = json.loads((studio / "manifest.json").read_text())
    ids = {f["id"] for f in manifest["frames"]}
    test = [f["id"] for f in manifest["frames"] if f["split"] == "test"]
    sel = json.loads((studio / "selection.json").read_text())["frames"]
    assert set(sel) <= ids and len(sel) == json.loads((out / "demo.json").read_text())["settings"]["n_select"]
    val = [f["id"] for f in manifest["frames"] if f["split"] == "val"]
    for fid in sel + val + test:  # cleaned and rendered: what training and evaluation need
        assert (studio / "scans" / "clean" / f"{fid}.ply").exists()
        assert (studio / "views" / f"{fid}.npz").exists()
    assert (run / "checkpoints" / "best.pt").exists() and (run / "run.json").exists()
    meta = json.loads((run / "run.json").read_text())
    assert val and meta["val_frames"] and set(meta["val_frames"]) <= set(val)  # validated on val, never test
    m = json.loads((run / "eval" / "metrics.json").read_text())
    assert set(m) == set(METRIC_KEYS) and m["n_test_frames"] == len(test)
    assert res.metrics["test_depth_loss"] == m["test_depth_loss"]
    assert res.report == run / "eval" / "report.md" and res.report.exists()
    for name in ("eval_per_frame.png", "eval_depth_grid.png", "eval_vertex_error.png"):
        assert (run / "eval" / name).stat().st_size > 10_000
    assert f"{m['test_depth_loss']:.3f}" in res.summary and f"{m['test_vertex_error_mm_mean']:.2f}" in res.summary
    state = json.loads((out / "demo.json").read_text())
    assert all(state["stages"][s]["done"] for s in STAGES)


def test_tiny_demo_end_to_end_and_restart(tmp_path_factory):
    from dhmlite.demo import STAGES, DemoSettings, run_demo

    lines: list[str] = []
    out, res = tiny_demo(tmp_path_factory.mktemp("tiny") / "demo", echo=lines.append)
    _check_outputs(out, res)
    if lines:  # built here (not by an earlier test): every stage ran and said so
        assert [ln.split("]")[0] for ln in lines if ln.startswith("[")] == [f"[{k}/6" for k in range(1, 7)]
        assert not res.skipped

    # a rerun skips every stage, quickly
    t0 = time.perf_counter()
    again = run_demo(out, DemoSettings(**TINY), quiet=True)
    assert again.skipped == list(STAGES) and time.perf_counter() - t0 < 30
    assert again.summary == res.summary

    # outputs gone: only the stages that made them run again (training is kept)
    best = out / "run" / "checkpoints" / "best.pt"
    stamp = best.stat().st_mtime_ns
    (out / "run" / "eval" / "metrics.json").unlink()
    third = run_demo(out, DemoSettings(**TINY), quiet=True)
    assert third.skipped == list(STAGES[:-1]) and best.stat().st_mtime_ns == stamp
    assert (out / "run" / "eval" / "metrics.json").exists()


def test_demo_cli_bad_input(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["-q", "demo", str(f)]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert main(["-q", "demo", str(tmp_path / "d"), "--workers", "-1"]) == 2


@pytest.mark.slow
def test_full_demo(tmp_path, capsys):
    """The README's command, as a user runs it (minutes)."""
    out = tmp_path / "demo"
    assert main(["demo", str(out)]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    assert printed[-2] == f"report: {out / 'run' / 'eval' / 'report.md'}"
    assert printed[-1].startswith("demo (") and "L_DM" in printed[-1]
    from dhmlite.demo import DemoSettings, run_demo

    res = run_demo(out, DemoSettings(), quiet=True)
    _check_outputs(out, res)
    m = res.metrics
    assert m["n_test_frames"] >= 30 and m["test_vertex_error_mm_mean"] < 10
