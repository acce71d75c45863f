"""Readers and writers: DeepHandMesh ``hand_model/``, keypoints, scans, subject folders.

All return millimetres. Writers are atomic (temporary name, then rename).
"""

from dhmlite._lazy import lazy_exports

_EXPORTS = {
    "Frame": "dhmlite.io.subject",
    "Subject": "dhmlite.io.subject",
    "atomic_dir": "dhmlite.io.atomic",
    "atomic_open": "dhmlite.io.atomic",
    "atomic_path": "dhmlite.io.atomic",
    "guess_units": "dhmlite.io.units",
    "load_hand_model": "dhmlite.io.hand_model",
    "load_keypoints": "dhmlite.io.keypoints",
    "load_manifest": "dhmlite.io.subject",
    "load_mesh": "dhmlite.io.meshes",
    "load_subject": "dhmlite.io.subject",
    "read_pts": "dhmlite.io.keypoints",
    "save_hand_model": "dhmlite.io.hand_model",
    "save_keypoints": "dhmlite.io.keypoints",
    "save_manifest": "dhmlite.io.subject",
    "save_mesh": "dhmlite.io.meshes",
    "save_npz": "dhmlite.io.atomic",
    "to_mm": "dhmlite.io.units",
    "write_json": "dhmlite.io.atomic",
    "write_pts": "dhmlite.io.keypoints",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
