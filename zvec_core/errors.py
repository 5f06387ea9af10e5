"""Domain errors of ZVeC.

Every error a user can cause by handing ZVeC a bad file or a bad setting derives from
:class:`ZvecError`. The message is written for the person at the terminal: it names the
file (when there is one) and the problem, in one line. The CLI prints ``str(error)`` on
stderr and exits with code 2; no traceback.
"""

from __future__ import annotations

import os


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (its type's name when it has none): what a
    one-line error quotes of a library's multi-line one."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


class ZvecError(Exception):
    """Base class of all ZVeC errors a user can act on."""

    exit_code = 2

    def __init__(self, message: str, path: str | os.PathLike | None = None):
        self.path = None if path is None else os.fspath(path)
        self.problem = message
        super().__init__(f"{self.path}: {message}" if self.path else message)


class InputError(ZvecError):
    """A point-cloud file that cannot be used as it is."""


class UnsupportedFormatError(InputError):
    """The file's extension names no format ZVeC reads or writes."""


class CorruptFileError(InputError):
    """Wrong magic bytes, a truncated body, or a header that contradicts the body."""


class EmptyCloudError(InputError):
    """The file holds zero points."""


class InvalidCoordinatesError(InputError):
    """Some coordinates are NaN or infinite."""


class FileAccessError(InputError):
    """The file is missing, a directory, or not readable/writable."""


class ConfigError(ZvecError):
    """A setting that is out of range or inconsistent."""


class ModelUnavailableError(ZvecError):
    """A model backend cannot run: its extra is not installed or its weights are absent."""


class StageError(Exception):
    """An unexpected failure inside one stage of a run: a bug or the environment (memory,
    disk, a library), not the input. The CLI prints one line naming the stage and the log
    file that holds the full trace, and exits with code 1.
    """

    exit_code = 1

    def __init__(self, stage: str, cause: BaseException):
        self.stage = stage
        self.cause = cause
        text = str(cause).strip().splitlines()
        super().__init__(f"{type(cause).__name__}: {text[0][:300] if text else ''}".rstrip(": "))
