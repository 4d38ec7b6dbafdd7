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


class DiskFullError(UgviewError):
    """A write failed because the disk (or quota) is full; ``path`` is the file or folder."""

    def __init__(self, path: object, message: str) -> None:
        super().__init__(message)
        self.path = path


class ValidationError(UgviewError):
    """A mesh, camera or transfer function is invalid (NaN, out of range...)."""


class UgviewWarning(UserWarning):
    """Something the user should know but that does not stop the work.

    Examples: zero-volume cells dropped, inverted cells re-oriented, cell data
    averaged to points. The command line prints each as one
    ``ugview: warning: <message>`` line (see :func:`install_warning_printer`).
    """


def install_warning_printer() -> None:
    """Make every :class:`UgviewWarning` print as one ``ugview: warning: ...`` line on stderr.

    Other warnings keep Python's default display. Safe to call more than once.
    """
    import sys
    import warnings

    previous = warnings.showwarning
    if getattr(previous, "_ugview", False):
        return

    def show(message, category, filename, lineno, file=None, line=None):  # type: ignore[no-untyped-def]
        if issubclass(category, UgviewWarning):
            print(f"ugview: warning: {message}", file=file or sys.stderr)
        else:
            previous(message, category, filename, lineno, file, line)

    show._ugview = True  # type: ignore[attr-defined]
    warnings.showwarning = show
    warnings.simplefilter("always", UgviewWarning)
