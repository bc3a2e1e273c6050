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
    #: NLP solver, a name of :data:`csmbrl.control.solvers.SOLVERS`: "sqp-gn", csmbrl's
    #: Gauss-Newton SQP, the fastest that converges on every step (docs/pmpc.md); "ipopt" is
    #: the paper's (exact Hessian), "ipopt-gn" Ipopt with the same Gauss-Newton Hessian
    solver: str = "sqp-gn"
    #: extra options merged into the solver's (e.g. ``{"ipopt": {"mu_init": 1e-3}}``)
    solver_options: Mapping[str, Any] = field(default_factory=dict)
    #: build: "MX" (f_d called as given), "SX" (f_d expanded to SX), "compiled" (C code cached
    #: on disk: the casadi plugins' NLP oracles, or the linearisation ``lin`` of "sqp-gn" and
    #: "ipopt-gn"; needs a C compiler, docs/pmpc.md)
    variant: str = "MX"
    #: Gauss-Newton solvers on a DynamicsModel's f_d: after this many evaluations of a solve,
    #: step 1 comes from per-solve constants (csmbrl.model.first_step, the same numbers to
    #: round-off); 2: a warm solve that converges in 2 does not pay for them; 0: at once; None:
    #: never ("ipopt-gn": at once whenever not None; docs/pmpc.md)
    first_step_constants_after: int | None = 2
    #: f_d and its linearisation as hand-structured C (csmbrl.control.fd_native: the same
    #: numbers to round-off, CasADi's f_d without a C compiler); needs variant "MX" and a
    #: solver without the exact Hessian (no second derivatives); off: CasADi's (docs/model.md)
    native_fd: bool = False
    #: iteration limit of one solve (SQP: QPs; Ipopt: its iterations)
    max_iter: int = 100
    #: "sqp-gn": at most this many evaluations of ``lin`` per solve, a deterministic budget;
    #: 2: real-time iteration (acados' SQP-RTI), one QP step per control step from the shifted
    #: plan, the last improved iterate used (``accept_iterate``); None: up to max_iter
    #: (docs/pmpc.md)
    max_evaluations: int | None = 2
    #: "sqp-gn" with ``accept_iterate``: a solve at its budget whose iterate cannot be used yet
    #: goes on for up to this many more evaluations, stopping as soon as it can (soft budget,
    #: deterministic, csmbrl.control.sqp); 0: a hard budget (docs/pmpc.md)
    extra_evaluations: int = 16
    #: the casadi plugins (Ipopt) with ``accept_iterate``: a solve stopped by its limit
    #: (``max_iter``) whose iterate cannot be used yet runs again from that iterate and its
    #: multipliers, up to this many more times, until the deadline, stopping as soon as it can
    #: (their soft budget; the iterate is still checked against the first warm start,
    #: csmbrl.control.acceptance); 0: a hard budget ("sqp-gn" has ``extra_evaluations``)
    extra_solver_runs: int = 3
    #: CPU-time limit of one solve (s), for the plugins that bound it (Ipopt); catches runaways
    max_cpu_time: float = 30.0
    #: wall-clock budget of one solve (s), e.g. the control period; None: none. "sqp-gn" stops
    #: before an evaluation that would pass it, Ipopt gets 0.6 of it ("ipopt-gn" also a hard
    #: deadline at 0.8), casadi's SQP is only reported late; out of time -> the fallback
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
    #: C compiler flags of the "compiled" variant: no -ffast-math (it drops the NaN checks the
    #: fallbacks rely on), no -march=native (other round-off, CPU-bound libraries); -O2, not the
    #: faster -O3, since a run resumes only under an equal config, which records them
    #: (docs/pmpc.md)
    compile_flags: tuple[str, ...] = ("-O2",)
    #: dt, control interval (s) of the braking control u = -v / dt (1 for the arms, whose
    #: control is the velocity change per step)
    brake_dt: float = 0.1
    #: what a failed solve applies: "brake" (decelerate within the limits) or "shifted_plan"
    fallback: str = "brake"
    #: use the last iterate of a solve stopped by its limits when it improved on its warm start
    #: and meets the planned limits within ``iterate_violation_tol`` (csmbrl.control.acceptance):
    #: real-time iteration, as acados' SQP-RTI (success True, converged False); False: such a
    #: solve gets the fallback
    accept_iterate: bool = True
    #: largest violation (control units) of the planned limits of steps 2..H that an accepted
    #: stopped iterate may keep (besides its warm start's own): they are predictions, re-planned
    #: at the next step, and the applied u_1 is projected onto the limits in force; 2e-3 = 1 %
    #: of the paper's |u| <= 0.2 (docs/pmpc.md)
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
        if not isinstance(self.native_fd, bool):
            raise ValueError(f"native_fd must be a bool, got {self.native_fd!r}")
        if self.native_fd and (self.variant != "MX" or SOLVERS[self.solver].exact_hessian):
            raise ValueError("native_fd needs variant 'MX' and a solver without the exact "
                             f"Hessian (no second derivatives of f_d), got {self.variant!r} / "
                             f"{self.solver!r}")
        if not is_int(self.max_iter) or self.max_iter < 1:
            raise ValueError(f"max_iter must be an int >= 1, got {self.max_iter!r}")
        if self.max_evaluations is not None and (not is_int(self.max_evaluations) or
                                                 self.max_evaluations < 1):
            raise ValueError(f"max_evaluations must be None or an int >= 1, got "
                             f"{self.max_evaluations!r}")
        for name in ("extra_evaluations", "extra_solver_runs"):
            if not is_int(getattr(self, name)) or getattr(self, name) < 0:
                raise ValueError(f"{name} must be an int >= 0, got {getattr(self, name)!r}")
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
        for name in ("horizon", "max_iter", "extra_evaluations", "extra_solver_runs"):
            object.__setattr__(self, name, int(getattr(self, name)))
        for name in ("max_evaluations", "first_step_constants_after"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, int(getattr(self, name)))
        for name in ("max_cpu_time", "tol", "cost_scale", "brake_dt"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if self.time_budget_s is not None:
            object.__setattr__(self, "time_budget_s", float(self.time_budget_s))
