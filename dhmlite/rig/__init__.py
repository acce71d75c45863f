"""The rigged hand: :class:`HandModel` and the skeleton's constants, forward kinematics
and skinning (LBS, DQS), bind frames from joint positions, and skinning weights.

- :class:`HandModel`, :data:`JOINT_NAMES`, :data:`PARENTS`, :data:`KEYPOINT_NAMES` (hand.py)
- :func:`forward_kinematics`, :func:`lbs`, :func:`dqs`, :func:`pose_mesh`, rotations (kinematics.py)
- :func:`bind_frames` (skeleton.py): joint frames in the project's convention
- :func:`compute_weights` (skinning.py): bone-heat-like skinning weights
"""

from dhmlite._lazy import lazy_exports

_EXPORTS = {
    "dhmlite.rig.hand": ("DIGITS", "ancestors", "HandModel", "JOINT_NAMES", "KEYPOINT_NAMES", "KEYPOINT_TO_JOINT", "N_JOINTS", "N_KEYPOINTS", "PARENTS", "tree_levels"),
    "dhmlite.rig.kinematics": ("axis_angle_to_matrix", "kabsch_rotation", "canonical_quaternion", "dqs", "forward_kinematics", "lbs", "matrix_to_quaternion", "pose_mesh", "quaternion_to_matrix", "skin", "skinning_transforms"),
    "dhmlite.rig.skeleton": ("bind_frames", "frame_child"),
    "dhmlite.rig.skinning": ("compute_weights",),
}  # fmt: skip
__all__ = sorted(n for names in _EXPORTS.values() for n in names)
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
