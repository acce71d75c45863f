"""The training loop on a toy problem that needs no renderer: decode poses of the toy hand
and fit the vertices of a "true" hand (the template with a known offset, posed by a slow
independent LBS). Checked: the sampling plan, that training reduces the error, that a
resumed run ends with the same weights as an uninterrupted one, that a corrupt checkpoint
is refused and never replaces a good one, and that 2 DDP processes (gloo, CPU) give the
same weights as 1 process on the same global batches."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from dhmlite.errors import CheckpointError
from dhmlite.model.config import TrainConfig
from dhmlite.model.data import Batch
from dhmlite.model.decoder import Decoder
from dhmlite.model.run import load_checkpoint, open_run, save_checkpoint
from dhmlite.model.train import epoch_batches, fit, item_views, shard
from tests.model.test_decoder import random_quats, slow_lbs, toy_hand

HERE = Path(__file__).parent


class ToySource:
    """Frames: random poses; targets: true vertices (template + offset, slow LBS)."""

    def __init__(self, hand, n=12, seed=0):
        self.q = random_quats(n, seed=seed).float()
        self.root = torch.randn(n, 3, generator=torch.Generator().manual_seed(seed)) * 5
        offset = 2.0 * np.sin(hand.verts / 7.0)
        self.truth = torch.as_tensor(np.stack([
            slow_lbs(hand, self.q[i].double().numpy(), self.root[i].numpy(), hand.verts + offset)
            for i in range(n)]), dtype=torch.float32)  # fmt: skip
        self.n_frames = n
        self.seen_views = []

    def n_views(self, i):
        return 10

    def batch(self, frames, views, device, dtype):
        self.seen_views.append(None if views is None else [v.tolist() for v in views])
        f = torch.as_tensor(np.asarray(frames), dtype=torch.long)
        return Batch(f, self.q[f].to(device, dtype), self.root[f].to(device, dtype),
                     {"verts": self.truth[f].to(device, dtype)})


class VertexObjective:
    names = ("vertex",)
    weights = {"vertex": 1.0}

    def __call__(self, verts, batch):
        return {"vertex": (verts - batch.targets["verts"]).square().sum(-1).mean(-1)}


class Unloadable:  # torch.save pickles it, but weights-only loading refuses it
    pass


CFG = TrainConfig(epochs=4, batch_size=4, repeats=2, views=3, lr=3e-3, init_scale=1e-3, hidden=32)


def test_sampling_plan():
    b = epoch_batches(5, 3, 4, seed=1, epoch=0)
    assert [len(x) for x in b] == [4, 4, 4, 3]
    assert sorted(np.concatenate(b).tolist()) == sorted(list(range(5)) * 3)
    again = epoch_batches(5, 3, 4, seed=1, epoch=0)
    assert all((x == y).all() for x, y in zip(b, again, strict=True))
    assert any((x != y).any() for x, y in zip(b, epoch_batches(5, 3, 4, seed=1, epoch=1), strict=True))
    assert [len(x) for x in epoch_batches(5, 3, 4, seed=1, epoch=0, min_batch=4)] == [4, 4, 4]
    v = item_views(0, 1, 2, 3, 64, 60)
    assert len(set(v.tolist())) == 60 and v.max() < 64
    assert (item_views(0, 1, 2, 3, 64, 60) == v).all() and not (item_views(0, 1, 2, 4, 64, 60) == v).all()
    assert item_views(0, 0, 0, 0, 4, 60).tolist() == [0, 1, 2, 3]
    items = np.arange(7)
    parts = [items[shard(items, r, 3)] for r in range(3)]
    assert np.concatenate(parts).tolist() == items.tolist()


def test_fit_learns_and_logs(tmp_path):
    hand = toy_hand()
    src = ToySource(hand)
    dec = Decoder(hand, hidden=32, seed=0)
    with torch.no_grad():
        before = VertexObjective()(dec(src.q, src.root), src.batch(np.arange(12), None, "cpu", torch.float32))["vertex"].mean()
    from dhmlite.model.decoder import lbs_baseline

    res = fit(dec, src, VertexObjective(), CFG, tmp_path / "run", val_source=src, val_objective=VertexObjective(),
              baselines={"lbs": lbs_baseline(dec)}, quiet=True)
    after = res.history[-1]["val_vertex"]
    assert after < 0.5 * float(before)
    assert [r["epoch"] for r in res.history] == [1, 2, 3, 4]
    assert res.baselines["lbs"]["vertex"] == pytest.approx(float(before), rel=1e-2)  # untrained ~ LBS
    val = list(csv.DictReader(open(tmp_path / "run" / "val.csv")))
    assert float(val[-1]["val_vertex"]) == pytest.approx(after, rel=1e-4) and "baseline_lbs_vertex" in val[0]
    rows = list(csv.DictReader(open(tmp_path / "run" / "log.csv")))
    assert len(rows) == 4 * 6 and set(rows[0]) >= {"epoch", "step", "loss", "vertex", "lr"}
    assert [int(r["step"]) for r in rows] == list(range(1, 25))
    assert (tmp_path / "run" / "checkpoints" / "best.pt").exists()
    assert (tmp_path / "run" / "val_curve.png").stat().st_size > 1000
    # each item of a step drew `views` distinct views
    drawn = [v for v in src.seen_views if v is not None]
    assert all(len(set(x)) == 3 for step in drawn for x in step)


def _weights(dec):
    return torch.cat([p.detach().flatten() for p in dec.parameters()])


def test_resume_equals_uninterrupted_and_corrupt_checkpoints(tmp_path):
    hand = toy_hand()
    src = ToySource(hand)
    full = Decoder(hand, hidden=32, seed=0)
    fit(full, src, VertexObjective(), CFG, tmp_path / "a", quiet=True)
    # interrupted after 2 epochs, then resumed
    part = Decoder(hand, hidden=32, seed=0)
    fit(part, src, VertexObjective(), CFG.replace(epochs=2), tmp_path / "b", quiet=True)
    last = tmp_path / "b" / "checkpoints" / "last.pt"
    resumed = Decoder(hand, hidden=32, seed=0)
    fit(resumed, src, VertexObjective(), CFG, tmp_path / "b", resume=last, quiet=True)
    torch.testing.assert_close(_weights(resumed), _weights(full), rtol=0, atol=0)
    rows = list(csv.DictReader(open(tmp_path / "b" / "log.csv")))
    assert [int(r["step"]) for r in rows] == list(range(1, 25))  # no duplicated or lost rows
    assert load_checkpoint(last)["epoch"] == 4

    # a corrupt last checkpoint: a clear error naming it (and the good one), nothing overwritten
    good = last.read_bytes()
    last.write_bytes(good[: len(good) // 2])
    with pytest.raises(CheckpointError, match=r"last\.pt.*corrupt.*best\.pt"):
        fit(Decoder(hand, hidden=32, seed=0), src, VertexObjective(), CFG.replace(epochs=6),
            tmp_path / "b", resume=last, quiet=True)
    assert last.read_bytes() == good[: len(good) // 2]
    # saving never renames a file that does not load over a good one
    best = tmp_path / "b" / "checkpoints" / "best.pt"
    before = best.read_bytes()

    with pytest.raises(CheckpointError):
        save_checkpoint(best, {"decoder": {}, "model": {}, "epoch": 9, "bad": Unloadable()})
    assert best.read_bytes() == before and not list(best.parent.glob(".*tmp*"))
    run = open_run(tmp_path / "b", "best")
    assert run.epoch >= 1 and run.decoder.spec.hidden == 32


DDP_SCRIPT = textwrap.dedent("""
    import sys, numpy as np, torch
    sys.path.insert(0, {here!r})
    from tests.model.test_train_loop import ToySource, VertexObjective, CFG
    from tests.model.test_decoder import toy_hand
    from dhmlite.model.decoder import Decoder
    from dhmlite.model.train import fit
    torch.set_num_threads(1)
    hand = toy_hand()
    dec = Decoder(hand, hidden=32, seed=0)
    cfg = CFG.replace(epochs=2, batch_size=6, repeats=3)
    fit(dec, ToySource(hand), VertexObjective(), cfg, None, quiet=True)
    if torch.distributed.is_initialized() and torch.distributed.get_rank() == 0 or not torch.distributed.is_initialized():
        np.save(sys.argv[1], torch.cat([p.detach().flatten() for p in dec.parameters()]).numpy())
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()
    # the work is done: leave without the interpreter's teardown, where gloo's threads can
    # still be joinable and abort the process (std::terminate; seen once in CI, 2026-12-24)
    import os
    sys.stdout.flush(); sys.stderr.flush()
    os._exit(0)
""")


def run_group(cmd, env, timeout):
    """Run ``cmd`` in its own process group; on a timeout end the whole group (torchrun's
    workers too), then fail."""
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, 9)
        p.communicate()
        pytest.fail(f"{cmd[0]} timed out after {timeout} s")
    return subprocess.CompletedProcess(cmd, p.returncode, out, err)


def test_ddp_two_processes_match_one(tmp_path):
    script = tmp_path / "ddp_fit.py"
    script.write_text(DDP_SCRIPT.format(here=str(HERE.parent.parent)))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("WORLD_SIZE", None)
    one = run_group([sys.executable, str(script), str(tmp_path / "one.npy")], env, 120)
    assert one.returncode == 0, one.stderr[-2000:]
    torchrun = Path(sys.executable).with_name("torchrun")
    two = run_group([str(torchrun), "--standalone", "--nproc_per_node=2", str(script),
                     str(tmp_path / "two.npy")], env, 300)
    assert two.returncode == 0, two.stderr[-3000:]
    w1, w2 = np.load(tmp_path / "one.npy"), np.load(tmp_path / "two.npy")
    start = _weights(Decoder(toy_hand(), hidden=32, seed=0)).numpy()
    assert np.abs(w1 - start).max() > 1e-3  # it trained
    np.testing.assert_allclose(w2, w1, rtol=0, atol=2e-5)
