"""The synthetic subject studio: a procedural template hand, a hidden true subject posed
with effects linear blend skinning cannot make, a grasp library, spoiled raw scans and
noisy keypoints, written as a subject folder (``dhmlite synth``).

Public entry points: :func:`make_studio`, :func:`load_config`, :func:`build_template`,
:func:`dhmlite.synth.skinning.compute_weights`, :func:`lbs_gap`.
"""

from dhmlite.synth.config import StudioConfig, load_config
from dhmlite.synth.gap import lbs_gap
from dhmlite.synth.skinning import compute_weights
from dhmlite.synth.studio import load_truth, make_studio
from dhmlite.synth.template import build_template

__all__ = ["StudioConfig", "build_template", "compute_weights", "lbs_gap", "load_config", "load_truth",
           "make_studio"]
