"""Outputs that appear whole or not at all.

Every file ugview writes goes first to a temporary file beside the target
(``.<name>.ugtmp-<pid>``) and is renamed into place only on success, so a
failure (an error, a full disk, SIGKILL) never leaves a half-written output
nor destroys a good file that was there. Temporaries left by a killed run are
removed by the next run that writes into the same folder, once their process
is gone.
"""

from __future__ import annotations

import contextlib
import errno
import os
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np

from viewer.errors import DiskFullError, UgviewError

TMP_TAG = ".ugtmp-"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale_temporaries(folder: str | Path) -> int:
    """Remove ``*.ugtmp-<pid>*`` files in ``folder`` whose writing process no longer exists."""
    removed = 0
    try:
        entries = list(Path(folder).iterdir())
    except OSError:
        return 0
    for p in entries:
        name = p.name
        if TMP_TAG not in name:
            continue
        pid_text = name.split(TMP_TAG, 1)[1].split(".", 1)[0]
        if pid_text.isdigit() and not _pid_alive(int(pid_text)):
            with contextlib.suppress(OSError):
                if p.is_dir():
                    import shutil
                    shutil.rmtree(p)
                else:
                    p.unlink()
                removed += 1
    return removed


def temp_path_for(target: str | Path, suffix: str = "") -> Path:
    """The temporary name used while ``target`` is being written."""
    t = Path(target)
    return t.with_name(f".{t.name}{TMP_TAG}{os.getpid()}{suffix}")


def is_disk_full(e: OSError) -> bool:
    """True for ENOSPC / EDQUOT, and for NumPy's short write (``tofile`` raises an OSError
    without errno, "N requested and M written", when the disk fills)."""
    if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        return True
    return e.errno is None and "requested and" in str(e) and "written" in str(e)


def disk_error(path: str | Path, e: OSError, temporary: bool = False) -> UgviewError:
    """The one-line error for a failed write to ``path`` (a folder of temporaries when ``temporary``)."""
    what = " temporary files" if temporary else ""
    if is_disk_full(e):
        return DiskFullError(path, f"{path}: disk full while writing{what} (No space left on device); "
                             "nothing was written" + ("; free space there" if temporary else ""))
    return UgviewError(f"{path}: cannot write{what} ({e.strerror or str(e) or type(e).__name__})")


def write_array(f: BinaryIO, arr: np.ndarray, path: str | Path, temporary: bool = False) -> None:
    """Write an array's bytes to an open file; a failure becomes :func:`disk_error`.

    ``ndarray.tofile`` reports a full disk as an OSError without errno; ``write`` on a
    memoryview gives the real ENOSPC.
    """
    data = np.ascontiguousarray(arr)
    try:
        f.write(memoryview(data.reshape(-1).view(np.uint8)))
    except OSError as e:
        raise disk_error(path, e, temporary) from None


@contextlib.contextmanager
def atomic_output(target: str | Path) -> Iterator[Path]:
    """Yield a temporary path; on success rename it to ``target``, on any failure delete it.

    Examples
    --------
    >>> import tempfile, os
    >>> d = tempfile.mkdtemp()
    >>> with atomic_output(os.path.join(d, "x.txt")) as tmp:
    ...     _ = tmp.write_text("hello")
    >>> open(os.path.join(d, "x.txt")).read()
    'hello'
    """
    target = Path(target)
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise UgviewError(f"{target}: output folder {folder} " +
                          ("is a file, not a folder" if folder.exists() else "does not exist"))
    clean_stale_temporaries(folder)
    tmp = temp_path_for(target)
    try:
        yield tmp
        os.replace(tmp, target)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise disk_error(target, e) from None
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
