"""Register the frames of a subject: each frame's cleaned scan (``scans/clean/<id>.ply``,
:mod:`dhmlite.curate.clean`'s output) against the template posed from its keypoints.

With ``regrid``, each frame's digits are then searched again about the registered pose
(:func:`dhmlite.register.align.regrid_digits`, as ``curate keypoints`` does) and a short
registration runs from the digits that change, kept where it fits better: a finger that a
keypoint start puts into a wrong local minimum (fingers curled in a fist, whose keypoints
bunch up) is found again.

A frame whose registration fails (:class:`RegistrationError`: an empty scan, a scan of
another pose) keeps its initial pose, is marked ``"skipped"`` and is logged as a warning
naming the frame and the reason: never a silent wrong pose.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from dhmlite.errors import InputError
from dhmlite.io.meshes import load_mesh
from dhmlite.register.align import regrid_registration, short_settings
from dhmlite.register.articulated import (
    ArticulatedModel,
    RegisterSettings,
    RegistrationError,
    register_scan,
    scan_from_mesh,
)

log = logging.getLogger(__name__)


@dataclass
class FrameRegistrations:
    """What :func:`register_frames` returns.

    Attributes:
        ids: ``N`` frame ids.
        quaternions: ``(N, 22, 4)`` float64, the registered poses (the initial ones where skipped).
        root: ``(N, 3)`` float64 mm.
        status: per frame ``"converged"``, ``"max_iterations"`` or ``"skipped"``.
        reports: per frame id, :meth:`Registration.summary` or ``{"status": "skipped", "error": message}``.
    """

    ids: list[str]
    quaternions: torch.Tensor
    root: torch.Tensor
    status: list[str]
    reports: dict = field(default_factory=dict)

    @property
    def skipped(self) -> list[str]:
        return [i for i, s in zip(self.ids, self.status, strict=True) if s == "skipped"]


def clean_scan_path(subject, frame_id: str) -> Path:
    """``SUBJECT/scans/clean/<id>.ply``, the cleaned scan of a frame."""
    return Path(subject.root) / "scans" / "clean" / f"{frame_id}.ply"


def register_frames(subject, ids, hand, quaternions, root, settings: RegisterSettings | None = None,
                    rest_offsets=None, progress: bool = False, regrid: bool = False) -> FrameRegistrations:
    """Register frames ``ids`` of ``subject`` from their initial poses.

    Args:
        subject: a :class:`dhmlite.io.Subject` whose scans are cleaned (``curate clean``).
        ids: ``N`` frame ids.
        hand: the template posed (as the decoder poses it: ``with_bone_lengths``).
        quaternions: ``(N, 22, 4)`` initial local rotations; ``root (N, 3)`` mm.
        settings: :class:`RegisterSettings`.
        rest_offsets: optional ``(V, 3)`` mm added to the template's rest vertices.
        progress: a progress bar on stderr.
        regrid: search each frame's digits again after its registration (the module docstring).

    Raises:
        InputError: a frame has no cleaned scan (run ``curate clean`` first).
    """
    settings = settings or RegisterSettings()
    ids = list(ids)
    q0 = torch.as_tensor(np.asarray(quaternions), dtype=torch.float64)
    r0 = torch.as_tensor(np.asarray(root), dtype=torch.float64)
    if q0.shape != (len(ids), hand.n_joints, 4) or r0.shape != (len(ids), 3):
        raise InputError(f"expected quaternions ({len(ids)}, {hand.n_joints}, 4) and root ({len(ids)}, 3), "
                         f"got {tuple(q0.shape)} and {tuple(r0.shape)}", "quaternions")  # fmt: skip
    missing = [i for i in ids if not clean_scan_path(subject, i).exists()]
    if missing:
        raise InputError(f"no cleaned scan for {len(missing)} frame(s) (first: {missing[0]}): run "
                         f"`curate clean {subject.root}` first", Path(subject.root) / "scans" / "clean")  # fmt: skip
    model = ArticulatedModel(hand, rest_offsets, settings.fixed, skinning=settings.skinning)
    q, r = q0.clone(), r0.clone()
    status, reports = [], {}
    it = ids
    if progress:
        from tqdm import tqdm

        it = tqdm(ids, desc="register", unit="frame")
    for k, fid in enumerate(it):
        path = clean_scan_path(subject, fid)
        try:
            points, normals = scan_from_mesh(*load_mesh(path))
            reg = register_scan(hand, q0[k], r0[k], points, normals, settings, model=model, where=str(path))
            changed, first_fit = [], reg.fit_mm
            if regrid:
                reg, changed, _ = regrid_registration(hand, reg, points, normals, short_settings(settings), model,
                                                      str(path))  # fmt: skip
        except RegistrationError as e:
            log.warning("register: skipping %s, it keeps its keypoint pose: %s", fid, e)
            status.append("skipped")
            reports[fid] = {"status": "skipped", "error": str(e)}
            continue
        q[k], r[k] = reg.quaternions, reg.root
        status.append(reg.status)
        reports[fid] = reg.summary()
        if regrid:
            reports[fid]["regrid"] = {"digits": changed, "fit_mm_before": first_fit}
    return FrameRegistrations(ids, q, r, status, reports)

