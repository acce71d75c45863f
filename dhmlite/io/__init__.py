"""Readers and writers: DeepHandMesh ``hand_model/``, keypoints, scans, subject folders.

All return millimetres. Writers are atomic (temporary name, then rename).
"""

from dhmlite.io.atomic import atomic_dir, atomic_open, atomic_path, save_npz, write_json
from dhmlite.io.hand_model import load_hand_model, save_hand_model
from dhmlite.io.keypoints import load_keypoints, read_pts, save_keypoints, write_pts
from dhmlite.io.meshes import load_mesh, save_mesh
from dhmlite.io.subject import Frame, Subject, load_manifest, load_subject, save_manifest
from dhmlite.io.units import guess_units, to_mm

__all__ = [
    "Frame", "Subject", "atomic_dir", "atomic_open", "atomic_path", "guess_units",
    "load_hand_model", "load_keypoints", "load_manifest", "load_mesh", "load_subject",
    "read_pts", "save_hand_model", "save_keypoints", "save_manifest", "save_mesh", "save_npz",
    "to_mm", "write_json", "write_pts",
]  # fmt: skip
