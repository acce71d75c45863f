"""Exceptions. Every error caused by user input is an :class:`InputError` whose message
names the file or argument and says what was wrong; the CLI prints it as one line and
exits with status 2."""

from __future__ import annotations

from os import PathLike


class DhmliteError(Exception):
    """Base class of the errors dhmlite raises on purpose."""


class InputError(DhmliteError, ValueError):
    """Bad input: a file that does not parse, an argument out of range, a shape mismatch.

    ``where`` is the file or argument at fault; it leads the message.
    """

    def __init__(self, message: str, where: str | PathLike | None = None):
        self.where = None if where is None else str(where)
        self.detail = message
        super().__init__(f"{self.where}: {message}" if self.where else message)


class CheckpointError(InputError):
    """A run folder or checkpoint that is missing or corrupt."""
