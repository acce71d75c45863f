"""Stage 2: the decoder (template + identity and pose correctives, skinned), its losses,
the training data, configuration, pose refinement, runs and the trainer.

The kinematics and the pose solver moved to :mod:`dhmlite.rig` and :mod:`dhmlite.pose`;
their names still resolve here, with a :class:`DeprecationWarning`, until dhmlite 0.3.
"""

from dhmlite._lazy import lazy_exports

_EXPORTS = {
    "dhmlite.model.decoder": ("Decoder", "DecoderSpec"),
    "dhmlite.model.run": ("load_run", "open_run"),
}  # fmt: skip
_MOVED = {
    **dict.fromkeys(["canonical_quaternion", "dqs", "forward_kinematics", "lbs", "matrix_to_quaternion",
                     "pose_mesh", "quaternion_to_matrix", "skin", "skinning_transforms"], "dhmlite.rig.kinematics"),
    **dict.fromkeys(["Pose", "PoseSolver", "flexion_angles", "keypoints_to_joints", "keypoints_to_pose",
                     "mean_bone_lengths", "mirror_points", "normalize_bone_lengths"], "dhmlite.pose.solver"),
}  # fmt: skip
__all__ = sorted(n for names in _EXPORTS.values() for n in names)
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS, _MOVED)
