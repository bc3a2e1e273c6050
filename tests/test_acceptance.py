"""continue_rejected (csmbrl.control.acceptance): the plugins' soft budget, on scripted runs."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from csmbrl.control.acceptance import continue_rejected
from csmbrl.control.backends import SolverOutcome
from csmbrl.control.solvers import SOLVERS

SPEC = SOLVERS["ipopt-gn"]
LIMIT = "Maximum_Iterations_Exceeded"


def _out(value: float, status: str = LIMIT, iterations: int = 4) -> SolverOutcome:
    """A run ending at u = (value, value) after ``iterations``, 1 ms wall and 0.5 ms CPU."""
    return SolverOutcome(np.full(2, value), np.zeros(2), np.zeros(0), status, False, iterations,
                         1e-3, 5e-4, violation=value, start_violation=0.5, cost=1.0,
                         start_cost=2.0)


def _script(values: list[float], usable_below: float):
    """rerun: the next scripted run (recording where each one started); accept: a run is
    usable when its u is below ``usable_below``."""
    starts: list[float] = []
    queue = list(values)

    def rerun(o: SolverOutcome) -> SolverOutcome:
        starts.append(float(o.u[0]))
        return _out(queue.pop(0))._replace(start_violation=math.nan, start_cost=math.nan)

    def accept(o: SolverOutcome) -> SolverOutcome | None:
        return o if o.u[0] < usable_below else None

    return rerun, accept, starts


def test_reruns_from_each_refused_iterate_until_one_is_usable() -> None:
    rerun, accept, starts = _script([0.8, 0.3, 0.1], usable_below=0.4)
    last, used = continue_rejected(_out(0.9), accept, rerun, SPEC, 3, None)
    assert used is not None and used.u[0] == 0.3
    assert starts == [0.9, 0.8]  # each rerun starts from the previous refused iterate
    # the runs add up; the check stays against the first warm start's values
    assert used.iterations == 12 and used.time_s == pytest.approx(3e-3)
    assert used.cpu_s == pytest.approx(1.5e-3)
    assert (used.start_violation, used.start_cost) == (0.5, 2.0)
    assert used.status == f"{LIMIT} (+2 runs)"
    assert last.status == LIMIT  # the last outcome itself carries no suffix


def test_a_usable_first_run_or_no_runs_left_reruns_nothing() -> None:
    rerun, accept, starts = _script([0.1], usable_below=0.4)
    last, used = continue_rejected(_out(0.2), accept, rerun, SPEC, 3, None)
    assert used is not None and used.status == LIMIT and starts == []
    last, used = continue_rejected(_out(0.9), accept, rerun, SPEC, 0, None)
    assert used is None and last.u[0] == 0.9 and starts == []


def test_reruns_stop_at_max_runs_at_the_deadline_and_on_other_statuses() -> None:
    rerun, accept, starts = _script([0.9, 0.9, 0.9, 0.1], usable_below=0.4)
    last, used = continue_rejected(_out(0.9), accept, rerun, SPEC, 3, None)
    assert used is None and len(starts) == 3 and last.iterations == 16
    rerun, accept, starts = _script([0.1], usable_below=0.4)
    past = time.perf_counter() - 1.0
    assert continue_rejected(_out(0.9), accept, rerun, SPEC, 3, past)[1] is None
    # a run as slow as the first (1 ms) would pass a deadline 0.5 ms away: not started
    soon = time.perf_counter() + 5e-4
    assert continue_rejected(_out(0.9), accept, rerun, SPEC, 3, soon)[1] is None
    assert starts == []
    later = time.perf_counter() + 10.0
    assert continue_rejected(_out(0.9), accept, rerun, SPEC, 3, later)[1] is not None
    assert starts == [0.9]
    rerun, accept, starts = _script([0.1], usable_below=0.4)
    # a failure (not a stop at the limit) and a NaN iterate are not run on
    for first in (_out(0.9, status="Infeasible_Problem_Detected"), _out(math.nan)):
        assert continue_rejected(first, accept, rerun, SPEC, 3, None)[1] is None
    assert starts == []
