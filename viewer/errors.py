"""Errors that mean "the user gave us something wrong" (exit status 2, one line)."""

from __future__ import annotations


class UgviewError(Exception):
    """A user-facing error: bad input file, bad argument, not enough disk.

    The command line prints ``ugview: error: <message>`` and exits with
    status 2; it never shows a traceback for these.
    """


class FormatError(UgviewError):
    """A file is truncated, foreign, or its header disagrees with its size."""

    def __init__(self, path: object, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = path
        self.problem = problem


class ValidationError(UgviewError):
    """A mesh, camera or transfer function is invalid (NaN, out of range...)."""
