"""dhmlite: personalised hand meshes from a few scans, posed in real time from keypoints.

Subpackages: ``io`` (file formats), ``synth`` (the synthetic subject studio), ``curate``
(stage 1), ``render`` (cameras and depth), ``model`` (stage 2: kinematics, decoder,
losses, training). See the README and ``DESIGN.md`` for the data flow.
"""

from dhmlite.errors import DhmliteError, InputError
from dhmlite.hand import HandModel

__version__ = "0.1.0"

__all__ = ["DhmliteError", "HandModel", "InputError", "__version__"]
