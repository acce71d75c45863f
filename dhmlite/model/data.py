"""Training data: batches of poses with their depth targets, the view-bank source, the
paper's objective, and :func:`prepare` (everything ``train`` needs from a subject)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class Batch:
    """One batch (or one process's slice of it).

    Attributes:
        frames: ``(B,)`` indices of the frames in their source.
        quaternions: ``(B, 22, 4)`` local joint rotations (w, x, y, z), canonical.
        root: ``(B, 3)`` mm, the wrist's world position.
        targets: whatever the objective compares against (depth maps and cameras, true
            vertices, ...), keyed by name.
    """

    frames: torch.Tensor
    quaternions: torch.Tensor
    root: torch.Tensor
    targets: dict = field(default_factory=dict)
