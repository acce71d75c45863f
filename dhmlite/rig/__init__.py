"""The rigged hand: :class:`HandModel` and the skeleton's constants, forward kinematics
and skinning (LBS, DQS), bind frames from joint positions, and skinning weights.

- :class:`HandModel`, :data:`JOINT_NAMES`, :data:`PARENTS`, :data:`KEYPOINT_NAMES` (hand.py)
- :func:`forward_kinematics`, :func:`lbs`, :func:`dqs`, :func:`pose_mesh`, rotations (kinematics.py)
- :func:`bind_frames` (skeleton.py): joint frames in the project's convention
- :func:`compute_weights` (skinning.py): bone-heat-like skinning weights
"""

from dhmlite._lazy import lazy_exports

_EXPORTS = {
    "DIGITS": "dhmlite.rig.hand",
    "HandModel": "dhmlite.rig.hand",
    "JOINT_NAMES": "dhmlite.rig.hand",
    "KEYPOINT_NAMES": "dhmlite.rig.hand",
    "KEYPOINT_TO_JOINT": "dhmlite.rig.hand",
    "N_JOINTS": "dhmlite.rig.hand",
    "N_KEYPOINTS": "dhmlite.rig.hand",
    "PARENTS": "dhmlite.rig.hand",
    "tree_levels": "dhmlite.rig.hand",
    "canonical_quaternion": "dhmlite.rig.kinematics",
    "dqs": "dhmlite.rig.kinematics",
    "forward_kinematics": "dhmlite.rig.kinematics",
    "lbs": "dhmlite.rig.kinematics",
    "matrix_to_quaternion": "dhmlite.rig.kinematics",
    "pose_mesh": "dhmlite.rig.kinematics",
    "quaternion_to_matrix": "dhmlite.rig.kinematics",
    "skin": "dhmlite.rig.kinematics",
    "skinning_transforms": "dhmlite.rig.kinematics",
    "bind_frames": "dhmlite.rig.skeleton",
    "frame_child": "dhmlite.rig.skeleton",
    "compute_weights": "dhmlite.rig.skinning",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
