"""The pieces of tests/conftest.py's `mujoco` marker guard: an import hook that fails MuJoCo's
import from an unmarked test, and the static reading of a module's `pytestmark` that lets
`-m "not mujoco"` skip importing the modules marked `mujoco` as a whole."""

from __future__ import annotations

import ast
import importlib.abc
from pathlib import Path
from typing import Any

import pytest

GUARDED = "mujoco"  # the top-level package whose import needs the marker


class MujocoImportGuard(importlib.abc.MetaPathFinder):
    """Fails `import mujoco` (while MuJoCo is not loaded) when `context` names an unmarked
    test or test module; installed first on `sys.meta_path`."""

    def __init__(self) -> None:
        self.context: str | None = None

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> None:
        if self.context is not None and name.partition(".")[0] == GUARDED:
            # the import fails, so MuJoCo stays unloaded and every later offender is caught
            # too; pytest.fail raises an OutcomeException (a BaseException): library code that
            # catches ImportError or Exception cannot swallow it
            pytest.fail(f"{self.context} imports MuJoCo but is not marked `mujoco`: add "
                        "@pytest.mark.mujoco (or pytestmark = pytest.mark.mujoco for a module "
                        "that imports it at import time); see tests/conftest.py", pytrace=False)
        return None


def module_marks(path: Path) -> set[str]:
    """Names x in a test module's top-level `pytestmark = pytest.mark.x` or
    `[pytest.mark.x, ...]` (empty when there is none or the file does not parse)."""
    try:
        tree = ast.parse(path.read_bytes(), filename=str(path))
    except (OSError, SyntaxError, ValueError):
        return set()
    marks: set[str] = set()
    for node in tree.body:
        if not (isinstance(node, ast.Assign)
                and any(isinstance(t, ast.Name) and t.id == "pytestmark" for t in node.targets)):
            continue
        values = node.value.elts if isinstance(node.value, ast.List | ast.Tuple) else [node.value]
        for v in values:
            if (isinstance(v, ast.Attribute) and isinstance(v.value, ast.Attribute)
                    and v.value.attr == "mark"):
                marks.add(v.attr)
    return marks


def _kleene(node: ast.AST, known: set[str]) -> bool | None:
    """Three-valued `-m` expression: True / False when it holds for every item carrying the
    marks `known` (and possibly others), None when that depends on the item."""
    if isinstance(node, ast.Name):
        return True if node.id in known else None
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
        v = _kleene(node.operand, known)
        return None if v is None else not v
    if isinstance(node, ast.BoolOp):
        vals = [_kleene(v, known) for v in node.values]
        if isinstance(node.op, ast.And):
            return False if False in vals else (None if None in vals else True)
        return True if True in vals else (None if None in vals else False)
    return None  # anything else (a mark's keyword arguments, ...): undecided


def deselects_all(markexpr: str, marks: set[str]) -> bool:
    """Whether `-m markexpr` deselects every test that carries the marks `marks`, whatever
    other marks it has (False when undecidable: the module is then collected as usual)."""
    try:
        tree = ast.parse(markexpr, mode="eval")
    except SyntaxError:
        return False
    return _kleene(tree.body, marks) is False
