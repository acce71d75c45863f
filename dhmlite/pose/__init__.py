"""Keypoints to pose: 21 joint positions -> the 22 joints' local rotations, with the bone
lengths normalised to the subject (the paper's closed-form solve, :class:`PoseSolver`).
"""

from dhmlite._lazy import lazy_exports

#: How :class:`PoseSolver` solves (``method``): the paper's closed form, or the fit on top
#: of it (:mod:`dhmlite.pose.fit`). Here, not in the solver's module, so that command-line
#: parsers can offer the choice without importing torch.
POSE_METHODS = ("closed", "fit")

_EXPORTS = {
    "dhmlite.pose.skeleton": ("fit_skeleton",),
    "dhmlite.pose.solver": ("Pose", "PoseSolver", "flexion_angles", "keypoints_to_joints", "keypoints_to_pose", "mean_bone_lengths", "mirror_points", "normalize_bone_lengths"),
}  # fmt: skip
__all__ = ["POSE_METHODS", *sorted(n for names in _EXPORTS.values() for n in names)]
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
