"""Outputs that appear whole or not at all, through temporaries nobody can plant.

Every file ugview writes goes first to a temporary file beside the target and is
renamed into place only on success, so a failure (an error, a full disk, SIGKILL)
never leaves a half-written output nor destroys a good file that was there.

Temporaries are created **exclusively** (``O_CREAT | O_EXCL | O_NOFOLLOW`` through
:func:`tempfile.mkstemp`) under an unpredictable name ``.<name>.ugtmp-<pid>.<random>``:
a file or symbolic link planted at that name can neither be predicted nor written
through. The rename replaces whatever is at the target, a symbolic link included,
so a link at an output path is replaced by the output, never followed. The pid in
the name lets the next run that writes into the same folder remove the
temporaries of a killed run (:func:`clean_stale_temporaries`).

:func:`check_outputs` is what every command calls before any work: each output's
folder exists and is writable, no output is a folder, and no output is the same
file as an input or as another output.
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np

from viewer.errors import DiskFullError, UgviewError

TMP_TAG = ".ugtmp-"


def _read_umask() -> int:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


def clean_stale_temporaries(folder: str | Path) -> int:
    """Remove ``*.ugtmp-<pid>*`` entries in ``folder`` whose writing process no longer exists.

    A symbolic link is removed as a link; nothing it points at is touched.
    """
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
                if stat.S_ISDIR(p.lstat().st_mode):
                    import shutil
                    shutil.rmtree(p)
                else:
                    p.unlink()
                removed += 1
    return removed


def _folder_of(target: Path) -> Path:
    return target.parent if str(target.parent) else Path(".")


def create_temporary(target: str | Path, suffix: str = "") -> tuple[int, Path]:
    """Create, exclusively, a new empty temporary beside ``target``: ``(fd, path)``.

    The name is ``.<target name>.ugtmp-<pid>.<random><suffix>`` and the file is made
    with ``O_CREAT | O_EXCL | O_NOFOLLOW`` (``tempfile.mkstemp``), so nothing already
    there, a planted symbolic link included, is ever opened. Its permissions are those
    of a normal new file (0666 less the umask), as the output it becomes.
    """
    t = Path(target)
    folder = _folder_of(t)
    name = t.name[:120]  # room for the tag and the random part within NAME_MAX
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{name}{TMP_TAG}{os.getpid()}.", suffix=suffix, dir=folder)
    except OSError as e:
        raise disk_error(t, e) from None
    with contextlib.suppress(OSError):
        os.fchmod(fd, 0o666 & ~_UMASK)
    return fd, Path(tmp)


def open_exclusive(path: str | Path) -> BinaryIO:
    """Open a *new* file for writing: ``O_CREAT | O_EXCL | O_NOFOLLOW`` (fails if anything is there).

    For temporaries inside a private folder whose names are fixed (sort runs).
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    fd = os.open(path, flags, 0o600)
    return os.fdopen(fd, "wb")


def temp_path_for(target: str | Path, suffix: str = "") -> Path:
    """A temporary name for ``target``, made (empty, exclusively) at once; see :func:`create_temporary`."""
    fd, tmp = create_temporary(target, suffix)
    os.close(fd)
    return tmp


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
        f.write(data.reshape(-1).view(np.uint8).data)
    except OSError as e:
        raise disk_error(path, e, temporary) from None


def _is_dir(p: Path) -> bool:
    try:
        return stat.S_ISDIR(os.stat(p).st_mode)
    except (OSError, ValueError):
        return False


def refuse_special(target: str | Path) -> None:
    """Refuse an output path that holds a device, pipe or socket (``/dev/null``, a FIFO): the
    rename that makes outputs atomic would replace it. A symbolic link is fine: the link
    itself is replaced, whatever it points at is left alone."""
    try:
        mode = os.lstat(target).st_mode
    except (OSError, ValueError):
        return
    if not (stat.S_ISREG(mode) or stat.S_ISLNK(mode) or stat.S_ISDIR(mode)):
        raise UgviewError(f"{target}: is not a regular file (a device, pipe or socket); ugview writes "
                          "each output to a temporary and renames it into place, so name a file")


def _check_folder(target: Path) -> Path:
    folder = _folder_of(target)
    if not folder.is_dir():
        raise UgviewError(f"{target}: output folder {folder} " +
                          ("is a file, not a folder" if folder.exists() else "does not exist"))
    return folder


@contextlib.contextmanager
def atomic_file(target: str | Path, mode: str = "wb") -> Iterator[BinaryIO]:
    """Yield a file open on an exclusive temporary; on success rename it to ``target``.

    On any failure the temporary is deleted and whatever was at ``target`` is kept.

    Examples
    --------
    >>> import tempfile, os
    >>> d = tempfile.mkdtemp()
    >>> with atomic_file(os.path.join(d, "x.txt"), "w") as f:
    ...     _ = f.write("hello")
    >>> open(os.path.join(d, "x.txt")).read()
    'hello'
    """
    target = Path(target)
    refuse_special(target)
    clean_stale_temporaries(_check_folder(target))
    fd, tmp = create_temporary(target)
    with _replace_on_success(tmp, target):
        with os.fdopen(fd, mode) as f:
            yield f  # type: ignore[misc]


@contextlib.contextmanager
def _replace_on_success(tmp: Path, target: Path) -> Iterator[None]:
    """Rename ``tmp`` over ``target`` when the block succeeds; remove it on any failure (a disk
    error becomes one :func:`disk_error` naming the target)."""
    try:
        yield
        os.replace(tmp, target)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise disk_error(target, e) from None
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


@contextlib.contextmanager
def atomic_output(target: str | Path) -> Iterator[Path]:
    """Yield the path of an exclusive, empty temporary; on success rename it to ``target``,
    on any failure delete it. Prefer :func:`atomic_file`, which hands over the open file.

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
    refuse_special(target)
    clean_stale_temporaries(_check_folder(target))
    tmp = temp_path_for(target)
    with _replace_on_success(tmp, target):
        yield tmp


# ------------------------------------------------------------- outputs checked before any work
def same_file(a: str | Path, b: str | Path) -> bool:
    """Same resolved path, or two names of one file (a symbolic or hard link)."""
    try:
        if Path(a).resolve() == Path(b).resolve():
            return True
    except (OSError, RuntimeError):
        pass
    try:
        return os.path.exists(a) and os.path.exists(b) and os.path.samefile(a, b)
    except (OSError, ValueError):
        return False


def check_outputs(outputs: Iterable[tuple[str, str | Path | None]],
                  inputs: Iterable[str | Path | None] = ()) -> None:
    """Refuse, before any work, outputs that cannot be written or would destroy a file in use.

    ``outputs`` are ``(option, path)`` pairs (``("-o", "x.png")``, ``("--stats", "s.json")``);
    ``None`` paths are skipped. Each output's folder must exist and be writable, no output
    may be a folder, and no output may be the same file (by resolved path or
    ``os.path.samefile``) as an input or as another output.
    """
    ins = [Path(p) for p in inputs if p is not None and str(p) != ""]
    seen: list[tuple[str, Path]] = []
    for option, path in outputs:
        if path is None or str(path) == "":
            continue
        out = Path(path)
        if len(os.fsencode(out.name)) > 255:
            raise UgviewError(f"{out.name[:40]}...: {option} file name too long (more than 255 bytes)")
        if _is_dir(out):
            raise UgviewError(f"{out}: is a folder; {option} names a file")
        refuse_special(out)
        folder = _check_folder(out)
        if not os.access(folder, os.W_OK | os.X_OK):
            raise UgviewError(f"{out}: cannot write into {folder} (Permission denied)")
        for i in ins:
            if same_file(i, out):
                raise UgviewError(f"{out}: {option} would overwrite the input {i}; name another file")
        for other_option, other in seen:
            if same_file(other, out):
                raise UgviewError(f"{out}: {option} is the same file as {other_option} {other}; "
                                  "name another file")
        seen.append((option, out))
