"""The `mujoco` marker guard of tests/conftest.py (tests/markguard.py): the mark-expression
logic directly, the hooks in child pytest runs on small test files.

A stand-in `mujoco.py` in the child's folder shadows the real package (the guard goes by the
name), so these runs need no MuJoCo and belong to the maths-core selection.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
from markguard import deselects_all, module_marks

HERE = Path(__file__).parent
# the child runs load no third-party plugin: the guard needs none, and each child starts faster
INI = """[pytest]
addopts = --strict-markers -p no:cacheprovider -p no:xdist -p no:benchmark -p no:hypothesispytest
markers =
    mujoco: needs MuJoCo
    slow: long
"""


@pytest.mark.parametrize(("expr", "marks", "expected"), [
    # every test carries both marks: an expression false for both deselects them all
    ("not mujoco", {"mujoco", "slow"}, True),
    ("not mujoco and not slow", {"mujoco"}, True),
    ("not slow", {"mujoco", "slow"}, True),
    ("not (mujoco or slow)", {"slow"}, True),
    ("not mujoco or not slow", {"mujoco", "slow"}, True),
    # selected, or depending on marks a test may add: collected as usual
    ("mujoco", {"mujoco"}, False),
    ("not mujoco and not slow", {"slow2"}, False),
    ("not slow", {"mujoco"}, False),
    ("not mujoco or core", {"mujoco"}, False),
    ("not mujoco", set(), False),
    ("mujoco(x=1)", {"mujoco"}, False),  # keyword matching: not decided statically
    ("not (", {"mujoco"}, False),  # pytest reports the bad expression itself
])
def test_deselects_all_is_three_valued_logic(expr: str, marks: set[str], expected: bool) -> None:
    assert deselects_all(expr, marks) is expected


def test_module_marks_reads_pytestmark(tmp_path: Path) -> None:
    cases = {
        "pytestmark = pytest.mark.mujoco\n": {"mujoco"},
        "import pytest\npytestmark = [pytest.mark.mujoco, pytest.mark.slow]\n": {"mujoco", "slow"},
        "def f():\n    pytestmark = pytest.mark.mujoco\n": set(),  # not at module level
        "@pytest.mark.mujoco\ndef test_x():\n    pass\n": set(),  # a test's mark, not the module's
        "this is not python(": set(),
    }
    for k, (source, marks) in enumerate(cases.items()):
        path = tmp_path / f"test_{k}.py"
        path.write_text(source)
        assert module_marks(path) == marks, source
    # and on this suite: the scene tests are marked as a whole, this file is not
    assert "mujoco" in module_marks(HERE / "test_envs.py")
    assert module_marks(Path(__file__)) == set()


@pytest.fixture
def child(pytester: pytest.Pytester) -> pytest.Pytester:
    pytester.makeconftest((HERE / "conftest.py").read_text())
    pytester.makepyfile(markguard=(HERE / "markguard.py").read_text(),
                        mujoco="LOADED = True\n")
    pytester.makeini(INI)
    return pytester


@pytest.mark.slow
def test_unmarked_imports_of_mujoco_fail_and_marked_ones_pass(child: pytest.Pytester) -> None:
    child.makepyfile(
        test_a_unmarked="def test_uses():\n    import mujoco  # noqa: F401\n",
        test_b_at_import="import mujoco  # noqa: F401\n\ndef test_nothing():\n    pass\n",
        test_c_swallowed=("def test_catches():\n    try:\n        import mujoco  # noqa: F401\n"
                          "    except Exception:\n        pass\n"),
        test_d_marked=("import pytest\n\n@pytest.mark.mujoco\ndef test_uses():\n"
                       "    import mujoco\n    assert mujoco.LOADED\n"),
    )
    res = child.runpytest_subprocess("--continue-on-collection-errors")
    # the module importing at import time is a collection error; the two unmarked tests fail
    # (the guard's failure is no Exception, so `except Exception` cannot hide it) and, since
    # the refused imports leave MuJoCo unloaded, the marked test still imports it and passes
    res.assert_outcomes(passed=1, failed=2, errors=1)
    res.stdout.fnmatch_lines_random([
        "*test module test_b_at_import.py (at import time) imports MuJoCo but is not marked*",
        "*test test_a_unmarked.py::test_uses imports MuJoCo but is not marked `mujoco`*",
        "*test test_c_swallowed.py::test_catches imports MuJoCo but is not marked `mujoco`*",
    ])


@pytest.mark.slow
def test_modules_deselected_by_their_pytestmark_are_not_imported(child: pytest.Pytester) -> None:
    child.makepyfile(
        test_scene=("import pytest\n\npytestmark = pytest.mark.mujoco\n"
                    "raise RuntimeError('the scene module was imported')\n"),
        test_core="def test_core():\n    pass\n",
    )
    # (without -m it is imported: test_b_at_import above)
    child.runpytest_subprocess("-m", "not mujoco").assert_outcomes(passed=1)
    # "not slow" may select its tests: it is imported
    res = child.runpytest_subprocess("-m", "not slow", "--continue-on-collection-errors")
    res.assert_outcomes(passed=1, errors=1)
    res.stdout.fnmatch_lines(["*the scene module was imported*"])


def test_auto_workers_are_the_available_cores_at_most_max_workers(
        monkeypatch: pytest.MonkeyPatch) -> None:
    conftest = sys.modules["conftest"]  # this suite's tests/conftest.py, loaded by pytest
    hook = conftest.pytest_xdist_auto_num_workers
    monkeypatch.delenv("PYTEST_XDIST_AUTO_NUM_WORKERS", raising=False)
    for cores, expected in ((1, 1), (2, 2), (conftest.MAX_WORKERS + 56, conftest.MAX_WORKERS)):
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid, n=cores: set(range(n)))
        assert hook(None) == expected
    monkeypatch.setenv("PYTEST_XDIST_AUTO_NUM_WORKERS", "3")
    assert hook(None) is None  # the variable wins: xdist's own provider reads it
