"""A subject folder: DeepHandMesh's layout plus a ``manifest.json``.

::

    SUBJECT/
      manifest.json          frames, their sequence and split (below)
      hand_model/            DeepHandMesh template (hand.obj, skeleton.txt, ...), cm on disk
      keypoints/<id>.pts     21 right-hand keypoints per frame, mm
      scans/raw/<id>.ply     raw scans, mm (never modified by any command)
      scans/clean/<id>.ply   written by ``curate clean``
      selection.json         written by ``curate select``
      views/<id>.npz         the depth view bank, written by ``curate render``
      truth/                 synthetic subjects only: true meshes, rotations, bone lengths

``manifest.json``::

    {"format": "dhmlite-subject", "version": 1, "name": "studio", "units": "mm",
     "frames": [{"id": "train_0000", "sequence": "power_grasp", "split": "train",
                 "keypoints": "keypoints/train_0000.pts", "scan": "scans/raw/train_0000.ply",
                 "truth": "truth/meshes/train_0000.ply"}, ...]}

Paths are relative to the subject folder; ``scan`` and ``truth`` may be null. ``split`` is
``train`` (the library training draws its poses from), ``val`` (held out for choosing
epochs and checkpoints; the studio writes sequences of its own) or ``test`` (held out for
evaluation only; nothing is ever chosen on it). A DeepHandMesh folder without a manifest
is read by pairing ``keypoints/**/*.pts`` with scans of the same stem (all frames
``train``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dhmlite.errors import InputError
from dhmlite.io.atomic import write_json
from dhmlite.io.files import read_json
from dhmlite.io.hand_model import load_hand_model
from dhmlite.io.keypoints import load_keypoints
from dhmlite.io.meshes import MESH_SUFFIXES
from dhmlite.rig.hand import N_JOINTS, HandModel

MANIFEST = "manifest.json"
#: the splits a frame may belong to (see the module docstring)
SPLITS = ("train", "val", "test")
_SPLITS_TEXT = " or ".join(f"'{s}'" for s in SPLITS)


@dataclass
class Frame:
    """One captured frame. ``keypoints (21, 3)`` mm, ``valid (21,)``; paths are absolute."""

    id: str
    keypoints: np.ndarray
    valid: np.ndarray
    scan: Path | None
    split: str  #: one of :data:`SPLITS`
    sequence: str
    truth: Path | None = None
    keypoints_path: Path | None = None


@dataclass
class Subject:
    """A subject: its template ``hand``, its ``frames`` and the folder it lives in."""

    hand: HandModel
    frames: list[Frame]
    root: Path
    name: str = "subject"
    meta: dict = field(default_factory=dict)

    def frame(self, frame_id: str) -> Frame:
        for f in self.frames:
            if f.id == frame_id:
                return f
        raise InputError(f"no frame with id {frame_id!r}", self.root / MANIFEST)

    def split(self, split: str) -> list[Frame]:
        return [f for f in self.frames if f.split == split]

    def keypoints(self, split: str | None = None) -> np.ndarray:
        """``(N, 21, 3)`` keypoints of the frames of ``split`` (all when None)."""
        frames = self.frames if split is None else self.split(split)
        return np.stack([f.keypoints for f in frames]) if frames else np.zeros((0, 21, 3))


def _rel(root: Path, p) -> Path | None:
    return None if p in (None, "") else root / p


def load_manifest(folder: str | os.PathLike) -> dict:
    path = Path(folder) / MANIFEST
    obj = read_json(path, missing="no manifest.json (is this a subject folder? `dhmlite synth OUT` makes one)")
    if not isinstance(obj, dict) or not isinstance(obj.get("frames"), list):
        raise InputError("expected an object with a 'frames' list", path)
    for i, fr in enumerate(obj["frames"]):
        if not isinstance(fr, dict) or "id" not in fr or "keypoints" not in fr:
            raise InputError(f"frame {i}: needs at least 'id' and 'keypoints'", path)
        if fr.get("split", "train") not in SPLITS:
            raise InputError(f"frame {fr['id']!r}: split must be {_SPLITS_TEXT}, got {fr.get('split')!r}", path)
    ids = [fr["id"] for fr in obj["frames"]]
    if len(set(ids)) != len(ids):
        raise InputError("frame ids are not unique", path)
    return obj


def save_manifest(folder: str | os.PathLike, frames: list[dict], name: str = "subject", **extra) -> None:
    """Write ``manifest.json`` (atomically). ``frames``: dicts with id, sequence, split,
    keypoints, scan, truth (paths relative to ``folder``)."""
    for fr in frames:
        if fr.get("split", "train") not in SPLITS:
            raise InputError(f"frame {fr.get('id')!r}: split must be {_SPLITS_TEXT}, got {fr.get('split')!r}",
                             "frames")
    obj = {"format": "dhmlite-subject", "version": 1, "name": name, "units": "mm", **extra,
           "frames": frames}  # fmt: skip
    write_json(Path(folder) / MANIFEST, obj)


def _discover_frames(root: Path) -> list[dict]:
    """Frames of a DeepHandMesh folder without a manifest: keypoints/**/*.pts + scans."""
    kp_files = sorted((root / "keypoints").rglob("*.pts")) if (root / "keypoints").is_dir() else []
    if not kp_files:
        raise InputError("no manifest.json and no keypoints/**/*.pts: not a subject folder", root)
    scans = {}
    for d in ("scans/raw", "scans", "3D_scans_decimated"):
        if (root / d).is_dir():
            for p in (root / d).rglob("*"):
                if p.suffix.lower() in MESH_SUFFIXES:
                    scans.setdefault(p.stem, p)
    frames = []
    for p in kp_files:
        rel = p.relative_to(root)
        fid = str(rel.with_suffix("")).replace(os.sep, "_").removeprefix("keypoints_")
        scan = scans.get(p.stem)
        frames.append({"id": fid, "sequence": p.parent.name, "split": "train",
                       "keypoints": str(rel), "scan": None if scan is None else str(scan.relative_to(root)),
                       "truth": None})  # fmt: skip
    return frames


def load_subject(folder: str | os.PathLike, hand: HandModel | None = None) -> Subject:
    """Load a subject folder (see the module docstring) into a :class:`Subject`."""
    root = Path(folder)
    if not root.is_dir():
        raise InputError("subject folder not found", root)
    if (root / MANIFEST).exists():
        manifest = load_manifest(root)
    else:
        manifest = {"name": root.name, "frames": _discover_frames(root)}
    hand = hand if hand is not None else load_hand_model(root / "hand_model", n_joints=N_JOINTS)
    frames = []
    for fr in manifest["frames"]:
        kp_path = root / fr["keypoints"]
        kp, valid = load_keypoints(kp_path)
        frames.append(Frame(
            id=str(fr["id"]), keypoints=kp, valid=valid, scan=_rel(root, fr.get("scan")),
            split=fr.get("split", "train"), sequence=str(fr.get("sequence", "")),
            truth=_rel(root, fr.get("truth")), keypoints_path=kp_path,
        ))  # fmt: skip
    meta = {k: v for k, v in manifest.items() if k != "frames"}
    return Subject(hand=hand, frames=frames, root=root, name=str(manifest.get("name", root.name)), meta=meta)
