"""Registry of the CasADi NLP solvers the pMPC (paper Eq. 10) can use, with their options.

Each entry maps a csmbrl solver name to a ``casadi.nlpsol`` plugin and the options that make it
quiet, bounded (iterations, CPU time where the plugin has such a limit) and warm-startable.
User options are merged on top (nested dictionaries such as ``{"ipopt": {...}}`` are merged key by
key), so every plugin option stays reachable.

Names (all present in the casadi 3.8.2 wheel, checked with ``casadi.has_nlpsol``/``has_conic``):

=================  ==========================================================================
``sqp-gn``         csmbrl's Gauss-Newton SQP (:mod:`csmbrl.control.sqp`) on the fused f_d
                   linearisation, qpOASES for its QPs, with a wall-clock deadline (the default)
``ipopt``          interior point, exact Hessian of the Lagrangian (the paper's solver)
``ipopt-gn``       Ipopt with the same Gauss-Newton Hessian as ``sqp-gn`` (``hess_lag``), and its
                   structured secant correction from the 8th point of a solve, made positive
                   definite; from a warm start it also stops at Ipopt's acceptable level on a
                   cost change < 1e-6; a hard deadline inside its iterations
                   (:mod:`csmbrl.control.gn_callbacks`)
``ipopt-lbfgs``    Ipopt with a limited-memory (L-BFGS) Hessian
``sqp-qrqp``       CasADi's SQP (sqpmethod) with a BFGS Hessian and the dense active-set QP qrqp
``sqp-qpoases``    sqpmethod with a BFGS Hessian and qpOASES
``sqp-osqp``       sqpmethod with a BFGS Hessian and OSQP (ADMM QP, exact-ish via polishing)
=================  ==========================================================================

Every solver runs with ``calc_lam_p=False``: the pMPC's parameters include the model weights,
whose derivatives the theta-free f_d (``PMPC.from_model``) does not provide.

Not offered: ``blocksqp`` (needs the HSL MA27 inertia-revealing solver, absent from the wheel)
and ``fatrop`` (needs an optimal-control stage structure that single shooting does not have).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from csmbrl.control.gn_callbacks import DeadlineStop, GaussNewtonHessian, MemoLinearization
from csmbrl.control.sqp import GaussNewtonSQP, solver_output_logged

__all__ = ["IPOPT_HARD_DEADLINE", "SolverSpec", "SOLVERS", "SolverOutcome", "available_solvers",
           "make_backend", "solver_options", "solver_report"]


@dataclass(frozen=True)
class SolverSpec:
    """One entry of the registry: plugin, base options and how limits are spelt for it."""

    #: csmbrl name of the solver
    name: str
    #: casadi.nlpsol plugin
    plugin: str
    #: quiet, robust base options (merged under the user's)
    options: Mapping[str, Any] = field(default_factory=dict)
    #: QP plugin the SQP needs (None for interior point)
    qp_plugin: str | None = None
    #: True when the plugin uses the multipliers given as lam_x0/lam_g0
    dual_warm_start: bool = False
    #: True when the plugin can bound the CPU time itself
    has_time_limit: bool = False
    #: True when the plugin needs the exact Hessian of the Lagrangian (second derivatives)
    exact_hessian: bool = False
    #: statuses that mean "stopped at a point it cannot improve": accepted when feasible
    acceptable_status: tuple[str, ...] = ()
    #: "exact", "limited-memory" or "gauss-newton" (the pMPC builds the Gauss-Newton model)
    hessian: str = "exact"
    #: options merged when the pMPC warm-starts (from the shifted plan and its multipliers)
    warm_start_options: Mapping[str, Any] = field(default_factory=dict)
    #: statuses of a solve stopped by its iteration or time limit at an iterate that improved
    #: on the warm start: used when ``PMPCConfig.accept_iterate`` and feasible (real-time
    #: iteration); a plugin whose iterate may be worse than its start has none
    limit_status: tuple[str, ...] = ()
    #: False when every iterate of the solver is better than its start (a monotone merit
    #: descent): the limit iterate is then used without comparing its cost with the start's
    limit_needs_check: bool = True
    #: Gauss-Newton Ipopt: its Hessian gets the structured secant correction from this point
    #: of a solve on (``csmbrl.control.gn_callbacks.GaussNewtonHessian``); None: the Gauss-Newton
    #: model alone. The user option ``"secant_after"`` (an int >= 1 or None) overrides it
    secant_after: int | None = None
    #: True when a warm solve takes several evaluations anyway: step 1's per-solve constants
    #: (``PMPCConfig.first_step_constants_after`` not None) are then used from the first one
    #: ("ipopt-gn": warm solves take 4 or more evaluations; on the 120 2-DoF problems of the
    #: 900-particle runs, interleaved with the constants after 2: CPU median -8 %)
    first_step_constants_at_once: bool = False


_QRQP = {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}
_SQP = {
    "hessian_approximation": "limited-memory",
    "print_header": False,
    "print_iteration": False,
    "print_status": False,
    "error_on_fail": False,
}

# sqpmethod stops so when the step is below min_step_size: a stationary point in practice
_SQP_SMALL_STEP = ("Search_Direction_Becomes_Too_Small",)

# sqp-gn on a majorizer curvature model: Gauss-Newton alone for the first two iterations
_SECANT_AFTER_MAJORIZER = 3

# Ipopt from a given primal-dual point: small barrier, no push away from active bounds, and the
# adaptive barrier update (measured on closed-loop mixing problems, M = 65: 3 iterations and
# 11 ms median instead of 5 and 17 ms with the monotone update from mu_init; docs/pmpc.md)
_IPOPT_WARM = {"ipopt": {"warm_start_init_point": "yes", "mu_init": 1e-4,
                         "warm_start_bound_push": 1e-9, "warm_start_mult_bound_push": 1e-9,
                         "mu_strategy": "adaptive"}}
# "ipopt-gn" from a warm start also stops at Ipopt's "acceptable" level once an iteration changes
# the cost by < 1e-6 (1 um of the pose loss, below sqp-gn's step tolerance of ~7 um at the tool)
# with complementarity and violation still <= 1e-6 and the scaled KKT error <= 1e-2: the final
# linearly converging iterations of the Gauss-Newton model buy nothing (as sqp-gn's step_tol).
# Measured on the 120 2-DoF problems of the 900-particle runs (the positive definite model with
# the secant from the 8th point): lin evaluations median 9 / mean 12.85 against 11 / 14.10 at
# 1e-8 and 10 / 13.44 at 1e-7 (1e-5: 8 / 11.31), cost above the exact-Hessian reference at the
# 90th percentile 4.8e-7 against < 0 at 1e-8 (1e-5: 4.9e-6); on the 98 problems of a first
# trained baseline-1 trial at 100 particles, 98 instead of 93 converged, mean 34.5 against
# 41.2 (docs/pmpc.md). The bar is absolute for costs below 1 (Ipopt scales it by max(1, |f|)):
# at 1e-5 a small planar test loss (tests/test_first_step.py) stopped after one iteration.
# Its warm start is pushed 1e-3 off the bounds (Ipopt's defaults) instead of 1e-9: from an
# iterate on a bound its first Gauss-Newton direction was cut to ~2 % by the fraction-to-the-
# boundary rule (||d|| 1.7, alpha_pr 0.017 on a 900-particle problem). On the 120 problems,
# two interleaved rounds, compiled lin (-O3), CPU median / mean per solve 12.88 / 15.89 ms
# against 13.58 / 17.30 (a second run: 13.81 / 17.17 against 14.12 / 18.28), Ipopt iterations
# mean 8.99 against 10.28, cost above the 1e-9 push's at the 90th percentile 2.2e-7, at most
# 1.8e-5; 1e-2 and 1e-5 gained less (docs/pmpc.md)
_IPOPT_GN_WARM = {"ipopt": {**_IPOPT_WARM["ipopt"], "warm_start_bound_push": 1e-3,
                            "warm_start_mult_bound_push": 1e-3,
                            "acceptable_tol": 1e-2, "acceptable_iter": 1,
                            "acceptable_obj_change_tol": 1e-6,
                            "acceptable_constr_viol_tol": 1e-6,
                            "acceptable_compl_inf_tol": 1e-6}}
#: "ipopt-gn" stopped by its hard deadline inside an iteration (csmbrl.control.gn_callbacks)
IPOPT_HARD_DEADLINE = "Maximum_WallTime_Exceeded_In_Iteration"
# Ipopt stopped by its own limits: its last iterate, used when within the planned limits and
# not dominated by the warm start (PMPCConfig.accept_iterate; the pMPC's filter test)
_IPOPT_LIMITS = ("Maximum_Iterations_Exceeded", "Maximum_WallTime_Exceeded",
                 "Maximum_CpuTime_Exceeded", IPOPT_HARD_DEADLINE)
# "ipopt-gn": the structured secant correction of its Hessian from the 8th point of a solve on
# (csmbrl.control.gn_callbacks). Measured on the 120 2-DoF problems of the 900-particle runs (warm,
# no deadline): Gauss-Newton alone converged on 98 (22 at max_iter 100; lin evaluations median 12,
# mean 73, max 507); from the 5th, 6th, 7th, 8th or 10th point on 120 of 120 (median 13, 12,
# 12, 12, 12; mean 18.2, 17.6, 16.5, 16.3, 16.7; max 86, 109, 75, 66, 102); from the 1st or
# 3rd, more iterations on the problems Gauss-Newton alone solves fast (median 20 and 13.5
# against 11): late enough for a warm solve that converges, soon enough for one that stalls
_IPOPT_SECANT_AFTER = 8
# share of time_budget_s given to Ipopt as max_wall_time: Ipopt looks at the clock once per
# iteration (3-6 ms here with its line search) and the pMPC then checks a limit iterate (then
# with three roll-outs of ~1.5 ms each at M = 65); at 0.85 solves ended at 92-122 ms for a
# 0.1 s budget in the closed loop (mixing, baseline-1, load ~2)
_IPOPT_WALL_SHARE = 0.6
# "ipopt-gn": share of the time left at the start of a solve after which its callbacks refuse
# new points (csmbrl.control.gn_callbacks). What can follow: the evaluation under way (~1-3 ms at
# M = 65), Ipopt's end at its next iteration and the pMPC's check of the iterate (from the
# callback's values at the points it evaluated, else a roll-out of ~1.5 ms)
_IPOPT_HARD_SHARE = 0.8
# "ipopt-gn": eigenvalue floor of its Hessian model relative to max(1, |lambda|_max), as sqp-gn's
_IPOPT_GN_REGULARIZATION = 1e-9

SOLVERS: dict[str, SolverSpec] = {
    "sqp-gn": SolverSpec(
        "sqp-gn",
        "csmbrl-sqp",
        # step tolerance in control units (rad/s per step for the arms), min(this, 100 tol):
        # 1e-4 moves the tool by ~L dt 1e-4 ~ 7 um (the converged tracking error is ~200 um),
        # and saves the confirming third iteration of a quadratically converging warm solve
        # (measured on converged-trial mixing problems: second steps 1e-5..1e-4, third 1e-9)
        {"qpsol": "qpoases", "step_tol": 1e-4},
        qp_plugin="qpoases",
        has_time_limit=True,
        hessian="gauss-newton",
        # every accepted SQP step lowers the l1 merit: the last iterate is better than the start
        limit_status=("Maximum_Iterations_Exceeded", "Deadline", "Evaluation_Limit"),
        limit_needs_check=False,
    ),
    "ipopt": SolverSpec(
        "ipopt",
        "ipopt",
        {"ipopt": {"print_level": 0, "sb": "yes"}},
        dual_warm_start=True,
        has_time_limit=True,
        exact_hessian=True,
        warm_start_options=_IPOPT_WARM,
        limit_status=_IPOPT_LIMITS,
    ),
    "ipopt-gn": SolverSpec(
        "ipopt-gn",
        "ipopt",
        {"ipopt": {"print_level": 0, "sb": "yes"}},
        dual_warm_start=True,
        has_time_limit=True,
        hessian="gauss-newton",
        warm_start_options=_IPOPT_GN_WARM,
        limit_status=_IPOPT_LIMITS,
        secant_after=_IPOPT_SECANT_AFTER,
        first_step_constants_at_once=True,
    ),
    "ipopt-lbfgs": SolverSpec(
        "ipopt-lbfgs",
        "ipopt",
        {"ipopt": {"print_level": 0, "sb": "yes", "hessian_approximation": "limited-memory"}},
        dual_warm_start=True,
        has_time_limit=True,
        hessian="limited-memory",
        warm_start_options=_IPOPT_WARM,
        limit_status=_IPOPT_LIMITS,
    ),
    "sqp-qrqp": SolverSpec(
        "sqp-qrqp",
        "sqpmethod",
        dict(_SQP, qpsol="qrqp", qpsol_options=_QRQP),
        qp_plugin="qrqp",
        dual_warm_start=True,
        acceptable_status=_SQP_SMALL_STEP,
        hessian="limited-memory",
    ),
    "sqp-qpoases": SolverSpec(
        "sqp-qpoases",
        "sqpmethod",
        dict(
            _SQP,
            qpsol="qpoases",
            qpsol_options={"printLevel": "none", "error_on_fail": False, "sparse": False},
        ),
        qp_plugin="qpoases",
        dual_warm_start=True,
        acceptable_status=_SQP_SMALL_STEP,
        hessian="limited-memory",
    ),
    "sqp-osqp": SolverSpec(
        "sqp-osqp",
        "sqpmethod",
        dict(
            _SQP,
            qpsol="osqp",
            qpsol_options={
                "error_on_fail": False,
                # polishing turns the ADMM iterate into the exact active-set solution
                "osqp": {"verbose": False, "polish": True, "eps_abs": 1e-9, "eps_rel": 1e-9,
                         "max_iter": 20000},
            },
        ),
        qp_plugin="osqp",
        dual_warm_start=True,
        acceptable_status=_SQP_SMALL_STEP,
        hessian="limited-memory",
    ),
}


def available_solvers() -> list[str]:
    """Registry names whose plugins are present in the installed casadi."""
    out = []
    for name, spec in SOLVERS.items():
        has_plugin = spec.plugin == "csmbrl-sqp" or ca.has_nlpsol(spec.plugin)
        if has_plugin and (spec.qp_plugin is None or ca.has_conic(spec.qp_plugin)):
            out.append(name)
    return out


def _merge(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def solver_options(
    name: str,
    *,
    max_iter: int,
    max_cpu_time: float,
    tol: float,
    user_options: Mapping[str, Any] | None = None,
    time_budget_s: float | None = None,
    warm_start: bool = False,
) -> tuple[SolverSpec, dict[str, Any]]:
    """(spec, nlpsol options) for registry ``name`` with the iteration / time / tolerance limits.

    ``tol`` is the optimality and feasibility tolerance spelt the plugin's way; ``max_cpu_time``
    (s) and ``time_budget_s`` (wall clock, s) are passed where the plugin can bound time
    (Ipopt); casadi's SQP is bounded by ``max_iter`` only; ``warm_start`` adds the spec's
    ``warm_start_options``. For "sqp-gn" the options are those of :class:`csmbrl.control.sqp.
    GaussNewtonSQP` (``qpsol``, ``qp_options``, ``regularization``, ``step_tol``,
    ``secant_after``). For the Gauss-Newton Ipopt a user's ``"secant_after"`` stays in the
    options (csmbrl's key, not Ipopt's): :func:`make_backend` takes it out
    (``SolverSpec.secant_after``).
    Raises ValueError for an unknown or unavailable name or bad limits.
    """
    if name not in SOLVERS:
        raise ValueError(f"unknown solver {name!r}; choose one of {sorted(SOLVERS)}")
    if name not in available_solvers():
        raise ValueError(f"solver {name!r} needs plugins missing from this casadi build")
    if not isinstance(max_iter, int) or max_iter < 1:
        raise ValueError(f"max_iter must be an int >= 1, got {max_iter!r}")
    if not (isinstance(max_cpu_time, (int, float)) and max_cpu_time > 0 and
            math.isfinite(max_cpu_time)):
        raise ValueError(f"max_cpu_time must be a finite number > 0 (s), got {max_cpu_time!r}")
    if not (isinstance(tol, (int, float)) and 0 < tol < 1):
        raise ValueError(f"tol must lie in (0, 1), got {tol!r}")
    spec = SOLVERS[name]
    if spec.plugin == "csmbrl-sqp":
        return spec, _merge(dict(spec.options), user_options or {})
    # lam_p would be a reverse sweep over all model weights, never needed here, and with the
    # theta-free f_d of PMPC.from_model (d s_next / d theta structurally 0) it would be 0: off
    # for every solver; no plugin here asks for other derivatives in the parameters p
    opts: dict[str, Any] = {"print_time": False, "calc_lam_p": False}
    opts = _merge(opts, spec.options)
    if spec.plugin == "ipopt":
        opts = _merge(opts, {"ipopt": {"max_iter": max_iter, "max_cpu_time": float(max_cpu_time),
                                       "tol": tol, "constr_viol_tol": tol,
                                       # Ipopt's own default 1e-4 would stop 1e-5 off a bound
                                       "compl_inf_tol": tol}})
        if time_budget_s is not None:
            opts = _merge(opts, {"ipopt": {"max_wall_time":
                                           _IPOPT_WALL_SHARE * float(time_budget_s)}})
    elif spec.plugin == "sqpmethod":
        opts = _merge(opts, {"max_iter": max_iter, "tol_pr": tol, "tol_du": tol})
    if warm_start:
        opts = _merge(opts, spec.warm_start_options)
    if user_options:
        opts = _merge(opts, user_options)
    return spec, opts


def solver_report(solver: ca.Function) -> tuple[str, bool, int]:
    """(status string, success flag, iteration count) of the last call of an nlpsol Function."""
    stats = solver.stats()
    status = str(stats.get("return_status", "unknown"))
    success = bool(stats.get("success", False))
    iterations = int(stats.get("iter_count", -1))
    return status, success, iterations


class SolverOutcome(NamedTuple):
    """What a backend's solve returns: the plan ``u`` (n,) (NaN if none), multipliers,
    status, success, iterations, wall time (s) and the calling thread's CPU time (s)."""

    u: np.ndarray
    lam_x: np.ndarray | None
    lam_g: np.ndarray | None
    status: str
    success: bool
    iterations: int
    time_s: float
    cpu_s: float
    #: max violation of the NLP's g >= 0 (the limits of steps 2..H) at ``u`` and at x0, where
    #: the backend evaluated them (NaN where it did not: the limits are then recomputed)
    violation: float = math.nan
    start_violation: float = math.nan
    #: the cost sum_k l (unscaled) at ``u`` and at x0, where the backend evaluated them (NaN:
    #: recomputed where needed)
    cost: float = math.nan
    start_cost: float = math.nan


class NLPParameters(NamedTuple):
    """The NLP's parameters p in the forms a backend reads (``parameter_forms``): a DM for the
    casadi plugins, a C-contiguous numpy array for the buffered calls (csmbrl.control.fastcall);
    None where not read."""

    dm: ca.DM | None
    array: np.ndarray | None


class _NlpsolBackend:
    """A casadi nlpsol Function; the deadline is the plugin's own (Ipopt) or checked after.
    With the Gauss-Newton callbacks (csmbrl.control.gn_callbacks) a solve also gets a hard deadline
    at
    ``_IPOPT_HARD_SHARE`` of its time: met, the solve returns the last accepted iterate
    (status ``IPOPT_HARD_DEADLINE``; NaN before the first), which the pMPC checks as any
    limit iterate."""

    def __init__(self, solver: ca.Function,
                 callbacks: tuple[MemoLinearization | None, GaussNewtonHessian | None,
                                  DeadlineStop | None] = (None, None, None)) -> None:
        self.solver = solver
        # kept alive with the solver that calls them
        self._memo, self._hessian, self._stop = callbacks
        memo = self._memo
        #: the forms of p that run reads (NLPParameters)
        self.parameter_forms = ("dm",) if memo is None else ("dm", "numpy")

    def run(self, x0: np.ndarray, lam_x0: np.ndarray | None, lam_g0: np.ndarray | None,
            p: NLPParameters, lbx: np.ndarray, ubx: np.ndarray,
            deadline: float | None) -> SolverOutcome:
        args: dict[str, Any] = {"x0": x0, "p": p.dm, "lbx": lbx, "ubx": ubx, "lbg": 0.0,
                                "ubg": np.inf}
        if lam_x0 is not None:
            args["lam_x0"], args["lam_g0"] = lam_x0, lam_g0
        t0, c0 = time.perf_counter(), time.thread_time()
        hard = None
        if self._memo is not None:
            assert p.array is not None
            if deadline is not None and self._hessian is not None and self._stop is not None:
                hard = t0 + _IPOPT_HARD_SHARE * max(deadline - t0, 0.0)
            self._memo.forget(p.array, hard)  # new parameters p
        try:
            sol = self.solver(**args)
            status, success, iters = solver_report(self.solver)
            u = np.asarray(sol["x"]).ravel()
            lam_x = np.asarray(sol["lam_x"]).ravel()
            lam_g = np.asarray(sol["lam_g"]).ravel()
        except RuntimeError as err:  # plugins that raise instead of reporting
            status, success, iters = f"exception: {err}".splitlines()[0], False, -1
            u, lam_x, lam_g = np.full(x0.shape, np.nan), None, None
        if hard is not None and self._memo is not None and (
                self._memo.expired or status == "User_Requested_Stop"):
            assert self._hessian is not None
            # stopped between iterations: Ipopt returns its current iterate; else (it ended
            # otherwise on refused points) the last one the Hessian was asked at
            if status != "User_Requested_Stop":
                it = self._hessian.iterate
                if it is None:
                    u, lam_x, lam_g = np.full(x0.shape, np.nan), None, None
                else:
                    u, lam_x, lam_g = it.copy(), None, None
            status, success = IPOPT_HARD_DEADLINE, False
        nan = math.nan
        at_u = at_0 = None
        if self._memo is not None and not success:  # for the pMPC's check of the iterate
            at_u, at_0 = self._memo.evaluated(u), self._memo.evaluated(x0)
        cost, violation = at_u or (nan, nan)
        start_cost, start_violation = at_0 or (nan, nan)
        t1 = time.perf_counter()
        if deadline is not None and t1 > deadline:
            status, success = f"Deadline (after {status})", False
        return SolverOutcome(u, lam_x, lam_g, status, success, iters, t1 - t0,
                             time.thread_time() - c0, violation, start_violation, cost,
                             start_cost)


class _GaussNewtonBackend:
    """:class:`csmbrl.control.sqp.GaussNewtonSQP` on the horizon's ``lin`` function."""

    #: the forms of p that run reads (NLPParameters): its buffered calls read p in place
    parameter_forms = ("numpy",)

    def __init__(self, sqp: GaussNewtonSQP) -> None:
        self.solver = sqp

    def run(self, x0: np.ndarray, lam_x0: np.ndarray | None, lam_g0: np.ndarray | None,
            p: NLPParameters, lbx: np.ndarray, ubx: np.ndarray,
            deadline: float | None) -> SolverOutcome:
        del lam_x0, lam_g0  # the Gauss-Newton Hessian needs no multipliers
        t0, c0 = time.perf_counter(), time.thread_time()
        r = self.solver.solve(x0, p.array, lbx, ubx, 0.0, np.inf, deadline)
        return SolverOutcome(r.x, r.lam_x, r.lam_g, r.status, r.success, r.iterations,
                             time.perf_counter() - t0, time.thread_time() - c0,
                             r.violation, r.start_violation)


def make_backend(spec: SolverSpec, *, nlp: dict[str, Any], gauss_newton: ca.Function | None,
                 cost_scale: float, max_iter: int, max_cpu_time: float, tol: float,
                 time_budget_s: float | None, warm_start: bool,
                 user_options: Mapping[str, Any] | None,
                 max_evaluations: int | None = None, extra_evaluations: int = 0,
                 feasibility_target: float = 0.0,
                 compile_fn: Callable[[ca.Function, str, Mapping[str, Any]], ca.Function] | None,
                 secant: bool = True,
                 prepared: tuple[ca.Function, ca.Function] | None = None,
                 prepare_after: int = 0,
                 merit: ca.Function | None = None) -> _NlpsolBackend | _GaussNewtonBackend:
    """The solver of the pMPC's NLP ``nlp`` (x, p, f = cost_scale * cost, g >= 0) for
    ``spec``. ``gauss_newton``: the horizon's ``lin(x, p) -> (f, grad_f, B, g, jac_g)``
    (unscaled), needed when ``spec.hessian == "gauss-newton"``: "sqp-gn" iterates on it, Ipopt
    gets ``cost_scale * lam_f * B`` as its Hessian of the Lagrangian, plus the structured
    secant correction from point ``secant_after`` of a solve on, made positive definite, and a
    hard deadline (csmbrl.control.gn_callbacks; with the callbacks of the MX and lin-compiled
    builds, not with ``compile_fn``).
    ``compile_fn(solver, plugin, options)`` compiles a casadi plugin's oracles;
    ``secant``: False when the Hessian model is a majorizer (the loss's own curvature model):
    "sqp-gn" then adds its structured secant correction only from iteration 3 on
    (:class:`GaussNewtonSQP`, ``secant_after``); ``extra_evaluations`` and
    ``feasibility_target``: its soft evaluation budget (csmbrl.control.sqp); ``prepared``: a
    :class:`csmbrl.control.horizon.PreparedGaussNewton` of the same horizon (step 1 from per-solve
    constants), used by "sqp-gn" and by Ipopt's Gauss-Newton callback after the first
    ``prepare_after`` evaluations of a solve (csmbrl.control.sqp); ``merit``: (x, p) -> (f, g) of
    the same NLP, "sqp-gn"'s evaluation of the last trial point of its budget."""
    _, opts = solver_options(spec.name, max_iter=max_iter, max_cpu_time=max_cpu_time, tol=tol,
                             user_options=user_options, time_budget_s=time_budget_s,
                             warm_start=warm_start)
    if spec.hessian == "gauss-newton" and gauss_newton is None:
        raise ValueError(f"solver {spec.name!r} needs the Gauss-Newton function of the horizon")
    secant_after = None
    if spec.plugin != "csmbrl-sqp":  # csmbrl's own option, not the plugin's
        secant_after = opts.pop("secant_after", spec.secant_after)
        if secant_after is not None and (spec.hessian != "gauss-newton" or isinstance(
                secant_after, bool) or not isinstance(secant_after, int) or secant_after < 1):
            raise ValueError(f"secant_after must be None or an int >= 1 (Gauss-Newton Ipopt "
                             f"only), got {secant_after!r} for {spec.name!r}")
    if spec.plugin == "csmbrl-sqp":
        assert gauss_newton is not None
        return _GaussNewtonBackend(GaussNewtonSQP(
            gauss_newton, tol=tol, max_iter=max_iter,
            qpsol=opts.get("qpsol", "qpoases"),
            regularization=opts.get("regularization", 1e-9), qp_options=opts.get("qp_options"),
            secant_after=opts.get("secant_after", 1 if secant else _SECANT_AFTER_MAJORIZER),
            step_tol=min(float(opts.get("step_tol", math.inf)), 100 * tol),
            max_evaluations=opts.get("max_evaluations", max_evaluations),
            extra_evaluations=opts.get("extra_evaluations", extra_evaluations),
            feasibility_target=feasibility_target,
            prepared=prepared, prepare_after=prepare_after, merit=merit))
    memo = hessian_cb = stop = None
    if spec.hessian == "gauss-newton":
        assert gauss_newton is not None
        x, p = nlp["x"], nlp["p"]
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", nlp["g"].shape[0])
        if compile_fn is None:  # a Python callback cannot be compiled: then one lin per call
            memo = MemoLinearization(gauss_newton, prepared, prepare_after)
            if spec.plugin == "ipopt":
                stop = DeadlineStop(memo, x.numel(), nlp["g"].numel(), nlp["p"].numel())
            f0, grad, B, g, jac = memo(x)
            nlp = {**nlp, "f": cost_scale * f0, "g": g}
            # Ipopt returns f, g and lam_x itself: casadi's re-evaluation of them after the solve
            # would differentiate the callback (no derivatives) and is not needed
            opts = _merge(opts, {"calc_lam_x": False, "calc_f": False, "calc_g": False,
                                 "bound_consistency": False})
        else:
            f0, grad, B, g, jac = gauss_newton(x, p)
        hess = cost_scale * lam_f * B
        if spec.plugin == "ipopt":
            hess = ca.triu(hess)  # Ipopt takes the upper triangle, casadi's SQP the full matrix
            if memo is not None:
                hessian_cb = GaussNewtonHessian(memo, cost_scale, secant_after,
                                                _IPOPT_GN_REGULARIZATION)
                hess = hessian_cb(x, lam_f, lam_g)
        opts = _merge(opts, {
            "hess_lag": ca.Function("nlp_hess_l", [x, p, lam_f, lam_g], [hess],
                                    ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"]),
            # first derivatives from the same forward sensitivities (one fused f_d call per
            # step), not by casadi's AD through f_d's custom Jacobian
            "grad_f": ca.Function("nlp_grad_f", [x, p], [cost_scale * f0, cost_scale * grad],
                                  ["x", "p"], ["f", "grad"]),
            "jac_g": ca.Function("nlp_jac_g", [x, p], [g, jac], ["x", "p"], ["g", "jac"])})
    if stop is not None:  # set last, not merged: a Callback cannot be deep-copied
        opts["iteration_callback"] = stop
    with solver_output_logged(f"nlpsol {spec.name}"):
        solver = ca.nlpsol(f"pmpc_{spec.name.replace('-', '_')}", spec.plugin, nlp, opts)
        if compile_fn is not None:
            solver = compile_fn(solver, spec.plugin, opts)
    return _NlpsolBackend(solver, (memo, hessian_cb, stop))
