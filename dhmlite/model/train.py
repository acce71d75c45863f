"""Training the decoder: the sampling plan, one step, validation, the loop, and ``train``.

The pieces, each a small function:

- :func:`epoch_batches` / :func:`item_views`: which frames and which views each step sees.
  A pure function of ``(seed, epoch, step, slot)``, so a resumed run and a run split over
  several processes see exactly what one uninterrupted process would have seen.
- An *objective* maps predicted meshes ``(B, V, 3)`` and a batch to per-item loss terms
  ``{name: (B,)}`` (:class:`dhmlite.model.data.DepthObjective` is the paper's:
  L_DM, L_P, L_L); the step minimises the batch mean of ``sum_k w_k term_k``.
- A *source* turns frame indices (and view indices) into a :class:`~dhmlite.model.data.Batch`
  (:class:`dhmlite.model.data.ViewBankSource` reads the depth view bank).
- :func:`fit` runs the epochs: Adam, a tqdm bar with the running losses, a CSV row per
  step, validation every epoch, atomic ``last``/``best`` checkpoints, ``resume``, and data
  parallelism over ``torch.distributed`` (each process takes its slice of every global
  batch; DDP averages the gradients, so the update equals one process's on the whole batch).
- :func:`train` builds all of it from a subject folder and a :class:`TrainConfig`.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from dhmlite.errors import CheckpointError, InputError
from dhmlite.io import load_subject
from dhmlite.io.atomic import atomic_open, atomic_path
from dhmlite.model import data
from dhmlite.model.config import GivenSettings, TrainConfig
from dhmlite.model.data import DepthObjective, ViewBankSource, frame_poses
from dhmlite.model.decoder import Decoder, lbs_baseline
from dhmlite.model.refine import PoseRefinement, RefinedDecoder, skinned_joints
from dhmlite.model.run import (
    create_run_folder,
    load_checkpoint,
    load_run,
    read_run_json,
    save_checkpoint,
    update_run_json,
)
from dhmlite.pose.solver import PoseSolver

log = logging.getLogger(__name__)

#: With pose refinement, train warns below this many visits per frame (epochs x repeats).
REFINE_MIN_VISITS = 10


# ------------------------------------------------------------------ sampling plan
def epoch_batches(n_frames: int, repeats: int, batch_size: int, seed: int, epoch: int,
                  min_batch: int = 1) -> list[np.ndarray]:
    """The global batches of one epoch: every frame ``repeats`` times, shuffled (a fresh
    permutation each epoch, seeded by ``(seed, epoch)``), cut into ``batch_size`` items.

    A last batch smaller than ``min_batch`` (the number of processes) is dropped.
    Returns a list of ``(b,)`` int64 frame indices.
    """
    rng = np.random.default_rng([int(seed), int(epoch), 0x5EED])
    items = rng.permutation(np.repeat(np.arange(n_frames), repeats))
    batches = [items[i:i + batch_size] for i in range(0, len(items), batch_size)]
    return [b for b in batches if len(b) >= min_batch]


def item_views(seed: int, epoch: int, step: int, slot: int, n_available: int, k: int) -> np.ndarray:
    """``(k,)`` distinct view indices in ``[0, n_available)`` for item ``slot`` of ``step``
    (all of them, in order, if ``k >= n_available``)."""
    if k >= n_available:
        return np.arange(n_available)
    rng = np.random.default_rng([int(seed), int(epoch), int(step), int(slot), 0x71E3])
    return np.sort(rng.choice(n_available, size=k, replace=False))


def shard(items: np.ndarray, rank: int, world: int) -> slice:
    """The contiguous slice of a global batch that process ``rank`` of ``world`` takes."""
    bounds = np.linspace(0, len(items), world + 1).round().astype(int)
    return slice(int(bounds[rank]), int(bounds[rank + 1]))


# ------------------------------------------------------------------ distributed
@dataclass(frozen=True)
class Dist:
    """This process's place in a ``torch.distributed`` job (world 1: no job)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    def all_sum(self, x: torch.Tensor) -> torch.Tensor:
        """Sum ``x`` over the processes (identity in a single process)."""
        if self.world > 1:
            x = x.clone()
            torch.distributed.all_reduce(x)
        return x

    def barrier(self) -> None:
        if self.world > 1:
            torch.distributed.barrier()


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``"auto"``: ``cuda:<local_rank>`` if CUDA is available, else the CPU."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        name = f"cuda:{local_rank}"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"device {name!r} asked for, but CUDA is not available", "device")
    return torch.device(name)


def init_distributed(device_name: str = "auto") -> Dist:
    """Join the process group that ``torchrun`` describes in the environment (``RANK``,
    ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``/``PORT``): NCCL on GPUs, gloo on CPUs.
    Without those variables (a plain run) returns world 1 and starts nothing."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device_name, local)
    if not torch.distributed.is_initialized():
        backend = "nccl" if dev.type == "cuda" else "gloo"
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        torch.distributed.init_process_group(backend=backend)
    return Dist(rank=rank, world=world, local_rank=local)


# ------------------------------------------------------------------ one step
def total_loss(terms: dict, weights: dict) -> torch.Tensor:
    """``(B,)`` per-item ``sum_k weights[k] * terms[k]`` (terms without a weight count 0)."""
    out = None
    for k, w in weights.items():
        if k in terms and w:
            out = w * terms[k] if out is None else out + w * terms[k]
    if out is None:
        raise InputError("the objective gave none of the weighted loss terms", "objective")
    return out


def train_step(model, optimizer, batch, objective, global_batch: int, world: int = 1,
               weights: dict | None = None, frozen=None) -> dict:
    """One optimisation step on this process's slice of a global batch.

    ``model``: a :class:`~dhmlite.model.refine.RefinedDecoder` (or DDP around one); the
    objective sees the batch with the poses the vertices were posed with (refined, where
    a refinement is on), and its terms plus the model's prior terms (if on) are summed
    with ``weights`` (default ``objective.weights``).

    The loss is ``sum(items) * world / global_batch``; DDP averages gradients over the
    ``world`` processes, so the update is that of the mean over the whole global batch.
    ``frozen``: parameters this step leaves as they are (their gradients are dropped, so
    Adam neither moves them nor counts the step in their moments), e.g. the decoder's in
    a pose-refinement warm-up.
    Returns per-item terms and totals (detached) for logging.
    """
    verts, q, root, priors = model(batch.frames, batch.quaternions, batch.root)
    if q is not batch.quaternions or root is not batch.root:
        batch = dataclasses.replace(batch, quaternions=q, root=root)
    terms = {**objective(verts, batch), **priors}
    total = total_loss(terms, objective.weights if weights is None else weights)
    loss = total.sum() * (world / global_batch)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    for p in frozen or ():
        p.grad = None
    optimizer.step()
    return {"loss": total.detach(), **{k: v.detach() for k, v in terms.items()}}


@torch.no_grad()
def evaluate(decoder: Decoder, source, objective, dist: Dist = Dist(), batch_size: int = 8,
             device=None) -> dict[str, float]:
    """Mean of each per-item term of ``objective`` over all of ``source``'s frames (its
    fixed views), the frames shared among the processes. Returns ``{term: mean}``; where
    the source has true poses and meshes (a studio's, ``source.true_poses``), also
    ``vertex_true_mm``: the mean vertex error decoded at the true poses (the shape's own
    error, without the keypoints' pose noise)."""
    device = device or decoder.template.device
    was = decoder.training
    decoder.eval()
    mine = np.arange(source.n_frames)[dist.rank::dist.world]
    sums: dict[str, torch.Tensor] = {}
    true = getattr(source, "true_poses", None) if getattr(source, "truth", None) is not None else None
    for i in range(0, len(mine), batch_size):
        batch = source.batch(mine[i:i + batch_size], None, device, decoder.template.dtype)
        terms = objective(decoder(batch.quaternions, batch.root), batch)
        if true is not None:
            f = torch.as_tensor(mine[i:i + batch_size])
            v = decoder(true[0][f].to(device), true[1][f].to(device))
            terms["vertex_true_mm"] = (v - source.truth[f].to(v)).norm(dim=-1).mean(-1)
        for k, v in terms.items():
            sums[k] = sums.get(k, torch.zeros((), dtype=torch.float64, device=device)) + v.double().sum()
    names = list(objective.names) + (["vertex_true_mm"] if true is not None else [])
    vec = torch.stack([sums.get(k, torch.zeros((), dtype=torch.float64, device=device)) for k in names])
    vec = dist.all_sum(vec)
    decoder.train(was)
    return {k: float(v) / max(source.n_frames, 1) for k, v in zip(names, vec.tolist(), strict=True)}


def compare_decoders(decoders: dict[str, Decoder], source, objective, dist: Dist = Dist(),
                     batch_size: int = 8) -> dict[str, dict[str, float]]:
    """:func:`evaluate` each named decoder on the same frames and views: the held-out
    comparison (e.g. ``{"ours": ..., "lbs": lbs_baseline(ours), "identity": ...}``)."""
    return {name: evaluate(dec, source, objective, dist, batch_size) for name, dec in decoders.items()}


def compare_runs(subject: str | os.PathLike, runs: dict, *, stride: int = 1, frames: list[str] | None = None,
                 depth_mask: str = "union", wrist_mask: bool = True, lbs: bool = True,
                 batch_size: int = 8) -> dict[str, dict[str, float]]:
    """The held-out comparison: trained runs (and the LBS-only baseline) on the same frames
    and views of a subject, by L_DM and, where the subject has true meshes, vertex error.

    Args:
        subject: the subject folder (its ``views/`` must hold the frames' fixed views).
        runs: ``{name: run folder, checkpoint path or Decoder}``.
        stride: pixel subsampling of the depth maps (1 = the view bank's size).
        frames: frame ids (default: every test frame).
        depth_mask, wrist_mask: L_DM's settings (the paper's by default).
        lbs: add ``"lbs"``: the first run's template posed by skinning alone.

    Returns:
        ``{name: {"depth": mean L_DM over frames and their 4 fixed views, "vertex_mm":
        mean vertex distance to the truth (mm), "vertex_mm_median", "vertex_mm_max":
        median and max over frames of the per-frame mean, "n_frames"}}``. Each decoder's
        poses are solved from the keypoints with its own template, as at inference.
    """
    subj = load_subject(subject)
    ids = list(frames) if frames is not None else [f.id for f in subj.split("test")]
    if not ids:
        raise InputError("no frames to compare on (the subject has no test frames)", subj.root)
    decoders = {n: (r if isinstance(r, Decoder) else load_run(r)) for n, r in runs.items()}
    if lbs and decoders:
        decoders["lbs"] = lbs_baseline(next(iter(decoders.values())), skinning="lbs")
    cfg = TrainConfig(stride=stride, depth_mask=depth_mask, wrist_mask=wrist_mask)
    out = {}
    for name, dec in decoders.items():
        hand = dec.hand()
        q, root = frame_poses(subj, ids, PoseSolver(hand, dtype=torch.float64), dec.bone_lengths.double().cpu())
        src = ViewBankSource(subj, ids, q, root, stride=stride, truth=True)
        obj = DepthObjective(hand, dec.faces, cfg, terms=("depth",), vertex_error=src.truth is not None)
        per = _per_frame(dec, src, obj, batch_size)
        res = {"depth": float(per["depth"].mean()), "n_frames": len(ids)}
        if "vertex_mm" in per:
            v = per["vertex_mm"]
            res.update(vertex_mm=float(v.mean()), vertex_mm_median=float(v.median()), vertex_mm_max=float(v.max()))
        out[name] = res
    return out


@torch.no_grad()
def _per_frame(decoder, source, objective, batch_size) -> dict[str, torch.Tensor]:
    decoder.eval()
    parts: dict[str, list] = {}
    for i in range(0, source.n_frames, batch_size):
        batch = source.batch(np.arange(i, min(i + batch_size, source.n_frames)), None,
                             decoder.template.device, decoder.template.dtype)
        for k, v in objective(decoder(batch.quaternions, batch.root), batch).items():
            parts.setdefault(k, []).append(v.double().cpu())
    return {k: torch.cat(v) for k, v in parts.items()}


def comparison_table(results: dict[str, dict[str, float]]) -> str:
    """:func:`compare_runs`'s result as a Markdown table."""
    lines = ["| model | L_DM (held out) | vertex error mean mm | median | max |", "|---|---|---|---|---|"]
    for name, r in results.items():
        v = [f"{r[k]:.3f}" if k in r else "-" for k in ("vertex_mm", "vertex_mm_median", "vertex_mm_max")]
        lines.append(f"| {name} | {r['depth']:.3f} | {' | '.join(v)} |")
    return "\n".join(lines)


# ------------------------------------------------------------------ logs
class StepLog:
    """``log.csv``: one row per step (``epoch, step, items`` and every loss term)."""

    def __init__(self, path: Path, names: list[str], keep_below_epoch: int | None):
        self.path, self.names = path, ["epoch", "step", "items", "loss", *names, "lr", "seconds"]
        rows = []
        if keep_below_epoch is not None and path.exists():
            with open(path, newline="", encoding="utf-8") as f:
                rows = [r for r in csv.DictReader(f) if int(r["epoch"]) < keep_below_epoch]
        with atomic_open(path, "w", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, self.names, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
        self.f = open(path, "a", newline="", encoding="utf-8")
        self.w = csv.DictWriter(self.f, self.names, extrasaction="ignore")

    def write(self, row: dict) -> None:
        self.w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def write_val_csv(path: Path, history: list[dict]) -> None:
    names = list(dict.fromkeys(k for row in history for k in row))
    with atomic_open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, names)
        w.writeheader()
        for row in history:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})


def plot_curve(path: Path, history: list[dict], key: str, baselines: dict[str, float],
               title: str = "validation", second: str | None = None,
               second_baselines: dict[str, float] | None = None) -> None:
    """The validation curve (``key`` per epoch) with the baselines as horizontal lines;
    ``second`` (e.g. ``val_vertex_mm``) on a right-hand axis, dashed, with its baselines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in history if key in r]
    fig, ax = plt.subplots(figsize=(6.4, 3.8), dpi=110)
    ax.plot(ep, [r[key] for r in history if key in r], "o-", color="C0", label=key)
    for i, (name, v) in enumerate(baselines.items()):
        ax.axhline(v, color="C0", ls=(0, (1, 1 + i)), lw=1.2, label=f"{name}: {v:.4g}")
    ax.set_xlabel("epoch")
    ax.set_ylabel(key, color="C0")
    ax.grid(alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    if second and any(second in r for r in history):
        ax2 = ax.twinx()
        ax2.plot([r["epoch"] for r in history if second in r], [r[second] for r in history if second in r],
                 "s--", color="C3", ms=4, label=second)
        for i, (name, v) in enumerate((second_baselines or {}).items()):
            ax2.axhline(v, color="C3", ls=(0, (1, 1 + i)), lw=1.2, label=f"{name}: {v:.4g}")
        ax2.set_ylabel(second, color="C3")
        h2, l2 = ax2.get_legend_handles_labels()
        handles, labels = handles + h2, labels + l2
    ax.legend(handles, labels, fontsize=7, loc="best")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)


# ------------------------------------------------------------------ the loop
@dataclass
class FitResult:
    """What :func:`fit` did: the validation ``history`` (one dict per epoch), the ``best``
    validation value and its epoch, the baselines' validation terms (``{name: {term:
    value}}``), the seconds per epoch, and the run folder."""

    history: list[dict]
    best: float
    best_epoch: int
    baselines: dict[str, dict[str, float]] = field(default_factory=dict)
    epoch_seconds: list[float] = field(default_factory=list)
    folder: Path | None = None
    rank: int = 0


def _checkpoint_state(decoder, refine, optimizer, config, epoch, step, best, best_epoch, history, metrics):
    return {"decoder": decoder.describe(), "model": decoder.state_dict(),
            "refine": None if refine is None else refine.state_dict(),
            "optimizer": optimizer.state_dict(), "epoch": epoch, "step": step, "best": best,
            "best_epoch": best_epoch, "history": history, "config": config.to_dict(),
            "metrics": metrics}  # fmt: skip


def make_optimizer(decoder: Decoder, refine, config: TrainConfig) -> torch.optim.Optimizer:
    """Adam: the decoder at ``config.lr``; a pose refinement's root and rotation
    corrections at their own rates (mm and radians per step)."""
    groups = [{"params": list(decoder.parameters()), "lr": config.lr}]
    if refine is not None:
        groups.append({"params": [refine.root], "lr": config.refine_lr_root})
        if refine.rotation is not None:
            groups.append({"params": [refine.rotation], "lr": config.refine_lr_rotation})
    return torch.optim.Adam(groups)


def fit(decoder: Decoder, source, objective, config: TrainConfig, out: str | os.PathLike | None, *,
        val_source=None, val_objective=None, baselines: dict[str, Decoder] | None = None,
        resume: str | os.PathLike | None = None, quiet: bool = False, dist: Dist | None = None,
        val_key: str | None = None) -> FitResult:
    """Train ``decoder`` in place (see the module docstring).

    Args:
        decoder: the model (its device is set here from ``config.device``).
        source, objective: training data and per-item loss terms (weights in
            ``objective.weights``).
        config: epochs, lr, batch size, repeats, views, seed, device, ...
        out: the run folder (None: nothing written, no checkpoints).
        val_source, val_objective: validation data (fixed views) and its terms; the first
            of ``val_objective.names`` (or ``val_key``) picks the best checkpoint.
        baselines: decoders evaluated once on the validation data (e.g. LBS only; the
            untrained decoder is within a hair of it, so epoch 0 is not validated).
        resume: a checkpoint to continue from (``out/checkpoints/last.pt`` usually).
        quiet: no progress bar.
        dist: the process group (default: from the environment, see :func:`init_distributed`).
    """
    dist = dist or init_distributed(config.device)
    device = resolve_device(config.device, dist.local_rank)
    if config.threads:
        torch.set_num_threads(config.threads)
    elif dist.world > 1 and device.type == "cpu":
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // int(os.environ.get("LOCAL_WORLD_SIZE", dist.world))))
    torch.manual_seed(config.seed)
    out = None if out is None else Path(out)
    decoder.to(device).train()
    refine = None
    if config.refine_pose != "none":
        refine = PoseRefinement(source.n_frames, config.refine_pose, decoder.n_joints,
                                joints=skinned_joints(decoder.weights)).to(device)
    if refine is not None and config.epochs * config.repeats < REFINE_MIN_VISITS and dist.rank == 0:
        log.warning("refine_pose=%r with each frame seen %d times (epochs x repeats): Adam's "
                    "momentum moves a frame's correction long after the frame has left the batch, "
                    "and nothing pulls it back. Refinement suits a small selection seen often (the "
                    "paper's 24 poses x 3 repeats x 25 epochs); consider refine_pose='none'",
                    config.refine_pose, config.epochs * config.repeats)  # fmt: skip
    model = RefinedDecoder(decoder, refine, offsets=config.w_pose_offset > 0, tangential=config.w_tangential > 0)
    priors = {k: w for k, w in (("offset", config.w_pose_offset), ("tangential", config.w_tangential)) if w > 0}
    weights = {**objective.weights, **priors}
    train_names = list(objective.names) + list(priors)  # the logged per-step terms
    if dist.world > 1:
        model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)
    optimizer = make_optimizer(decoder, refine, config)
    val_key = val_key or (val_objective.names[0] if val_objective is not None else None)

    start_epoch, step, best, best_epoch, history = 0, 0, math.inf, -1, []
    if resume is not None:
        state = load_checkpoint(resume)
        try:
            decoder.load_state_dict(state["model"])
            if (refine is None) != (state.get("refine") is None):
                raise ValueError("refine_pose differs from the checkpoint's")
            if refine is not None:
                refine.load_state_dict(state["refine"])
            optimizer.load_state_dict(state["optimizer"])
        except (RuntimeError, ValueError, KeyError) as e:
            raise CheckpointError(f"does not fit this model ({str(e).splitlines()[0][:160]})", resume) from None
        start_epoch, step = int(state["epoch"]), int(state["step"])
        best, best_epoch = float(state["best"]), int(state["best_epoch"])
        history = list(state.get("history", []))
    if out is not None:
        (out / "checkpoints").mkdir(parents=True, exist_ok=True)

    base_vals: dict[str, dict[str, float]] = dict(state.get("baselines", {})) if resume is not None else {}
    if val_source is not None:
        for name, dec in (baselines or {}).items():
            if name not in base_vals:
                dec.to(device)
                base_vals[name] = evaluate(dec, val_source, val_objective, dist, config.batch_size)
    base_cols = {f"baseline_{n}_{k}": x for n, terms in base_vals.items() for k, x in terms.items()}

    steplog = None
    if out is not None and dist.main:
        steplog = StepLog(out / "log.csv", train_names, start_epoch + 1 if resume else 0)

    from tqdm.auto import tqdm

    epoch_seconds = [r["seconds"] for r in history if "seconds" in r]
    plans = [epoch_batches(source.n_frames, config.repeats, config.batch_size, config.seed, e, dist.world)
             for e in range(start_epoch, config.epochs)]
    total_steps = sum(len(p) for p in plans)
    bar = tqdm(total=total_steps, disable=quiet or not dist.main, dynamic_ncols=True, unit="step",
               desc=f"train {start_epoch + 1}/{config.epochs}")
    try:
        for epoch, plan in zip(range(start_epoch, config.epochs), plans, strict=True):
            t0 = time.perf_counter()
            running: dict[str, float] = {}
            n_items = 0
            warmup = epoch < config.refine_warmup  # only the poses learn (TrainConfig.refine_warmup)
            frozen = list(decoder.parameters()) if warmup else None
            bar.set_description(f"epoch {epoch + 1}/{config.epochs}" + (" (pose warm-up)" if warmup else ""))
            for b, items in enumerate(plan):
                ts = time.perf_counter()
                sl = shard(items, dist.rank, dist.world)
                mine = items[sl]
                views = [item_views(config.seed, epoch, b, sl.start + s, source.n_views(int(f)), config.views)
                         for s, f in enumerate(mine)]
                batch = source.batch(mine, views, device, decoder.template.dtype)
                out_terms = train_step(model, optimizer, batch, objective, len(items), dist.world, weights,
                                       frozen)
                names = list(out_terms)
                sums = dist.all_sum(torch.stack([out_terms[k].double().sum() for k in names]))
                means = {k: float(v) / len(items) for k, v in zip(names, sums.tolist(), strict=True)}
                step += 1
                n_items += len(items)
                for k, v in means.items():
                    running[k] = running.get(k, 0.0) + v * len(items)
                if steplog is not None:
                    steplog.write({"epoch": epoch + 1, "step": step, "items": len(items), **means,
                                   "lr": optimizer.param_groups[0]["lr"], "seconds": time.perf_counter() - ts})
                bar.set_postfix({k: f"{v:.4g}" for k, v in means.items()}, refresh=False)
                bar.update(1)
            row = {"epoch": epoch + 1, "train_loss": running.get("loss", 0.0) / max(n_items, 1)}
            for k in train_names:
                row[f"train_{k}"] = running.get(k, 0.0) / max(n_items, 1)
            if val_source is not None:
                v = evaluate(decoder, val_source, val_objective, dist, config.batch_size)
                row.update({f"val_{k}": x for k, x in v.items()})
                improved = v[val_key] < best
            else:
                improved = row["train_loss"] < best
            if refine is not None:
                row.update({f"refine_{k}": x for k, x in refine.summary().items()})
            row["seconds"] = time.perf_counter() - t0
            epoch_seconds.append(row["seconds"])
            history.append(row)
            if improved:
                best, best_epoch = (v[val_key] if val_source is not None else row["train_loss"]), epoch + 1
            if not quiet and dist.main:
                msg = " ".join(f"{k}={x:.4g}" for k, x in row.items() if k not in ("epoch",))
                bar.write(f"epoch {epoch + 1}: {msg}" + (" (best)" if improved else ""))
            if out is not None and dist.main:
                metrics = {k: x for k, x in row.items() if k != "epoch"}
                state = _checkpoint_state(decoder, refine, optimizer, config, epoch + 1, step, best, best_epoch,
                                          history, metrics)
                state["baselines"] = base_vals
                if improved:
                    save_checkpoint(out / "checkpoints" / "best.pt", state)
                if (epoch + 1) % config.checkpoint_every == 0 or epoch + 1 == config.epochs:
                    save_checkpoint(out / "checkpoints" / "last.pt", state)
                write_val_csv(out / "val.csv", [{**r, **base_cols} for r in history])
                if val_source is not None:
                    second = next((k for k in val_objective.names if k != val_key), None)
                    plot_curve(out / "val_curve.png", history, f"val_{val_key}",
                               {f"{n} baseline": t[val_key] for n, t in base_vals.items()},
                               title=f"validation on {val_source.n_frames} held-out frames x 4 fixed views",
                               second=None if second is None else f"val_{second}",
                               second_baselines={f"{n} baseline": t[second] for n, t in base_vals.items()
                                                 if second in t})
                if (out / "run.json").exists():
                    update_run_json(out, progress={"epoch": epoch + 1, "epochs": config.epochs,
                                                   "step": step, "best": best, "best_epoch": best_epoch,
                                                   "seconds_per_epoch": epoch_seconds,
                                                   "baselines": base_vals})
            dist.barrier()
    finally:
        bar.close()
        if steplog is not None:
            steplog.close()
    return FitResult(history=history, best=best, best_epoch=best_epoch, baselines=base_vals,
                     epoch_seconds=epoch_seconds, folder=out, rank=dist.rank)


# ------------------------------------------------------------------ from a subject
def train(subject: str | os.PathLike, config: TrainConfig | None = None, out: str | os.PathLike | None = None,
          *, resume: bool | str | os.PathLike = False, overwrite: bool = False, quiet: bool = False,
          given: GivenSettings | None = None) -> FitResult:
    """Train a decoder on a subject folder (curated: ``selection.json`` and ``views/``).

    Args:
        subject: the subject folder.
        config: settings (default: the paper's configuration).
        out: the run folder (default ``runs/<subject name>``).
        resume: ``True`` continues from ``out/checkpoints/last.pt``; a path continues from
            that checkpoint. The run's saved settings are used: a setting given (in
            ``given``, or every field of ``config``) must equal the run's, but for those of
            :data:`~dhmlite.model.config.RESUME_MAY_CHANGE` (``epochs`` raised extends the
            run, and run.json says so); a conflict raises :class:`InputError`.
        overwrite: replace an existing run in ``out`` instead of refusing.
        quiet: no progress bar.
        given: the settings a command line gave (:func:`~dhmlite.model.config.given_settings`),
            applied over ``config`` (or, with ``resume``, over the run's).
    """
    subject = Path(subject)
    out = Path(out) if out is not None else Path("runs") / subject.resolve().name
    ckpt, done = None, 0  # the checkpoint resumed from, and its epochs
    if resume:
        ckpt = out / "checkpoints" / "last.pt" if resume is True else Path(resume)
        meta = read_run_json(out)
        saved = TrainConfig(**{k: v for k, v in meta["config"].items()})
        layers = (GivenSettings.of(config).layers if config is not None else ()) + (given.layers if given else ())
        config = GivenSettings(layers).resume(saved)
        done = int(load_checkpoint(ckpt)["epoch"])  # fail early, with the file's name, if it is corrupt
    else:
        config = (given or GivenSettings()).apply(config)
        if (out / "checkpoints").is_dir() and any((out / "checkpoints").glob("*.pt")) and not overwrite:
            raise InputError("already holds a run: continue it with --resume, or pass --overwrite "
                             "(or choose another --out)", out)
    dist = init_distributed(config.device)
    if dist.main and resume and config != saved:
        update_run_json(out, config=config.to_dict())  # an extended run says so for the next --resume
    setup = data.prepare(subject, config, quiet=quiet or not dist.main, run=out)
    decoder = setup.decoder
    if dist.main and not resume:
        create_run_folder(out, config=config.to_dict(), subject=str(subject.resolve()), decoder=decoder,
                          extra={"train_frames": setup.train_ids, "val_frames": setup.val_ids,
                                 "world_size": dist.world, "views_source": setup.notes},
                          pose_library=setup.pose_library)
    dist.barrier()
    baselines = {"lbs": lbs_baseline(decoder, skinning="lbs")}
    args = dict(val_source=setup.val_source, val_objective=setup.val_objective, baselines=baselines, quiet=quiet,
                dist=dist)
    try:
        k = config.reregister_epoch
        if k and k < config.epochs and config.pose_init == "scan":  # to epoch k, register again, train on
            cache = out / data.REREGISTERED_POSES
            if done < k:
                fit(decoder, setup.source, setup.objective, dataclasses.replace(config, epochs=k), out,
                    resume=ckpt, **args)
                q, root = data.reregistered_poses(setup.source.subject, setup.train_ids, decoder,
                                                  setup.source.q, setup.source.root, cache,
                                                  quiet=quiet or not dist.main,
                                                  **data.registration_options(config))  # fmt: skip
                ckpt = out / "checkpoints" / "last.pt"
            else:
                q, root = data.read_reregistered_poses(cache, setup.train_ids)
            setup.source.q, setup.source.root = q.to(setup.source.q.dtype), root.to(setup.source.root.dtype)
        return fit(decoder, setup.source, setup.objective, config, out, resume=ckpt, **args)
    finally:
        if dist.world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


__all__ = [
    "Dist", "FitResult", "compare_decoders", "compare_runs", "comparison_table", "epoch_batches", "evaluate", "fit", "init_distributed", "make_optimizer",
    "item_views", "plot_curve", "resolve_device", "shard", "total_loss", "train", "train_step",
]  # fmt: skip
