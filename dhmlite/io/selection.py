"""``selection.json``: the frames ``curate select`` picked, read back and checked."""

from __future__ import annotations

import os
from pathlib import Path

from dhmlite.errors import InputError
from dhmlite.io.files import read_json

#: The selection's file name inside a subject folder.
SELECTION = "selection.json"


def read_selection(path: str | os.PathLike, frame_ids) -> list[str]:
    """Read a ``selection.json`` and check it against a subject's ``frame_ids``.

    Returns the selected ids; raises :class:`InputError` naming the file when it does not
    parse, holds no frame list, repeats a frame or names frames the subject lacks.
    """
    path = Path(path)
    obj = read_json(path, missing="selection file not found (run `curate select SUBJECT`)")
    frames = obj.get("frames") if isinstance(obj, dict) else None
    if not isinstance(frames, list) or not frames or not all(isinstance(f, str) for f in frames):
        raise InputError("expected a non-empty 'frames' list of frame ids", path)
    if len(set(frames)) != len(frames):
        raise InputError("names a frame more than once", path)
    known = set(map(str, frame_ids))
    missing = [f for f in frames if f not in known]
    if missing:
        raise InputError(f"names {len(missing)} frame(s) the subject does not have: "
                         f"{', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}", path)  # fmt: skip
    return frames
