"""Registry of the CasADi NLP solvers the pMPC (paper Eq. 10) can use, with their options.

Each entry maps a csmbrl solver name to a ``casadi.nlpsol`` plugin and the options that make it
quiet, bounded (iterations, CPU time where the plugin has such a limit) and warm-startable.
User options are merged on top (nested dictionaries such as ``{"ipopt": {...}}`` are merged key by
key), so every plugin option stays reachable.

Names (all present in the casadi 3.8.2 wheel, checked with ``casadi.has_nlpsol``/``has_conic``):

=================  ==========================================================================
``ipopt``          interior point, exact Hessian of the Lagrangian (the paper's solver)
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
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import casadi as ca

__all__ = ["SolverSpec", "SOLVERS", "available_solvers", "solver_options", "solver_report"]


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

SOLVERS: dict[str, SolverSpec] = {
    "ipopt": SolverSpec(
        "ipopt",
        "ipopt",
        {"ipopt": {"print_level": 0, "sb": "yes"}},
        dual_warm_start=True,
        has_time_limit=True,
        exact_hessian=True,
    ),
    "ipopt-lbfgs": SolverSpec(
        "ipopt-lbfgs",
        "ipopt",
        {"ipopt": {"print_level": 0, "sb": "yes", "hessian_approximation": "limited-memory"}},
        dual_warm_start=True,
        has_time_limit=True,
    ),
    "sqp-qrqp": SolverSpec(
        "sqp-qrqp",
        "sqpmethod",
        dict(_SQP, qpsol="qrqp", qpsol_options=_QRQP),
        qp_plugin="qrqp",
        dual_warm_start=True,
        acceptable_status=_SQP_SMALL_STEP,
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
    ),
}


def available_solvers() -> list[str]:
    """Registry names whose plugins are present in the installed casadi."""
    out = []
    for name, spec in SOLVERS.items():
        if ca.has_nlpsol(spec.plugin) and (spec.qp_plugin is None or ca.has_conic(spec.qp_plugin)):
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
) -> tuple[SolverSpec, dict[str, Any]]:
    """(spec, nlpsol options) for registry ``name`` with the iteration / time / tolerance limits.

    ``tol`` is the optimality and feasibility tolerance spelt the plugin's way; ``max_cpu_time``
    (s) is passed where the plugin can bound time (Ipopt); the SQP plugins are bounded by
    ``max_iter``. Raises ValueError for an unknown or unavailable name or bad limits.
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
    elif spec.plugin == "sqpmethod":
        opts = _merge(opts, {"max_iter": max_iter, "tol_pr": tol, "tol_du": tol})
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
