"""dhmlite: personalised hand meshes from a few scans, posed in real time from keypoints.

Subpackages, each a stage, with imports that only point down (docs/architecture.md):
``rig`` (the hand model, kinematics, skeletons, skinning weights), ``io`` (file formats),
``pose`` (keypoints to pose), ``render`` (cameras and depth), ``curate`` (stage 1),
``model`` (stage 2: decoder, losses, training), ``evaluate`` (the paper's protocol,
experiments), ``runtime`` (fast decode, streaming, export) and ``synth`` (the synthetic
studio subject).
"""

from dhmlite._lazy import install_aliases, lazy_exports
from dhmlite.errors import DhmliteError, InputError

__version__ = "0.2.10"

__all__ = ["DhmliteError", "HandModel", "InputError", "__version__"]

install_aliases()
__getattr__, __dir__ = lazy_exports(globals(), {"dhmlite.rig.hand": ("HandModel",)})
