"""The depth view bank: one ``views/<frame_id>.npz`` per frame, written by ``curate render``.

Format (``np.savez_compressed``; read with :func:`load_views`)::

    format       ()           str     "dhmlite-views"
    version      ()           int64   1
    frame_id     ()           str     the frame's id (manifest.json)
    depth        (N, H, W)    float32 camera-space z, mm, 0 = background (no hit)
    K            (N, 3, 3)    float64 intrinsics, pixels
    R            (N, 3, 3)    float64 world-to-camera rotation
    t            (N, 3)       float64 world-to-camera translation, mm (x_cam = R x + t)
    image_size   (2,)         int64   [H, W]
    fixed        (4,)         int64   indices into N of the fixed views, in FIXED_VIEWS order
    fixed_names  (4,)         str     "top", "bottom", "left", "right"
    seed         ()           int64   seed of the random view directions
    source       ()           str     the mesh that was rendered (path relative to the subject)
    settings     ()           str     JSON of the RenderSettings used

Views ``0 .. N-5`` are seeded random directions on a sphere around the hand; the last 4
are the fixed evaluation views (see :mod:`dhmlite.render.cameras`). Cameras follow
DESIGN.md (OpenCV; pixel ``[v, u]`` samples ``K^-1 (u, v, 1)``). The world frame is the
subject's (the scan's and the keypoints'), so a predicted mesh in that frame renders
from the same cameras.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dhmlite.errors import InputError
from dhmlite.io.atomic import save_npz
from dhmlite.render.cameras import FIXED_VIEWS, Cameras

FORMAT = "dhmlite-views"
VERSION = 1
_KEYS = ("format", "version", "frame_id", "depth", "K", "R", "t", "image_size", "fixed")


@dataclass
class ViewBank:
    """One frame's ground-truth depth views.

    Attributes:
        frame_id: the frame's id.
        depth: ``(N, H, W)`` float32, mm, 0 = background.
        cameras: the ``N`` :class:`Cameras`.
        fixed: ``(4,)`` int64 indices of the fixed views (:data:`FIXED_VIEWS` order).
        seed, source, settings: how it was made.
    """

    frame_id: str
    depth: np.ndarray
    cameras: Cameras
    fixed: np.ndarray
    seed: int = 0
    source: str = ""
    settings: dict | None = None

    @property
    def image_size(self) -> tuple[int, int]:
        return self.cameras.height, self.cameras.width

    @property
    def random(self) -> np.ndarray:
        """``(N - 4,)`` indices of the random views."""
        return np.setdiff1d(np.arange(len(self.cameras)), self.fixed)

    def fixed_view(self, name: str) -> int:
        """Index of the fixed view ``name`` (one of :data:`FIXED_VIEWS`)."""
        if name not in FIXED_VIEWS:
            raise InputError(f"expected one of {FIXED_VIEWS}, got {name!r}", "view")
        return int(self.fixed[FIXED_VIEWS.index(name)])


def save_views(path: str | os.PathLike, bank: ViewBank) -> None:
    """Write ``bank`` to ``path`` (atomically, compressed)."""
    cams = bank.cameras
    if bank.depth.shape != (len(cams), cams.height, cams.width):
        raise InputError(f"depth {bank.depth.shape} does not match {len(cams)} cameras of "
                         f"{cams.height}x{cams.width}", "depth")  # fmt: skip
    save_npz(
        path, format=np.array(FORMAT), version=np.int64(VERSION), frame_id=np.array(bank.frame_id),
        depth=np.asarray(bank.depth, dtype=np.float32), K=cams.K, R=cams.R, t=cams.t,
        image_size=np.array([cams.height, cams.width], dtype=np.int64),
        fixed=np.asarray(bank.fixed, dtype=np.int64), fixed_names=np.array(FIXED_VIEWS),
        seed=np.int64(bank.seed), source=np.array(str(bank.source)),
        settings=np.array(json.dumps(bank.settings or {})),
    )  # fmt: skip


def load_views(path: str | os.PathLike) -> ViewBank:
    """Read one ``views/<frame_id>.npz`` (see the module docstring); raises :class:`InputError`
    naming the file if it is missing, not a view bank, or inconsistent."""
    path = Path(path)
    if not path.exists():
        raise InputError("view bank file not found (run `curate render`)", path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile/pickle/ValueError for broken files
        raise InputError(f"could not be read as a view bank ({type(e).__name__}: {e})", path) from None
    missing = [k for k in _KEYS if k not in data]
    if missing or str(data.get("format")) != FORMAT:
        raise InputError(f"not a {FORMAT} file (missing {', '.join(missing) or 'format tag'})", path)
    if int(data["version"]) > VERSION:
        raise InputError(f"view bank version {int(data['version'])} is newer than this dhmlite "
                         f"reads ({VERSION})", path)  # fmt: skip
    h, w = (int(s) for s in data["image_size"])
    try:
        cams = Cameras(data["K"], data["R"], data["t"], h, w)
    except InputError as e:
        raise InputError(e.detail, path) from None
    depth = data["depth"]
    if depth.shape != (len(cams), h, w):
        raise InputError(f"depth has shape {depth.shape}, expected {(len(cams), h, w)}", path)
    settings = json.loads(str(data["settings"])) if "settings" in data else None
    return ViewBank(
        frame_id=str(data["frame_id"]), depth=depth.astype(np.float32, copy=False), cameras=cams,
        fixed=data["fixed"].astype(np.int64), seed=int(data.get("seed", 0)),
        source=str(data.get("source", "")), settings=settings,
    )  # fmt: skip
