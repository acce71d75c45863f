"""Stage 2: kinematics (FK, LBS, DQS), pose from keypoints, decoder, losses, training."""

from dhmlite.model.decoder import Decoder, DecoderSpec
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
from dhmlite.model.run import load_run, open_run  # noqa: E402

__all__ += ["Decoder", "DecoderSpec", "load_run", "open_run"]  # decoder and runs (issue 7)

from dhmlite.model.pose import (  # noqa: E402
    Pose,
    PoseSolver,
    flexion_angles,
    keypoints_to_joints,
    keypoints_to_pose,
    mean_bone_lengths,
    mirror_points,
    normalize_bone_lengths,
)

__all__ += [
    "Pose", "PoseSolver", "flexion_angles", "keypoints_to_joints", "keypoints_to_pose",
    "mean_bone_lengths", "mirror_points", "normalize_bone_lengths",
]  # pose from keypoints (issue 4)
