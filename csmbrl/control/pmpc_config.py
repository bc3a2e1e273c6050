"""Settings of the pMPC (paper Eq. 10, Sec. V defaults): horizon, solver, budgets, fallback.

:class:`PMPCConfig` is consumed by :class:`csmbrl.control.pmpc.PMPC` (and re-exported there); the
fields of the solvers' budgets are explained in docs/pmpc.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from csmbrl.checks import is_int, is_real
from csmbrl.control.solvers import SOLVERS

__all__ = ["PMPCConfig"]

_VARIANTS = ("MX", "SX", "compiled")
_FALLBACKS = ("brake", "shifted_plan")


def _positive(v: Any) -> bool:
    return is_real(v) and math.isfinite(v) and v > 0


@dataclass(frozen=True)
class PMPCConfig:
    """Settings of the pMPC (paper Eq. 10, Sec. V defaults)."""

    #: H, planning horizon (steps), Eq. 10
    horizon: int = 3
    #: NLP solver, a name of :data:`csmbrl.control.solvers.SOLVERS`. Default "sqp-gn", csmbrl's
    #: Gauss-Newton SQP: on the closed-loop problem sets and in the loop it is the fastest
    #: solver that converges on every step (docs/pmpc.md, benchmarks/closed_loop.py); "ipopt"
    #: is the paper's (exact Hessian), "ipopt-gn" Ipopt with the same Gauss-Newton Hessian
    solver: str = "sqp-gn"
    #: extra options merged into the solver's (e.g. ``{"ipopt": {"mu_init": 1e-3}}``)
    solver_options: Mapping[str, Any] = field(default_factory=dict)
    #: build: "MX" (f_d called as given), "SX" (f_d expanded to SX), "compiled" (C code, cached
    #: on disk: of the NLP oracles for the casadi plugins, of the linearisation ``lin`` for
    #: "sqp-gn", 12 % faster per evaluation at M = 65; needs a C compiler, docs/pmpc.md)
    variant: str = "MX"
    #: Gauss-Newton solvers ("sqp-gn", "ipopt-gn") on a DynamicsModel's f_d
    #: (``PMPC.from_model``): after this many evaluations of a solve, step 1 (whose input s_1
    #: is a parameter) comes from constants computed once for the solve (its exponentials and
    #: pair terms; csmbrl.model.first_step): each further evaluation of it is one (2M)^2
    #: matrix-vector product per output, the same numbers to round-off. 2: a warm solve that
    #: converges in 2 evaluations (most steps of a converged mixing loop) does not pay for the
    #: constants (measured: 0.7-0.9 ms at k = 2 against 0.35 ms saved per evaluation; at k = 4
    #: 1.6 ms against 1.2 ms, docs/pmpc.md); 0: from the first evaluation; None: never. A
    #: solver whose warm solves never end that soon ("ipopt-gn": 4 evaluations or more;
    #: ``SolverSpec.first_step_constants_at_once``) uses them from its first evaluation
    #: whenever this is not None
    first_step_constants_after: int | None = 2
    #: iteration limit of one solve (SQP: QPs; Ipopt: its iterations)
    max_iter: int = 100
    #: "sqp-gn" only: at most this many evaluations of the horizon's linearisation per solve,
    #: a deterministic real-time budget; with ``accept_iterate`` the last improved iterate is
    #: then used. 2: real-time iteration (acados' SQP-RTI): one QP step per control step from
    #: the shifted plan, its trial point evaluated by f and g alone (csmbrl.control.sqp); the next
    #: step goes on from it. Measured in the closed loop at the paper's 900 particles (mixing)
    #: and on the 4-DoF arm with the same tracking and force as 8 (docs/pmpc.md,
    #: benchmarks/closed_loop.py); a task whose optimum moves far between steps may need more
    #: (the Reacher example uses 8). None: up to max_iter
    max_evaluations: int | None = 2
    #: "sqp-gn" with ``accept_iterate`` only: a solve at its ``max_evaluations`` that would get
    #: the fallback (no accepted step yet, or planned limits of steps 2..H violated by more than
    #: ``iterate_violation_tol``, 10 tol and its warm start's violation) goes on for up to this
    #: many more evaluations and stops as soon as its iterate can be used (csmbrl.control.sqp, soft
    #: budget); deterministic like the budget. 16: of the 40 braked steps of the first
    #: 900-particle runs (seed 0, replayed), 13 braked again with 0 and none with 16. 0: hard
    extra_evaluations: int = 16
    #: CPU-time limit of one solve (s), for the plugins that bound it (Ipopt); catches runaways
    max_cpu_time: float = 30.0
    #: wall-clock budget of one solve (s), e.g. the control period; None: none. "sqp-gn" stops
    #: before an evaluation that would pass it, Ipopt gets 0.6 of it as max_wall_time
    #: ("ipopt-gn" also a hard deadline at 0.8 inside its iterations, csmbrl.control.gn_callbacks);
    #: casadi's SQP cannot be interrupted and is only reported late. Out of time -> the
    #: fallback
    time_budget_s: float | None = None
    #: optimality / feasibility tolerance. "sqp-gn": step size (control units) and constraint
    #: violation; Ipopt: tol, constr_viol_tol, compl_inf_tol; casadi SQP: tol_pr, tol_du
    tol: float = 1e-6
    #: c, objective scale of the casadi plugins: they minimise c * sum_k l (same minimisers);
    #: BFGS starts at the identity, so c ~ 1 / (curvature in u) shortens cold starts. "sqp-gn"
    #: needs none (its Hessian model has the loss's own scale)
    cost_scale: float = 1.0
    #: start from the shifted previous plan (and multipliers where the solver uses them)
    warm_start: bool = True
    #: compute only the mean of s_hat_{H+1} in the NLP when the loss reads no variance
    prune_last_step: bool = True
    #: C compiler flags of the "compiled" variant (-ffast-math is avoided, it drops the NaN checks
    #: the fallbacks rely on; so is -march=native, whose fused multiply-adds change round-off
    #: and whose libraries only load on the CPU that built them). ("-O3",) is faster: on the
    #: 120 2-DoF problems of the 900-particle runs, "ipopt-gn" with lin compiled took a CPU
    #: median of 11.3 ms instead of 12.3 ms (interleaved in one process) with the same
    #: evaluations and costs, and lin built in 4.0 s instead of 2.7 s (M = 65, cached after
    #: the first build; docs/pmpc.md). The default stays -O2: every run's config.json records
    #: these flags and a run resumes only under an equal config
    compile_flags: tuple[str, ...] = ("-O2",)
    #: dt, control interval (s) of the braking control u = -v / dt (1 for the arms, whose
    #: control is the velocity change per step)
    brake_dt: float = 0.1
    #: what a failed solve applies: "brake" (decelerate within the limits) or "shifted_plan"
    fallback: str = "brake"
    #: use the last iterate of a solve stopped by its limits (``max_evaluations``, ``max_iter``,
    #: ``time_budget_s``) when it improved on the warm start ("sqp-gn": every accepted step
    #: lowered its merit; Ipopt: not dominated by it in (violation, cost), else the warm start
    #: itself where it meets the limits) and satisfies the planned limits (within
    #: ``iterate_violation_tol``): real-time iteration, as acados' SQP-RTI (the result has
    #: success True, converged False); False: such a solve gets the fallback
    accept_iterate: bool = True
    #: largest violation (control units) of the planned limits of steps 2..H that an accepted
    #: stopped iterate may keep (besides its warm start's own): those limits are predictions,
    #: re-planned at the next step, and the applied u_1 is projected onto the limits in force.
    #: 2e-3 = 1 % of the paper's |u| <= 0.2; measured at 900 particles (mixing, contact-safe
    #: (6, 6), trial 3): stopped iterates from feasible warm starts violated them by 5e-5-1.5e-3
    iterate_violation_tol: float = 2e-3

    def __post_init__(self) -> None:
        if not is_int(self.horizon) or self.horizon < 1:
            raise ValueError(f"horizon must be an int >= 1, got {self.horizon!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; choose one of {sorted(SOLVERS)}")
        if not isinstance(self.solver_options, Mapping):
            raise TypeError("solver_options must be a mapping")
        if self.variant not in _VARIANTS:
            raise ValueError(f"variant must be one of {_VARIANTS}, got {self.variant!r}")
        if not is_int(self.max_iter) or self.max_iter < 1:
            raise ValueError(f"max_iter must be an int >= 1, got {self.max_iter!r}")
        if self.max_evaluations is not None and (not is_int(self.max_evaluations) or
                                                 self.max_evaluations < 1):
            raise ValueError(f"max_evaluations must be None or an int >= 1, got "
                             f"{self.max_evaluations!r}")
        if not is_int(self.extra_evaluations) or self.extra_evaluations < 0:
            raise ValueError(f"extra_evaluations must be an int >= 0, got "
                             f"{self.extra_evaluations!r}")
        for name in ("max_cpu_time", "brake_dt", "cost_scale"):
            if not _positive(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number > 0, got "
                                 f"{getattr(self, name)!r}")
        if not (is_real(self.iterate_violation_tol) and math.isfinite(self.iterate_violation_tol)
                and self.iterate_violation_tol >= 0):
            raise ValueError(f"iterate_violation_tol must be a finite number >= 0, got "
                             f"{self.iterate_violation_tol!r}")
        object.__setattr__(self, "iterate_violation_tol", float(self.iterate_violation_tol))
        if self.time_budget_s is not None and not _positive(self.time_budget_s):
            raise ValueError(f"time_budget_s must be None or a finite number > 0 (s), got "
                             f"{self.time_budget_s!r}")
        if (not isinstance(self.compile_flags, tuple) or
                not all(isinstance(f, str) and f.startswith("-") for f in self.compile_flags)):
            raise ValueError(f"compile_flags must be a tuple of '-flag' strings, got "
                             f"{self.compile_flags!r}")
        if not is_real(self.tol) or not (0 < self.tol < 1):
            raise ValueError(f"tol must lie in (0, 1), got {self.tol!r}")
        if not all(isinstance(getattr(self, n), bool) for n in ("warm_start", "prune_last_step",
                                                                 "accept_iterate")):
            raise TypeError("warm_start, prune_last_step and accept_iterate must be bools")
        if self.first_step_constants_after is not None and (
                not is_int(self.first_step_constants_after) or self.first_step_constants_after < 0):
            raise ValueError(f"first_step_constants_after must be None or an int >= 0, got "
                             f"{self.first_step_constants_after!r}")
        if self.fallback not in _FALLBACKS:
            raise ValueError(f"fallback must be one of {_FALLBACKS}, got {self.fallback!r}")
        # numpy scalars accepted, stored as Python numbers (casadi's options and JSON need them)
        for name in ("horizon", "max_iter", "extra_evaluations"):
            object.__setattr__(self, name, int(getattr(self, name)))
        for name in ("max_evaluations", "first_step_constants_after"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, int(getattr(self, name)))
        for name in ("max_cpu_time", "tol", "cost_scale", "brake_dt"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if self.time_budget_s is not None:
            object.__setattr__(self, "time_budget_s", float(self.time_budget_s))
