"""The package's layers: imports run downward only, and the maths layers stay robot-agnostic.

model -> control -> loop -> studies -> cli, with the envs and the kinematics below the loop and
the shared helpers (checks, resources, provenance) below everything (docs/design.md, "Layout").
Every import is checked, also those inside functions.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import csmbrl

PACKAGE = Path(csmbrl.__file__).parent
#: group -> rank; a module may import its own group or any group of lower rank (gravity builds
#: on the kinematics' chain)
RANKS = {"base": 0, "model": 1, "kinematics": 1, "gravity": 1.5, "control": 2, "envs": 2, "loop": 3,
         "studies": 4, "cli": 5}
BASE = {"checks", "resources", "provenance"}
#: third-party packages the maths layers must not need (they run against a real robot driver)
ROBOT_AGNOSTIC = {"model": {"mujoco", "matplotlib", "gymnasium"},
                  "control": {"mujoco", "matplotlib", "gymnasium"}}


def _group(parts: tuple[str, ...]) -> str:
    """Layer of module csmbrl.<parts...>."""
    head = parts[0]
    if head in BASE:
        return "base"
    if head in RANKS:
        return head
    raise AssertionError(f"csmbrl.{'.'.join(parts)} belongs to no layer")


def _modules() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if p.name != "__init__.py" or
                  p.parent != PACKAGE)


def _imports(path: Path) -> set[str]:
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            if node.module == "csmbrl":
                out |= {f"csmbrl.{a.name}" for a in node.names}
    return out


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_run_downward(path: Path) -> None:
    parts = path.relative_to(PACKAGE).with_suffix("").parts
    own = _group(parts)
    for name in _imports(path):
        top, *rest = name.split(".")
        if top == "csmbrl" and rest:
            other = _group(tuple(rest))
            assert other == own or RANKS[other] < RANKS[own], \
                f"{'.'.join(parts)} ({own}) imports {name} ({other}): upward or sideways"
        elif top in ROBOT_AGNOSTIC.get(own, ()):
            raise AssertionError(f"{'.'.join(parts)} ({own}) imports {name}")


def test_every_layer_has_a_docstring_naming_its_modules() -> None:
    for layer in ("model", "control", "loop", "studies", "envs"):
        init = PACKAGE / layer / "__init__.py"
        doc = ast.get_docstring(ast.parse(init.read_text())) or ""
        mods = sorted(p.stem for p in (PACKAGE / layer).glob("*.py") if p.stem != "__init__")
        missing = [m for m in mods if m not in doc]
        assert not missing, f"csmbrl/{layer}/__init__.py does not name {missing}"


def test_the_public_names_resolve_from_the_package() -> None:
    for name in csmbrl.__all__:
        assert getattr(csmbrl, name) is not None, name
    from csmbrl.loop.controller import ContactSafeController
    assert csmbrl.ContactSafeController is ContactSafeController


def test_no_module_over_500_lines() -> None:
    long = {str(p.relative_to(PACKAGE)): n for p in PACKAGE.rglob("*.py")
            if (n := len(p.read_text().splitlines())) > 500}
    assert not long, long
