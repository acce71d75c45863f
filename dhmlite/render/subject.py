"""A subject's ground-truth depth view bank (``views/<id>.npz``), as ``curate render``
writes it.

Which frames: ``--frames FILE`` (a ``selection.json``: ``{"frames": [ids], ...}``), else
the subject's own ``selection.json`` when it has one, else every frame; and always the
held-out frames as well (splits ``val`` and ``test``), because training validates and
evaluation scores on their 4 fixed views (``--no-test`` leaves them out). Which mesh: ``scans/clean/<id>.ply`` when ``curate
clean`` made one, else the frame's raw scan. Cameras are framed on the frame's 21
keypoints (the hand only, so a scan's forearm does not set the crop).

Restartable: a frame whose ``views/<id>.npz`` exists is skipped unless ``--force``;
each file is written atomically.
"""

from __future__ import annotations

import logging
import os
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

from dhmlite.errors import InputError
from dhmlite.io import load_mesh, load_subject
from dhmlite.io.selection import read_selection
from dhmlite.render.cameras import Framing, hand_cameras
from dhmlite.render.raycast import raycast_depth
from dhmlite.render.viewbank import ViewBank, save_views

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RenderSettings:
    """Settings of the view bank.

    Attributes:
        views: random views per frame (default 60; the 4 fixed views come on top).
        size: image side in pixels (default 256, DeepHandMesh's).
        seed: base seed; frame ``id`` uses ``seed + crc32(id)`` for its view directions.
        framing: :class:`dhmlite.render.cameras.Framing` (distance, pad, scale).
    """

    views: int = 60
    size: int = 256
    seed: int = 0
    framing: Framing = field(default_factory=Framing)

    def __post_init__(self):
        if self.views < 0 or self.size < 8:
            raise InputError(f"expected views >= 0 and size >= 8, got {self.views}, {self.size}", "settings")


def frame_seed(seed: int, frame_id: str) -> int:
    """The seed of one frame's random view directions (stable across runs and machines)."""
    return (int(seed) + zlib.crc32(str(frame_id).encode())) % (2**31)


def render_views(verts, faces, keypoints, frame_id: str, settings: RenderSettings = RenderSettings(),
                 source: str = "") -> ViewBank:
    """One frame's :class:`ViewBank`: cameras framed on ``keypoints (21, 3)``, depth of the
    mesh ``verts (V, 3), faces (F, 3)`` (mm) by Open3D ray casting."""
    seed = frame_seed(settings.seed, frame_id)
    cams, fixed = hand_cameras(keypoints, settings.views, settings.size, seed, settings.framing)
    depth = raycast_depth(verts, faces, cams)
    return ViewBank(frame_id, depth, cams, fixed, seed, source, asdict(settings))


def frames_to_render(subject, frames_file: str | os.PathLike | None = None,
                     with_test: bool = True) -> list[str]:
    """The frame ids ``curate render`` renders (see the module docstring), in subject order."""
    ids = [f.id for f in subject.frames]
    path = Path(frames_file) if frames_file is not None else subject.root / "selection.json"
    if frames_file is not None or path.exists():
        chosen = set(read_selection(path, ids))
    else:
        chosen = set(ids)
    if with_test:
        chosen |= {f.id for f in subject.frames if f.split in ("val", "test")}
    return [i for i in ids if i in chosen]


def mesh_for(subject, frame) -> Path:
    """The scan to render for ``frame``: ``scans/clean/<id>.ply`` if present, else the raw one."""
    clean = subject.root / "scans" / "clean" / f"{frame.id}.ply"
    if clean.exists():
        return clean
    if frame.scan is None:
        raise InputError(f"frame {frame.id!r} has no scan", subject.root / "manifest.json")
    return Path(frame.scan)


def render_subject(folder: str | os.PathLike, settings: RenderSettings = RenderSettings(),
                   frames_file=None, with_test: bool = True, force: bool = False,
                   progress: bool = True) -> dict:
    """Write ``views/<id>.npz`` for the frames of the subject in ``folder``; returns a summary."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    subject = load_subject(folder)
    ids = frames_to_render(subject, frames_file, with_test)
    out_dir = subject.root / "views"
    done = skipped = 0
    rays = 0
    for fid in tqdm(ids, desc="render", unit="frame", disable=not progress):
        path = out_dir / f"{fid}.npz"
        if path.exists() and not force:
            skipped += 1
            continue
        frame = subject.frame(fid)
        scan = mesh_for(subject, frame)
        verts, faces = load_mesh(scan)
        rel = os.path.relpath(scan, subject.root)
        bank = render_views(verts, faces, frame.keypoints, fid, settings, rel)
        save_views(path, bank)
        rays += bank.depth.size
        done += 1
    secs = time.perf_counter() - t0
    return {"folder": str(subject.root), "frames": len(ids), "rendered": done, "skipped": skipped,
            "views_per_frame": settings.views + 4, "size": settings.size, "rays": rays,
            "seconds": round(secs, 2)}  # fmt: skip
