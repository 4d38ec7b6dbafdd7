"""An X display for the window tests (marked ``gl``), started once per session when needed.

If ``DISPLAY`` is set it is used. Otherwise, when ``Xvfb`` is installed, one
is started on a free display (``-displayfd`` lets the server pick it, so
parallel runs do not collide), ``DISPLAY`` points at it for the session and
it is stopped at the end. Without either, tests that use the fixture skip,
saying why.
"""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest

XVFB_SCREEN = "1280x1024x24"


def _start_xvfb(xvfb: str) -> tuple[subprocess.Popen, str]:
    read_fd, write_fd = os.pipe()
    proc = subprocess.Popen([xvfb, "-displayfd", str(write_fd), "-screen", "0", XVFB_SCREEN, "-nolisten", "tcp"],
                            pass_fds=(write_fd,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(write_fd)
    with os.fdopen(read_fd) as f:
        number = f.readline().strip()  # written once the server accepts connections
    if not number.isdigit():
        proc.kill()
        proc.wait()
        raise RuntimeError("Xvfb did not report a display number")
    return proc, f":{number}"


@pytest.fixture(scope="session")
def x_display():  # noqa: ANN201 - yields the display name
    """``DISPLAY`` for GL tests: the existing one, or a private Xvfb for the session."""
    if os.environ.get("DISPLAY"):
        yield os.environ["DISPLAY"]
        return
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        pytest.skip("gl: no DISPLAY and no Xvfb to start one (apt-get install xvfb)")
    try:
        proc, display = _start_xvfb(xvfb)
    except (OSError, RuntimeError) as e:
        pytest.skip(f"gl: could not start Xvfb ({e})")
    os.environ["DISPLAY"] = display
    try:
        yield display
    finally:
        del os.environ["DISPLAY"]
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(params=("cpu", "gpu"))
def cl_variant(request, monkeypatch) -> str:
    """Run the test with each kernel variant (``UGVIEW_CL_VARIANT``): the cpu one (work-groups of one
    item) and the gpu one (work-groups of 64, local memory, atomics), both on whatever device the
    suite uses (PoCL in CI), so the variant a GPU runs is tested on every run."""
    monkeypatch.setenv("UGVIEW_CL_VARIANT", request.param)
    return request.param
