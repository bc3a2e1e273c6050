"""Which plan a pMPC solve returns (paper Eq. 10): the solver's, a checked iterate, or a fallback.

Acceptance (``accept_outcome``; None: the fallback applies):
    converged -> used; stopped at a point it cannot improve (``SolverSpec.acceptable_status``)
    -> used if it meets every limit within 10 tol; stopped by its budget
    (``SolverSpec.limit_status``, with ``PMPCConfig.accept_iterate``) -> used if its planned
    limits of steps 2..H are violated by no more than max(10 tol, ``iterate_violation_tol``,
    the warm start's violation) and, for a solver without monotone descent, the filter test
    ``filter_acceptable`` holds against the warm start x0; else x0 itself where it meets the
    limits (status "... (start kept)").

Soft budget of the casadi plugins (``continue_rejected``): a stopped iterate refused above is
run on from itself (and its multipliers) up to ``PMPCConfig.extra_solver_runs`` more times
while the deadline allows; each result is checked as above against the first warm start x0.

Fallback plan (``brake_plan``): u_k = clip(-v_k / dt, lo, hi), v_{k+1} = v_k + dt u_k.

Contract: step 1's limits always hold, since the pMPC projects u_1 onto them; measurements
behind these rules: docs/pmpc.md ("Safety of the output").
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from csmbrl.control.backends import SolverOutcome
from csmbrl.control.limits import ControlLimits
from csmbrl.control.pmpc_config import PMPCConfig
from csmbrl.control.solvers import SolverSpec

__all__ = ["FILTER_GAMMA_PHI", "FILTER_GAMMA_THETA", "accept_outcome", "accept_with_reruns",
           "brake_plan", "continue_rejected", "filter_acceptable", "plan_violation",
           "planned_violation"]

#: (u (H U,)) -> the trajectory dict of a plan (``trajectory_split`` at this solve's theta, q)
Rollout = Callable[[np.ndarray], Mapping[str, Any]]

#: the filter's margins (Waechter & Biegler 2006, Eq. 18; Ipopt's gamma_theta, gamma_phi)
FILTER_GAMMA_THETA = 1e-5
FILTER_GAMMA_PHI = 1e-8


def filter_acceptable(violation: float, cost: float, start_violation: float,
                      start_cost: float) -> bool:
    """An iterate (theta, phi) = (violation, cost) not dominated by the start (theta_0, phi_0):

        theta < (1 - gamma_theta) theta_0   or   phi <= phi_0 - gamma_phi theta_0,

    the filter test of Ipopt's own line search against the one filter entry x0 (strict in
    theta: from a feasible start only the cost can improve). For a stopped iterate of a solver
    without monotone descent (Ipopt's barrier iterates): a cost-only test would refuse
    iterates that became feasible at a slightly higher cost (docs/pmpc.md)."""
    return (violation < (1.0 - FILTER_GAMMA_THETA) * start_violation
            or cost <= start_cost - FILTER_GAMMA_PHI * start_violation)


def plan_violation(u: np.ndarray, rollout: Rollout,
                   tr: Mapping[str, Any] | None = None) -> float:
    """max_k,j of the plan's limit violation (control units) at s_hat_1..s_hat_H, from the
    trajectory ``tr`` (rolled out if None)."""
    tr = tr if tr is not None else rollout(u.ravel())
    lo, hi = np.asarray(tr["u_min"]), np.asarray(tr["u_max"])
    u = u.reshape(lo.shape)
    return float(np.max(np.maximum(lo - u, 0.0) + np.maximum(u - hi, 0.0), initial=0.0))


def planned_violation(u: np.ndarray, known: float, lim0: ControlLimits, shape: tuple[int, int],
                      rollout: Rollout, tr: Mapping[str, Any] | None = None) -> float:
    """``plan_violation`` of u (H, U) = ``shape``, with the backend's violation ``known`` of
    steps 2..H where finite (step 1's then from lim0, the limits at s_hat_1 = s0 in force)."""
    if not math.isfinite(known):
        return plan_violation(u, rollout, tr)
    u1 = u.reshape(shape)[0]
    v1 = np.maximum(lim0.u_min - u1, 0.0) + np.maximum(u1 - lim0.u_max, 0.0)
    return max(float(known), float(v1.max(initial=0.0)))


def accept_outcome(out: SolverOutcome, spec: SolverSpec, config: PMPCConfig, x0: np.ndarray,
                   lim0: ControlLimits, rollout: Rollout) -> SolverOutcome | None:
    """The outcome used for ``out`` (u (H, U)) of a solve from the warm start x0 (H U,), or
    None (the fallback): the rules of the module docstring. The violations are the backend's
    own evaluations of the limits of steps 2..H where it reports them
    (``SolverOutcome.violation``), else recomputed from ``rollout``."""
    if not np.all(np.isfinite(out.u)):
        return None
    if out.success:
        return out
    shape = out.u.shape
    slack = 10 * config.tol
    if out.status in spec.acceptable_status:
        ok = planned_violation(out.u, out.violation, lim0, shape, rollout) <= slack
        return out if ok else None
    if not (config.accept_iterate and out.status in spec.limit_status):
        return None
    # a stopped iterate need not be feasible yet: it is used when it is not less feasible than
    # where the solver started, up to iterate_violation_tol on the planned (not the applied)
    # limits (docs/pmpc.md)
    u_start = x0.reshape(out.u.shape)
    check = spec.limit_needs_check
    # roll-outs only where the backend did not evaluate the point
    tr0 = None if math.isfinite(out.start_violation) and (
        not check or math.isfinite(out.start_cost)) else rollout(x0)
    start_violation = planned_violation(u_start, out.start_violation, lim0, shape, rollout, tr0)
    bar = max(slack, config.iterate_violation_tol)
    tr_u = None if math.isfinite(out.violation) and (
        not check or math.isfinite(out.cost)) else rollout(out.u.ravel())
    violation = planned_violation(out.u, out.violation, lim0, shape, rollout, tr_u)
    if not check:
        return out if violation <= max(bar, start_violation) else None
    # a solver without monotone descent: not dominated by where it started
    cost = out.cost if tr_u is None else float(tr_u["cost"])
    start_cost = out.start_cost if tr0 is None else float(tr0["cost"])
    if violation <= max(bar, start_violation) and filter_acceptable(
            violation, cost, start_violation, start_cost):
        return out
    # rejected iterates came from starts within the limits (docs/pmpc.md): keep the start
    if start_violation <= bar:
        return out._replace(u=u_start.copy(), lam_x=None, lam_g=None,
                            status=f"{out.status} (start kept)", violation=start_violation)
    return None


def continue_rejected(
    first: SolverOutcome, accept: Callable[[SolverOutcome], SolverOutcome | None],
    rerun: Callable[[SolverOutcome], SolverOutcome], spec: SolverSpec, max_runs: int,
    deadline: float | None,
) -> tuple[SolverOutcome, SolverOutcome | None]:
    """(last outcome, the one used or None) of a solve whose first run is ``first``: while
    ``accept`` refuses a run stopped at its limit (``spec.limit_status``, finite u), fewer than
    ``max_runs`` reruns were made and the slowest run so far would still end before
    ``deadline`` (``time.perf_counter`` s; None: no deadline), ``rerun`` continues from it. A
    rerun's iterations, wall and CPU times add to the previous runs' and its start values are
    the first run's (the check stays against the first warm start); a used rerun's status gets
    the suffix `` (+k runs)``."""
    out, used, runs, slowest = first, accept(first), 0, first.time_s
    while (used is None and runs < max_runs and out.status in spec.limit_status
           and np.all(np.isfinite(out.u))
           and (deadline is None or time.perf_counter() + slowest < deadline)):
        nxt = rerun(out)
        runs += 1
        slowest = max(slowest, nxt.time_s)
        out = nxt._replace(iterations=out.iterations + max(nxt.iterations, 0),
                           time_s=out.time_s + nxt.time_s, cpu_s=out.cpu_s + nxt.cpu_s,
                           start_violation=first.start_violation, start_cost=first.start_cost)
        used = accept(out)
    if used is not None and runs:
        used = used._replace(status=f"{used.status} (+{runs} runs)")
    return out, used


def accept_with_reruns(
    out: SolverOutcome, spec: SolverSpec, config: PMPCConfig, x0: np.ndarray,
    lim0: ControlLimits, rollout: Rollout, rerun: Callable[[SolverOutcome], SolverOutcome],
    t_start: float,
) -> tuple[SolverOutcome, SolverOutcome | None]:
    """``continue_rejected`` of ``accept_outcome`` for a solve started at ``t_start``
    (``time.perf_counter`` s): ``config.extra_solver_runs`` reruns for the casadi plugins
    with ``accept_iterate`` ("sqp-gn" has its own soft budget), before the solve's deadline
    (``config.time_budget_s`` after ``t_start``)."""
    runs = config.extra_solver_runs if (config.accept_iterate
                                        and spec.plugin != "csmbrl-sqp") else 0
    budget = config.time_budget_s
    return continue_rejected(out, lambda o: accept_outcome(o, spec, config, x0, lim0, rollout),
                             rerun, spec, runs, None if budget is None else t_start + budget)


def brake_plan(v: np.ndarray, lo: np.ndarray, hi: np.ndarray, dt: float,
               shape: tuple[int, int]) -> np.ndarray:
    """u (H, U) = ``shape``: u_k = clip(-v_k / dt, lo, hi), v_{k+1} = v_k + dt u_k from the
    actuated velocities v (U,): the joints stop as fast as [lo, hi] allows (v = 0 where not
    finite)."""
    v = np.where(np.isfinite(v), v, 0.0)
    u = np.zeros(shape)
    for k in range(shape[0]):
        u[k] = np.clip(-v / dt, lo, hi)
        v = v + dt * u[k]
    return u
