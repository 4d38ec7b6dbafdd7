"""Errors that mean "the user gave us something wrong" (exit status 2, one line)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import TextIO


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


_ALL_CATEGORIES = False


def install_warning_printer(all_categories: bool = False) -> None:
    """Make every :class:`UgviewWarning` print as one ``ugview: warning: ...`` line on stderr.

    With ``all_categories`` (the command line) every other warning too, NumPy's
    ``RuntimeWarning`` included, as ``ugview: warning: <message> (<category>)``;
    otherwise other warnings keep Python's default display. Safe to call more than once.
    """
    import sys
    import warnings

    global _ALL_CATEGORIES
    _ALL_CATEGORIES = _ALL_CATEGORIES or all_categories
    previous = warnings.showwarning
    if getattr(previous, "_ugview", False):
        return

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int,
             file: TextIO | None = None, line: str | None = None) -> None:
        if issubclass(category, UgviewWarning):
            print(f"ugview: warning: {message}", file=file or sys.stderr)
        elif _ALL_CATEGORIES:
            text = " ".join(str(message).split())
            print(f"ugview: warning: {text} ({category.__name__})", file=file or sys.stderr)
        else:
            previous(message, category, filename, lineno, file, line)

    show._ugview = True  # type: ignore[attr-defined]  # a mark on the function: installed once
    warnings.showwarning = show
    warnings.simplefilter("always", UgviewWarning)


def deferred_signals() -> contextlib.AbstractContextManager[None]:
    """A context manager holding SIGINT and SIGTERM back from the calling thread while it runs.

    For C code that a signal would break midway without telling Python (an OpenCL kernel
    build: clang's reads fail with EINTR and it prints ``1 error generated.``): the signal
    stays pending and is delivered, as a ``KeyboardInterrupt`` in the main thread, when the
    block ends. A thread started inside the block inherits the mask and never receives them.
    """
    import signal

    @contextlib.contextmanager
    def block() -> Iterator[None]:
        mask = getattr(signal, "pthread_sigmask", None)
        if mask is None:
            yield
            return
        old = mask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        try:
            yield
        finally:
            mask(signal.SIG_SETMASK, old)

    return block()


def quiet_compiler_noise() -> contextlib.AbstractContextManager[None]:
    """A context manager that drops a kernel compiler's stray summary lines from stderr.

    An interrupt during an OpenCL build makes LLVM's signal handler remove the compiler's
    temporary files, and clang then prints ``1 error generated.`` on the process's stderr
    (fd 2) by itself; the build's real errors reach us in the exception. While the block
    runs, fd 2 goes through a pipe whose reader forwards every other line unchanged.
    """
    import os
    import re
    import threading

    noise = re.compile(rb"^\d+ (warning|error)s? (and \d+ (warning|error)s? )?generated\.\s*$")

    @contextlib.contextmanager
    def filtered() -> Iterator[None]:
        try:
            saved = os.dup(2)
            r, w = os.pipe()
        except OSError:
            yield
            return

        def forward() -> None:
            with os.fdopen(r, "rb", buffering=0) as src:
                pending = b""
                while True:
                    chunk = src.read(65536)
                    if not chunk:
                        break
                    pending += chunk
                    *lines, pending = pending.split(b"\n")
                    for line in lines:
                        if not noise.match(line):
                            os.write(saved, line + b"\n")
                if pending and not noise.match(pending):
                    os.write(saved, pending)

        reader = threading.Thread(target=forward, name="ugview-stderr-filter", daemon=True)
        reader.start()
        os.dup2(w, 2)
        os.close(w)
        try:
            yield
        finally:
            import sys

            with contextlib.suppress(Exception):
                sys.stderr.flush()
            os.dup2(saved, 2)  # the pipe's last writer closes: the reader drains and stops
            reader.join(timeout=5)
            os.close(saved)

    return filtered()
