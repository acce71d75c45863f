"""Stage 2: kinematics (FK, LBS, DQS), pose from keypoints, decoder, losses, training."""

from dhmlite.model.kinematics import (
    canonical_quaternion,
    dqs,
    forward_kinematics,
    lbs,
    matrix_to_quaternion,
    pose_mesh,
    quaternion_to_matrix,
    skin,
    skinning_transforms,
)

__all__ = [
    "canonical_quaternion", "dqs", "forward_kinematics", "lbs", "matrix_to_quaternion",
    "pose_mesh", "quaternion_to_matrix", "skin", "skinning_transforms",
]  # fmt: skip
