"""The architecture: arrows point one way, app -> render -> preprocess -> io -> model (docs/design.md section 5)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "viewer"
RANK = {"model": 0, "io": 1, "preprocess": 2, "render": 3, "app": 4}
GUI = ("moderngl", "glfw", "imgui_bundle", "OpenGL")


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text())
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append(node.module)
    return out


def _modules() -> list[Path]:
    return sorted(p for p in ROOT.rglob("*.py") if p.relative_to(ROOT).parts[0] in RANK)


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_layer_imports_point_down(path: Path):
    layer = path.relative_to(ROOT).parts[0]
    for name in _imports(path):
        parts = name.split(".")
        if parts[0] == "viewer" and len(parts) > 1 and parts[1] in RANK:
            assert RANK[parts[1]] <= RANK[layer], \
                f"{path.name} ({layer}) imports {name}: layers point one way"
        if layer != "app":
            assert parts[0] not in GUI, f"{path.name} ({layer}) imports GUI module {name}"
        if layer == "model":
            assert parts[0] in {"numpy", "viewer", "__future__"} or parts[0] in __import__("sys").stdlib_module_names, \
                f"model module {path.name} imports {name}: the model is NumPy only"
