"""Evaluation of a trained run on a subject's test frames, the paper's protocol.

Every test frame (the studio's rest -> pose -> rest sequences) is posed from its
keypoints by the run's pose solver, exactly as a user's decode would be
(``PoseSolver(run.hand)(keypoints, run.bone_lengths)``, never the true rotations), decoded,
rendered from the frame's 4 fixed views of the view bank (top, bottom, left, right;
``views/<id>.npz``), and compared with the ground-truth depth by L_DM, the training loss
(:func:`dhmlite.model.losses.depth_loss`: smooth-L1 over the pixels where either map is
foreground, forearm removed by the wrist mask, mean over all pixels of a map). The same is
done for the paper's baseline, the template posed by LBS alone (:func:`paper_baseline`: the
subject's template re-proportioned to its keypoints' mean bone lengths, LBS, no
correctives, its poses solved from the same keypoints by the same solver), which needs no
training and shows what the whole method bought (the run's skeleton fit and skinning
included, where it uses them).

Where the subject has true meshes (``truth/meshes/<id>.ply``, the template's topology),
the vertex error (Euclidean distance of each predicted vertex to its true position, mm)
is measured too. Where it also has the true poses (``truth/poses.npz``, the studio's), the
model and the baseline are decoded at those poses as well, and both the vertex error and
the symmetric surface distance to the truth (:func:`dhmlite.surface.surface_distances`:
points sampled evenly on each surface, a fixed number with a fixed seed, exact distances
to the other mesh's triangles, the two directed means averaged) are measured there: the
shape error without the keypoints' noise, the latter blind to vertices sliding along the
skin.

:func:`evaluate_run` writes to ``OUT`` (default ``RUN/eval``):

- ``metrics.json`` (keys in :data:`METRIC_KEYS`), ``frames.csv`` (one row per test
  frame: per-view losses, vertex errors, for the model and the baseline),
- ``eval_per_frame.png`` (the paper's Figure 4: loss per frame, the 4 best frames by green
  vertical lines, the 4 worst by red, the mean in the title; the LBS baseline dashed),
- ``eval_depth_grid.png`` (Figure 5: ground truth, model, difference, LBS, difference,
  colourised, for the 4 best and the 4 worst frames),
- ``eval_vertex_error.png`` (per-vertex mean error on the template, seen from four sides,
  the model beside the baseline, one colour scale),
- ``report.md`` (the numbers and the figures).

Pure functions do the work (:func:`test_poses`, :func:`fixed_view_losses`,
:func:`vertex_errors`, :func:`decode_times`, :func:`render_values`); the figures and
the report are built from their outputs.
"""

from __future__ import annotations

import csv
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from dhmlite import __version__
from dhmlite.checks import check_shape
from dhmlite.errors import InputError
from dhmlite.io import load_subject
from dhmlite.io.atomic import atomic_open, atomic_path, write_json
from dhmlite.io.meshes import load_mesh
from dhmlite.model.config import TrainConfig
from dhmlite.model.data import subject_template, subsample_cameras, true_poses, wrist_kernel
from dhmlite.model.decoder import lbs_baseline
from dhmlite.model.losses import DepthLossSettings, depth_loss, masked_ground_truth
from dhmlite.model.run import open_run
from dhmlite.pose.solver import PoseSolver
from dhmlite.render.cameras import FIXED_VIEWS, Framing, fixed_directions, frame_cameras, hand_axes
from dhmlite.render.diff import render_depth
from dhmlite.render.raycast import raycast_depth
from dhmlite.render.viewbank import load_views
from dhmlite.rig.hand import KEYPOINT_TO_JOINT
from dhmlite.runtime.fast import FastDecoder

log = logging.getLogger(__name__)

#: Every key of ``metrics.json`` and what it holds (the report prints this table).
METRIC_KEYS: dict[str, str] = {
    "n_test_frames": "test frames evaluated (all of the subject's 'test' split)",
    "views": "the fixed views each frame is scored on (the view bank's, in order)",
    "image_size": "[H, W] of the depth maps scored (the view bank's size / stride)",
    "test_depth_loss": "L_DM of the model, mean over test frames and the 4 views (the training loss: "
                       "smooth-L1, mm, union of silhouettes, wrist-masked, mean over all pixels)",
    "test_depth_loss_median": "median over test frames of the per-frame L_DM (mean of its 4 views)",
    "test_depth_loss_per_view": "{view: L_DM of the model, mean over test frames}",
    "test_vertex_error_mm_mean": "mean distance of predicted to true vertices, mm, over all test "
                                 "frames and vertices (null without truth meshes)",
    "test_vertex_error_mm_median": "median of the same distances, mm",
    "test_vertex_error_mm_max": "largest of the same distances, mm",
    "test_vertex_error_mm_p95": "95th percentile of the same distances, mm",
    "baseline_lbs_depth_loss": "L_DM of the template posed by LBS alone (no correctives, same poses)",
    "baseline_lbs_depth_loss_median": "median per-frame L_DM of the LBS baseline",
    "baseline_lbs_depth_loss_per_view": "{view: L_DM of the LBS baseline}",
    "baseline_lbs_vertex_error_mm_mean": "mean vertex error of the LBS baseline, mm",
    "baseline_lbs_vertex_error_mm_median": "median vertex error of the LBS baseline, mm",
    "baseline_lbs_vertex_error_mm_max": "largest vertex error of the LBS baseline, mm",
    "baseline_lbs_vertex_error_mm_p95": "95th percentile vertex error of the LBS baseline, mm",
    "test_vertex_error_true_pose_mm_mean": "mean vertex error of the model decoded at the true poses "
                                           "(truth/poses.npz, the studio's) instead of the keypoint-solved "
                                           "ones: the shape error, without the keypoints' noise (null "
                                           "without true poses)",
    "baseline_lbs_vertex_error_true_pose_mm_mean": "the same for the LBS baseline",
    "test_vertex_error_true_pose_mm_per_frame": "{frame id: the model's mean vertex error at the true pose, mm}",
    "baseline_lbs_vertex_error_true_pose_mm_per_frame": "{frame id: the LBS baseline's mean vertex error at "
                                                        "the true pose, mm}",
    "test_surface_distance_true_pose_mm_mean": "symmetric surface-to-surface distance of the model to the truth "
                                               "at the true poses, mm, mean over test frames: per frame, the "
                                               "mean of the two directed mean point-to-triangle distances of "
                                               "points sampled evenly on each surface (dhmlite.surface; null "
                                               "without true poses)",
    "test_surface_distance_true_pose_mm_max": "the largest per-frame surface distance of the model, mm",
    "test_surface_distance_true_pose_mm_per_frame": "{frame id: the model's surface distance at the true pose, mm}",
    "baseline_lbs_surface_distance_true_pose_mm_mean": "the same mean for the LBS baseline",
    "baseline_lbs_surface_distance_true_pose_mm_max": "the largest per-frame surface distance of the LBS baseline",
    "baseline_lbs_surface_distance_true_pose_mm_per_frame": "{frame id: the LBS baseline's surface distance, mm}",
    "surface_distance_points": "points sampled on each surface per frame (EvalSettings.surface_points; seed 0 "
                               "for the prediction, 1 for the truth)",
    "surface_distance_seconds": "wall time of the surface distances (all frames, both meshes)",
    "test_vertex_error_pose_region_mm_mean": "the same mean at the true poses, over only the vertices "
                                             "(of each frame) that the truth's pose effects move more "
                                             "than 1 mm: where the pose corrective has work to do "
                                             "(dhmlite.synth.gap.pose_effects; null without the "
                                             "studio's truth/rest.ply)",
    "baseline_lbs_vertex_error_pose_region_mm_mean": "the same for the LBS baseline",
    "pose_region_fraction": "the fraction of vertices of all test frames in that region",
    "depth_loss_reduction_pct": "100 (1 - test_depth_loss / baseline_lbs_depth_loss)",
    "vertex_error_reduction_pct": "100 (1 - test_vertex_error_mm_mean / baseline_lbs_vertex_error_mm_mean)",
    "decode_ms_median": "median wall time of one decode on the runtime a user deploys "
                        "(dhmlite.runtime.FastDecoder, fp32, batch 1, poses -> mesh, this machine), ms",
    "decode_ms_p90": "90th percentile of the same, ms",
    "baseline_lbs_decode_ms_median": "median decode time of the LBS baseline, ms",
    "pose_solve_ms_median": "median time of the pose solver (21 keypoints -> 22 rotations, batch 1; the method "
                            "of settings.pose_solve), ms",
    "best_frames": "ids of the 4 frames with the lowest model L_DM (green in the figures)",
    "worst_frames": "ids of the 4 frames with the highest model L_DM (red in the figures)",
    "run": "the run folder", "checkpoint": "the checkpoint evaluated", "epoch": "its epoch",
    "subject": "the subject folder", "settings": "the EvalSettings used", "seconds": "evaluation wall time",
    "dhmlite": "the dhmlite version",
}  # fmt: skip

FIGURES = ("eval_per_frame.png", "eval_depth_grid.png", "eval_vertex_error.png")


@dataclass(frozen=True)
class EvalSettings:
    """How :func:`evaluate_run` scores a run.

    Attributes:
        stride: use every ``stride``-th pixel of the view bank's maps (1: full size, the
            protocol; the intrinsics are scaled to match exactly).
        batch_size: frames decoded and rendered at a time.
        n_marked: how many best and worst frames the figures mark (the paper: 4).
        timing_frames: how many decodes to time (0: none), after ``warmup``.
        warmup: untimed decodes first.
        device: where to decode (``"cpu"``, ``"cuda"``...); visibility is cast on the CPU.
        which: the run's checkpoint, ``"best"`` or ``"last"``.
        figures: draw the figures (False: metrics only, e.g. for experiments' sweeps).
        antialias: blend silhouette pixels when rendering the predictions, as training does
            (default); False gives plain ray-cast depth, equal to Open3D's.
        surface_points: points sampled on each surface for the surface distance at the
            true poses (fixed seeds; the standard error of a frame's mean is well under
            0.05 mm at 5000). 0: not measured.
        pose_solve: how the test frames' keypoints are solved to poses, the
            :class:`~dhmlite.pose.solver.PoseSolver` method: ``"fit"`` (default, as ``decode``
            solves: least squares with joint limits on top of the closed form) or ``"closed"``
            (the paper's closed form).
    """

    stride: int = 1
    batch_size: int = 8
    n_marked: int = 4
    timing_frames: int = 64
    warmup: int = 5
    device: str = "cpu"
    which: str = "best"
    figures: bool = True
    antialias: bool = True
    surface_points: int = 5000
    pose_solve: str = "fit"

    def __post_init__(self):
        from dhmlite.pose import POSE_METHODS

        if self.pose_solve not in POSE_METHODS:
            raise InputError(f"expected one of {POSE_METHODS}, got {self.pose_solve!r}", "pose_solve")
        for name, lo in (("stride", 1), ("batch_size", 1), ("n_marked", 1), ("timing_frames", 0),
                         ("warmup", 0), ("surface_points", 0)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise InputError(f"expected an integer >= {lo}, got {v!r}", name)


# ------------------------------------------------------------------ poses
def test_frames(subject) -> list:
    """The subject's test frames in manifest order (raises if there are none)."""
    frames = subject.split("test")
    if not frames:
        raise InputError("has no test frames (split 'test' in manifest.json): nothing to evaluate on",
                         subject.root / "manifest.json")
    bad = [f.id for f in frames if not bool(np.all(f.valid))]
    if bad:
        raise InputError(f"test frame(s) {bad[:3]} lack valid keypoints (all 21 are needed to pose them)",
                         subject.root)
    return frames


def test_poses(frames, hand, bone_lengths, solver=None, method: str = "closed") -> tuple[torch.Tensor, torch.Tensor]:
    """Poses of ``frames`` from their keypoints, as a user's decode solves them.

    Args:
        frames: :class:`dhmlite.io.Frame` list.
        hand: the decoder's template (``run.hand``); its bind frames define the rotations.
        bone_lengths: ``(22,)`` mm, the run's (``run.bone_lengths``).
        solver: optional prebuilt :class:`dhmlite.pose.solver.PoseSolver` of ``hand``.
        method: the solver's method where ``solver`` is None (``"closed"`` or ``"fit"``).

    Returns:
        ``quaternions (N, 22, 4)`` float64 (w, x, y, z) and ``root (N, 3)`` float64 mm.
    """
    solver = solver or PoseSolver(hand, dtype=torch.float64, method=method)
    kp = torch.as_tensor(np.stack([f.keypoints for f in frames]), dtype=torch.float64)
    pose = solver(kp, torch.as_tensor(np.asarray(bone_lengths), dtype=torch.float64))
    return pose.quaternions, pose.root


# ------------------------------------------------------------------ depth
def paper_depth_settings(stride: int = 1):
    """The paper's L_DM settings, whatever a run was trained with: union of silhouettes,
    wrist mask (13 x 13 on the view bank's pixels, scaled down for a ``stride`` as the
    trainer scales it), per-map mean (``reduction="none"`` gives one value per map)."""
    return DepthLossSettings(mask="union", wrist=True, kernel=wrist_kernel(TrainConfig().wrist_kernel, stride),
                             reduction="none")


def per_map_depth_loss(pred: torch.Tensor, gt: torch.Tensor, stride: int = 1) -> torch.Tensor:
    """L_DM of each map: ``pred, gt (B, N, H, W)`` mm (0 = background) -> ``(B, N)``.

    Each value is :func:`dhmlite.model.losses.depth_loss` of one map alone (the training
    loss, :func:`paper_depth_settings`; ``stride``: the maps' subsampling of the view bank);
    the mean over a frame's ``N`` maps is the value the trainer's validation reports.
    """
    B, N, H, W = check_shape(pred, ("B", "N", "H", "W"), "pred").values()
    check_shape(gt, (B, N, H, W), "gt")
    flat = depth_loss(pred.reshape(B * N, 1, H, W), gt.reshape(B * N, 1, H, W), paper_depth_settings(stride))
    return flat.view(B, N)


@dataclass
class FixedViews:
    """The ground-truth fixed views of some frames (from their view banks).

    Attributes:
        depth: ``(N, 4, H, W)`` float32 mm, 0 = background.
        K, R, t: ``(N, 4, 3, 3)``, ``(N, 4, 3, 3)``, ``(N, 4, 3)`` cameras (K scaled to the stride).
        names: the 4 view names.
        stride: the pixel subsampling of the view bank they were read with.
    """

    depth: torch.Tensor
    K: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    names: tuple
    stride: int = 1

    @property
    def size(self) -> tuple[int, int]:
        return int(self.depth.shape[-2]), int(self.depth.shape[-1])


def load_fixed_views(subject, ids, stride: int = 1) -> FixedViews:
    """The 4 fixed views of frames ``ids`` from ``SUBJECT/views/<id>.npz``.

    Raises :class:`InputError` naming the folder when a frame has no view bank, and the
    file when image sizes differ between frames.
    """
    folder = subject.root / "views"
    paths = [folder / f"{i}.npz" for i in ids]
    missing = [p.name for p in paths if not p.exists()]
    if missing:
        raise InputError(f"no view bank for {len(missing)} of {len(paths)} test frame(s) (first: {missing[0]}): "
                         f"run `curate render {subject.root}`", folder)  # fmt: skip
    depth, K, R, t, size = [], [], [], [], None
    for p in paths:
        bank = load_views(p)
        if size is not None and bank.image_size != size:
            raise InputError(f"image size {bank.image_size} differs from the other frames' {size}", p)
        size = bank.image_size
        fx = bank.fixed
        depth.append(bank.depth[fx, ::stride, ::stride])
        K.append(bank.cameras.K[fx])
        R.append(bank.cameras.R[fx])
        t.append(bank.cameras.t[fx])
    K, _, _ = subsample_cameras(np.stack(K), size[0], size[1], stride)
    return FixedViews(torch.as_tensor(np.ascontiguousarray(np.stack(depth))), torch.as_tensor(K),
                      torch.as_tensor(np.stack(R)), torch.as_tensor(np.stack(t)), tuple(FIXED_VIEWS), stride)


def render_fixed(decoder, quaternions, root, views: FixedViews, index, antialias: bool = True) -> torch.Tensor:
    """``(b, 4, H, W)`` depth (mm) of the decoder's meshes for frames ``index``, seen from
    their fixed views (the differentiable renderer, as in training, without autograd)."""
    dev, dt = decoder.template.device, decoder.template.dtype
    idx = torch.as_tensor(np.asarray(index), dtype=torch.long)
    with torch.no_grad():
        verts = decoder(quaternions[idx].to(dev, dt), root[idx].to(dev, dt))
        return render_depth(verts, decoder.faces, views.K[idx].to(dev, dt), views.R[idx].to(dev, dt),
                            views.t[idx].to(dev, dt), *views.size, antialias=antialias).cpu()


def fixed_view_losses(decoder, quaternions, root, views: FixedViews, batch_size: int = 8,
                      progress=None, antialias: bool = True) -> np.ndarray:
    """``(N, 4)`` L_DM of every frame's fixed views (see :func:`per_map_depth_loss`)."""
    out = []
    for s in range(0, len(quaternions), batch_size):
        idx = np.arange(s, min(s + batch_size, len(quaternions)))
        pred = render_fixed(decoder, quaternions, root, views, idx, antialias)
        out.append(per_map_depth_loss(pred.double(), views.depth[idx].double(), views.stride).numpy())
        if progress is not None:
            progress.update(len(idx))
    return np.concatenate(out)


# ------------------------------------------------------------------ vertices
def load_truth_meshes(frames, n_verts: int) -> np.ndarray | None:
    """``(N, V, 3)`` float64 true vertices of ``frames`` (``truth/meshes/<id>.ply``), or
    None if any frame has none or their vertex count is not the template's ``n_verts``."""
    if not all(f.truth is not None and Path(f.truth).exists() for f in frames):
        return None
    meshes = []
    for f in frames:
        v = load_mesh(f.truth)[0]
        if len(v) != n_verts:
            log.warning("%s: %d vertices, the template has %d: no vertex error", f.truth, len(v), n_verts)
            return None
        meshes.append(np.asarray(v, dtype=np.float64))
    return np.stack(meshes)


def load_true_poses(subject, ids) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The true poses of frames ``ids`` (``truth/poses.npz`` of a studio subject:
    ``quaternions (N, 22, 4)``, ``root (N, 3)`` float64), or None where they are not all
    there. They refer to the template's bind orientations, as the solved poses do."""
    try:
        return true_poses(subject, ids)
    except InputError:
        return None


def decode_all(decoder, quaternions, root, batch_size: int = 8) -> np.ndarray:
    """``(N, V, 3)`` float64 mm, the decoder's meshes for all poses (no autograd)."""
    dev, dt = decoder.template.device, decoder.template.dtype
    out = []
    with torch.no_grad():
        for s in range(0, len(quaternions), batch_size):
            sl = slice(s, s + batch_size)
            out.append(decoder(quaternions[sl].to(dev, dt), root[sl].to(dev, dt)).double().cpu().numpy())
    return np.concatenate(out)


def vertex_errors(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``(N, V)`` mm, the distance of each predicted vertex to its true position;
    ``pred, truth (N, V, 3)`` mm in the same topology."""
    check_shape(truth, tuple(pred.shape), "truth")
    return np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(truth, np.float64), axis=-1)


def error_summary(err: np.ndarray) -> dict:
    """``mean``, ``median``, ``max``, ``p95`` of all entries of ``err`` (mm)."""
    return {"mean": float(err.mean()), "median": float(np.median(err)), "max": float(err.max()),
            "p95": float(np.percentile(err, 95))}


# ------------------------------------------------------------------ timing
def decode_times(decoder, quaternions, root, n: int = 64, warmup: int = 5) -> np.ndarray:
    """``(n,)`` ms, wall time of single decodes (batch 1, no autograd) of the first ``n``
    poses (cycled), after ``warmup`` untimed ones. ``decoder``: any module called as
    ``decoder(quaternions (1, J, 4), root (1, 3))`` (evaluate times the fast runtime)."""
    ref = next(iter(decoder.buffers()))
    dev, dt = ref.device, torch.float32
    q, r = quaternions.to(dev, dt), root.to(dev, dt)
    m = len(q)
    out = np.empty(n)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    with torch.inference_mode():
        for k in range(warmup):
            decoder(q[k % m:k % m + 1], r[k % m:k % m + 1])
        for k in range(n):
            i = k % m
            sync()
            t0 = time.perf_counter()
            decoder(q[i:i + 1], r[i:i + 1])
            sync()
            out[k] = (time.perf_counter() - t0) * 1e3
    return out


def pose_solve_times(solver, keypoints: np.ndarray, bone_lengths, n: int = 64, warmup: int = 5) -> np.ndarray:
    """``(n,)`` ms, wall time of the pose solver on one frame's keypoints (float32)."""
    kp = torch.as_tensor(keypoints, dtype=torch.float32)
    bl = torch.as_tensor(np.asarray(bone_lengths), dtype=torch.float32)
    out = np.empty(n)
    for k in range(warmup + n):
        t0 = time.perf_counter()
        solver(kp[k % len(kp)][None], bl)
        if k >= warmup:
            out[k - warmup] = (time.perf_counter() - t0) * 1e3
    return out


# ------------------------------------------------------------------ the result
@dataclass
class Evaluation:
    """What :func:`evaluate_run` measured (also written to ``out``).

    Attributes:
        metrics: the ``metrics.json`` dict (:data:`METRIC_KEYS`).
        ids, sequences: the test frames, in manifest order.
        losses, baseline_losses: ``(N, 4)`` L_DM per frame and fixed view.
        vertex_error, baseline_vertex_error: ``(N, V)`` mm, or None without truth.
        surface_distance: ``{"test": (N,), "baseline_lbs": (N,)}`` mm, the symmetric surface
            distance at the true poses, or None without them.
        out: the output folder; ``report``: its report.md.
    """

    metrics: dict
    ids: list
    sequences: list
    losses: np.ndarray
    baseline_losses: np.ndarray
    vertex_error: np.ndarray | None = None
    baseline_vertex_error: np.ndarray | None = None
    surface_distance: dict | None = None
    out: Path | None = None
    figures: dict = field(default_factory=dict)

    @property
    def report(self) -> Path | None:
        return None if self.out is None else self.out / "report.md"

    def summary(self) -> str:
        """One line: depth loss and vertex error against the LBS baseline, decode time."""
        m = self.metrics
        s = f"L_DM {m['test_depth_loss']:.3f} ({_relative(m['depth_loss_reduction_pct'])} LBS only's " \
            f"{m['baseline_lbs_depth_loss']:.3f})"
        if m.get("test_vertex_error_mm_mean") is not None:
            s += (f", vertex error {m['test_vertex_error_mm_mean']:.2f} mm mean / "
                  f"{m['test_vertex_error_mm_max']:.1f} mm max ({_relative(m['vertex_error_reduction_pct'])} "
                  f"LBS only's {m['baseline_lbs_vertex_error_mm_mean']:.2f} mm)")
        if m.get("decode_ms_median") is not None:
            s += f", decode {m['decode_ms_median']:.2f} ms/frame"
        return s + f" on {m['n_test_frames']} test frames"


def _relative(reduction_pct: float) -> str:
    """``12.3`` -> ``"12% below"``, ``-3`` -> ``"3% above"``."""
    return f"{abs(reduction_pct):.0f}% {'below' if reduction_pct >= 0 else 'above'}"


def marked_frames(per_frame: np.ndarray, n: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the ``n`` lowest and ``n`` highest values (each sorted best first /
    worst first); with fewer than ``2 n`` frames the two sets may overlap."""
    order = np.argsort(per_frame, kind="stable")
    n = min(n, len(order))
    return order[:n], order[::-1][:n]


def paper_template(subject):
    """The paper's LBS baseline's template for ``subject``: its hand model re-proportioned to
    the mean bone lengths of its training frames' keypoints (``train --config paper``'s)."""
    return subject_template(subject, "mean")[0]


def evaluate_run(run: str | os.PathLike, subject: str | os.PathLike | None = None,
                 out: str | os.PathLike | None = None, settings: EvalSettings = EvalSettings(),
                 quiet: bool = False) -> Evaluation:
    """Evaluate a run folder on its subject's test frames (the module docstring).

    Args:
        run: a run folder written by ``train`` (or one of its checkpoints).
        subject: the subject folder (default: the one recorded in ``run.json``); it needs
            test frames with keypoints and a view bank (``curate render``).
        out: where to write (default ``RUN/eval``).
        settings: :class:`EvalSettings`.
        quiet: no progress bar.

    Returns:
        :class:`Evaluation`.
    """
    from tqdm.auto import tqdm

    t_start = time.perf_counter()
    r = open_run(run, settings.which)
    if subject is None:
        subject = r.meta.get("subject")
        if not subject:
            raise InputError("run.json names no subject: pass --subject SUBJECT", r.folder)
        if not Path(subject).is_dir():
            raise InputError(f"the run's subject {subject} is not there any more: pass --subject SUBJECT",
                             r.folder / "run.json")
    if not Path(subject).is_dir():
        raise InputError("subject folder not found", subject)
    subj = load_subject(subject)
    out = r.folder / "eval" if out is None else Path(out)
    device = torch.device(settings.device)
    decoder = r.decoder.to(device).eval()
    base_hand = paper_template(subj)
    base = lbs_baseline(base_hand).to(device).eval()

    frames = test_frames(subj)
    ids, seqs = [f.id for f in frames], [f.sequence for f in frames]
    views = load_fixed_views(subj, ids, settings.stride)
    q, root = test_poses(frames, r.hand, r.bone_lengths, method=settings.pose_solve)
    qb, rootb = test_poses(frames, base_hand, base_hand.bone_lengths(), method=settings.pose_solve)
    N = len(ids)
    truth = load_truth_meshes(frames, decoder.n_verts)
    true_poses = None if truth is None else load_true_poses(subj, ids)
    steps = 2 * N + (2 if truth is not None else 0) + (3 if true_poses is not None else 0)
    bar = tqdm(total=steps, disable=quiet, unit="frame", desc="evaluate", dynamic_ncols=True)
    try:
        bar.set_description("evaluate: model depth")
        L = fixed_view_losses(decoder, q, root, views, settings.batch_size, bar, settings.antialias)
        bar.set_description("evaluate: LBS depth")
        Lb = fixed_view_losses(base, qb, rootb, views, settings.batch_size, bar, settings.antialias)
        err = err_b = None
        if truth is not None:
            bar.set_description("evaluate: vertex error")
            err = vertex_errors(decode_all(decoder, q, root, settings.batch_size), truth).astype(np.float32)
            bar.update(1)
            err_b = vertex_errors(decode_all(base, qb, rootb, settings.batch_size), truth).astype(np.float32)
            bar.update(1)
        true_err, true_frames, region_err, region, surf, surf_s = {}, {}, {}, None, None, None
        if true_poses is not None:
            from dhmlite.surface import surface_distances
            from dhmlite.synth.gap import POSE_REGION_MM, pose_effects

            effects = pose_effects(subj.root, ids, truth)
            region = None if effects is None else effects > POSE_REGION_MM
            bar.set_description("evaluate: vertex error at the true poses")
            at_true = {}
            for name, dec in (("test", decoder), ("baseline_lbs", base)):
                at_true[name] = decode_all(dec, *true_poses, settings.batch_size)
                e = vertex_errors(at_true[name], truth)
                true_err[name] = float(e.mean())
                true_frames[name] = e.mean(1)
                if region is not None and region.any():
                    region_err[name] = float(e[region].mean())
                bar.update(1)
            if settings.surface_points:
                bar.set_description("evaluate: surface distance at the true poses")
                faces = decoder.faces.cpu().numpy()  # the truth meshes have the template's topology
                t_surf = time.perf_counter()
                surf = surface_distances(at_true, faces, truth, faces, settings.surface_points, seed=0)
                surf_s = time.perf_counter() - t_surf
            del at_true
            bar.update(1)
        bar.set_description("evaluate: timing")
        times = times_b = solve = None
        if settings.timing_frames:
            times = decode_times(FastDecoder.from_decoder(decoder), q, root, settings.timing_frames, settings.warmup)
            times_b = decode_times(FastDecoder.from_decoder(base), qb, rootb, settings.timing_frames,
                                   settings.warmup)  # fmt: skip
            solver32 = PoseSolver(r.hand, method=settings.pose_solve)
            solve = pose_solve_times(solver32, np.stack([f.keypoints for f in frames]), r.bone_lengths,
                                     settings.timing_frames, settings.warmup)
    finally:
        bar.close()

    per_frame, per_frame_b = L.mean(1), Lb.mean(1)
    best, worst = marked_frames(per_frame, settings.n_marked)
    m: dict = {
        "n_test_frames": N, "views": list(views.names), "image_size": list(views.size),
        "test_depth_loss": float(L.mean()), "test_depth_loss_median": float(np.median(per_frame)),
        "test_depth_loss_per_view": {v: float(L[:, k].mean()) for k, v in enumerate(views.names)},
        "baseline_lbs_depth_loss": float(Lb.mean()), "baseline_lbs_depth_loss_median": float(np.median(per_frame_b)),
        "baseline_lbs_depth_loss_per_view": {v: float(Lb[:, k].mean()) for k, v in enumerate(views.names)},
    }  # fmt: skip
    m["depth_loss_reduction_pct"] = 100.0 * (1.0 - m["test_depth_loss"] / max(m["baseline_lbs_depth_loss"], 1e-12))
    for prefix, e in (("test", err), ("baseline_lbs", err_b)):
        s = error_summary(e) if e is not None else dict.fromkeys(("mean", "median", "max", "p95"))
        for k, v in s.items():
            m[f"{prefix}_vertex_error_mm_{k}"] = v
    for name in ("test", "baseline_lbs"):
        m[f"{name}_vertex_error_true_pose_mm_mean"] = true_err.get(name)
        e = true_frames.get(name)
        m[f"{name}_vertex_error_true_pose_mm_per_frame"] = (
            None if e is None else {i: float(x) for i, x in zip(ids, e, strict=True)})
        m[f"{name}_vertex_error_pose_region_mm_mean"] = region_err.get(name)
    m["pose_region_fraction"] = None if region is None else float(region.mean())
    for name in ("test", "baseline_lbs"):
        d = None if surf is None else surf[name]
        key = f"{name}_surface_distance_true_pose_mm"
        m[f"{key}_mean"] = None if d is None else float(d.mean())
        m[f"{key}_max"] = None if d is None else float(d.max())
        m[f"{key}_per_frame"] = None if d is None else {i: float(x) for i, x in zip(ids, d, strict=True)}
    m["surface_distance_points"] = settings.surface_points if surf is not None else None
    m["surface_distance_seconds"] = surf_s
    m["vertex_error_reduction_pct"] = (
        None if err is None else 100.0 * (1.0 - m["test_vertex_error_mm_mean"] / max(m["baseline_lbs_vertex_error_mm_mean"], 1e-12)))
    m["decode_ms_median"] = None if times is None else float(np.median(times))
    m["decode_ms_p90"] = None if times is None else float(np.percentile(times, 90))
    m["baseline_lbs_decode_ms_median"] = None if times_b is None else float(np.median(times_b))
    m["pose_solve_ms_median"] = None if solve is None else float(np.median(solve))
    m["best_frames"] = [ids[i] for i in best]
    m["worst_frames"] = [ids[i] for i in worst]
    m.update(run=str(r.folder), checkpoint=str(r.checkpoint), epoch=r.epoch, subject=str(subj.root),
             settings=asdict(settings), dhmlite=__version__)
    ev = Evaluation(m, ids, seqs, L, Lb, err, err_b, surf, out)
    out.mkdir(parents=True, exist_ok=True)
    write_frames_csv(out / "frames.csv", ev)
    if settings.figures:
        ev.figures = draw_figures(ev, decoder, base, q, root, views, out)
    m["seconds"] = time.perf_counter() - t_start
    write_json(out / "metrics.json", m)
    write_report(out / "report.md", ev)
    return ev


def write_frames_csv(path: Path, ev: Evaluation) -> None:
    """``frames.csv``: id, sequence, per-view L_DM and mean, vertex error, model and LBS,
    and the surface distance at the true poses (empty without them)."""
    names = ev.metrics["views"]
    head = ["frame", "sequence", *[f"depth_{v}" for v in names], "depth", *[f"lbs_depth_{v}" for v in names],
            "lbs_depth", "vertex_mm_mean", "vertex_mm_max", "lbs_vertex_mm_mean", "lbs_vertex_mm_max",
            "surface_mm_true_pose", "lbs_surface_mm_true_pose"]
    with atomic_open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(head)
        for i, fid in enumerate(ev.ids):
            row = [fid, ev.sequences[i], *ev.losses[i], ev.losses[i].mean(), *ev.baseline_losses[i],
                   ev.baseline_losses[i].mean()]
            for e in (ev.vertex_error, ev.baseline_vertex_error):
                row += ["", ""] if e is None else [e[i].mean(), e[i].max()]
            sd = ev.surface_distance
            row += ["", ""] if sd is None else [sd["test"][i], sd["baseline_lbs"][i]]
            w.writerow([f"{x:.6g}" if isinstance(x, (float, np.floating)) else x for x in row])


# ------------------------------------------------------------------ figures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    _plt().close(fig)
    return path


def plot_per_frame(path: Path, ev: Evaluation, n_marked: int = 4) -> Path:
    """Figure 4: L_DM per test frame (mean of its 4 views), the best frames by green and
    the worst by red vertical lines, the mean in the title; the LBS baseline dashed."""
    plt = _plt()
    y, yb = ev.losses.mean(1), ev.baseline_losses.mean(1)
    x = np.arange(len(y))
    best, worst = marked_frames(y, n_marked)
    fig, ax = plt.subplots(figsize=(9, 3.6), dpi=110)
    # sequence boundaries, lightly
    for i in range(1, len(x)):
        if ev.sequences[i] != ev.sequences[i - 1]:
            ax.axvline(i - 0.5, color="0.85", lw=0.8, zorder=0)
    for i in best:
        ax.axvline(i, color="tab:green", lw=1.4, alpha=0.9, zorder=1)
    for i in worst:
        ax.axvline(i, color="tab:red", lw=1.4, alpha=0.9, zorder=1)
    ax.plot(x, yb, "--", color="0.45", lw=1.2, label=f"LBS only (mean {yb.mean():.3f})", zorder=2)
    ax.plot(x, y, "-o", color="tab:blue", ms=2.5, lw=1.4, label=f"ours (mean {y.mean():.3f})", zorder=3)
    ax.plot([], [], color="tab:green", label=f"{len(best)} best")
    ax.plot([], [], color="tab:red", label=f"{len(worst)} worst")
    ax.set_xlim(-0.5, len(x) - 0.5)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("test frame (sequences rest -> pose -> rest, in order)")
    ax.set_ylabel("L_DM (4 fixed views)")
    ax.set_title(f"test depth loss per frame: mean {y.mean():.3f} (LBS only {yb.mean():.3f})", fontsize=10)
    ax.legend(fontsize=8, loc="upper right", ncol=2)
    ax.grid(alpha=0.25, axis="y")
    fig.tight_layout()
    return _save(fig, path)


def _depth_img(d: np.ndarray):
    return np.ma.masked_where(d <= 0, d)


def _diff_img(d: np.ndarray, ref: np.ndarray, far: float):
    """``d - ref`` on the union of both silhouettes, a miss on either side taken as ``far``."""
    union = (d > 0) | (ref > 0)
    return np.ma.masked_where(~union, np.where(d > 0, d, far) - np.where(ref > 0, ref, far))


def plot_depth_grid(path: Path, ev: Evaluation, decoder, base, q, root, views: FixedViews,
                    n_marked: int = 4, diff_range: float = 10.0) -> Path:
    """Figure 5: for the best and the worst frames (rows), at each frame's worst fixed
    view: ground-truth depth (wrist-masked, the removed forearm in grey), the model's
    depth, model minus ground truth, the LBS baseline's depth and its difference."""
    plt = _plt()
    per_frame = ev.losses.mean(1)
    best, worst = marked_frames(per_frame, n_marked)
    rows = list(best) + list(worst)
    view_of = [int(np.argmax(ev.losses[i])) for i in rows]
    pred = render_fixed(decoder, q, root, views, rows).double()
    pred_b = render_fixed(base, q, root, views, rows).double()
    gt = views.depth[rows].double()
    kernel = paper_depth_settings(views.stride).kernel
    gt_m = masked_ground_truth(pred, gt, kernel)  # each prediction has its own wrist mask, as in the loss
    gt_mb = masked_ground_truth(pred_b, gt, kernel)
    cmap_d = plt.get_cmap("viridis").with_extremes(bad="white")
    cmap_e = plt.get_cmap("RdBu_r").with_extremes(bad="white")
    cols = ["ground truth", "ours", "ours - GT (mm)", "LBS only", "LBS - GT (mm)"]
    fig, axes = plt.subplots(len(rows), 5, figsize=(10, 2.05 * len(rows)), dpi=66, squeeze=False)
    im_d = im_e = None
    for r, (i, v) in enumerate(zip(rows, view_of, strict=True)):
        g, gm, gmb = gt[r, v].numpy(), gt_m[r, v].numpy(), gt_mb[r, v].numpy()
        p, pb = pred[r, v].numpy(), pred_b[r, v].numpy()
        fg = gm[gm > 0]
        lo, hi = (np.percentile(fg, 1), np.percentile(fg, 99)) if fg.size else (0, 1)
        removed = (g > 0) & (gm == 0)

        far = hi + diff_range  # a silhouette miss counts as far off (saturates the colour scale)
        panels = [_depth_img(gm), _depth_img(p), _diff_img(p, gm, far), _depth_img(pb), _diff_img(pb, gmb, far)]
        for c, img in enumerate(panels):
            ax = axes[r, c]
            if c in (0, 1, 3):
                im_d = ax.imshow(img, cmap=cmap_d, vmin=lo, vmax=hi, interpolation="nearest")
                if c == 0 and removed.any():
                    ax.imshow(np.ma.masked_where(~removed, np.ones_like(g)), cmap="gray", vmin=0, vmax=2.5,
                              interpolation="nearest")
            else:
                im_e = ax.imshow(img, cmap=cmap_e, vmin=-diff_range, vmax=diff_range, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(cols[c], fontsize=9)
        tag = "best" if r < len(best) else "worst"
        col = "tab:green" if tag == "best" else "tab:red"
        axes[r, 0].set_ylabel(f"{tag} {r + 1 if r < len(best) else r + 1 - len(best)}\n{ev.ids[i]}\n"
                              f"{views.names[v]}", fontsize=7.5, color=col)
        axes[r, 2].set_xlabel(f"L_DM {ev.losses[i, v]:.2f}", fontsize=7)
        axes[r, 4].set_xlabel(f"L_DM {ev.baseline_losses[i, v]:.2f}", fontsize=7)
    fig.suptitle("depth at each frame's worst fixed view: 4 best (green) and 4 worst (red) test frames\n"
                 "grey: forearm removed by the wrist mask; differences clipped at "
                 f"+-{diff_range:g} mm (silhouette misses saturate)", fontsize=9)
    fig.tight_layout(rect=(0, 0.03, 1, 0.97))
    if im_d is not None and im_e is not None:
        cax = fig.add_axes((0.1, 0.012, 0.35, 0.008))
        fig.colorbar(im_d, cax=cax, orientation="horizontal").set_label("depth (per-row range), mm", fontsize=7)
        cax.tick_params(labelsize=6)
        cax2 = fig.add_axes((0.56, 0.012, 0.35, 0.008))
        fig.colorbar(im_e, cax=cax2, orientation="horizontal").set_label("difference, mm", fontsize=7)
        cax2.tick_params(labelsize=6)
    return _save(fig, path)


def template_keypoints(hand) -> np.ndarray:
    """``(21, 3)`` mm, the keypoints of a hand's bind skeleton (DeepHandMesh order)."""
    return np.asarray(hand.joint_positions)[list(KEYPOINT_TO_JOINT)]


def side_cameras(keypoints: np.ndarray, size: int = 320, points: np.ndarray | None = None):
    """The 4 fixed views (top, bottom, left, right) of a hand framed on ``points``
    (default: the keypoints, grown by the default pad): :class:`Cameras`."""
    pts = keypoints if points is None else points
    framing = Framing() if points is None else Framing(pad_mm=2.0, scale=1.05)
    return frame_cameras(pts, fixed_directions(keypoints), size, size, framing, up=hand_axes(keypoints)[0])


def render_values(verts: np.ndarray, faces: np.ndarray, cameras, values: np.ndarray | None = None,
                  vmin: float = 0.0, vmax: float = 1.0, cmap: str = "magma",
                  colour=(0.78, 0.68, 0.6)) -> np.ndarray:
    """Shaded pictures of a mesh, coloured by per-vertex ``values`` (or one ``colour``).

    Args:
        verts: ``(V, 3)`` mm; faces: ``(F, 3)``.
        cameras: :class:`dhmlite.render.Cameras` (``N`` views).
        values: optional ``(V,)``; each face takes the mean of its vertices', mapped
            through ``cmap`` over ``[vmin, vmax]``.

    Returns:
        ``(N, H, W, 3)`` float RGB in [0, 1], white background (Lambert shading with a
        headlight, from Open3D's raycast of which face each pixel sees).
    """
    from matplotlib import colormaps

    verts, faces = np.asarray(verts, np.float64), np.asarray(faces, np.int64)
    _, face = raycast_depth(verts, faces, cameras, return_faces=True)
    tri = verts[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True).clip(1e-12)
    if values is None:
        fcol = np.broadcast_to(np.asarray(colour, np.float64), (len(faces), 3))
    else:
        fv = np.asarray(values, np.float64)[faces].mean(1)
        fcol = colormaps[cmap](np.clip((fv - vmin) / max(vmax - vmin, 1e-12), 0, 1))[:, :3]
    img = np.ones((*face.shape, 3))
    for k in range(len(face)):
        hit = face[k] >= 0
        view_dir = cameras.R[k][2]  # camera z axis in world: from the camera into the scene
        shade = np.abs(n[face[k][hit]] @ view_dir)
        img[k][hit] = fcol[face[k][hit]] * (0.3 + 0.7 * shade[:, None])
    return img


def plot_vertex_error(path: Path, hand, err: np.ndarray, err_b: np.ndarray, size: int = 300) -> Path:
    """Per-vertex mean error (mm) over the test frames, on the template at rest, from the
    four fixed sides; the model (top row) and the LBS baseline (bottom row) share one scale."""
    plt = _plt()
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    e, eb = err.mean(0), err_b.mean(0)
    vmax = float(np.percentile(np.concatenate([e, eb]), 99))
    kp = template_keypoints(hand)
    cams = side_cameras(kp, size, points=hand.verts)
    names = ("top (back)", "bottom (palm)", "left (thumb side)", "right (little finger)")
    fig, axes = plt.subplots(2, 4, figsize=(11, 6.2), dpi=80, squeeze=False)
    for r, (vals, label) in enumerate(((e, "ours"), (eb, "LBS only"))):
        imgs = render_values(hand.verts, hand.faces, cams, vals, 0.0, vmax)
        for c in range(4):
            ax = axes[r, c]
            ax.imshow(imgs[c])
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(names[c], fontsize=9)
        axes[r, 0].set_ylabel(f"{label}\nmean {vals.mean():.2f} mm, max {vals.max():.1f} mm", fontsize=9)
    fig.suptitle("per-vertex error to the truth, mean over the test frames, on the template at rest", fontsize=10)
    fig.tight_layout(rect=(0, 0, 0.93, 0.95))
    cax = fig.add_axes((0.94, 0.12, 0.012, 0.72))
    fig.colorbar(ScalarMappable(Normalize(0, vmax), "magma"), cax=cax).set_label("mm", fontsize=8)
    return _save(fig, path)


def draw_figures(ev: Evaluation, decoder, base, q, root, views, out: Path) -> dict:
    """Draw the figures into ``out``; returns ``{name: path}``."""
    n = ev.metrics["settings"]["n_marked"]
    figs = {"per_frame": plot_per_frame(out / FIGURES[0], ev, n),
            "depth_grid": plot_depth_grid(out / FIGURES[1], ev, decoder, base, q, root, views, n)}
    if ev.vertex_error is not None:
        figs["vertex_error"] = plot_vertex_error(out / FIGURES[2], decoder.hand(), ev.vertex_error,
                                                 ev.baseline_vertex_error)
    return figs


# ------------------------------------------------------------------ report
def _fmt(v, nd=3):
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def write_report(path: Path, ev: Evaluation) -> None:
    """``report.md``: the table of the model against the LBS baseline, the figures, the
    per-view losses and what every ``metrics.json`` key means."""
    m = ev.metrics
    lines = [
        "# Evaluation", "",
        f"Run `{m['run']}` (checkpoint `{Path(m['checkpoint']).name}`, epoch {m['epoch']}) on subject "
        f"`{m['subject']}`: {m['n_test_frames']} test frames, each scored at the {len(m['views'])} fixed views "
        f"({', '.join(m['views'])}) of {m['image_size'][0]}x{m['image_size'][1]} pixels. Poses come from the "
        "frames' keypoints through the run's pose solver (the "
        + ("fitted solve" if m["settings"].get("pose_solve") == "fit" else "closed form")
        + "), as a user's decode gets them. L_DM is the "
        "training loss (smooth-L1 depth difference over the union of silhouettes, forearm removed by "
        "the wrist mask, mean over all pixels).", "",
        "| | ours | LBS only | change |", "| --- | --- | --- | --- |",
        f"| test depth loss L_DM | {_fmt(m['test_depth_loss'])} | {_fmt(m['baseline_lbs_depth_loss'])} | "
        f"{_fmt(-m['depth_loss_reduction_pct'], 1)}% |",
        f"| median per-frame L_DM | {_fmt(m['test_depth_loss_median'])} | {_fmt(m['baseline_lbs_depth_loss_median'])} | |",
    ]  # fmt: skip
    if m["test_vertex_error_mm_mean"] is not None:
        for k in ("mean", "median", "p95", "max"):
            ch = (f"{_fmt(-m['vertex_error_reduction_pct'], 1)}%" if k == "mean" else "")
            lines.append(f"| vertex error {k}, mm | {_fmt(m[f'test_vertex_error_mm_{k}'], 2)} | "
                         f"{_fmt(m[f'baseline_lbs_vertex_error_mm_{k}'], 2)} | {ch} |")
    if m.get("test_vertex_error_true_pose_mm_mean") is not None:
        a, b = m["test_vertex_error_true_pose_mm_mean"], m["baseline_lbs_vertex_error_true_pose_mm_mean"]
        lines.append(f"| vertex error mean at the true poses, mm | {_fmt(a, 2)} | {_fmt(b, 2)} | "
                     f"{_fmt(100 * (a / max(b, 1e-12) - 1), 1)}% |")
    if m.get("test_surface_distance_true_pose_mm_mean") is not None:
        a, b = m["test_surface_distance_true_pose_mm_mean"], m["baseline_lbs_surface_distance_true_pose_mm_mean"]
        lines.append(f"| surface distance mean at the true poses (symmetric), mm | {_fmt(a, 2)} | {_fmt(b, 2)} | "
                     f"{_fmt(100 * (a / max(b, 1e-12) - 1), 1)}% |")
        lines.append(f"| surface distance of the worst frame at the true poses, mm | "
                     f"{_fmt(m['test_surface_distance_true_pose_mm_max'], 2)} | "
                     f"{_fmt(m['baseline_lbs_surface_distance_true_pose_mm_max'], 2)} | |")
    if m.get("test_vertex_error_pose_region_mm_mean") is not None:
        a, b = m["test_vertex_error_pose_region_mm_mean"], m["baseline_lbs_vertex_error_pose_region_mm_mean"]
        lines.append(f"| the same where the pose effects exceed 1 mm ({_fmt(100 * m['pose_region_fraction'], 1)}% "
                     f"of vertices), mm | {_fmt(a, 2)} | {_fmt(b, 2)} | {_fmt(100 * (a / max(b, 1e-12) - 1), 1)}% |")
    if m["decode_ms_median"] is not None:
        lines.append(f"| decode time per frame (median), ms | {_fmt(m['decode_ms_median'], 2)} | "
                     f"{_fmt(m['baseline_lbs_decode_ms_median'], 2)} | |")
        lines.append(f"| pose solve per frame (median), ms | {_fmt(m['pose_solve_ms_median'], 2)} | "
                     f"{_fmt(m['pose_solve_ms_median'], 2)} | |")
    lines += ["", "Per view (L_DM, mean over the test frames):", "",
              "| view | " + " | ".join(m["views"]) + " |", "| --- |" + " --- |" * len(m["views"]),
              "| ours | " + " | ".join(_fmt(m["test_depth_loss_per_view"][v]) for v in m["views"]) + " |",
              "| LBS only | " + " | ".join(_fmt(m["baseline_lbs_depth_loss_per_view"][v]) for v in m["views"]) + " |",
              "", f"Best frames: {', '.join(m['best_frames'])}. Worst frames: {', '.join(m['worst_frames'])}.", ""]
    if m.get("test_surface_distance_true_pose_mm_per_frame") is not None:
        ours, lbs = m["test_surface_distance_true_pose_mm_per_frame"], m["baseline_lbs_surface_distance_true_pose_mm_per_frame"]
        lines += ["<details><summary>Surface distance at the true poses, per frame "
                  f"({m['surface_distance_points']} points sampled on each surface, "
                  f"{_fmt(m['surface_distance_seconds'], 1)} s in all; also in frames.csv)</summary>", "",
                  "| frame | ours, mm | LBS only, mm |", "| --- | --- | --- |"]
        lines += [f"| {i} | {_fmt(ours[i], 2)} | {_fmt(lbs[i], 2)} |" for i in ours]
        lines += ["", "</details>", ""]
    captions = {
        "per_frame": "Depth loss per test frame (the paper's Figure 4): the 4 best frames in green, the "
                     "4 worst in red; LBS alone dashed.",
        "depth_grid": "Ground truth, our depth and the difference, beside LBS alone, for the 4 best and "
                      "4 worst frames (the paper's Figure 5).",
        "vertex_error": "Mean per-vertex error to the truth over the test frames, on the template at "
                        "rest (knuckles, thumb base and palm folds are where LBS fails).",
    }  # fmt: skip
    for key, p in ev.figures.items():
        lines += [f"![{key}]({Path(p).name})", "", captions.get(key, ""), ""]
    lines += ["## metrics.json", "", "| key | meaning |", "| --- | --- |"]
    lines += [f"| `{k}` | {v} |" for k, v in METRIC_KEYS.items()]
    lines.append("")
    with atomic_open(path, "w", encoding="utf-8") as f:
        f.write("\n".join(lines))


__all__ = [
    "METRIC_KEYS", "EvalSettings", "Evaluation", "FixedViews", "decode_all", "decode_times", "error_summary",
    "evaluate_run", "fixed_view_losses", "load_fixed_views", "load_truth_meshes", "marked_frames",
    "paper_depth_settings", "per_map_depth_loss", "plot_depth_grid", "plot_per_frame", "plot_vertex_error",
    "render_fixed", "render_values", "side_cameras", "template_keypoints", "test_frames", "test_poses",
    "vertex_errors",
]  # fmt: skip
