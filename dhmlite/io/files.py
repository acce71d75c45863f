"""Reading JSON, NumPy, text and TOML files with errors that name the file (:class:`InputError`)."""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path

import numpy as np

from dhmlite.errors import InputError


def read_json(path: str | os.PathLike, missing: str | None = None, error=InputError):
    """Parse the JSON file ``path``.

    A missing file raises ``InputError(missing)`` when ``missing`` is given (else
    FileNotFoundError propagates); a file that does not parse raises ``error``.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        if missing is None:
            raise
        raise InputError(missing, path) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise error(f"not valid JSON ({e.msg} at line {e.lineno})", path) from None


def load_npy(path: str | os.PathLike) -> np.ndarray:
    """``np.load`` of a ``.npy`` file, without pickles."""
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise InputError(f"not a readable .npy file ({e})", path) from None


def load_npz(path: str | os.PathLike):
    """``np.load`` of a ``.npz`` archive, without pickles."""
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise InputError(f"not a readable .npz file ({e})", path) from None


def read_text(path: str | os.PathLike, missing: str = "file not found") -> str:
    """The UTF-8 text of ``path``; ``InputError(missing)`` when it does not exist."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(missing, path) from None
    except (IsADirectoryError, UnicodeDecodeError):
        raise InputError("not a text file", path) from None


def parse_toml(text: str, path: str | os.PathLike) -> dict:
    """``tomllib.loads(text)``; a syntax error raises :class:`InputError` naming ``path``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"not valid TOML ({e})", path) from None


def read_toml(path: str | os.PathLike) -> dict:
    """The table of the settings file ``path`` (TOML)."""
    return parse_toml(read_text(path, "config file not found"), path)
