"""The synthetic subject studio: a procedural template hand, a hidden true subject posed
with effects linear blend skinning cannot make, a grasp library, spoiled raw scans and
noisy keypoints, written as a subject folder (``dhmlite synth``).

Public entry points: :func:`make_studio`, :func:`write_sequences`, :func:`load_config`, :func:`build_template`,
:func:`dhmlite.rig.skinning.compute_weights`, :func:`lbs_gap`.
"""

from dhmlite._lazy import lazy_exports

_EXPORTS = {
    "dhmlite.rig.skinning": ("compute_weights",),
    "dhmlite.synth.config": ("StudioConfig", "load_config"),
    "dhmlite.synth.gap": ("lbs_gap",),
    "dhmlite.synth.studio": ("load_truth", "make_studio", "write_sequences"),
    "dhmlite.synth.template": ("build_template",),
}  # fmt: skip
__all__ = sorted(n for names in _EXPORTS.values() for n in names)
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
