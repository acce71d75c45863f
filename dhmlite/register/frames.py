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


#: the short registration after a regrid (as ``curate keypoints``' own)
SHORT_ITERATIONS = 6
SHORT_SIGMA_START = 4.0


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
                reg, changed = _regrid(hand, reg, points, normals, settings, model, str(path))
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


def _regrid(hand, reg, points, normals, settings: RegisterSettings, model, where: str):
    """``(registration, digits)``: ``reg`` or, where some digits' grid choice about it
    differs and the short registration from there fits better, that one and the digits."""
    from dataclasses import replace

    from dhmlite.register.align import regrid_digits

    q2, changed = regrid_digits(hand, points, reg.quaternions.numpy(), reg.root.numpy())
    if not changed:
        return reg, []
    short = replace(settings, iterations=SHORT_ITERATIONS, rigid_iterations=0,
                    sigma_start=min(SHORT_SIGMA_START, settings.sigma_start))  # fmt: skip
    try:
        reg2 = register_scan(hand, torch.as_tensor(q2), reg.root, points, normals, short, model=model, where=where)
    except RegistrationError:
        return reg, []
    return (reg2, changed) if reg2.fit_mm < reg.fit_mm else (reg, [])
