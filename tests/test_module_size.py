"""Size rules of the code (issue 13, README "Layout"): no module over ~500 lines, no class over
~300, no ``__init__`` over ~40, in the packages that ship (``hil``, ``plant_emulator``). "~" is
10 %: a module of 540 lines passes, one of 560 does not. A module that is one table or data
declaration may be longer; it is named below with its reason."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODULE_LINES, CLASS_LINES, INIT_LINES = 550, 330, 44

# module -> why it may be longer (a single table or data declaration)
LONG_TABLES: dict[str, str] = {}


def _sources() -> list[Path]:
    return sorted(
        p
        for pkg in ("hil", "plant_emulator")
        for p in (ROOT / pkg).rglob("*.py")
        if "__pycache__" not in p.parts
    )


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def test_the_rule_sees_the_big_modules() -> None:
    """The walk covers the controller node and the emulator (a moved tree cannot escape it)."""
    names = {_rel(p) for p in _sources()}
    assert {"hil/node/controller_node.py", "plant_emulator/node.py", "hil/cli/program.py"} <= names


@pytest.mark.parametrize("path", _sources(), ids=_rel)
def test_module_class_and_init_sizes(path: Path) -> None:
    text = path.read_text(encoding="utf-8")
    problems = []
    lines = len(text.splitlines())
    if lines > MODULE_LINES and _rel(path) not in LONG_TABLES:
        problems.append(f"module has {lines} lines (limit {MODULE_LINES})")
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.ClassDef):
            size = node.end_lineno - node.lineno + 1  # type: ignore[operator]
            if size > CLASS_LINES:
                problems.append(f"class {node.name} has {size} lines (limit {CLASS_LINES})")
            for item in node.body:
                if isinstance(item, ast.FunctionDef) and item.name == "__init__":
                    size = item.end_lineno - item.lineno + 1  # type: ignore[operator]
                    if size > INIT_LINES:
                        problems.append(
                            f"{node.name}.__init__ has {size} lines (limit {INIT_LINES})"
                        )
    assert problems == []
