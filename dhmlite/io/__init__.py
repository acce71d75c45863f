"""Readers and writers: DeepHandMesh ``hand_model/``, keypoints, scans, subject folders.

All return millimetres. Writers are atomic (temporary name, then rename).
"""

from dhmlite._lazy import lazy_exports

_EXPORTS = {
    "dhmlite.io.atomic": ("atomic_dir", "atomic_open", "atomic_path", "save_npz", "write_json"),
    "dhmlite.io.hand_model": ("load_hand_model", "save_hand_model"),
    "dhmlite.io.keypoints": ("load_keypoints", "read_pts", "save_keypoints", "write_pts"),
    "dhmlite.io.meshes": ("load_mesh", "save_mesh"),
    "dhmlite.io.subject": ("Frame", "Subject", "load_manifest", "load_subject", "save_manifest"),
    "dhmlite.io.units": ("guess_units", "to_mm"),
}  # fmt: skip
__all__ = sorted(n for names in _EXPORTS.values() for n in names)
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
