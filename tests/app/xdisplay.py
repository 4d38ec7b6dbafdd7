"""Starting Xvfb for the window tests, and what to do without a display (tests/app/conftest.py).

A server that does not answer in time (a loaded machine: once the window tests were skipped
because Xvfb did not start in time) is killed and started again, with a longer wait each time
(:data:`XVFB_WAITS`). Without a display the window tests skip, saying why; in CI (the ``CI``
environment variable set, as CI services and ``.ci/run`` do) they FAIL instead, so a run whose
window tests did not run cannot pass.
"""

from __future__ import annotations

import os
import select
import subprocess
import tempfile
import time

import pytest

XVFB_SCREEN = "1280x1024x24"
XVFB_WAITS = (20.0, 40.0, 80.0)   # seconds for each try to report its display number


def in_ci() -> bool:
    """``CI`` is set to anything but empty, 0 or false (GitHub, GitLab and ``.ci/run`` set 'true')."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def gl_unavailable(why: str) -> None:
    """No display or GL for the window tests: skip them, or fail them in CI."""
    if in_ci():
        pytest.fail(f"gl: {why} (CI is set: the window tests must run)", pytrace=False)
    pytest.skip(f"gl: {why}")


def _start_xvfb(xvfb: str, wait: float) -> tuple[subprocess.Popen, str]:
    log = tempfile.TemporaryFile()   # its messages (a file: a pipe nobody reads could fill and block it)
    read_fd, write_fd = os.pipe()
    proc = subprocess.Popen([xvfb, "-displayfd", str(write_fd), "-screen", "0", XVFB_SCREEN, "-nolisten", "tcp"],
                            pass_fds=(write_fd,), stdout=subprocess.DEVNULL, stderr=log)
    os.close(write_fd)
    text, t_end = b"", time.monotonic() + wait
    try:
        while not text.endswith(b"\n"):   # the number is written once the server accepts connections
            left = t_end - time.monotonic()
            if left <= 0 or not select.select([read_fd], [], [], left)[0]:
                raise RuntimeError(f"Xvfb reported no display within {wait:g} s")
            chunk = os.read(read_fd, 64)
            if not chunk:   # the server exited
                proc.wait(timeout=5)
                log.seek(0)
                err = log.read().decode(errors="replace").strip().splitlines()
                raise RuntimeError(f"Xvfb exited ({err[-1] if err else 'no message'})")
            text += chunk
    except BaseException:
        stop_xvfb(proc)
        raise
    finally:
        os.close(read_fd)
        log.close()
    number = text.strip().decode()
    if not number.isdigit():
        stop_xvfb(proc)
        raise RuntimeError(f"Xvfb reported {number!r}, not a display number")
    return proc, f":{number}"


def stop_xvfb(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def start_xvfb(xvfb: str, waits: tuple[float, ...] = XVFB_WAITS) -> tuple[subprocess.Popen, str]:
    """Start Xvfb, retrying with each wait of ``waits`` in turn; RuntimeError after the last."""
    errors = []
    for wait in waits:
        try:
            return _start_xvfb(xvfb, wait)
        except (OSError, RuntimeError, subprocess.TimeoutExpired) as e:
            errors.append(str(e))
    raise RuntimeError("; ".join(errors))


