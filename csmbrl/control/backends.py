"""The pMPC's solver backends (paper Eq. 10): one ``run`` per solve on the NLP built once.

Backends:
    ``_NlpsolBackend``: a casadi nlpsol Function (Ipopt, casadi's SQP); for the Gauss-Newton
    Ipopt with csmbrl's callbacks (csmbrl.control.gn_callbacks): ``hess_lag`` = c lam_f B plus
    the structured secant correction, made positive definite, and a hard deadline.
    ``_GaussNewtonBackend``: csmbrl's Gauss-Newton SQP (csmbrl.control.sqp) on the horizon's
    ``lin(x, p) -> (f, grad_f, B, g, jac_g)``.

Contract: ``run(x0, lam_x0, lam_g0, p, lbx, ubx, deadline) -> SolverOutcome`` for the NLP
min f(x, p) s.t. lbx <= x <= ubx, g(x, p) >= 0; ``parameter_forms`` names the forms of p it
reads (``NLPParameters``). The options come from the registry (csmbrl.control.solvers).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from csmbrl.control.gn_callbacks import DeadlineStop, GaussNewtonHessian, MemoLinearization
from csmbrl.control.solvers import IPOPT_HARD_DEADLINE, SolverSpec, merge_options, solver_options
from csmbrl.control.sqp import GaussNewtonSQP, solver_output_logged

__all__ = ["NLPParameters", "SolverOutcome", "make_backend", "solver_report"]

# sqp-gn on a majorizer curvature model: Gauss-Newton alone for the first two iterations
_SECANT_AFTER_MAJORIZER = 3
# "ipopt-gn": share of the time left at the start of a solve after which its callbacks refuse
# new points (csmbrl.control.gn_callbacks); the rest is for the evaluation under way, Ipopt's
# end at its next iteration and the pMPC's check of the iterate (docs/pmpc.md)
_IPOPT_HARD_SHARE = 0.8
# "ipopt-gn": eigenvalue floor of its Hessian model relative to max(1, |lambda|_max), as sqp-gn's
_IPOPT_GN_REGULARIZATION = 1e-9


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
    With the Gauss-Newton callbacks (csmbrl.control.gn_callbacks) a solve also gets a hard
    deadline at ``_IPOPT_HARD_SHARE`` of its time: met, the solve returns the last accepted
    iterate (status ``IPOPT_HARD_DEADLINE``; NaN before the first), which the pMPC checks as
    any limit iterate."""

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
            opts = merge_options(opts, {"calc_lam_x": False, "calc_f": False, "calc_g": False,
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
        opts = merge_options(opts, {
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
