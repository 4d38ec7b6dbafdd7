"""Fixtures for the whole suite. The window tests' X display (``x_display``) is in
tests/app/conftest.py, with them."""

from __future__ import annotations

import pytest


@pytest.fixture(params=("cpu", "gpu"))
def cl_variant(request, monkeypatch) -> str:
    """Run the test with each kernel variant (``UGVIEW_CL_VARIANT``): the cpu one (work-groups of one
    item) and the gpu one (work-groups of 64, local memory, atomics), both on whatever device the
    suite uses (PoCL in CI), so the variant a GPU runs is tested on every run."""
    monkeypatch.setenv("UGVIEW_CL_VARIANT", request.param)
    return request.param
