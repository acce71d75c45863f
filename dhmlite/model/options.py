"""The model's named choices, in one light module: the decoder, the depth loss and the
training config (whose ``--help`` must not import torch) all read them from here."""

#: Which correctives the decoder adds to the template (:class:`dhmlite.model.decoder.DecoderSpec`).
CORRECTIVES = ("both", "identity", "none")
#: What the pose corrective reads: the canonical quaternions as they are (the paper), or
#: relative to the rest pose (zero at rest).
POSE_INPUTS = ("absolute", "relative")
#: Which joints a vertex's pose offset reads: all of them (the paper), or only those whose
#: bones move its skin (as STAR's sparse pose correctives).
POSE_SUPPORTS = ("global", "joints")
#: Skinning methods: the keys of :data:`dhmlite.rig.kinematics.SKINNING`.
SKINNING_METHODS = ("lbs", "dqs")
#: Which pixels the depth loss compares (:class:`dhmlite.model.losses.DepthLossSettings`).
DEPTH_MASKS = ("union", "intersection", "agree")
#: How the correctives move a vertex: along any direction (the paper) or along the
#: template's rest vertex normal only (:class:`dhmlite.model.decoder.DecoderSpec`).
OFFSETS = ("free", "normal")
#: Where the template's rest joints come from: the paper's mean bone lengths, or the
#: subject's skeleton fitted to its keypoints (:func:`dhmlite.pose.skeleton.fit_skeleton`).
SKELETONS = ("mean", "fit")
