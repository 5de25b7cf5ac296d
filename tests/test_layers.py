"""The layering rule, read from the source: no module imports a layer above its own.

carpe (the method, the live pipeline) < recorder (the session format) < ros2node (a ROS 2 robot's topics) < replay
< adapt. Every import counts,
the lazy ones inside functions included; a higher layer reaches a lower one's command line only through the
entry points in pyproject.toml.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("carpe", "recorder", "ros2node", "replay", "adapt")  # lowest first


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every absolute import in the file, at any depth of the syntax tree."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.extend((node.lineno, f"{node.module}.{alias.name}") for alias in node.names)
    return found


def upward_imports(root: Path) -> list[str]:
    """'file:line imports module' for every import of a layer above the file's own."""
    rank = {layer: index for index, layer in enumerate(LAYERS)}
    problems: list[str] = []
    for layer in LAYERS:
        for path in sorted((root / layer).rglob("*.py")):
            for line, module in imported_modules(path):
                top = module.split(".")[0]
                if top in rank and rank[top] > rank[layer]:
                    problems.append(f"{path.relative_to(root)}:{line} ({layer}) imports {module} ({top})")
    return problems


def test_no_module_imports_a_layer_above_its_own():
    assert upward_imports(ROOT) == []


def test_the_check_sees_lazy_imports_and_names_them(tmp_path):
    for layer in LAYERS:
        (tmp_path / layer).mkdir()
    (tmp_path / "carpe" / "ok.py").write_text("from carpe import types\nimport numpy\n")
    (tmp_path / "recorder" / "bad.py").write_text("def later():\n    from replay.engine import Replay\n")
    (tmp_path / "replay" / "ok.py").write_text("import recorder.session\nfrom carpe.types import Frame\n")
    assert upward_imports(tmp_path) == ["recorder/bad.py:2 (recorder) imports replay.engine.Replay (replay)"]


@pytest.mark.parametrize("group", ["carpe.commands", "carpe.sources"])
def test_every_entry_point_names_a_module_of_the_project(group):
    points = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"][group]
    for name, target in points.items():
        module, _, attribute = target.partition(":")
        assert (ROOT / Path(*module.split("."))).with_suffix(".py").is_file(), name
        assert module.split(".")[0] in LAYERS[1:], f"{name}: the core registers nothing through entry points"
        assert attribute.isidentifier()
