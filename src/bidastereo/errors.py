"""The exceptions bidastereo raises, one class per kind of problem.

Every error raised for bad user input is a subclass of :class:`BiDAStereoError`, and also of
the matching built-in (``ValueError``, ``OSError``, ...), so callers can catch either.
"""

from __future__ import annotations


class BiDAStereoError(Exception):
    """Base class of every error raised by bidastereo.

    ``cli_hint``: what to do on the command line, where that differs from the library's words
    (its options); the library's message names the call's own arguments, and the CLI adds the hint.
    """

    def __init__(self, *args: object, cli_hint: str | None = None) -> None:
        super().__init__(*args)
        self.cli_hint = cli_hint


class InputError(BiDAStereoError, ValueError):
    """Frames, arrays or options passed by the user are not what the call accepts."""


class ShapeError(InputError):
    """A tensor or array has the wrong rank, channel count or size."""


class CheckpointError(BiDAStereoError, ValueError):
    """A weights file is missing, unreadable, or does not match the network."""


class FlowBackendError(BiDAStereoError, RuntimeError):
    """An optical-flow backend is unknown or returned something outside its contract."""


class DownloadError(BiDAStereoError, OSError):
    """A pretrained checkpoint could not be downloaded or failed its integrity check."""


class ReadError(BiDAStereoError, OSError):
    """An input file or folder is missing or cannot be decoded."""


class OutputExistsError(BiDAStereoError, FileExistsError):
    """An output file exists already and overwriting was not asked for."""
