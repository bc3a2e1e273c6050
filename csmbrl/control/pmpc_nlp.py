"""The pMPC's NLP (paper Eq. 10), built once: horizon, trajectory, Gauss-Newton pieces, solver.

NLP (single shooting, csmbrl.control.horizon):
    x = [u_1; ...; u_H] (H U,),
    p = [theta (P,); s_t (2D,); refs (H R,); n_inv; var_ref (n_pos,)] (P + q,);
    f = c sum_{k=2}^{H+1} l(s_hat_k, ref_k),  g >= 0: the limits of steps 2..H (Eqs. 11-14);
    step 1's limits depend on p only and are the solver's bounds.

Pieces:
    ``trajectory_split(u, theta, q)``: the predicted trajectory with theta and q = p[P:] as
    separate inputs (a result evaluates it later from the cached theta DM);
    for the Gauss-Newton solvers ``lin(x, p) -> (f, grad_f, B, g, jac_g)``, optionally step 1
    from per-solve constants (csmbrl.model.first_step), and "sqp-gn"'s ``gn_merit(x, p) ->
    (f, g)``; the solver backend (csmbrl.control.backends.make_backend).

Contract: built once per :class:`csmbrl.control.pmpc.PMPC`; retraining, new references or
samples change p only. "compiled": C code of lin (Gauss-Newton solvers) or of the plugin's
oracles, cached on disk (csmbrl.control.codegen).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import casadi as ca

from csmbrl.control.backends import make_backend
from csmbrl.control.codegen import compile_function, compile_nlpsol
from csmbrl.control.horizon import (
    PreparedGaussNewton,
    as_sx,
    build_gauss_newton,
    build_gauss_newton_prepared,
    build_horizon,
    generic_linearization,
    mean_only,
    reads_variance,
)
from csmbrl.control.pmpc_config import PMPCConfig
from csmbrl.control.solvers import SolverSpec
from csmbrl.model.first_step import FirstStep

__all__ = ["PMPCNLP", "build_nlp"]


class PMPCNLP(NamedTuple):
    """The built NLP: its solver backend, the trajectory function and whether the last step
    is mean-only."""

    backend: Any
    trajectory_split: ca.Function
    pruned_last_step: bool


def build_nlp(f_d: ca.Function, loss: ca.Function, loss_hessian: ca.Function | None,
              limits_fn: ca.Function, spec: SolverSpec, cfg: PMPCConfig,
              f_d_lin: ca.Function | None, f_d_mean_lin: ca.Function | None,
              first_step: FirstStep | None) -> PMPCNLP:
    """The NLP of Eq. 10 for f_d: (s (2D,), u (U,), theta (P,)) -> s_next (2D,), the stage
    ``loss``, ``limits_fn`` and the solver ``spec`` under ``cfg``. ``f_d_lin``,
    ``f_d_mean_lin`` and ``first_step``: f_d's fused linearisations and step 1 (see ``PMPC``)."""
    D, U, P = int(f_d.numel_in(0)) // 2, int(f_d.numel_in(1)), int(f_d.numel_in(2))
    H = cfg.horizon
    # s_hat_{H+1} only enters the loss: when the loss reads no variance, the last step needs
    # the predicted mean only (no M^2 pair terms); not in the compiled variant of the casadi
    # plugins (that flat SX graph is slow to build and to run); "sqp-gn" compiles its MX
    # linearisation, which keeps the pruned step (docs/pmpc.md)
    own_sqp = spec.plugin == "csmbrl-sqp"
    # the Gauss-Newton solvers evaluate lin through a buffered call or callback: their
    # compiled variant compiles lin (and its first-step parts), not the whole NLP
    lin_compiled = cfg.variant == "compiled" and spec.hessian == "gauss-newton"
    prune = (cfg.prune_last_step and (cfg.variant != "compiled" or lin_compiled)
             and not reads_variance(loss, D))
    f_last = mean_only(f_d, D) if prune else None
    f = as_sx(f_d) if cfg.variant == "SX" else f_d
    hz = build_horizon(f, f_d, f_last, loss, limits_fn, H)
    # the trajectory with theta and the rest of p as separate inputs: a result evaluates its
    # trajectory later from the cached theta DM and its own small q (csmbrl.control.plan)
    u_s, th_s = ca.MX.sym("u", H * U), ca.MX.sym("theta", P)
    q_s = ca.MX.sym("q", hz.p.numel() - P)
    trajectory_split = ca.Function(
        "trajectory_split", [u_s, th_s, q_s],
        hz.trajectory.call([u_s, ca.vertcat(th_s, q_s)]),
        ["u", "theta", "q"], hz.trajectory.name_out())
    gn = prepared = None
    if spec.hessian == "gauss-newton":
        if f_d_lin is None:
            f_d_lin = generic_linearization(f_d)
        pieces = (f_d_lin, f_d_mean_lin if prune else None, loss, loss_hessian, limits_fn, H)
        gn = build_gauss_newton(*pieces)
        # step 1 from constants of p (csmbrl.model.first_step)
        if cfg.first_step_constants_after is not None and first_step is not None:
            prepared = build_gauss_newton_prepared(*pieces, first_step)
        if lin_compiled:  # C code of lin, cached by its source
            flags = (*cfg.compile_flags, "-fPIC", "-shared")
            gn = compile_function(gn, flags=flags)
            if prepared is not None:
                prepared = PreparedGaussNewton(compile_function(prepared.prepare, flags=flags),
                                               compile_function(prepared.lin, flags=flags))
    # the SQP's last trial of a budget needs f and g only, cheaper than lin (csmbrl.control.sqp)
    merit = None
    if own_sqp and cfg.max_evaluations is not None:
        merit = ca.Function("gn_merit", [hz.x, hz.p], [hz.cost, hz.g], ["x", "p"],
                            ["f", "g"])
        if cfg.variant == "compiled":
            merit = compile_function(merit, flags=(*cfg.compile_flags, "-fPIC", "-shared"))

    def compile_plugin(solver: ca.Function, plugin: str, opts: Mapping[str, Any]) -> ca.Function:
        return compile_nlpsol(solver, plugin, opts,
                              flags=(*cfg.compile_flags, "-fPIC", "-shared"))

    nlp = {"x": hz.x, "p": hz.p, "f": cfg.cost_scale * hz.cost, "g": hz.g}
    backend = make_backend(
        spec, nlp=nlp, gauss_newton=gn, cost_scale=cfg.cost_scale,
        max_iter=cfg.max_iter, max_cpu_time=cfg.max_cpu_time, tol=cfg.tol,
        time_budget_s=cfg.time_budget_s, warm_start=cfg.warm_start,
        user_options=cfg.solver_options, max_evaluations=cfg.max_evaluations,
        # the soft budget's bar is the acceptance's for a stopped iterate (without the warm
        # start's own violation, which the SQP adds from its first evaluation)
        extra_evaluations=cfg.extra_evaluations if cfg.accept_iterate else 0,
        feasibility_target=max(10 * cfg.tol, cfg.iterate_violation_tol),
        compile_fn=compile_plugin if cfg.variant == "compiled" and not lin_compiled else None,
        # a loss's own curvature model is a majorizer: no secant correction on top of it
        secant=loss_hessian is None, prepared=prepared,
        prepare_after=0 if spec.first_step_constants_at_once else
        cfg.first_step_constants_after or 0, merit=merit)
    return PMPCNLP(backend, trajectory_split, hz.pruned_last_step)
