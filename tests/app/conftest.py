"""An X display for the window tests (marked ``gl``), started once per session when needed.

If ``DISPLAY`` is set it is used. Otherwise, when ``Xvfb`` is installed, one is started on a
free display (``-displayfd`` lets the server pick it, so parallel runs do not collide), retried
with longer waits if it does not answer in time (:mod:`xdisplay`); ``DISPLAY`` points at it for
the session and it is stopped at the end. Without a display the tests that use the fixture skip,
saying why, and FAIL when the ``CI`` environment variable is set (``.ci/run`` sets it).
"""

from __future__ import annotations

import os
import shutil

import pytest
from xdisplay import XVFB_WAITS, gl_unavailable, start_xvfb, stop_xvfb


@pytest.fixture(scope="session")
def no_gl():  # noqa: ANN201 - the callable
    """:func:`gl_unavailable`, for the tests' own checks (GLFW cannot open the display)."""
    return gl_unavailable


@pytest.fixture(scope="session")
def x_display():  # noqa: ANN201 - yields the display name
    """``DISPLAY`` for GL tests: the existing one, or a private Xvfb for the session."""
    if os.environ.get("DISPLAY"):
        yield os.environ["DISPLAY"]
        return
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        gl_unavailable("no DISPLAY and no Xvfb to start one (apt-get install xvfb)")
    try:
        proc, display = start_xvfb(xvfb)
    except RuntimeError as e:
        gl_unavailable(f"could not start Xvfb in {len(XVFB_WAITS)} tries: {e}")
    os.environ["DISPLAY"] = display
    try:
        yield display
    finally:
        del os.environ["DISPLAY"]
        stop_xvfb(proc)
