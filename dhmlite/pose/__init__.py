"""Keypoints to pose: 21 joint positions -> the 22 joints' local rotations, with the bone
lengths normalised to the subject (the paper's closed-form solve, :class:`PoseSolver`).
"""

from dhmlite._lazy import lazy_exports

_EXPORTS = {
    "Pose": "dhmlite.pose.solver",
    "PoseSolver": "dhmlite.pose.solver",
    "flexion_angles": "dhmlite.pose.solver",
    "keypoints_to_joints": "dhmlite.pose.solver",
    "keypoints_to_pose": "dhmlite.pose.solver",
    "mean_bone_lengths": "dhmlite.pose.solver",
    "mirror_points": "dhmlite.pose.solver",
    "normalize_bone_lengths": "dhmlite.pose.solver",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
