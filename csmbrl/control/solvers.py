"""Registry of the CasADi NLP solvers the pMPC (paper Eq. 10) can use, with their options.

Registry:
    each entry (:class:`SolverSpec`) maps a csmbrl solver name to a ``casadi.nlpsol`` plugin and
    the options that make it quiet, bounded (iterations, CPU time where the plugin has such a
    limit) and warm-startable; the solvers built from it: csmbrl.control.backends.

Options:
    user options are merged on top (nested dictionaries such as ``{"ipopt": {...}}`` key by key,
    ``merge_options``), so every plugin option stays reachable. Every solver runs with
    ``calc_lam_p=False``: the pMPC's parameters include the model weights, whose derivatives the
    theta-free f_d (``PMPC.from_model``) does not provide.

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

Not offered: ``blocksqp`` (needs the HSL MA27 inertia-revealing solver, absent from the wheel)
and ``fatrop`` (needs an optimal-control stage structure that single shooting does not have).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import casadi as ca

__all__ = ["IPOPT_HARD_DEADLINE", "SolverSpec", "SOLVERS", "available_solvers", "merge_options",
           "solver_options"]


@dataclass(frozen=True)
class SolverSpec:
    """One entry of the registry: plugin, base options and how limits are spelt for it."""

    #: csmbrl name of the solver
    name: str
    #: casadi.nlpsol plugin ("csmbrl-sqp": csmbrl.control.sqp)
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
    #: iteration)
    limit_status: tuple[str, ...] = ()
    #: False when every iterate is better than its start (a monotone merit descent): the limit
    #: iterate is then used without comparing its cost with the start's
    limit_needs_check: bool = True
    #: Gauss-Newton Ipopt: the structured secant correction of its Hessian from this point of a
    #: solve on (csmbrl.control.gn_callbacks.GaussNewtonHessian); None: Gauss-Newton alone. The
    #: user option ``"secant_after"`` (an int >= 1 or None) overrides it
    secant_after: int | None = None
    #: True when a warm solve takes several evaluations anyway ("ipopt-gn": 4 or more): step 1's
    #: per-solve constants (``PMPCConfig.first_step_constants_after`` not None) are then used
    #: from the first one (docs/pmpc.md)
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

# Ipopt from a given primal-dual point: small barrier, no push away from active bounds, and the
# adaptive barrier update (fewer iterations than the monotone one from mu_init; docs/pmpc.md)
_IPOPT_WARM = {"ipopt": {"warm_start_init_point": "yes", "mu_init": 1e-4,
                         "warm_start_bound_push": 1e-9, "warm_start_mult_bound_push": 1e-9,
                         "mu_strategy": "adaptive"}}
# "ipopt-gn" from a warm start: also stops at Ipopt's "acceptable" level once an iteration
# changes the cost by < 1e-6 (1 um of the pose loss, below sqp-gn's step tolerance) with
# complementarity and violation <= 1e-6 and the scaled KKT error <= 1e-2 (absolute for costs
# below 1): the last linearly converging Gauss-Newton iterations buy nothing. Pushed 1e-3 off
# the bounds (Ipopt's defaults), not 1e-9: from an iterate on a bound the fraction-to-the-
# boundary rule cut its first direction short. Measurements: docs/pmpc.md.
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
# (csmbrl.control.gn_callbacks): late enough for a warm solve that converges, soon enough for
# one that stalls (docs/pmpc.md)
_IPOPT_SECANT_AFTER = 8
# share of time_budget_s given to Ipopt as max_wall_time: Ipopt looks at the clock once per
# iteration, and the pMPC then checks a limit iterate within the budget (docs/pmpc.md)
_IPOPT_WALL_SHARE = 0.6

SOLVERS: dict[str, SolverSpec] = {
    "sqp-gn": SolverSpec(
        "sqp-gn",
        "csmbrl-sqp",
        # step tolerance in control units (rad/s per step for the arms), min(this, 100 tol):
        # 1e-4 moves the tool by ~L dt 1e-4 ~ 7 um, and saves the confirming third iteration of
        # a quadratically converging warm solve (docs/pmpc.md)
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


def merge_options(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """A deep copy of ``base`` with ``extra`` merged on top, nested mappings key by key."""
    out = copy.deepcopy(base)
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = merge_options(out[key], value)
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
    options (csmbrl's key, not Ipopt's): ``csmbrl.control.backends.make_backend`` takes it out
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
        return spec, merge_options(dict(spec.options), user_options or {})
    # lam_p would be a reverse sweep over all model weights, never needed here, and with the
    # theta-free f_d of PMPC.from_model (d s_next / d theta structurally 0) it would be 0: off
    # for every solver; no plugin here asks for other derivatives in the parameters p
    opts: dict[str, Any] = {"print_time": False, "calc_lam_p": False}
    opts = merge_options(opts, spec.options)
    if spec.plugin == "ipopt":
        # compl_inf_tol: Ipopt's own default 1e-4 would stop 1e-5 off a bound
        opts = merge_options(opts, {"ipopt": {"max_iter": max_iter,
                                              "max_cpu_time": float(max_cpu_time),
                                              "tol": tol, "constr_viol_tol": tol,
                                              "compl_inf_tol": tol}})
        if time_budget_s is not None:
            opts = merge_options(opts, {"ipopt": {"max_wall_time":
                                                  _IPOPT_WALL_SHARE * float(time_budget_s)}})
    elif spec.plugin == "sqpmethod":
        opts = merge_options(opts, {"max_iter": max_iter, "tol_pr": tol, "tol_du": tol})
    if warm_start:
        opts = merge_options(opts, spec.warm_start_options)
    if user_options:
        opts = merge_options(opts, user_options)
    return spec, opts
