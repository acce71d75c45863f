"""Training data: batches of poses with their depth targets, the view-bank source, the
paper's objective, and :func:`prepare` (everything ``train`` needs from a subject).

- :class:`ViewBankSource`: frames of a subject with their poses (from keypoints) and
  their ground-truth depth views (``views/<id>.npz``, :mod:`dhmlite.render.viewbank`);
  a training batch draws given random views per item, a validation batch takes the 4
  fixed views. Depth maps can be subsampled by an integer ``stride`` (the intrinsics are
  scaled to match, exactly: new pixel ``[v, u]`` is old pixel ``[s v, s u]``).
- :class:`DepthObjective`: the predicted meshes rendered with the ground truth's cameras
  (:func:`dhmlite.render.diff.render_depth`), and per item L_DM (wrist-masked depth,
  union or intersection of the silhouettes), L_P (penetration), L_L (Laplacian), plus
  the vertex error to the true meshes where a studio subject has them (validation only).
"""

from __future__ import annotations

import logging
import os
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from dhmlite.errors import InputError
from dhmlite.io import load_subject
from dhmlite.io.atomic import save_npz, write_json
from dhmlite.io.meshes import load_mesh
from dhmlite.io.selection import read_selection
from dhmlite.model import losses
from dhmlite.model.decoder import Decoder, DecoderSpec
from dhmlite.pose.skeleton import fit_skeleton
from dhmlite.pose.solver import PoseSolver, mean_bone_lengths
from dhmlite.register import RegisterSettings, register_frames
from dhmlite.render.diff import render_depth
from dhmlite.render.viewbank import load_views
from dhmlite.rig.kinematics import (
    forward_kinematics,
    local_bind,
    matrix_to_quaternion,
    quaternion_to_matrix,
)
from dhmlite.surface import sample_surface

log = logging.getLogger(__name__)


@dataclass
class Batch:
    """One batch (or one process's slice of it).

    Attributes:
        frames: ``(B,)`` indices of the frames in their source.
        quaternions: ``(B, 22, 4)`` local joint rotations (w, x, y, z), canonical.
        root: ``(B, 3)`` mm, the wrist's world position.
        targets: whatever the objective compares against, keyed by name; a
            :class:`ViewBankSource` gives ``depth (B, N, H, W)`` mm (0 = background),
            ``K (B, N, 3, 3)``, ``R (B, N, 3, 3)``, ``t (B, N, 3)``, ``size (H, W)`` and,
            where the subject has them, ``truth (B, V, 3)`` true vertices, mm.
    """

    frames: torch.Tensor
    quaternions: torch.Tensor
    root: torch.Tensor
    targets: dict = field(default_factory=dict)


# ------------------------------------------------------------------ frames and poses
def training_frame_ids(subject, config) -> list[str]:
    """The ids of the frames to train on: ``selection.json``'s (config.frames =
    ``"selection"``), every training frame (``"all"``), or ``n_random`` of them drawn with
    ``seed`` (``"random"``)."""
    train = [f.id for f in subject.split("train")]
    if not train:
        raise InputError("has no training frames (split 'train' in manifest.json)", subject.root)
    if config.frames == "all":
        return train
    if config.frames == "random":
        if config.n_random > len(train):
            raise InputError(f"n_random = {config.n_random} but the subject has only {len(train)} "
                             "training frames", "n_random")
        rng = np.random.default_rng([int(config.seed), 0xF4A3E5])
        return [train[i] for i in np.sort(rng.choice(len(train), config.n_random, replace=False))]
    path = subject.root / "selection.json"
    if not path.exists():
        raise InputError("no selection.json: run `curate select SUBJECT` first (or train with "
                         "--frames all / --frames random)", path)
    ids = read_selection(path, [f.id for f in subject.frames])
    not_train = [i for i in ids if subject.frame(i).split != "train"]
    if not_train:
        raise InputError(f"selects test frame(s) {not_train[:3]}: training uses training frames only", path)
    return ids


def subject_bone_lengths(subject, hand) -> np.ndarray:
    """``(22,)`` mm: the mean bone lengths over the keypoints of all training frames."""
    frames = subject.split("train")
    kp = np.stack([f.keypoints for f in frames])
    valid = np.stack([f.valid for f in frames])
    return mean_bone_lengths(torch.as_tensor(kp, dtype=torch.float64), hand, valid=valid).numpy()


def pose_library(subject) -> np.ndarray | None:
    """``(N, 21, 3)`` mm: the keypoints of the training frames with all 21 valid, the poses
    a run's fitted pose solve fills missing keypoints from (``pose_library.npy``); None
    where there are none."""
    kp = [f.keypoints for f in subject.split("train") if bool(np.all(f.valid))]
    return np.stack(kp).astype(np.float32) if kp else None


def scans_skeleton(subject) -> tuple[np.ndarray, float] | None:
    """``(bone_lengths (22,), palm_width)``: the skeleton `curate keypoints` read the
    subject's keypoints off (``SUBJECT/keypoints_report.json``), or None where its keypoints
    did not come from there (no report, no subject skeleton in it, or a training frame the
    report did not write)."""
    from dhmlite.curate.keypoints import REPORT
    from dhmlite.io.files import read_json

    path = Path(subject.root) / REPORT
    if not path.exists():
        return None
    rep = read_json(path)
    lengths = rep.get("subject_bone_lengths_mm")
    scans = rep.get("scans", {})
    if lengths is None or any(scans.get(f.id, {}).get("status") != "done" for f in subject.split("train")):
        return None
    return np.asarray(lengths, np.float64), float(rep.get("subject_palm_width") or 1.0)


def subject_template(subject, skeleton: str = "mean"):
    """The decoder's template for ``subject`` and notes for run.json: the subject's hand
    model with its rest joints from the training frames' keypoints, ``skeleton`` =
    ``"mean"`` (the paper: re-proportioned to their mean bone lengths) or ``"fit"``
    (:func:`dhmlite.pose.skeleton.fit_skeleton`, the wrist's skin widened as the fitted
    digits' bases spread: ``HandModel.palm_width_of``). Where the keypoints came from `curate
    keypoints` (:func:`scans_skeleton`), ``"fit"`` takes the skeleton they were read off:
    its bone lengths and its palm's width, which stretches the palm's skin too
    (``HandModel.with_palm_width``); a skeleton fitted to its joints can only come back
    less exact, and without the width."""
    if skeleton == "mean":
        bl = subject_bone_lengths(subject, subject.hand)
        return subject.hand.with_bone_lengths(bl), {"skeleton": "mean"}
    from_scans = scans_skeleton(subject)
    if from_scans is not None:
        lengths, palm = from_scans
        log.info("%s: the skeleton curate keypoints read the keypoints off (keypoints_report.json: palm %.3f "
                 "times the template's)", subject.root, palm)
        return subject.hand.with_proportions(lengths, palm), {"skeleton": "fit", "palm_width": palm,
                                                              "skeleton_from": "keypoints_report.json"}  # fmt: skip
    frames = subject.split("train")
    kp = np.stack([f.keypoints for f in frames])
    valid = np.stack([f.valid for f in frames])
    fitted, report = fit_skeleton(kp, subject.hand, valid)
    # the fitted palm layout spreads the digits' bases; the wrist's own skin spreads with
    # them (HandModel.with_palm_width), which joint moves alone do not carry
    palm = subject.hand.palm_width_of(fitted.joint_positions)
    template = subject.hand.with_palm_width(palm).with_joint_positions(fitted.joint_positions)
    moved = np.linalg.norm(template.joint_positions - subject.hand.with_bone_lengths(
        subject_bone_lengths(subject, subject.hand)).joint_positions, axis=1)
    log.info("%s: skeleton fitted to %d training frames' keypoints (RMS residual %.2f mm; the joints "
             "moved %.2f mm on average from the mean bone lengths'; palm %.3f times the template's)",
             subject.root, len(frames), report["rms_mm"][-1], moved.mean(), palm)
    return template, {"skeleton": "fit", "skeleton_rms_mm": report["rms_mm"],
                      "skeleton_moved_mm": float(moved.mean()), "palm_width": palm}


def frame_poses(subject, ids, solver, bone_lengths=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Poses of frames ``ids`` from their keypoints: ``quaternions (N, 22, 4)``, ``root (N, 3)``
    (float64), with ``solver`` a :class:`dhmlite.pose.solver.PoseSolver` of the decoder's
    template and ``bone_lengths (22,)`` its bone lengths (as evaluation and decoding pass them)."""
    frames = [subject.frame(i) for i in ids]
    bad = [f.id for f in frames if not bool(np.all(f.valid))]
    if bad:
        raise InputError(f"frame(s) {bad[:3]} lack valid keypoints (all 21 are needed to pose them)",
                         subject.root)
    kp = torch.as_tensor(np.stack([f.keypoints for f in frames]), dtype=torch.float64)
    bl = None if bone_lengths is None else torch.as_tensor(np.asarray(bone_lengths), dtype=torch.float64)
    pose = solver(kp, bl)
    return pose.quaternions, pose.root


def true_poses(subject, ids) -> tuple[torch.Tensor, torch.Tensor]:
    """A studio subject's true poses of frames ``ids`` (``truth/poses.npz``) as
    ``quaternions (N, 22, 4)``, ``root (N, 3)`` float64: the accuracy ladder's rungs with
    true poses (docs/accuracy.md), validation at the true poses, and `evaluate`. The true
    skeleton's joint frames are the template's, so its local rotations apply to any
    re-proportioned template; the root is the true wrist position. Raises
    :class:`InputError` naming the file where it or a frame's pose is missing."""
    path = Path(subject.root) / "truth" / "poses.npz"
    if not path.exists():
        raise InputError("pose_init = 'truth' needs a studio subject's truth/poses.npz", path)
    with np.load(path) as z:
        index = {str(f): k for k, f in enumerate(z["ids"])}
        missing = [i for i in ids if str(i) not in index]
        if missing:
            raise InputError(f"no true pose for frame(s) {missing[:3]}", path)
        sel = [index[str(i)] for i in ids]
        R, root = z["rotations"][sel], z["root"][sel]
    return (matrix_to_quaternion(torch.as_tensor(R, dtype=torch.float64)),
            torch.as_tensor(root, dtype=torch.float64))  # fmt: skip


#: where a run keeps its registered training poses (TrainConfig.pose_init = "scan")
REGISTERED_POSES = Path("poses") / "registered.npz"

#: the registrations' settings that :func:`registered_poses` keeps in its cache, each with the
#: value it had before it was a setting (what a cache or a config without it means)
REGISTRATION_BEFORE = {"skinning": "lbs", "regrid": False, "prior_rotation": 1.0, "anatomy": 0.0}


def registered_poses(subject, ids, hand, quaternions, root, cache: Path | None = None,
                     quiet: bool = False, skinning: str = "lbs", regrid: bool = False,
                     prior_rotation: float = 1.0, anatomy: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The poses of frames ``ids`` registered to their cleaned scans
    (:func:`dhmlite.register.register_frames`) from ``quaternions (N, 22, 4)``, ``root (N,
    3)`` (their keypoint poses) on ``hand`` (the decoder's template); float64.

    ``cache``: an ``.npz`` file (``RUN/poses/registered.npz``) read instead when it holds
    the same frames and the same initial poses (to 1e-9), written otherwise, with the
    per-frame reports beside it (``.json``), and registered with the same ``skinning``
    (``RegisterSettings.skinning``), ``regrid`` (``register_frames``'s: each frame's digits
    searched again after its registration), ``prior_rotation`` and ``anatomy`` (``RegisterSettings``'
    pull of each step toward the last pose and weight of the anatomy rows). A frame whose scan does not fit keeps its keypoint
    pose and is logged (``register_frames``)."""
    q0 = torch.as_tensor(quaternions, dtype=torch.float64)
    r0 = torch.as_tensor(root, dtype=torch.float64)
    options = {"skinning": str(skinning), "regrid": bool(regrid), "prior_rotation": float(prior_rotation),
               "anatomy": float(anatomy)}  # fmt: skip
    if cache is not None and Path(cache).exists():
        with np.load(cache) as z:
            same = (list(z["ids"]) == list(ids) and z["initial_quaternions"].shape == tuple(q0.shape)
                    and np.allclose(z["initial_quaternions"], q0.numpy(), atol=1e-9, rtol=0)
                    and np.allclose(z["initial_root"], r0.numpy(), atol=1e-9, rtol=0)
                    and all((type(before)(z[k]) if k in z.files else before) == options[k]
                            for k, before in REGISTRATION_BEFORE.items()))  # fmt: skip
            if same:
                log.info("%s: registered poses read from %s", subject.root, cache)
                return torch.as_tensor(z["quaternions"]), torch.as_tensor(z["root"])
        log.warning("%s: holds other frames, initial poses or registration settings: registering again", cache)
    settings = RegisterSettings(skinning=skinning, prior_rotation=prior_rotation, anatomy=anatomy)
    reg = register_frames(subject, ids, hand, q0, r0, settings, progress=not quiet, regrid=regrid)
    _kept(subject, reg, "their keypoint poses")
    if cache is not None:
        _save_registrations(cache, reg, skinning, initial_quaternions=q0.numpy(), initial_root=r0.numpy(),
                            **{k: np.array(v) for k, v in options.items() if k != "skinning"})  # fmt: skip
    return reg.quaternions, reg.root


def registration_options(config) -> dict:
    """:func:`registered_poses`' (and :func:`reregistered_poses`') keyword arguments from a
    :class:`~dhmlite.model.config.TrainConfig`'s ``register_<name>`` fields (a config without
    a field gets :data:`REGISTRATION_BEFORE`'s setting)."""
    return {k: getattr(config, f"register_{k}", before) for k, before in REGISTRATION_BEFORE.items()}


def _kept(subject, reg, what: str) -> None:
    """Log the frames of ``reg`` (:class:`~dhmlite.register.frames.FrameRegistrations`) whose
    scans did not fit, and so keep ``what``."""
    if reg.skipped:
        log.warning("%s: %d of %d frame(s) keep %s (their scans did not fit): %s",
                    subject.root, len(reg.skipped), len(reg.ids), what, ", ".join(reg.skipped))  # fmt: skip


def _save_registrations(cache: Path, reg, skinning: str, **extra) -> None:
    """Write ``reg``'s poses to ``cache`` (``.npz``: ids, quaternions, root, status,
    skinning and ``extra``) and its per-frame reports beside it (``.json``)."""
    Path(cache).parent.mkdir(parents=True, exist_ok=True)
    save_npz(cache, ids=np.array(reg.ids), quaternions=reg.quaternions.numpy(), root=reg.root.numpy(),
             status=np.array(reg.status), skinning=np.array(skinning), **extra)  # fmt: skip
    write_json(Path(cache).with_suffix(".json"), reg.reports)


#: where a run keeps its validation frames' poses registered to their scans (TrainConfig.val_pose_init)
VAL_REGISTERED_POSES = Path("poses") / "val_registered.npz"

#: where a run keeps its training poses registered again mid-training (TrainConfig.reregister_epoch)
REREGISTERED_POSES = Path("poses") / "reregistered.npz"


def reregistered_poses(subject, ids, decoder, quaternions, root, cache: Path, skinning: str = "lbs",
                       quiet: bool = False, regrid: bool = False, prior_rotation: float = 1.0,
                       anatomy: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The training poses ``quaternions (N, 22, 4)``, ``root (N, 3)`` registered again to
    their scans on ``decoder``'s template with its identity corrective so far as the rest
    shape (``TrainConfig.reregister_epoch``), with :func:`registered_poses`' settings; written
    to ``cache`` (with the reports beside it). A frame that does not fit keeps the pose it had."""
    with torch.no_grad():
        offsets = decoder.identity_corrective()
    offsets = None if offsets is None else offsets.detach().cpu().double().numpy()
    reg = register_frames(subject, ids, decoder.hand(), torch.as_tensor(quaternions, dtype=torch.float64),
                          torch.as_tensor(root, dtype=torch.float64),
                          RegisterSettings(skinning=skinning, prior_rotation=prior_rotation, anatomy=anatomy),
                          rest_offsets=offsets, progress=not quiet, regrid=regrid)  # fmt: skip
    _kept(subject, reg, "the poses they had")
    _save_registrations(cache, reg, skinning)
    return reg.quaternions, reg.root


def read_reregistered_poses(cache: Path, ids) -> tuple[torch.Tensor, torch.Tensor]:
    """What :func:`reregistered_poses` wrote to ``cache`` for frames ``ids`` (a resumed run
    past its ``reregister_epoch``). Raises :class:`InputError` naming the file if it is
    missing or holds other frames."""
    if not Path(cache).exists():
        raise InputError("the run is past its reregister_epoch but its registered-again poses are missing: "
                         "train it again with --overwrite", cache)
    with np.load(cache) as z:
        if list(z["ids"]) != list(ids):
            raise InputError("holds the poses of other frames than the run's training frames", cache)
        return torch.as_tensor(z["quaternions"]), torch.as_tensor(z["root"])


# ------------------------------------------------------------------ the view bank
def subsample_cameras(K: np.ndarray, H: int, W: int, stride: int):
    """Intrinsics and size of every ``stride``-th pixel: ``K (..., 3, 3)`` -> scaled ``K``,
    ``ceil(H / s)``, ``ceil(W / s)``."""
    if stride == 1:
        return K, H, W
    K = K.copy()
    K[..., :2, :] /= stride
    return K, -(-H // stride), -(-W // stride)


def _pick(bank, sel) -> tuple:
    """``(K, R, t, depth)`` of the views ``sel`` of a view bank."""
    return bank.cameras.K[sel], bank.cameras.R[sel], bank.cameras.t[sel], bank.depth[sel]


class ViewBankSource:
    """Frames of a subject with poses and depth views (see the module docstring).

    Args:
        subject: a :class:`dhmlite.io.Subject`.
        ids: frame ids.
        quaternions, root: ``(N, 22, 4)`` and ``(N, 3)`` poses of those frames.
        stride: pixel subsampling of the depth maps.
        truth: load the true meshes (studio subjects) as ``targets["truth"]``.
        cache_mb: how many megabytes of decoded view banks to keep in memory.
        forearm_cone: degrees; random views whose camera sits within this cone around the
            forearm direction (from the hand's centre away from the fingers, from the
            frame's keypoints) are left out of training. From there the scan's forearm
            covers the wrist's cut end, where the wrist mask cannot remove it (ground
            truth and prediction overlap), and pulls the wrist's vertices down the arm.
            0 keeps every view (the paper).
        scan_points: how many points to sample on each frame's cleaned scan
            (``scans/clean/<id>.ply``, evenly by area, seed 0) as ``targets["scan"]
            (B, P, 3)`` mm, for the scan term (0: none).
        scan_dense_points: how many of each frame's cleaned-scan vertices (a fixed random
            subset, seed 0) with their unit normals as ``targets["scan_dense"]`` and
            ``targets["scan_dense_normals"] (B, P, 3)``, for the scan term's other direction
            (``TrainConfig.w_scan_reverse``; 0: none).
    """

    def __init__(self, subject, ids, quaternions, root, stride: int = 1, truth: bool = False,
                 cache_mb: float = 2048, forearm_cone: float = 0.0, scan_points: int = 0,
                 scan_dense_points: int = 0):
        self.subject, self.ids = subject, list(ids)
        self.q = torch.as_tensor(quaternions)
        self.root = torch.as_tensor(root)
        self.stride = int(stride)
        self.n_frames = len(self.ids)
        self.cache: OrderedDict = OrderedDict()
        self.cache_bytes = cache_mb * 2**20
        self._load_views = load_views
        self.forearm_cone = float(forearm_cone)
        self._random: dict[int, np.ndarray] = {}
        self._fixed: dict[int, tuple] = {}  # frame -> (K, R, t, depth) of its fixed views
        self.paths = [subject.root / "views" / f"{i}.npz" for i in self.ids]
        missing = [p for p in self.paths if not p.exists()]
        if missing:
            raise InputError(
                f"no view bank for {len(missing)} of {len(self.paths)} frame(s) (first: {missing[0].name}): "
                f"run `curate render {subject.root}` for them", subject.root / "views")  # fmt: skip
        first = self._bank(0)
        self.size = first.image_size
        self.truth = None
        self.true_poses = None  # (quaternions, root) of a studio's validation frames (prepare)
        if truth:
            self.truth = self._load_truth()
        self.scan = self._load_scans(int(scan_points)) if scan_points else None
        self.scan_dense = self._load_scan_vertices(int(scan_dense_points)) if scan_dense_points else None

    def _scan_paths(self) -> list[Path]:
        paths = [self.subject.root / "scans" / "clean" / f"{i}.ply" for i in self.ids]
        missing = [p for p in paths if not p.exists()]
        if missing:
            raise InputError(f"no cleaned scan for {len(missing)} of {len(paths)} training frame(s) (first: "
                             f"{missing[0].name}), which the scan term needs: run `curate clean "
                             f"{self.subject.root}`, or train with w_scan = 0 and w_scan_reverse = 0", missing[0].parent)  # fmt: skip
        return paths

    def _load_scans(self, n: int) -> torch.Tensor:
        pts = []
        for p in self._scan_paths():
            v, f = load_mesh(p)
            pts.append(sample_surface(v, f, n, seed=0)[0])
        return torch.as_tensor(np.stack(pts), dtype=torch.float32)

    def _load_scan_vertices(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``(points, normals)``, each ``(frames, n, 3)``: ``n`` vertices of each cleaned scan
        (all of them, some repeated, where it has fewer) and their area-weighted normals."""
        import trimesh

        pts, nrm = [], []
        for p in self._scan_paths():
            v, f = load_mesh(p)
            mesh = trimesh.Trimesh(v, f, process=False)
            rng = np.random.default_rng(0)
            pick = rng.choice(len(v), n, replace=len(v) < n)
            pts.append(np.asarray(v, np.float64)[pick])
            nrm.append(np.asarray(mesh.vertex_normals, np.float64)[pick])
        return (torch.as_tensor(np.stack(pts), dtype=torch.float32),
                torch.as_tensor(np.stack(nrm), dtype=torch.float32))  # fmt: skip

    def _load_truth(self):
        frames = [self.subject.frame(i) for i in self.ids]
        if not all(f.truth is not None and Path(f.truth).exists() for f in frames):
            return None
        return torch.as_tensor(np.stack([load_mesh(f.truth)[0] for f in frames]), dtype=torch.float32)

    def _bank(self, i: int):
        i = int(i)
        if i in self.cache:
            self.cache.move_to_end(i)
            return self.cache[i]
        bank = self._load_views(self.paths[i])
        if bank.image_size != getattr(self, "size", bank.image_size):
            raise InputError(f"image size {bank.image_size} differs from the other frames' {self.size}",
                             self.paths[i])
        if self.stride > 1:
            bank.depth = np.ascontiguousarray(bank.depth[:, ::self.stride, ::self.stride])
        self.cache[i] = bank
        while len(self.cache) > 1 and sum(b.depth.nbytes for b in self.cache.values()) > self.cache_bytes:
            self.cache.popitem(last=False)
        return bank

    def random_views(self, i: int) -> np.ndarray:
        """Indices into frame ``i``'s view bank of its training views (random views, less
        those in the forearm cone)."""
        i = int(i)
        if i not in self._random:
            bank = self._bank(i)
            views = bank.random
            if self.forearm_cone > 0 and len(views):
                from dhmlite.render.cameras import hand_axes

                kp = self.subject.frame(self.ids[i]).keypoints
                arm = -hand_axes(kp)[0]
                d = bank.cameras.centers[views] - kp.mean(0)
                cos = d @ arm / np.linalg.norm(d, axis=1)
                keep = cos < np.cos(np.deg2rad(self.forearm_cone))
                views = views[keep] if keep.any() else views
            self._random[i] = views
        return self._random[i]

    def n_views(self, i: int) -> int:
        """How many training views frame ``i`` has."""
        return len(self.random_views(i))

    def fixed_views(self, i: int) -> tuple:
        """``(K, R, t, depth)`` of frame ``i``'s fixed views, kept for good (4 maps a
        frame: a validation pass never reloads a bank, however many frames it holds)."""
        i = int(i)
        if i not in self._fixed:
            b = self._bank(i)
            K, R, t, depth = _pick(b, b.fixed)
            self._fixed[i] = (K, R, t, np.ascontiguousarray(depth))
        return self._fixed[i]

    def batch(self, frames, views, device, dtype) -> Batch:
        """``frames (B,)`` indices; ``views``: per item indices into that frame's random
        views (all of the same length), or None for the 4 fixed views."""
        frames = np.asarray(frames, dtype=np.int64)
        if views is None:
            parts = [self.fixed_views(i) for i in frames]
        else:
            parts = [_pick(self._bank(i), self.random_views(i)[v]) for i, v in zip(frames, views, strict=True)]
        if len({len(p[0]) for p in parts}) > 1:
            raise InputError("items of one batch must have as many views each", "views")
        H, W = self.size
        K, R, t, depth = (np.stack(x) for x in zip(*parts, strict=True))
        K, H, W = subsample_cameras(K, H, W, self.stride)
        f = torch.as_tensor(frames)
        targets = {"depth": torch.as_tensor(depth).to(device, dtype),
                   "K": torch.as_tensor(K).to(device, dtype), "R": torch.as_tensor(R).to(device, dtype),
                   "t": torch.as_tensor(t).to(device, dtype), "size": (H, W)}  # fmt: skip
        if self.truth is not None:
            targets["truth"] = self.truth[f].to(device, dtype)
        if self.scan is not None:
            targets["scan"] = self.scan[f].to(device, dtype)
        if self.scan_dense is not None:
            targets["scan_dense"] = self.scan_dense[0][f].to(device, dtype)
            targets["scan_dense_normals"] = self.scan_dense[1][f].to(device, dtype)
        return Batch(f, self.q[f].to(device, dtype), self.root[f].to(device, dtype), targets)


# ------------------------------------------------------------------ the objective
def wrist_kernel(kernel: int, stride: int) -> int:
    """The wrist mask's opening size on maps subsampled by ``stride``: ``kernel / stride``
    rounded to the nearest odd integer >= 1 (so the same forearm survives the opening)."""
    return max(1, 2 * round((kernel / stride - 1) / 2) + 1)


def wrist_cut_distance(hand, where: str, offset: float = 0.0) -> float:
    """mm along the wrist joint's x-axis (toward the forearm) from the wrist joint to the
    wrist cut's plane: ``"joint"`` 0, ``"template"`` the farthest rest vertex of ``hand``
    along that axis (where the mesh ends); plus ``offset``."""
    if where == "joint":
        return float(offset)
    if where != "template":
        raise InputError(f"expected 'template' or 'joint', got {where!r}", "wrist_cut")
    bind = np.asarray(hand.bind, dtype=np.float64)
    side = (np.asarray(hand.verts, dtype=np.float64) - bind[0, :3, 3]) @ bind[0, :3, 0]
    return float(side.max() + offset)


class DepthObjective:
    """Per-item loss terms of predicted meshes against a :class:`ViewBankSource` batch.

    Terms (each ``(B,)``): ``depth`` (L_DM), ``penetration`` (L_P), ``laplacian`` (L_L);
    with ``vertex_error=True`` and true meshes in the batch, also ``vertex_mm``: the mean
    distance of the predicted vertices to the true ones (weight 0, for reporting); with
    ``total=True``, first, ``loss``: the weighted sum of the terms (a validation criterion).
    ``weights`` holds the weights of the total (the paper: 1, 1, 5).
    """

    def __init__(self, hand, faces: torch.Tensor, config, terms=("depth", "penetration", "laplacian"),
                 vertex_error: bool = False, total: bool = False):
        self.losses = losses
        self.faces = torch.as_tensor(faces, dtype=torch.int64)
        self.terms = tuple(terms)
        self.depth_settings = losses.DepthLossSettings(
            mask=config.depth_mask, agree_mm=getattr(config, "depth_agree_mm", 2.0),
            wrist=config.wrist_mask, kernel=wrist_kernel(config.wrist_kernel, config.stride), reduction="none")
        self.vertex_error = vertex_error
        self.total = total
        self.names = (("loss",) if total else ()) + self.terms + (("vertex_mm",) if vertex_error else ())
        w = {"depth": config.w_depth, "penetration": config.w_penetration, "laplacian": config.w_laplacian,
             "scan": getattr(config, "w_scan", 0.0), "scan_reverse": getattr(config, "w_scan_reverse", 0.0)}
        self.weights = {k: w[k] for k in self.terms}
        self.scan_max_mm = float(getattr(config, "scan_max_mm", 5.0))
        self.bind = torch.as_tensor(hand.bind)
        self.bind_local = local_bind(self.bind, hand.parents)
        self.parents = np.asarray(hand.parents)
        self.wrist_cut = None  # mm along the wrist joint's +x (toward the forearm) of the cut plane
        if getattr(config, "wrist_cut", "none") != "none":
            self.wrist_cut = wrist_cut_distance(hand, config.wrist_cut, config.wrist_cut_offset)
        # the scan term always leaves the forearm out, beyond its own plane
        self.scan_cut = wrist_cut_distance(hand, getattr(config, "scan_cut", "joint"))
        self.spheres = None
        if "penetration" in self.terms:
            self.spheres = losses.penetration_spheres(hand.joint_positions, hand.verts, hand.parents,
                                                      hand.weights, hand.joint_names)
        self._on: dict = {}

    def _moved(self, name, like):
        key = (name, like.device, like.dtype)
        if key not in self._on:
            v = getattr(self, name)
            self._on[key] = v.to(like.device, like.dtype) if torch.is_tensor(v) else v.to(like.device, like.dtype)
        return self._on[key]

    def render(self, verts, batch):
        """``(B, N, H, W)`` depth of ``verts`` seen from the batch's cameras."""
        T = batch.targets
        return render_depth(verts, self.faces.to(verts.device), T["K"], T["R"], T["t"], *T["size"])

    def transforms(self, batch) -> torch.Tensor:
        """``(B, J, 4, 4)`` posed joint-to-world transforms of the batch's poses."""
        q = batch.quaternions
        return forward_kinematics(quaternion_to_matrix(q), self._moved("bind", q), self.parents, batch.root,
                                  bind_local=self._moved("bind_local", q))

    def joints(self, batch) -> torch.Tensor:
        """``(B, J, 3)`` posed joint positions of the batch's poses (no correctives move
        joints, so they carry no gradient to the decoder)."""
        return self.transforms(batch)[..., :3, 3]

    def wrist_plane(self, batch, distance: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The wrist cut's plane of each item: ``point (B, 3)`` mm and unit ``normal (B, 3)``
        (the posed wrist joint's x-axis, toward the forearm; TrainConfig.wrist_cut), at
        ``distance`` mm from the joint along it (default: the wrist cut's)."""
        G = self.transforms(batch).detach()
        normal = G[:, 0, :3, 0]
        d = self.wrist_cut if distance is None else distance
        return G[:, 0, :3, 3] + d * normal, normal

    def excluded(self, pred_depth, batch) -> torch.Tensor | None:
        """``(B, N, H, W)`` bool: the pixels of the prediction or of the ground truth beyond
        the wrist plane (None without a wrist cut)."""
        if self.wrist_cut is None:
            return None
        T = batch.targets
        point, normal = self.wrist_plane(batch)
        cams = (T["K"], T["R"], T["t"], point, normal)
        return (self.losses.beyond_plane(pred_depth.detach(), *cams)
                | self.losses.beyond_plane(T["depth"], *cams))

    def __call__(self, verts: torch.Tensor, batch: Batch) -> dict[str, torch.Tensor]:
        T = batch.targets
        out = {}
        if "depth" in self.terms:
            pred = self.render(verts, batch)
            out["depth"] = self.losses.depth_loss(pred, T["depth"], self.depth_settings, self.excluded(pred, batch))
        if "penetration" in self.terms:
            out["penetration"] = self.losses.penetration_loss(
                self.joints(batch).to(verts.dtype), verts, self._moved("spheres", verts), reduction="none")
        if "laplacian" in self.terms:
            out["laplacian"] = self.losses.laplacian_loss(verts, self.faces.to(verts.device), reduction="none")
        if "scan" in self.terms or "scan_reverse" in self.terms:
            plane = self.wrist_plane(batch, self.scan_cut)
        if "scan" in self.terms:
            x = T["scan"]
            out["scan"] = self.losses.scan_loss(verts, self.faces, x, _hand_side(x, *plane), self.scan_max_mm,
                                                reduction="none")  # fmt: skip
        if "scan_reverse" in self.terms:
            out["scan_reverse"] = self.losses.mesh_to_scan_loss(
                verts, self.faces, T["scan_dense"], T["scan_dense_normals"], _hand_side(verts.detach(), *plane),
                self.scan_max_mm, reduction="none")
        if self.vertex_error and "truth" in T:
            out["vertex_mm"] = (verts - T["truth"]).norm(dim=-1).mean(-1)
        if self.total:
            out["loss"] = sum(self.weights[k] * out[k] for k in self.terms)
        return out


def _hand_side(x: torch.Tensor, point: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
    """``(B, N)`` bool: which of ``x (B, N, 3)`` lie on the hand's side of each item's wrist
    plane (``point``, ``normal (B, 3)``: :meth:`DepthObjective.wrist_plane`)."""
    return ((x - point[:, None].to(x.dtype)) * normal[:, None].to(x.dtype)).sum(-1) < 0


# ------------------------------------------------------------------ everything from a subject
@dataclass
class Setup:
    """What :func:`prepare` builds: the decoder (untrained), training and validation
    sources and objectives, the frame ids, and notes for run.json."""

    decoder: object
    source: ViewBankSource
    objective: DepthObjective
    val_source: ViewBankSource | None
    val_objective: DepthObjective | None
    train_ids: list[str]
    val_ids: list[str]
    bone_lengths: np.ndarray
    notes: dict = field(default_factory=dict)
    pose_library: np.ndarray | None = None


#: where :func:`validation_ids` found the frames (run.json's ``views_source.val_source``)
VAL_SPLIT, VAL_UNSELECTED, VAL_NONE = "val split", "unselected training frames", "none"


def val_pose_init(config) -> str:
    """How the validation frames are posed: ``"keypoints"`` or ``"scan"``
    (``TrainConfig.val_pose_init``; ``"train"``: ``"scan"`` when the training poses are
    registered, else ``"keypoints"``)."""
    how = getattr(config, "val_pose_init", "keypoints")
    if how == "train":
        return "scan" if getattr(config, "pose_init", "keypoints") == "scan" else "keypoints"
    return how


def validation_ids(subject, n: int, train_ids) -> tuple[list[str], str]:
    """The frames ``train`` validates on (and so chooses its best epoch on), and where they
    come from. Never a test frame:

    - :data:`VAL_SPLIT`: the subject's ``val`` split (``dhmlite synth`` writes one);
    - :data:`VAL_UNSELECTED`: without one (older studio folders, real data), the
      training-split frames not in ``train_ids`` that have a view bank
      (``views/<id>.npz``): the rest of the library, unseen by the trainer;
    - :data:`VAL_NONE`: neither (``[]``).

    ``n`` of them, evenly spaced in subject order (0 = all).
    """
    ids, source = [f.id for f in subject.split("val")], VAL_SPLIT
    if not ids:
        chosen = set(train_ids)
        ids = [f.id for f in subject.split("train")
               if f.id not in chosen and (subject.root / "views" / f"{f.id}.npz").exists()]
        source = VAL_UNSELECTED if ids else VAL_NONE
    if n and n < len(ids):
        ids = [ids[i] for i in np.linspace(0, len(ids) - 1, n).round().astype(int)]
    return ids, source


def prepare(subject_folder: str | os.PathLike, config, quiet: bool = False, run: str | os.PathLike | None = None) -> Setup:
    """Load a curated subject and build the decoder, sources and objectives for ``config``
    (``run``: the run folder, where ``pose_init = "scan"`` caches its registered poses)."""
    subject = load_subject(subject_folder)
    if not (subject.root / "views").is_dir():
        raise InputError("no view bank (views/): run `curate render SUBJECT` first", subject.root)
    ids = training_frame_ids(subject, config)
    template, skeleton_notes = subject_template(subject, getattr(config, "skeleton", "mean"))
    bl = template.bone_lengths()
    spec = DecoderSpec(correctives=config.correctives, skinning=config.skinning, code_dim=config.code_dim,
                       hidden=config.hidden, seed=config.seed, init_scale=config.init_scale,
                       pose_input=config.pose_input, pose_scale=config.pose_scale,
                       offsets=getattr(config, "offsets", "free"),
                       pose_support=getattr(config, "pose_support", "global"))
    decoder = Decoder(template, spec, bone_lengths=bl)
    solver = PoseSolver(template, dtype=torch.float64)
    start = (PoseSolver(template, dtype=torch.float64, method="fit")
             if getattr(config, "register_start", "closed") == "fit" else solver)  # fmt: skip
    register = registration_options(config)
    pose_init = getattr(config, "pose_init", "keypoints")
    q, root = frame_poses(subject, ids, start if pose_init == "scan" else solver, bl)
    if pose_init == "truth":
        q, root = true_poses(subject, ids)
    if pose_init == "scan":
        q, root = registered_poses(subject, ids, template, q, root,
                                   None if run is None else Path(run) / REGISTERED_POSES, quiet, **register)
    w_scan = getattr(config, "w_scan", 0.0)
    w_reverse = getattr(config, "w_scan_reverse", 0.0)
    dense = getattr(config, "scan_reverse_points", 0) if w_reverse > 0 else 0
    source = ViewBankSource(subject, ids, q, root, stride=config.stride, forearm_cone=config.forearm_cone,
                            scan_points=config.scan_points if w_scan > 0 else 0, scan_dense_points=dense)
    scan_terms = (("scan",) if w_scan > 0 else ()) + (("scan_reverse",) if w_reverse > 0 else ())
    terms = ("depth", "penetration", "laplacian") + scan_terms
    objective = DepthObjective(template, decoder.faces, config, terms=terms)
    val_ids, val_from = validation_ids(subject, config.val_frames, ids)
    val_source = val_objective = None
    if val_from == VAL_SPLIT:
        log.info("%s: validating on %d frames of the 'val' split", subject.root, len(val_ids))
    elif val_from == VAL_UNSELECTED:
        log.warning("%s: no 'val' split: validating on %d training frames that are not trained on "
                    "(not in the %d selected)", subject.root, len(val_ids), len(ids))
    else:
        log.warning("%s: no 'val' split and no unselected training frame with a view bank: training without "
                    "validation (best.pt = the lowest training loss; `curate render SUBJECT --frames FILE` "
                    "renders more training frames)", subject.root)
    if val_ids:
        val_scan = val_pose_init(config) == "scan"
        vq, vroot = frame_poses(subject, val_ids, start if val_scan else solver, bl)
        if val_scan:
            vq, vroot = registered_poses(subject, val_ids, template, vq, vroot,
                                         None if run is None else Path(run) / VAL_REGISTERED_POSES, quiet,
                                         **register)  # fmt: skip
        val_source = ViewBankSource(subject, val_ids, vq, vroot, stride=config.stride, truth=True,
                                    scan_points=config.scan_points if val_scan and w_scan > 0 else 0,
                                    scan_dense_points=dense if val_scan else 0)  # fmt: skip
        if val_source.truth is not None and (Path(subject.root) / "truth" / "poses.npz").exists():
            # a studio: the shape's own error at the val frames' true poses, beside the one at
            # their solved poses (a diagnostic: the checkpoint is still chosen by depth)
            val_source.true_poses = tuple(x.float() for x in true_poses(subject, val_ids))
        val_terms = ("depth",) + (scan_terms if val_scan else ())
        val_objective = DepthObjective(template, decoder.faces, config, terms=val_terms,
                                       vertex_error=val_source.truth is not None, total=val_scan)
    notes = {"n_train_frames": len(ids), "n_val_frames": len(val_ids), "val_source": val_from,
             "pose_init": getattr(config, "pose_init", "keypoints"),
             "image_size": list(source.size), "stride": config.stride, **skeleton_notes}  # fmt: skip
    return Setup(decoder, source, objective, val_source, val_objective, ids, val_ids, bl, notes,
                 pose_library=pose_library(subject))
