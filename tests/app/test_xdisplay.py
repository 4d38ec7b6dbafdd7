"""The window tests' display: Xvfb started with retries, and no display fails them in CI."""

from __future__ import annotations

import os
import stat
import time

import pytest
from xdisplay import gl_unavailable, in_ci, start_xvfb, stop_xvfb


def test_no_display_skips_and_fails_in_ci(monkeypatch):
    for value in ("", "0", "false"):
        monkeypatch.setenv("CI", value)
        assert not in_ci()
        with pytest.raises(pytest.skip.Exception):
            gl_unavailable("no display")
    monkeypatch.delenv("CI")
    with pytest.raises(pytest.skip.Exception):
        gl_unavailable("no display")
    for value in ("true", "1", "yes"):
        monkeypatch.setenv("CI", value)
        with pytest.raises(pytest.fail.Exception, match="CI is set"):
            gl_unavailable("no display")


def _fake_xvfb(tmp_path, body: str) -> str:
    """A stand-in for Xvfb: a script that gets ``-displayfd N`` as its first two arguments."""
    p = tmp_path / "Xvfb"
    p.write_text(f"#!/bin/sh\nfd=$2\ntries=$(cat {tmp_path}/tries 2>/dev/null || echo 0)\n"
                 f"echo $((tries + 1)) > {tmp_path}/tries\n{body}\n")
    p.chmod(p.stat().st_mode | stat.S_IXUSR)
    return str(p)


def test_a_server_that_does_not_answer_in_time_is_started_again(tmp_path):
    # the first start hangs without reporting a display; the second reports :97 at once
    xvfb = _fake_xvfb(tmp_path, 'if [ "$tries" = 0 ]; then exec sleep 60; fi\n'
                                'echo 97 > /dev/fd/$fd\nexec sleep 60')
    t0 = time.monotonic()
    proc, display = start_xvfb(xvfb, waits=(0.5, 10.0))
    try:
        assert display == ":97" and (tmp_path / "tries").read_text().strip() == "2"
        assert time.monotonic() - t0 < 10
        assert proc.poll() is None
    finally:
        stop_xvfb(proc)


def test_a_server_that_never_starts_is_an_error_after_every_try(tmp_path):
    xvfb = _fake_xvfb(tmp_path, 'echo "cannot open display" >&2\nexit 1')
    with pytest.raises(RuntimeError, match="Xvfb exited \\(cannot open display\\)") as e:
        start_xvfb(xvfb, waits=(5.0, 5.0, 5.0))
    assert str(e.value).count("Xvfb exited") == 3
    assert (tmp_path / "tries").read_text().strip() == "3"
    assert os.environ.get("DISPLAY") != ":97"
