"""Suite-wide settings of the tests: one BLAS thread, and the guard that keeps the `mujoco`
marker true.

- BLAS on one thread. The suite's matrices are small (at most a few hundred columns), where
  a multi-threaded OpenBLAS gains little; on a loaded machine its threads spin-wait for each
  other: the hyperparameter search of a 300-sample LGM-FF fit took
  9.8 s with OpenBLAS's default (2 threads on 2 cores at load 5) and 0.18 s with one thread,
  and `pytest -m "not mujoco"` went from 204 s to 74 s. Set before numpy loads (conftest.py
  is imported before any test module); an explicit OPENBLAS_NUM_THREADS / OMP_NUM_THREADS /
  MKL_NUM_THREADS in the environment wins. Subprocesses of the tests inherit it.
- `mujoco` marker guard (tests/markguard.py, tested by tests/test_markers.py). A test that
  imports MuJoCo (directly, through `csmbrl.envs`, a scene task or a gymnasium MuJoCo env)
  without the `mujoco` marker fails with a message naming it, and so does a test module that
  imports MuJoCo at import time without `pytestmark` marking it `mujoco`. The check fires while
  MuJoCo is not loaded: under `-m "not mujoco"` the modules marked `mujoco` as a whole are not
  even imported (`pytest_ignore_collect`) and an offending import fails (MuJoCo stays
  unloaded), which makes the check complete there. In a full run, tests after MuJoCo's first
  (legitimate) import are not checked; subprocesses are not checked. Under pytest-xdist every
  worker is a fresh process with its own guard, so the check holds per worker.
- Workers. pyproject's `-n auto` runs the suite on one worker per available core, at most
  MAX_WORKERS: each worker imports CasADi (and MuJoCo in a full run) and builds its modules'
  fixtures again, so past a few cores the copies cost more memory than they save time.
  PYTEST_XDIST_AUTO_NUM_WORKERS overrides the count; `-n 0` runs in one process.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
if "numpy" in sys.modules:  # a plugin loaded numpy first: limit the BLAS it loaded
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        pass
    else:
        threadpool_limits(int(os.environ["OPENBLAS_NUM_THREADS"]), user_api="blas")

import pytest  # noqa: E402
from markguard import GUARDED, MujocoImportGuard, deselects_all, module_marks  # noqa: E402

pytest_plugins = ["pytester"]  # tests/test_markers.py runs the guard in child pytest runs

MAX_WORKERS = 8

GUARD = MujocoImportGuard()
sys.meta_path.insert(0, GUARD)


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_auto_num_workers(config: pytest.Config) -> int | None:
    """`-n auto`: the available cores, at most MAX_WORKERS (module docstring)."""
    if "PYTEST_XDIST_AUTO_NUM_WORKERS" in os.environ:
        return None  # xdist's own provider reads it
    return min(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else os.cpu_count() or 1, MAX_WORKERS)


def pytest_ignore_collect(collection_path: Path, config: pytest.Config) -> bool | None:
    """Under `-m EXPR`, do not import a test module whose `pytestmark` alone deselects all its
    tests (e.g. `pytestmark = pytest.mark.mujoco` under `-m "not mujoco"`): the deselected
    tests are then not listed, and MuJoCo is not loaded for nothing."""
    expr = config.getoption("markexpr", "")
    if (expr and collection_path.suffix == ".py" and collection_path.name.startswith("test_")
            and deselects_all(expr, module_marks(collection_path))):
        return True
    return None


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector: pytest.Collector) -> Iterator[None]:
    """Importing a test module that is not marked `mujoco` as a whole must not load MuJoCo."""
    if isinstance(collector, pytest.Module) and GUARDED not in module_marks(collector.path):
        GUARD.context = f"test module {collector.nodeid} (at import time)"
    try:
        yield
    finally:
        GUARD.context = None


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    """Setup, call and teardown of a test not marked `mujoco` must not load MuJoCo."""
    if item.get_closest_marker(GUARDED) is None:
        GUARD.context = f"test {item.nodeid}"
    try:
        yield
    finally:
        GUARD.context = None
