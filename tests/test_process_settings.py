"""Process-wide settings (the allocator, the GIL switch interval, the quiet flag) are made by
``viewer.cli`` for the command it runs, never by the library a script calls."""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "viewer"
SETTERS = {"setswitchinterval", "mallopt", "set_quiet", "limit_allocator_slack", "return_freed_memory"}
# where a setter may be called: the CLI, and the helpers' own bodies (they are what the CLI calls);
# mpi_render quiets the ranks other than 0, which only it knows
ALLOWED = {("cli.py", None), ("render/ooc.py", "limit_allocator_slack"),
           ("commands/preprocess.py", "return_freed_memory"), ("commands/mpi_render.py", "cmd_render_parallel")}


def _calls(path: Path) -> list[tuple[str, str | None]]:
    """(setter, enclosing top-level function) for every call of a setter in ``path``."""
    out = []
    for top in ast.parse(path.read_text()).body:
        owner = top.name if isinstance(top, (ast.FunctionDef, ast.ClassDef)) else None
        for node in ast.walk(top):
            if isinstance(node, ast.Call):
                f = node.func
                name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
                if name in SETTERS:
                    out.append((name, owner))
    return out


def test_only_the_cli_changes_process_wide_settings():
    found = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        for name, owner in _calls(path):
            if (rel, None) not in ALLOWED and (rel, owner) not in ALLOWED:
                found.append(f"{rel}: {owner or 'module'} calls {name}")
    assert not found, found


def test_the_cli_settings_follow_the_command(monkeypatch):
    import viewer.cli as cli
    import viewer.progress as progress

    before = sys.getswitchinterval()
    try:
        monkeypatch.setattr(progress, "_quiet", False)
        cli._process_settings(argparse.Namespace(command="info", quiet=True))
        assert progress._quiet is True and sys.getswitchinterval() == before
        cli._process_settings(argparse.Namespace(command="view"))
        assert progress._quiet is False and sys.getswitchinterval() <= 0.001
    finally:
        sys.setswitchinterval(before)


def test_a_library_render_leaves_the_switch_interval_alone():
    pytest.importorskip("pyopencl")
    from viewer.model import Camera, TransferFunction
    from viewer.preprocess.generate import cube_5tets
    from viewer.render.zsweep import render_zsweep

    before = sys.getswitchinterval()
    m = cube_5tets()
    render_zsweep(m, Camera.reset_to(m.bounds), TransferFunction.default(m.scalar_range, m.bounds), 8, 8)
    assert sys.getswitchinterval() == before
