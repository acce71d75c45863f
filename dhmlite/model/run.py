"""Run folders, checkpoints and :func:`load_run`.

A run folder (written by ``train``)::

    RUN/
      run.json             format, code version (dhmlite.__version__, git commit), subject,
                           the decoder's description, created/updated times, progress
      config.toml          the resolved training settings (with the code version on top)
      bone_lengths.npy     (22,) mm, the subject's mean bone lengths (for the pose solver)
      pose_library.npy     (N, 21, 3) mm, the training frames' keypoints: the fitted pose
                           solve fills a frame's missing keypoints from the nearest of them
      template/            the re-proportioned template, DeepHandMesh hand_model layout
      checkpoints/last.pt  end of the latest finished epoch (what --resume continues)
      checkpoints/best.pt  the epoch with the lowest validation loss so far
      log.csv              one row per optimisation step: every loss term
      val.csv              one row per epoch: validation losses (and the LBS-only baseline)
      val_curve.png        the validation curve

Checkpoints are written to a temporary name, read back to check they load, and only then
renamed into place, so a crash or a full disk never replaces a good checkpoint with a
broken one. A checkpoint that does not load raises :class:`~dhmlite.errors.CheckpointError`.
"""

from __future__ import annotations

import os
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from dhmlite import __version__
from dhmlite.errors import CheckpointError, InputError
from dhmlite.io.atomic import atomic_path, write_json
from dhmlite.io.files import read_json
from dhmlite.io.hand_model import save_hand_model
from dhmlite.model.config import TrainConfig, save_config
from dhmlite.model.decoder import Decoder
from dhmlite.rig.hand import HandModel

RUN_FORMAT = "dhmlite-run"
CHECKPOINT_FORMAT = "dhmlite-checkpoint"
RUN_JSON = "run.json"
POSE_LIBRARY = "pose_library.npy"
CHECKPOINTS = ("best", "last")


def code_version() -> dict:
    """``{"dhmlite": __version__, "git_commit": sha or None, "git_dirty": bool or None}``."""
    out = {"dhmlite": __version__, "git_commit": None, "git_dirty": None}
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                             text=True, timeout=5)
        if sha.returncode == 0:
            out["git_commit"] = sha.stdout.strip()
            st = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "."],
                                cwd=here.parent, capture_output=True, text=True, timeout=5)
            out["git_dirty"] = bool(st.stdout.strip()) if st.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        pass
    return out


# ------------------------------------------------------------------ checkpoints
def save_checkpoint(path: str | os.PathLike, state: dict) -> None:
    """``torch.save(state)`` atomically; the file is read back before it replaces ``path``."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save({"format": CHECKPOINT_FORMAT, **state}, tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        _read_checkpoint(tmp, shown=path)  # never rename a file that does not load


def _read_checkpoint(path: Path, shown: Path | None = None) -> dict:
    shown = shown or path
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError("checkpoint not found", shown) from None
    except Exception as e:  # truncated zip, pickle errors, bit rot: all mean "corrupt"
        import zipfile

        why = ("not a torch archive: truncated or overwritten" if not zipfile.is_zipfile(path)
               else f"{type(e).__name__}: {str(e).splitlines()[0][:100]}")
        raise CheckpointError(f"corrupt or incomplete checkpoint ({why})", shown) from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError("not a dhmlite checkpoint", shown)
    for key in ("decoder", "model", "epoch"):
        if key not in state:
            raise CheckpointError(f"checkpoint lacks {key!r}", shown)
    return state


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` (on the CPU).

    Raises :class:`CheckpointError` (naming the file, and the run's other checkpoint when
    there is one) if it is missing, truncated or not a dhmlite checkpoint.
    """
    path = Path(path)
    try:
        return _read_checkpoint(path)
    except CheckpointError as e:
        others = [path.parent / f"{n}.pt" for n in CHECKPOINTS if (path.parent / f"{n}.pt") != path]
        good = [str(o) for o in others if o.exists()]
        if good:
            raise CheckpointError(f"{e.detail}; the run's other checkpoint is {good[0]}", path) from None
        raise


# ------------------------------------------------------------------ run folders
@dataclass
class Run:
    """A trained (or training) run folder, opened by :func:`open_run`.

    Attributes:
        folder: the run folder.
        decoder: the decoder of the chosen checkpoint, in eval mode, on the CPU.
        bone_lengths: ``(22,)`` mm, the subject's mean bone lengths (give them to
            :func:`dhmlite.model.keypoints_to_pose` so poses match the decoder's template).
        hand: the decoder's template (re-proportioned to ``bone_lengths``).
        config: the training settings (a dict of :class:`~dhmlite.model.config.TrainConfig`).
        meta: ``run.json``.
        checkpoint: which checkpoint was loaded (path), its ``epoch`` and ``metrics``.
        pose_library: ``(N, 21, 3)`` mm, the subject's training keypoints
            (``pose_library.npy``; None in a run written before it existed): give it to
            ``PoseSolver(library=...)`` or :attr:`dhmlite.runtime.FastDecoder.pose_library`.
    """

    folder: Path
    decoder: Decoder
    bone_lengths: np.ndarray
    hand: HandModel
    config: dict
    meta: dict
    checkpoint: Path
    epoch: int
    metrics: dict = field(default_factory=dict)
    pose_library: np.ndarray | None = None


def read_run_json(folder: str | os.PathLike) -> dict:
    path = Path(folder) / RUN_JSON
    if not path.exists():
        raise InputError("not a run folder (no run.json; `train SUBJECT --out RUN` makes one)", folder)
    meta = read_json(path, error=CheckpointError)
    if not isinstance(meta, dict) or meta.get("format") != RUN_FORMAT:
        raise CheckpointError(f"not a dhmlite run (format {meta.get('format')!r})", path)
    return meta


def run_folder(run: str | os.PathLike) -> Path:
    """The run folder of ``run``: itself, or the folder a checkpoint ``.pt`` belongs to
    (``RUN/checkpoints/best.pt`` -> ``RUN``; a loose ``X/y.pt`` -> ``X``)."""
    p = Path(run)
    if p.is_file() or p.suffix == ".pt":
        return p.parent.parent if p.parent.name == "checkpoints" else p.parent
    return p


def _checkpoint_path(run: str | os.PathLike, which: str) -> tuple[Path, Path]:
    p = Path(run)
    if p.is_file() or p.suffix == ".pt":
        return run_folder(p), p
    if not p.is_dir():
        raise InputError("run folder not found", p)
    if which not in CHECKPOINTS:
        raise InputError(f"expected one of {CHECKPOINTS}, got {which!r}", "checkpoint")
    ck = p / "checkpoints" / f"{which}.pt"
    if not ck.exists():
        other = [n for n in CHECKPOINTS if (p / "checkpoints" / f"{n}.pt").exists()]
        if not other:
            raise CheckpointError("no checkpoint in this run yet (has an epoch finished?)", p)
        ck = p / "checkpoints" / f"{other[0]}.pt"
    return p, ck


def open_run(run: str | os.PathLike, which: str = "best") -> Run:
    """Open a run folder (or one of its ``.pt`` files): decoder, bone lengths, template,
    settings. ``which``: ``"best"`` (lowest validation loss; falls back to ``"last"``)."""
    folder, ck = _checkpoint_path(run, which)
    state = load_checkpoint(ck)
    try:
        decoder = Decoder.from_state(state["decoder"], state["model"])
    except InputError as e:
        raise CheckpointError(e.detail, ck) from None
    meta = read_run_json(folder) if (folder / RUN_JSON).exists() else {}
    decoder.eval()
    bl = decoder.bone_lengths.double().numpy().copy()
    return Run(folder=folder, decoder=decoder, bone_lengths=bl, hand=decoder.hand(),
               config=dict(state.get("config", meta.get("config", {}))), meta=meta, checkpoint=ck,
               epoch=int(state["epoch"]), metrics=dict(state.get("metrics", {})),
               pose_library=read_pose_library(folder))  # fmt: skip


def read_pose_library(folder: str | os.PathLike) -> np.ndarray | None:
    """A run's ``pose_library.npy`` ``(N, 21, 3)`` mm, or None where it has none."""
    path = Path(folder) / POSE_LIBRARY
    if not path.exists():
        return None
    try:
        lib = np.load(path)
    except (OSError, ValueError) as e:
        raise CheckpointError(f"unreadable ({e})", path) from None
    if lib.ndim != 3 or lib.shape[1:] != (21, 3) or not np.isfinite(lib).all():
        raise CheckpointError(f"expected finite (N, 21, 3) keypoints, got shape {lib.shape}", path)
    return lib


def load_run(run: str | os.PathLike, which: str = "best") -> Decoder:
    """The trained :class:`Decoder` of a run folder (eval mode, CPU, float32).

    ``decoder.bone_lengths`` holds the subject's mean bone lengths the decoder's template
    was built from: pass them to :func:`dhmlite.model.keypoints_to_pose` so that poses
    solved from keypoints match it. :func:`open_run` gives the settings and metrics too.
    """
    return open_run(run, which).decoder


def create_run_folder(folder: str | os.PathLike, *, config: dict, subject: str, decoder: Decoder,
                      extra: dict | None = None, pose_library: np.ndarray | None = None) -> dict:
    """Write ``run.json``, ``config.toml``, ``bone_lengths.npy``, ``template/`` and, where
    given, ``pose_library.npy`` (atomically)."""
    folder = Path(folder)
    (folder / "checkpoints").mkdir(parents=True, exist_ok=True)
    version = code_version()
    now = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    meta = {"format": RUN_FORMAT, "version": 1, "code": version, "subject": str(subject),
            "created": now, "updated": now, "decoder": decoder.describe(), "config": config,
            **(extra or {})}  # fmt: skip
    write_json(folder / RUN_JSON, meta)
    save_config(TrainConfig(**config), folder / "config.toml",
                header={"dhmlite": version["dhmlite"], "git_commit": version["git_commit"],
                        "git_dirty": version["git_dirty"], "subject": subject, "created": now})
    with atomic_path(folder / "bone_lengths.npy") as tmp, open(tmp, "wb") as f:
        np.save(f, decoder.bone_lengths.detach().cpu().double().numpy())
    if pose_library is not None and len(pose_library):
        with atomic_path(folder / POSE_LIBRARY) as tmp, open(tmp, "wb") as f:
            np.save(f, np.asarray(pose_library, dtype=np.float32))
    save_hand_model(decoder.hand(), folder / "template")
    return meta


def update_run_json(folder: str | os.PathLike, **changes) -> dict:
    meta = read_run_json(folder)
    meta.update(changes, updated=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    write_json(Path(folder) / RUN_JSON, meta)
    return meta
