"""Probabilistic MPC with uncertainty-aware control limits (paper Eq. 10, Algorithm 1).

    minimise_{u_1..u_H}  sum_{k=2}^{H+1} l(s_hat_k, ref_k)
    subject to           s_hat_{k+1} = f_d(s_hat_k, u_k, theta),   s_hat_1 = s_t
                         u_min(s_hat_k) <= u_k <= u_max(s_hat_k),  k = 1..H      (Eqs. 11-14)

Single shooting: the decisions are the H*U controls; the predicted states are functions of them.
The NLP is built once; its parameters are ``p = [theta (P,); s_t (2D,); refs (H*R,); n_inv]``,
so retraining the model, moving the reference or collecting samples changes values, never the
graph. The limits of step 1 depend on the parameter s_t only and are passed as simple bounds
(lbx/ubx) computed by the numpy twin :func:`csmbrl.limits.control_limits`; those of steps 2..H
depend on earlier decisions through s_hat_k and are nonlinear inequality constraints
``u_k - u_min(s_hat_k) >= 0`` and ``u_max(s_hat_k) - u_k >= 0``.

Safety of the output: ``PMPCResult.u0`` always lies in the limits at the state it is planned
from (evaluated in numpy). Fallbacks, reported in ``result.fallback`` (None when the solver's
answer is used):

- ``"shifted_plan"``: the solver failed (iteration / time limit, infeasible, NaN); the previous
  plan shifted by one step (last control repeated), clipped to the limits at s_t;
- ``"clipped_iterate"``: the same without a previous plan: the solver's last iterate, clipped;
- ``"zero_plan"``: neither is finite: u = 0 clipped to the limits (the bound nearest zero);
- ``"brake"``: the state, the model weights, the references or n_inv are not finite; u0 drives
  the velocity to zero in one interval, u0 = clip(-v / dt, beta_s u_min, beta_s u_max) (v = 0
  where not finite), within the limits at s_t when they can be evaluated (finite s_t),
  otherwise within beta_s times the base limits, the tightest scaling Eq. 13 allows.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from csmbrl.codegen import compile_nlpsol
from csmbrl.fingerprint import check_parameters
from csmbrl.limits import ControlLimits, LimitsConfig, control_limits, limits_function
from csmbrl.solvers import SOLVERS, solver_options, solver_report

__all__ = ["PMPCConfig", "PMPCResult", "PMPC"]

_log = logging.getLogger(__name__)

_VARIANTS = ("MX", "SX", "compiled")


@dataclass(frozen=True)
class PMPCConfig:
    """Settings of the pMPC (paper Eq. 10, Sec. V defaults)."""

    #: H, planning horizon (steps), Eq. 10
    horizon: int = 3
    #: NLP solver, a name of :data:`csmbrl.solvers.SOLVERS`; default Ipopt with the exact
    #: Hessian (the paper's). "sqp-qpoases" (tol 1e-4, cost_scale 100) is the fastest on the
    #: benchmark problems, but in closed-loop mixing runs, once tracking is near exact and the
    #: norm loss of Eq. 15 sits at its (smoothed) kink, the BFGS-based solvers (SQP, Ipopt
    #: L-BFGS) hit 100 iterations on over half of the steps, while Ipopt converged on every
    #: one (docs/pmpc.md)
    solver: str = "ipopt"
    #: extra options merged into the solver's (e.g. ``{"ipopt": {"mu_init": 1e-3}}``)
    solver_options: Mapping[str, Any] = field(default_factory=dict)
    #: build: "MX" (f_d called as given), "SX" (f_d expanded to SX), "compiled" (C code of the NLP)
    variant: str = "MX"
    #: iteration limit of one solve
    max_iter: int = 100
    #: CPU-time limit of one solve (s), enforced by the plugins that support it (Ipopt). The
    #: default only catches runaways: a limit near the solve time makes results depend on the
    #: machine's load; a real-time driver sets it to its control period
    max_cpu_time: float = 30.0
    #: optimality / feasibility tolerance of the solver
    tol: float = 1e-6
    #: c, objective scale: the NLP minimises c * sum_k l(s_hat_k, ref_k) (Eq. 10; same
    #: minimisers). The SQP plugins' BFGS Hessian starts at the identity, so c ~ 1 / (curvature
    #: of the cost in u) lets the first steps reach the optimum instead of crawling; the
    #: optimality tolerance ``tol`` then applies to c times the cost (stricter for c > 1)
    cost_scale: float = 1.0
    #: start from the shifted previous plan (and multipliers where the solver uses them)
    warm_start: bool = True
    #: compute only the mean of s_hat_{H+1} in the NLP when the loss reads no variance
    prune_last_step: bool = True
    #: C compiler flags of the "compiled" variant (measured: -O3 -march=native gains < 5 % on
    #: f_d; -ffast-math is avoided, it drops the NaN checks the fallbacks rely on)
    compile_flags: tuple[str, ...] = ("-O2",)
    #: dt, control interval (s) used by the braking fallback u = -v / dt
    brake_dt: float = 0.1

    def __post_init__(self) -> None:
        if not isinstance(self.horizon, int) or self.horizon < 1:
            raise ValueError(f"horizon must be an int >= 1, got {self.horizon!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; choose one of {sorted(SOLVERS)}")
        if not isinstance(self.solver_options, Mapping):
            raise TypeError("solver_options must be a mapping")
        if self.variant not in _VARIANTS:
            raise ValueError(f"variant must be one of {_VARIANTS}, got {self.variant!r}")
        if not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise ValueError(f"max_iter must be an int >= 1, got {self.max_iter!r}")
        for name in ("max_cpu_time", "brake_dt", "cost_scale"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if (not isinstance(self.compile_flags, tuple) or
                not all(isinstance(f, str) and f.startswith("-") for f in self.compile_flags)):
            raise ValueError(f"compile_flags must be a tuple of '-flag' strings, got "
                             f"{self.compile_flags!r}")
        if not isinstance(self.tol, (int, float)) or not (0 < self.tol < 1):
            raise ValueError(f"tol must lie in (0, 1), got {self.tol!r}")


@dataclass(frozen=True)
class PMPCResult:
    """One solve. Shapes: ``u``, ``Kt``, ``u_min``, ``u_max`` (H, U); ``Ks``, ``sigma_p_norm``
    (H,); ``states`` (H+1, 2D) = s_hat_1..s_hat_{H+1} under ``u``; ``u0`` (U,) = the control to
    apply, always within ``[u_min[0], u_max[0]]``."""

    u: np.ndarray
    u0: np.ndarray
    status: str
    success: bool
    fallback: str | None
    iterations: int
    solve_time_s: float
    cost: float
    states: np.ndarray
    Ks: np.ndarray
    Kt: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    sigma_p_norm: np.ndarray
    solver: str


def _as_sx(f: ca.Function) -> ca.Function:
    """``f`` evaluated on SX symbols: one flat scalar graph (casadi's ``expand`` of a graph with
    ``map`` nodes gives a function whose derivatives fail to build in casadi 3.8.2)."""
    args = [ca.SX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    return ca.Function(f.name(), args, f.call(args), f.name_in(), f.name_out())


def _mean_only(f_d: ca.Function, D: int) -> ca.Function | None:
    """mu_next (D,) = the first D outputs of f_d as a pruned SX graph; None if f_d cannot be
    evaluated symbolically (e.g. an external library)."""
    args = [ca.SX.sym(f_d.name_in(i), f_d.sparsity_in(i)) for i in range(3)]
    try:
        out = f_d.call(args)[0]
    except RuntimeError:
        return None
    return ca.Function("f_d_mean", args, [out[:D]], ["s", "u", "theta"], ["mu_next"])


def _reads_variance(loss: ca.Function, D: int) -> bool:
    """True when the loss depends structurally on the variance entries s[D:]."""
    return any(c >= D for c in loss.sparsity_jac(0, 0).get_col())


def _check_function(f: Any, what: str, n_in: int, n_out: int | None) -> ca.Function:
    """``n_out`` None: at least one output (the first is used)."""
    if not isinstance(f, ca.Function):
        raise TypeError(f"{what} must be a casadi.Function, got {type(f).__name__}")
    if f.n_in() != n_in or (f.n_out() != n_out if n_out else f.n_out() < 1):
        raise ValueError(f"{what} must have {n_in} inputs and {n_out or 'at least 1'} "
                         f"output(s), got {f.n_in()} and {f.n_out()}")
    for i in range(n_in):
        if f.size2_in(i) != 1 and f.size1_in(i) != 1 and f.numel_in(i) > 0:
            raise ValueError(f"{what} input {f.name_in(i)!r} must be a vector")
    return f


class PMPC:
    """pMPC of Eq. 10 built once from ``f_d(s (2D,), u (U,), theta (P,)) -> s_next (2D,)`` and a
    stage loss ``l(s (2D,), ref (R,)) -> (1,)`` (its first output; more are ignored), the limit
    settings ``limits`` (Eqs. 11-14; default ``LimitsConfig()``) and the solver / horizon settings
    ``config``.

    ``layout`` gives the position / velocity index sets (``csmbrl.dynamics.StateLayout``); by
    default the design.md layout for U = f_d's control size joints. ``solve`` plans from a state,
    ``plan_ahead`` implements the one-step-ahead planning of Algorithm 1. Build from a
    ``DynamicsModel`` with :meth:`from_model` (theta-free f_d, several times cheaper Jacobian).
    """

    def __init__(
        self,
        f_d: ca.Function,
        loss: ca.Function,
        limits: LimitsConfig | None = None,
        config: PMPCConfig | None = None,
        layout: Any = None,
    ) -> None:
        self.config = config if config is not None else PMPCConfig()
        self.limits_config = limits if limits is not None else LimitsConfig()
        if not isinstance(self.limits_config, LimitsConfig):
            raise TypeError(f"limits must be a LimitsConfig, got {type(limits).__name__}")
        if not isinstance(self.config, PMPCConfig):
            raise TypeError(f"config must be a PMPCConfig, got {type(config).__name__}")
        f_d = _check_function(f_d, "f_d", 3, 1)
        loss = _check_function(loss, "loss", 2, None)
        self.U = int(f_d.numel_in(1))
        self.P = int(f_d.numel_in(2))
        n_s = int(f_d.numel_in(0))
        if n_s % 2 or f_d.numel_out(0) != n_s:
            raise ValueError(
                f"f_d must map s (2D,) to s_next (2D,), got {n_s} -> {f_d.numel_out(0)}"
            )
        self.D = n_s // 2
        if layout is None:
            from csmbrl.dynamics import StateLayout  # the maths core's layout owner

            layout = StateLayout(self.U)
        self.layout = layout
        if (int(self.layout.D), int(self.layout.U)) != (self.D, self.U):
            raise ValueError(f"layout has D={self.layout.D}, U={self.layout.U}; f_d has "
                             f"D={self.D}, U={self.U}")
        if loss.numel_in(0) != n_s or loss.numel_out(0) != 1:
            raise ValueError(f"loss must map s ({n_s},) and ref to a scalar")
        self.R = int(loss.numel_in(1))
        self.H = self.config.horizon
        self.f_d = f_d
        self.loss = loss
        self.limits = limits_function(self.layout, self.limits_config)
        self.base_u_min, self.base_u_max = self.limits_config.base_limits(self.U)
        self._build()
        self._theta_key: np.ndarray | None = None
        self._theta_dm: ca.DM | None = None
        self.reset()

    @classmethod
    def from_model(
        cls,
        model: Any,
        loss: ca.Function,
        limits: LimitsConfig | None = None,
        config: PMPCConfig | None = None,
    ) -> PMPC:
        """The pMPC of ``model`` (a ``csmbrl.dynamics.DynamicsModel``) built for solving: f_d =
        ``model.fd_function(theta_derivatives=False)``, the same values as the default f_d with a
        Jacobian in (s, u) only (d s_next / d theta is structurally zero). theta is an NLP
        parameter and every registry solver runs with ``calc_lam_p=False``, so no derivative in
        theta is ever asked for; the Jacobian skips the P model-weight columns (P = 55,782 at
        k = 2, M = 65), which made up most of a solve's time. Layout: ``model.layout``."""
        fd_function = getattr(model, "fd_function", None)
        if not callable(fd_function) or not hasattr(model, "layout"):
            raise TypeError(f"model must be a DynamicsModel (fd_function, layout), got "
                            f"{type(model).__name__}")
        pmpc = cls(fd_function(theta_derivatives=False), loss, limits, config,
                   layout=model.layout)
        pmpc.model_fingerprint = getattr(model, "fingerprint", None)  # checked by solve
        return pmpc

    # ------------------------------------------------------------------ construction
    def _build(self) -> None:
        H, U, D, P, R = self.H, self.U, self.D, self.P, self.R
        cfg = self.config
        f = _as_sx(self.f_d) if cfg.variant == "SX" else self.f_d
        # s_hat_{H+1} only enters the loss: when the loss reads no variance, the last step
        # needs the predicted mean only, a far smaller graph (no M^2 pair terms)
        # (not in the compiled variant: that flat SX graph becomes straight-line C that gcc needs
        # minutes for, and runs slower than the virtual machine)
        prune = cfg.prune_last_step and cfg.variant != "compiled"
        f_last = _mean_only(self.f_d, D) if prune else None
        if f_last is not None and _reads_variance(self.loss, D):
            f_last = None
        self.pruned_last_step = f_last is not None
        x = ca.MX.sym("u", H * U)
        theta = ca.MX.sym("theta", P)
        s0 = ca.MX.sym("s0", 2 * D)
        refs = ca.MX.sym("refs", H * R)
        n_inv = ca.MX.sym("n_inv", 1)
        cost, g = self._graph(f, f_last, x, theta, s0, refs, n_inv)
        # the same plan rolled out with the full f_d, for the results and logs
        s = s0
        states = [s0]
        lims = []
        log_cost = 0
        for k in range(H):
            lims.append(self.limits(s=s, n_inv=n_inv))
            s = self.f_d(s, x[k * U:(k + 1) * U], theta)
            states.append(s)
            log_cost = log_cost + self.loss.call([s, refs[k * R:(k + 1) * R]])[0]
        p = ca.vertcat(theta, s0, refs, n_inv)
        self._n_g = 2 * U * (H - 1)
        nlp = {"x": x, "p": p, "f": cfg.cost_scale * cost,
               "g": ca.vertcat(*g) if g else ca.MX(0, 1)}
        spec, opts = solver_options(cfg.solver, max_iter=cfg.max_iter,
                                    max_cpu_time=cfg.max_cpu_time, tol=cfg.tol,
                                    user_options=cfg.solver_options)
        if cfg.warm_start and spec.plugin == "ipopt":
            # warm-start Ipopt from the given primal and dual point
            opts = dict(opts)
            opts["ipopt"] = dict(opts["ipopt"])
            opts["ipopt"].setdefault("warm_start_init_point", "yes")
            opts["ipopt"].setdefault("mu_init", 1e-4)
            opts["ipopt"].setdefault("warm_start_bound_push", 1e-9)
            opts["ipopt"].setdefault("warm_start_mult_bound_push", 1e-9)
        self.spec = spec
        name = f"pmpc_{cfg.solver.replace('-', '_')}"
        solver = ca.nlpsol(name, spec.plugin, nlp, opts)
        if cfg.variant == "compiled":
            solver = compile_nlpsol(solver, spec.plugin, opts,
                                    flags=(*cfg.compile_flags, "-fPIC", "-shared"))
        self.solver = solver
        self._trajectory = ca.Function(
            "trajectory", [x, p],
            [ca.horzcat(*states).T, log_cost,
             ca.horzcat(*[lm["Ks"] for lm in lims]).T,
             ca.horzcat(*[lm["Kt"] for lm in lims]).T,
             ca.horzcat(*[lm["u_min"] for lm in lims]).T,
             ca.horzcat(*[lm["u_max"] for lm in lims]).T,
             ca.horzcat(*[lm["sigma_p_norm"] for lm in lims]).T],
            ["u", "p"], ["states", "cost", "Ks", "Kt", "u_min", "u_max", "sigma_p_norm"])

    def _graph(self, f: ca.Function, f_last: ca.Function | None, x: ca.MX, theta: ca.MX,
               s0: ca.MX, refs: ca.MX, n_inv: ca.MX) -> tuple[ca.MX, list[ca.MX]]:
        """Cost sum_{k=2}^{H+1} l(s_hat_k) and constraints g of steps 2..H (single shooting)."""
        H, U, D, R = self.H, self.U, self.D, self.R
        s = s0
        cost = 0
        g: list[ca.MX] = []
        for k in range(H):
            uk = x[k * U:(k + 1) * U]
            if k > 0:  # step 1 limits are simple bounds, see the module docstring
                lim = self.limits(s=s, n_inv=n_inv)
                g += [uk - lim["u_min"], lim["u_max"] - uk]
            if k == H - 1 and f_last is not None:
                s = ca.vertcat(f_last(s, uk, theta), ca.MX.zeros(D))
            else:
                s = f(s, uk, theta)
            cost = cost + self.loss.call([s, refs[k * R:(k + 1) * R]])[0]
        return cost, g

    # ------------------------------------------------------------------ helpers
    def reset(self) -> None:
        """Forget the previous plan (start of a trial)."""
        self._prev_u: np.ndarray | None = None
        self._prev_lam_g: np.ndarray | None = None
        self._prev_lam_x: np.ndarray | None = None

    def _theta(self, theta: np.ndarray) -> ca.DM:
        # converting ~1e5 weights to a DM costs milliseconds: do it once per model
        if self._theta_key is None or not np.array_equal(theta, self._theta_key):
            self._theta_key = theta.copy()
            self._theta_dm = ca.DM(theta)
        assert self._theta_dm is not None
        return self._theta_dm

    def _vector(self, value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
        arr = np.asarray(value, dtype=float)
        if arr.shape != shape:
            raise ValueError(f"{what} must have shape {shape}, got {arr.shape}")
        return arr

    def limits_at(self, s: np.ndarray, n_inv: float = 0.0) -> ControlLimits:
        """Numpy limits (Eqs. 11-14) at state ``s`` (2D,)."""
        return control_limits(self.layout, self.limits_config, s, n_inv)

    def predict(self, s: np.ndarray, u: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """s_next (2D,) = f_d(s, u, theta), Eq. 9."""
        s = self._vector(s, (2 * self.D,), "s")
        u = self._vector(u, (self.U,), "u")
        theta = self._vector(theta, (self.P,), "theta")
        return np.asarray(self.f_d(s, u, self._theta(theta))).ravel()

    # ------------------------------------------------------------------ solving
    def solve(
        self, s0: np.ndarray, refs: np.ndarray, theta: np.ndarray, n_inv: float = 0.0,
        u_init: np.ndarray | None = None,
    ) -> PMPCResult:
        """Plan u_1..u_H from state ``s0`` (2D,) for references ``refs`` (H, R) (row k-2 is the
        reference of s_hat_k) with model weights ``theta`` (P,) and ``n_inv`` = 1/N (mode
        "global"). ``u_init`` (H, U) replaces the warm start as the initial guess (its first row
        is clipped to the limits at s0; no multipliers are passed with it). Wrong shapes raise
        ValueError; non-finite values give the braking fallback."""
        H, U, D = self.H, self.U, self.D
        check_parameters(theta, getattr(self, "model_fingerprint", None))  # theta of this model?
        s0 = self._vector(s0, (2 * D,), "s0")
        refs = self._vector(refs, (H, self.R), "refs")
        theta = self._vector(theta, (self.P,), "theta")
        if isinstance(n_inv, (np.ndarray, list, tuple)) and np.size(n_inv) != 1:
            raise ValueError(f"n_inv must be a scalar, got shape {np.shape(n_inv)}")
        n_inv = float(np.asarray(n_inv).ravel()[0])
        if n_inv < 0:
            raise ValueError(f"n_inv = 1/N must be >= 0, got {n_inv}")
        finite = (np.all(np.isfinite(s0)) and np.all(np.isfinite(refs)) and
                  np.all(np.isfinite(theta)) and math.isfinite(n_inv))
        if not finite:
            return self._brake(s0, theta, refs, n_inv)
        lim0 = self.limits_at(s0, n_inv)
        if u_init is not None:
            u_init = self._vector(u_init, (H, U), "u_init")
            if not np.all(np.isfinite(u_init)):
                raise ValueError("u_init contains NaN or inf")
            x0 = u_init.copy()
            x0[0] = lim0.clip(x0[0])
            x0, lam_x0, lam_g0 = x0.ravel(), None, None
        else:
            x0, lam_x0, lam_g0 = self._initial_guess(lim0)
        lbx = np.full(H * U, -np.inf)
        ubx = np.full(H * U, np.inf)
        lbx[:U], ubx[:U] = lim0.u_min, lim0.u_max
        p = ca.vertcat(self._theta(theta), ca.DM(np.concatenate([s0, refs.ravel(), [n_inv]])))
        args: dict[str, Any] = {"x0": x0, "p": p, "lbx": lbx, "ubx": ubx,
                                "lbg": 0.0, "ubg": np.inf}
        if lam_x0 is not None:
            args["lam_x0"], args["lam_g0"] = lam_x0, lam_g0
        t0 = time.perf_counter()
        try:
            sol = self.solver(**args)
            status, success, iters = solver_report(self.solver)
            u = np.asarray(sol["x"]).reshape(H, U)
            lam_x = np.asarray(sol["lam_x"]).ravel()
            lam_g = np.asarray(sol["lam_g"]).ravel()
        except RuntimeError as err:  # plugins that raise instead of reporting
            status, success, iters = f"exception: {err}".splitlines()[0], False, -1
            u = np.full((H, U), np.nan)
            lam_x = lam_g = np.full(0, np.nan)
        dt = time.perf_counter() - t0
        if (not success and status in self.spec.acceptable_status and np.all(np.isfinite(u))
                and self._feasible(u, p)):
            success = True
        fallback = None
        if not (success and np.all(np.isfinite(u))):
            if self._prev_u is not None and np.all(np.isfinite(self._prev_u)):
                u, fallback = self._shifted(self._prev_u), "shifted_plan"
            elif np.all(np.isfinite(u)):
                fallback = "clipped_iterate"
            else:
                u, fallback = np.zeros((H, U)), "zero_plan"
            _log.warning("pMPC solver %s: %s (%d iterations); fallback %s",
                         self.config.solver, status, iters, fallback)
        u = u.copy()
        u[0] = lim0.clip(u[0])
        if fallback is None:
            self._prev_lam_x, self._prev_lam_g = lam_x, lam_g
        else:
            self._prev_lam_x = self._prev_lam_g = None
        self._prev_u = u.copy()
        return self._result(u, p, status, success, fallback, iters, dt)

    def plan_ahead(
        self, s_t: np.ndarray, u_t: np.ndarray, refs: np.ndarray, theta: np.ndarray,
        n_inv: float = 0.0,
    ) -> tuple[np.ndarray, PMPCResult]:
        """One-step-ahead planning (Algorithm 1): while ``u_t`` is applied at the measured state
        ``s_t`` (2D,), predict s_hat_{t+1} = f_d(s_t, u_t) and plan from it. ``refs`` (H, R)
        are the references of s_hat_{t+2}..s_hat_{t+H+1}. Returns (s_hat_{t+1}, result); apply
        ``result.u0`` at t+1."""
        s_t = self._vector(s_t, (2 * self.D,), "s_t")
        u_t = self._vector(u_t, (self.U,), "u_t")
        theta = self._vector(theta, (self.P,), "theta")
        if np.all(np.isfinite(s_t)) and np.all(np.isfinite(u_t)) and np.all(np.isfinite(theta)):
            s_next = np.asarray(self.f_d(s_t, u_t, self._theta(theta))).ravel()
        else:
            s_next = np.full(2 * self.D, np.nan)
        return s_next, self.solve(s_next, refs, theta, n_inv)

    # ------------------------------------------------------------------ internals
    def _feasible(self, u: np.ndarray, p: ca.DM) -> bool:
        """All limits of the plan hold within 10 tol (the solver's feasibility tolerance)."""
        tr = self._trajectory(u=u.ravel(), p=p)
        lo, hi = np.asarray(tr["u_min"]), np.asarray(tr["u_max"])
        slack = 10 * self.config.tol
        return bool(np.all(u >= lo - slack) and np.all(u <= hi + slack))

    def _shifted(self, u: np.ndarray) -> np.ndarray:
        return np.vstack([u[1:], u[-1:]])

    def _initial_guess(
        self, lim0: ControlLimits
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        H, U = self.H, self.U
        if self.config.warm_start and self._prev_u is not None:
            u = self._shifted(self._prev_u)
        else:
            u = np.tile(lim0.clip(np.zeros(U)), (H, 1))
        u[0] = lim0.clip(u[0])
        lam_x = lam_g = None
        if (self.config.warm_start and self.spec.dual_warm_start and
                self._prev_lam_x is not None and self._prev_lam_g is not None):
            lx = self._prev_lam_x.reshape(H, U)
            lam_x = np.vstack([lx[1:], lx[-1:]]).ravel()
            if H > 1:
                lg = self._prev_lam_g.reshape(H - 1, 2 * U)
                # step 2's constraints become step 1's bounds (lam_x); the rest shift by one
                # (casadi signs: lower bound active -> lam < 0, upper -> lam > 0)
                lam_x[:U] = lg[0, :U] - lg[0, U:]
                lam_g = np.vstack([lg[1:], lg[-1:]]).ravel()
            else:
                lam_g = np.zeros(0)
        return u.ravel(), lam_x, lam_g

    def _result(self, u: np.ndarray, p: ca.DM, status: str, success: bool,
                fallback: str | None, iters: int, dt: float) -> PMPCResult:
        tr = self._trajectory(u=u.ravel(), p=p)
        H = self.H
        return PMPCResult(
            u=u, u0=u[0].copy(), status=status, success=success, fallback=fallback,
            iterations=iters, solve_time_s=dt, cost=float(tr["cost"]),
            states=np.asarray(tr["states"]), Ks=np.asarray(tr["Ks"]).reshape(H),
            Kt=np.asarray(tr["Kt"]).reshape(H, self.U),
            u_min=np.asarray(tr["u_min"]).reshape(H, self.U),
            u_max=np.asarray(tr["u_max"]).reshape(H, self.U),
            sigma_p_norm=np.asarray(tr["sigma_p_norm"]).reshape(H), solver=self.config.solver)

    def _brake(self, s0: np.ndarray, theta: np.ndarray, refs: np.ndarray,
               n_inv: float) -> PMPCResult:
        H, U = self.H, self.U
        v = s0[: self.D][self.layout.vel]
        v = np.where(np.isfinite(v), v, 0.0)
        beta = self.limits_config.beta_s
        u0 = np.clip(-v / self.config.brake_dt, beta * self.base_u_min, beta * self.base_u_max)
        nan_h = np.full(H, np.nan)
        nan_hu = np.full((H, U), np.nan)
        u_min, u_max, Ks, Kt = nan_hu.copy(), nan_hu.copy(), nan_h.copy(), nan_hu.copy()
        if np.all(np.isfinite(s0)) and math.isfinite(n_inv):
            lim0 = self.limits_at(s0, n_inv)
            u0 = lim0.clip(u0)
            u_min[0], u_max[0], Ks[0], Kt[0] = lim0.u_min, lim0.u_max, lim0.Ks, lim0.Kt
        else:
            u_min[0], u_max[0] = beta * self.base_u_min, beta * self.base_u_max
        bad = [n for n, a in (("state", s0), ("theta", theta), ("refs", refs),
                              ("n_inv", np.array([n_inv]))) if not np.all(np.isfinite(a))]
        status = "invalid_input: non-finite " + ", ".join(bad)
        _log.warning("pMPC: %s; braking fallback", status)
        u = np.tile(u0, (H, 1))
        self.reset()
        return PMPCResult(
            u=u, u0=u0, status=status, success=False, fallback="brake", iterations=0,
            solve_time_s=0.0, cost=math.nan, states=np.full((H + 1, 2 * self.D), np.nan),
            Ks=Ks, Kt=Kt, u_min=u_min, u_max=u_max, sigma_p_norm=nan_h, solver=self.config.solver)
