"""Articulated registration: the rigged template's pose fitted to a scan (beyond the paper).

- :func:`register_scan`, :class:`RegisterSettings`, :class:`Registration`,
  :class:`RegistrationError`, :class:`ArticulatedModel` (articulated.py)
- :func:`register_frames` (frames.py): the frames of a subject, from their solved poses
- :func:`align_template`, :func:`regrid_digits` (align.py): the template placed on a scan
  from the scan alone (axis, handedness, digits' bends)
- :func:`scan_keypoints`, :class:`ScanKeypointSettings`, :class:`ScanKeypoints`
  (scan_keypoints.py): a scan's 21 keypoints without any given, as ``curate keypoints`` runs it
"""

from dhmlite._lazy import lazy_exports

_EXPORTS = {
    "dhmlite.register.articulated": ("ArticulatedModel", "RegisterSettings", "Registration", "RegistrationError", "register_scan", "scan_from_mesh", "vertex_normals"),
    "dhmlite.register.frames": ("FrameRegistrations", "register_frames"),
    "dhmlite.register.align": ("Alignment", "align_template", "regrid_digits"),
    "dhmlite.register.scan_keypoints": ("ScanKeypointSettings", "ScanKeypoints", "refit", "scan_keypoints",
                                        "subject_lengths", "subject_palm_width"),
}  # fmt: skip
__all__ = sorted(n for names in _EXPORTS.values() for n in names)
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
