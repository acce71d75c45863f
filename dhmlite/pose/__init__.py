"""Keypoints to pose: 21 joint positions -> the 22 joints' local rotations, with the bone
lengths normalised to the subject (the paper's closed-form solve, :class:`PoseSolver`).
"""

from dhmlite._lazy import lazy_exports

_EXPORTS = {
    "dhmlite.pose.solver": ("Pose", "PoseSolver", "flexion_angles", "keypoints_to_joints", "keypoints_to_pose", "mean_bone_lengths", "mirror_points", "normalize_bone_lengths"),
}  # fmt: skip
__all__ = sorted(n for names in _EXPORTS.values() for n in names)
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
