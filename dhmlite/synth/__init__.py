"""The synthetic subject studio: a procedural template hand, a hidden true subject posed
with effects linear blend skinning cannot make, a grasp library, spoiled raw scans and
noisy keypoints, written as a subject folder (``dhmlite synth``).

Public entry points: :func:`make_studio`, :func:`load_config`, :func:`build_template`,
:func:`dhmlite.rig.skinning.compute_weights`, :func:`lbs_gap`.
"""

from dhmlite._lazy import lazy_exports

_EXPORTS = {
    "StudioConfig": "dhmlite.synth.config",
    "build_template": "dhmlite.synth.template",
    "compute_weights": "dhmlite.rig.skinning",
    "lbs_gap": "dhmlite.synth.gap",
    "load_config": "dhmlite.synth.config",
    "load_truth": "dhmlite.synth.studio",
    "make_studio": "dhmlite.synth.studio",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
