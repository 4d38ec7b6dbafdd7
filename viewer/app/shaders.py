"""The one GLSL loader: ``shaders/<name>.glsl`` with ``#if defined VERTEX_SHADER`` sections.

Like moderngl-window's program loader: one file per program, the stage is
chosen by a define put after ``#version``, ``#include "file.glsl"`` pulls in
a shared file from the same folder, and extra defines are prepended.
"""

from __future__ import annotations

import re
from importlib import resources

import moderngl

VERSION = "#version 330 core"
_INCLUDE = re.compile(r'^\s*#include\s+"([^"]+)"\s*$', re.MULTILINE)
STAGES = ("VERTEX_SHADER", "GEOMETRY_SHADER", "FRAGMENT_SHADER")


def read_source(name: str, _seen: frozenset[str] = frozenset()) -> str:
    """The text of ``shaders/<name>`` with every ``#include`` resolved (no cycles)."""
    if name in _seen:
        raise ValueError(f"shaders/{name}: #include cycle")
    text = resources.files("viewer.shaders").joinpath(name).read_text()
    return _INCLUDE.sub(lambda m: read_source(m.group(1), _seen | {name}), text)


def stage_source(source: str, stage: str, defines: dict[str, object] | None = None) -> str:
    """``source`` compiled as ``stage``: version line, stage define, user defines, body."""
    lines = [VERSION, f"#define {stage} 1"]
    lines += [f"#define {k} {v}" for k, v in sorted((defines or {}).items())]
    return "\n".join(lines) + "\n#line 1\n" + source


def load_program(ctx: moderngl.Context, name: str,
                 defines: dict[str, object] | None = None) -> moderngl.Program:
    """Build the program in ``shaders/<name>.glsl`` (vertex + fragment, geometry if present)."""
    src = read_source(f"{name}.glsl")
    has = {s: f"defined {s}" in src for s in STAGES}
    return ctx.program(
        vertex_shader=stage_source(src, "VERTEX_SHADER", defines),
        fragment_shader=stage_source(src, "FRAGMENT_SHADER", defines),
        geometry_shader=stage_source(src, "GEOMETRY_SHADER", defines) if has["GEOMETRY_SHADER"] else None,
    )


def uniform(program: moderngl.Program, name: str) -> moderngl.Uniform:
    """The uniform ``name`` of ``program`` (``program[name]`` may also be a block, an attribute
    or a varying; a uniform is what the drawing code sets)."""
    member = program[name]
    if not isinstance(member, moderngl.Uniform):
        raise TypeError(f"{name!r} is a {type(member).__name__} of the program, not a uniform")
    return member
