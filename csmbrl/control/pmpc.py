"""Probabilistic MPC with uncertainty-aware control limits (paper Eq. 10, Algorithm 1).

Problem:
    minimise_{u_1..u_H}  sum_{k=2}^{H+1} l(s_hat_k, ref_k)
    subject to           s_hat_{k+1} = f_d(s_hat_k, u_k, theta),   s_hat_1 = s_t
                         u_min(s_hat_k) <= u_k <= u_max(s_hat_k),  k = 1..H      (Eqs. 11-14)

NLP (built once, csmbrl.control.pmpc_nlp): single shooting over the H*U controls, parameters
``p = [theta (P,); s_t (2D,); refs (H*R,); n_inv; var_ref (n_pos,)]`` (var_ref: Sigma_p^0 of
the limits' measure "prior"), so retraining the model, moving the reference or collecting
samples changes values, never the graph. Step 1's limits depend on s_t only: simple bounds
from the numpy twin :func:`csmbrl.control.limits.control_limits`; those of steps 2..H are
nonlinear inequality constraints.

Solvers (csmbrl.control.solvers): the default ``"sqp-gn"`` is csmbrl's Gauss-Newton SQP
(csmbrl.control.sqp) with a wall-clock deadline; the casadi plugins (Ipopt with its exact or the
same Gauss-Newton Hessian, casadi's SQP) remain available.

Safety of the output (docs/pmpc.md): ``PMPCResult.u0`` always lies in the limits at the
state it is planned from. A converged solve, or one stopped by its budget at a usable iterate
(csmbrl.control.acceptance; ``result.converged`` False), gives the plan; otherwise
``PMPCConfig.fallback`` does (``result.fallback`` names it): ``"brake"`` (default) u0 =
clip(-v / dt, limits at s_t), slowing the joints as fast as the limits allow, so a braking arm
does not push harder into what it touches; ``"shifted_plan"`` the previous plan shifted by one
step, clipped (``"clipped_iterate"`` without one; ``"zero_plan"`` if nothing is finite).
Non-finite state, weights, references, n_inv or var_ref always brake: clip(-v / dt, beta_s
u_min, beta_s u_max) (v = 0 where not finite), within the limits at s_t when they can be
evaluated, else within beta_s times the base limits, the tightest scaling Eq. 13 allows.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import casadi as ca
import numpy as np

from csmbrl.control.acceptance import accept_with_reruns, brake_plan
from csmbrl.control.backends import NLPParameters, SolverOutcome
from csmbrl.control.fd_native import model_fd
from csmbrl.control.force_safety import (
    ForceSafetyConfig,
    check_force_safety,
    force_factor_checked,
    force_step_limits,
)
from csmbrl.control.horizon import check_function
from csmbrl.control.limits import (
    ControlLimits,
    LimitsConfig,
    check_var_ref,
    control_limits,
    limits_function,
    n_positions,
)
from csmbrl.control.plan import PMPCResult
from csmbrl.control.pmpc_config import PMPCConfig
from csmbrl.control.pmpc_nlp import build_nlp
from csmbrl.control.solvers import SOLVERS
from csmbrl.model.fingerprint import check_parameters
from csmbrl.model.first_step import FirstStep

__all__ = ["PMPCConfig", "PMPCResult", "PMPC"]

_log = logging.getLogger(__name__)


class PMPC:
    """pMPC of Eq. 10 built once from ``f_d(s (2D,), u (U,), theta (P,)) -> s_next (2D,)`` and a
    stage loss ``l(s (2D,), ref (R,)) -> (1,)`` (its first output; more are ignored), the limit
    settings ``limits_config`` (Eqs. 11-14; default ``LimitsConfig()``) and the solver / horizon
    settings ``config``.

    ``layout``: the position / velocity index sets (``StateLayout``; default design.md's for U
    joints). Optional: ``loss_hessian(s, ref) -> (2D, 2D)`` a PSD curvature of the loss for the
    Gauss-Newton solvers (``losses.pose_loss_hessian``; default the exact Hessian, lifted to
    PSD); ``f_d_lin`` / ``f_d_mean_lin`` fused value-and-Jacobian functions of f_d
    (``build_fd_linearization``); ``first_step`` f_d's step 1 from per-solve constants
    (``FirstStep``, with ``PMPCConfig.first_step_constants_after``); :meth:`from_model` gives
    all three. ``solve`` plans from a state, ``plan_ahead`` is Algorithm 1's one-step-ahead.
    """

    def __init__(
        self,
        f_d: ca.Function,
        loss: ca.Function,
        limits_config: LimitsConfig | None = None,
        config: PMPCConfig | None = None,
        layout: Any = None,
        loss_hessian: ca.Function | None = None,
        f_d_lin: ca.Function | None = None,
        f_d_mean_lin: ca.Function | None = None,
        first_step: FirstStep | None = None,
        compensation: ca.Function | None = None,
    ) -> None:
        self.config = config if config is not None else PMPCConfig()
        self.limits_config = limits_config if limits_config is not None else LimitsConfig()
        if not isinstance(self.limits_config, LimitsConfig):
            raise TypeError(f"limits_config must be a LimitsConfig, got "
                            f"{type(limits_config).__name__}")
        if not isinstance(self.config, PMPCConfig):
            raise TypeError(f"config must be a PMPCConfig, got {type(config).__name__}")
        f_d = check_function(f_d, "f_d", 3, 1)
        loss = check_function(loss, "loss", 2, None)
        self.U = int(f_d.numel_in(1))
        self.P = int(f_d.numel_in(2))
        n_s = int(f_d.numel_in(0))
        if n_s % 2 or f_d.numel_out(0) != n_s:
            raise ValueError(f"f_d must map s (2D,) to s_next (2D,), got {n_s} -> "
                             f"{f_d.numel_out(0)}")
        self.D = n_s // 2
        if layout is None:
            from csmbrl.model.layout import StateLayout  # the maths core's layout owner

            layout = StateLayout(self.U)
        self.layout = layout
        if (int(self.layout.D), int(self.layout.U)) != (self.D, self.U):
            raise ValueError(f"layout has D={self.layout.D}, U={self.layout.U}; f_d has "
                             f"D={self.D}, U={self.U}")
        if loss.numel_in(0) != n_s or loss.numel_out(0) != 1:
            raise ValueError(f"loss must map s ({n_s},) and ref to a scalar")
        if loss_hessian is not None:
            loss_hessian = check_function(loss_hessian, "loss_hessian", 2, None)
            if loss_hessian.sparsity_out(0).shape != (n_s, n_s):
                raise ValueError(f"loss_hessian must give a ({n_s}, {n_s}) matrix")
        self.R = int(loss.numel_in(1))
        self.H = self.config.horizon
        self.f_d = f_d
        self.loss = loss
        self.loss_hessian = loss_hessian
        #: u_c(mu) (U,) the limits are centred on (csmbrl.control.compensation); None: on 0
        self.compensation = compensation
        self.limits_fn = limits_function(self.layout, self.limits_config,
                                         compensation=compensation)
        self.base_u_min, self.base_u_max = self.limits_config.base_limits(self.U)
        self.n_pos = n_positions(self.layout)
        self.spec = SOLVERS[self.config.solver]
        self._backend, self._trajectory_split, self.pruned_last_step = build_nlp(
            f_d, loss, loss_hessian, self.limits_fn, self.spec, self.config, f_d_lin,
            f_d_mean_lin, first_step)
        self._params_key: np.ndarray | None = None
        self._params_cached: ca.DM | None = None
        self._p: ca.DM | None = None  # the NLP parameters p, updated in place (_parameters)
        self._p_theta: ca.DM | None = None
        self._p_np: np.ndarray | None = None  # the same for the buffered sqp-gn
        self._p_np_key: np.ndarray | None = None  # the _params_key that _p_np holds
        self._params_checked: np.ndarray | None = None  # this solve's theta, checked once
        #: fingerprint of the model configuration theta must come from (set by from_model)
        self.model_fingerprint: Any = None
        #: the measured-force factor's settings (beyond the paper; off: set_force_safety)
        self.force_safety = ForceSafetyConfig()
        self.reset()

    def set_force_safety(self, config: ForceSafetyConfig) -> None:
        """Use ``config`` for :meth:`solve`'s force factor (step 1's limits; checked when on)."""
        if not isinstance(config, ForceSafetyConfig):
            raise TypeError(f"config must be a ForceSafetyConfig, got {type(config).__name__}")
        if config.enabled:
            check_force_safety(config, self.base_u_min, self.base_u_max,
                               self.limits_config.gamma_t, self.config.brake_dt)
        self.force_safety = config

    def step_limits(self, s0: np.ndarray, n_inv: float = 0.0, var_ref: np.ndarray | None = None,
                    force_factor: float = 1.0) -> ControlLimits:
        """Step 1's limits in force at ``s0`` (2D,): Eqs. 11-14 (:meth:`limits_at`) with the force
        factor kappa = ``force_factor`` in [0, 1] (Eq. F2, csmbrl.control.force_safety; 1: none)."""
        return force_step_limits(self.limits_at(s0, n_inv, var_ref), force_factor, s0, self.layout,
                                 self.base_u_min, self.base_u_max, self.force_safety,
                                 self.limits_config.gamma_t, self.config.brake_dt)

    @classmethod
    def from_model(
        cls,
        model: Any,
        loss: ca.Function,
        limits_config: LimitsConfig | None = None,
        config: PMPCConfig | None = None,
        loss_hessian: ca.Function | None = None,
        compensation: ca.Function | None = None,
        native_fd: bool = False,
    ) -> PMPC:
        """The pMPC of ``model`` (a ``csmbrl.model.dynamics.DynamicsModel``) built for solving:
        f_d = ``model.fd_function(theta_derivatives=False)`` (the same values as the default f_d
        with a Jacobian in (s, u) only: theta is an NLP parameter and every solver runs without
        parametric sensitivities) and its fused linearisations ``model.fd_linearization()`` for
        the Gauss-Newton solvers, with its step 1 from per-solve constants
        (``model.fd_first_step()``). Layout: ``model.layout``; ``compensation`` mu (D,) -> u_c
        (U,) centres the limits (csmbrl.control.limits).

        ``native_fd`` (off by default): f_d and its fused linearisation from
        :func:`csmbrl.control.fd_native.build_native_fd` (compiled C, the same numbers to
        round-off; CasADi's f_d, logged, when no C compiler), for the ``"MX"`` variant only
        (an external has no SX expansion and is not part of generated NLP code) and solvers
        that need no second derivative of f_d (the Gauss-Newton ones)."""
        for attr in ("fd_function", "fd_linearization", "layout"):
            if not hasattr(model, attr):
                raise TypeError(f"model must be a DynamicsModel (fd_function, fd_linearization, "
                                f"layout), got {type(model).__name__}")
        cfg = config if config is not None else PMPCConfig()
        f_d, f_d_lin = model_fd(model, native_fd or cfg.native_fd, cfg.variant)
        pmpc = cls(f_d, loss, limits_config, config, layout=model.layout,
                   loss_hessian=loss_hessian, f_d_lin=f_d_lin,
                   f_d_mean_lin=model.fd_linearization(True),
                   first_step=model.fd_first_step(), compensation=compensation)
        pmpc.model_fingerprint = getattr(model, "fingerprint", None)  # checked by solve
        return pmpc

    @property
    def solver(self) -> Any:
        """The solver built once for this NLP (a casadi nlpsol Function, or csmbrl's
        :class:`~csmbrl.control.sqp.GaussNewtonSQP`)."""
        return self._backend.solver

    # ------------------------------------------------------------------ helpers
    def reset(self) -> None:
        """Forget the previous plan (start of a trial)."""
        self._prev_u: np.ndarray | None = None
        self._prev_lam_g: np.ndarray | None = None
        self._prev_lam_x: np.ndarray | None = None

    def _sync_params(self, model_params: np.ndarray) -> None:
        """_params_key := a copy of model_params where they differ (the DM is then rebuilt)."""
        if model_params is self._params_checked:
            return  # the solve's own array, compared when it began
        if self._params_key is None or not np.array_equal(model_params, self._params_key):
            self._params_key = model_params.copy()
            self._params_cached = None

    def _params_dm(self, model_params: np.ndarray) -> ca.DM:
        # converting theta (P,) to a DM is costly: once per model
        self._sync_params(model_params)
        if self._params_cached is None:
            self._params_cached = ca.DM(self._params_key)
        return self._params_cached

    def _parameters(self, model_params: np.ndarray, q: np.ndarray) -> NLPParameters:
        """p = [model_params; q] (P + 2D + H R + 1 + n_pos,), q = [s0; refs; n_inv; var_ref], in
        the forms the backend reads (``NLPParameters``). Each is kept and updated in place, q
        written into it: a new DM of theta per solve, or one read back into numpy, would cost
        milliseconds (docs/pmpc.md)."""
        forms = self._backend.parameter_forms
        dm = arr = None
        if "numpy" in forms:
            self._sync_params(model_params)  # _params_key: model_params' copy
            if self._p_np is None or self._p_np_key is not self._params_key:
                self._p_np = np.concatenate([model_params, np.zeros(q.size)])
                self._p_np_key = self._params_key
            self._p_np[self.P:] = q
            arr = self._p_np
        if "dm" in forms:
            th = self._params_dm(model_params)
            if self._p is None or self._p_theta is not th:
                self._p = ca.vertcat(th, ca.DM.zeros(q.size))
                self._p_theta = th
            self._p[self.P:] = q
            dm = self._p
        return NLPParameters(dm, arr)

    def _vector(self, value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
        arr = np.asarray(value, dtype=float)
        if arr.shape != shape:
            raise ValueError(f"{what} must have shape {shape}, got {arr.shape}")
        return arr

    def limits_at(self, s: np.ndarray, n_inv: float = 0.0,
                  var_ref: np.ndarray | None = None) -> ControlLimits:
        """Numpy limits (Eqs. 11-14) at state ``s`` (2D,); ``var_ref`` (n_pos,) Sigma_p^0 of
        measure "prior" (``control_limits``)."""
        return control_limits(self.layout, self.limits_config, s, n_inv, var_ref,
                              self.compensation)

    def predict(self, s: np.ndarray, u: np.ndarray, model_params: np.ndarray) -> np.ndarray:
        """s_next (2D,) = f_d(s, u, model_params), Eq. 9."""
        s = self._vector(s, (2 * self.D,), "s")
        u = self._vector(u, (self.U,), "u")
        model_params = self._vector(model_params, (self.P,), "model_params (theta)")
        return np.asarray(self.f_d(s, u, self._params_dm(model_params))).ravel()

    # ------------------------------------------------------------------ solving
    def solve(
        self, s0: np.ndarray, refs: np.ndarray, model_params: np.ndarray, n_inv: float = 0.0,
        u_init: np.ndarray | None = None, var_ref: np.ndarray | None = None,
        force_factor: float = 1.0,
    ) -> PMPCResult:
        """Plan u_1..u_H from state ``s0`` (2D,) for references ``refs`` (H, R) (row k-2 is the
        reference of s_hat_k) with model weights ``model_params`` (P,), ``n_inv`` = 1/N (mode
        "global") and ``var_ref`` (n_pos,) = Sigma_p^0 > 0, the model's prior position
        variances (measure "prior", which needs it; ignored by the others, None: ones).
        ``u_init`` (H, U) replaces the warm start as the initial guess (its first row is clipped
        to the limits at s0; no multipliers are passed with it). ``force_factor``: kappa of the
        measured force in step 1's bounds (:meth:`step_limits`). Wrong shapes, n_inv < 0 or a
        var_ref entry <= 0 raise ValueError; non-finite values give the braking fallback."""
        force_factor = force_factor_checked(force_factor)
        t_start, c_start = time.perf_counter(), time.thread_time()
        # weights of this model's configuration? (csmbrl.model.fingerprint)
        check_parameters(model_params, self.model_fingerprint)
        s0, refs, model_params, n_inv = self._checked(s0, refs, model_params, n_inv)
        var_ref = self._checked_var_ref(var_ref)
        if not (np.all(np.isfinite(s0)) and np.all(np.isfinite(refs)) and
                np.all(np.isfinite(model_params)) and math.isfinite(n_inv) and
                np.all(np.isfinite(var_ref))):
            return self._brake_invalid(s0, model_params, refs, n_inv, var_ref, force_factor)
        self._sync_params(model_params)
        self._params_checked = model_params  # unchanged until the solve returns
        try:
            lim0 = self.step_limits(s0, n_inv, var_ref, force_factor)
            x0, lam_x0, lam_g0 = self._warm_start(lim0, u_init)
            q = np.concatenate([s0, refs.ravel(), [n_inv], var_ref])
            p = self._parameters(model_params, q)
            out = self._run(x0, lam_x0, lam_g0, p, lim0, t_start)
            out, used = self._accept(out, model_params, q, x0, lim0, p, t_start)
            success = used is not None
            out = out if used is None else used
            u, fallback = (out.u, None) if success else self._fallback(out, s0, lim0)
            u = u.copy()
            u[0] = lim0.clip(u[0])
            self._remember(u, out, fallback)
            timing = (time.perf_counter() - t_start, time.thread_time() - c_start)
            return self._result(u, model_params, q, out, success, fallback, timing)
        finally:
            self._params_checked = None

    def _checked(self, s0: Any, refs: Any, model_params: Any,
                 n_inv: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Shapes checked (ValueError); values may still be non-finite."""
        s0 = self._vector(s0, (2 * self.D,), "s0")
        refs = self._vector(refs, (self.H, self.R), "refs")
        model_params = self._vector(model_params, (self.P,), "model_params (theta)")
        if isinstance(n_inv, (np.ndarray, list, tuple)) and np.size(n_inv) != 1:
            raise ValueError(f"n_inv must be a scalar, got shape {np.shape(n_inv)}")
        n_inv = float(np.asarray(n_inv).ravel()[0])
        if n_inv < 0:
            raise ValueError(f"n_inv = 1/N must be >= 0, got {n_inv}")
        return s0, refs, model_params, n_inv

    def _checked_var_ref(self, var_ref: Any) -> np.ndarray:
        """Sigma_p^0 (n_pos,) checked (ValueError, ``check_var_ref``; NaN / inf kept for the
        braking fallback); None: ones under measures that do not read it."""
        cfg = self.limits_config
        if var_ref is None:
            if cfg.mode == "model" and cfg.measure == "prior":
                raise ValueError("measure 'prior' needs var_ref, the model's prior position "
                                 "variances Sigma_p^0 (DynamicsModel.prior_variance())")
            return np.ones(self.n_pos)
        return check_var_ref(var_ref, self.n_pos, finite=False)

    def _warm_start(
        self, lim0: ControlLimits, u_init: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Initial plan (flattened) and multipliers: ``u_init``, else the previous plan shifted
        by one step (last control repeated) with its multipliers, else the bound nearest 0."""
        H, U = self.H, self.U
        lam_x = lam_g = None
        if u_init is not None:
            u = self._vector(u_init, (H, U), "u_init").copy()
            if not np.all(np.isfinite(u)):
                raise ValueError("u_init contains NaN or inf")
        elif self.config.warm_start and self._prev_u is not None:
            u = self._shifted(self._prev_u)
            if (self.spec.dual_warm_start and self._prev_lam_x is not None and
                    self._prev_lam_g is not None):
                lam_x, lam_g = self._shifted_multipliers(self._prev_lam_x, self._prev_lam_g)
        else:
            u = np.tile(lim0.clip(np.zeros(U)), (H, 1))
        u[0] = lim0.clip(u[0])
        return u.ravel(), lam_x, lam_g

    def _shifted_multipliers(self, lam_x: np.ndarray,
                             lam_g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        H, U = self.H, self.U
        lx = lam_x.reshape(H, U)
        lam_x0 = np.vstack([lx[1:], lx[-1:]]).ravel()
        if H == 1:
            return lam_x0, np.zeros(0)
        lg = lam_g.reshape(H - 1, 2 * U)
        # step 2's constraints become step 1's bounds (lam_x); the rest shift by one
        # (casadi signs: lower bound active -> lam < 0, upper -> lam > 0)
        lam_x0[:U] = lg[0, :U] - lg[0, U:]
        return lam_x0, np.vstack([lg[1:], lg[-1:]]).ravel()

    def _run(self, x0: np.ndarray, lam_x0: np.ndarray | None, lam_g0: np.ndarray | None,
             p: NLPParameters, lim0: ControlLimits, t_start: float) -> SolverOutcome:
        """The solver on the NLP: step 1's limits as bounds, steps 2..H's as g >= 0."""
        H, U = self.H, self.U
        lbx, ubx = np.full(H * U, -np.inf), np.full(H * U, np.inf)
        lbx[:U], ubx[:U] = lim0.u_min, lim0.u_max
        budget = self.config.time_budget_s
        deadline = None if budget is None else t_start + budget
        out = self._backend.run(x0, lam_x0, lam_g0, p, lbx, ubx, deadline)
        return out._replace(u=out.u.reshape(H, U))

    def _accept(self, out: SolverOutcome, model_params: np.ndarray, q: np.ndarray,
                x0: np.ndarray, lim0: ControlLimits, p: NLPParameters,
                t_start: float) -> tuple[SolverOutcome, SolverOutcome | None]:
        """(last outcome, the used one or None: the fallback) by ``accept_with_reruns``."""
        traj, th = self._trajectory_split, self._params_dm(model_params)

        def rerun(o: SolverOutcome) -> SolverOutcome:
            duals = self.spec.dual_warm_start and o.lam_x is not None and o.lam_g is not None
            return self._run(o.u.ravel(), o.lam_x if duals else None,
                             o.lam_g if duals else None, p, lim0, t_start)

        return accept_with_reruns(out, self.spec, self.config, x0, lim0,
                                  lambda u: traj(u=u, theta=th, q=q), rerun, t_start)

    def _fallback(self, out: SolverOutcome, s0: np.ndarray,
                  lim0: ControlLimits) -> tuple[np.ndarray, str]:
        """(plan, name) replacing a failed solve (module docstring)."""
        if self.config.fallback == "brake":
            u, name = self._brake_plan(s0, lim0.u_min, lim0.u_max), "brake"
        elif self._prev_u is not None and np.all(np.isfinite(self._prev_u)):
            u, name = self._shifted(self._prev_u), "shifted_plan"
        elif np.all(np.isfinite(out.u)):
            u, name = out.u, "clipped_iterate"
        else:
            u, name = np.zeros((self.H, self.U)), "zero_plan"
        _log.warning("pMPC solver %s: %s (%d iterations); fallback %s",
                     self.config.solver, out.status, out.iterations, name)
        return u, name

    def _remember(self, u: np.ndarray, out: SolverOutcome, fallback: str | None) -> None:
        kept = fallback is None  # a fallback's plan has no multipliers of its own
        self._prev_lam_x, self._prev_lam_g = (out.lam_x, out.lam_g) if kept else (None, None)
        self._prev_u = u.copy()

    def plan_ahead(
        self, s_t: np.ndarray, u_t: np.ndarray, refs: np.ndarray, model_params: np.ndarray,
        n_inv: float = 0.0, var_ref: np.ndarray | None = None,
    ) -> tuple[np.ndarray, PMPCResult]:
        """One-step-ahead planning (Algorithm 1): while ``u_t`` is applied at the measured state
        ``s_t`` (2D,), predict s_hat_{t+1} = f_d(s_t, u_t) and plan from it. ``refs`` (H, R)
        are the references of s_hat_{t+2}..s_hat_{t+H+1}; ``n_inv``, ``var_ref`` as
        :meth:`solve`. Returns (s_hat_{t+1}, result); apply ``result.u0`` at t+1."""
        s_t = self._vector(s_t, (2 * self.D,), "s_t")
        u_t = self._vector(u_t, (self.U,), "u_t")
        model_params = self._vector(model_params, (self.P,), "model_params (theta)")
        if (np.all(np.isfinite(s_t)) and np.all(np.isfinite(u_t)) and
                np.all(np.isfinite(model_params))):
            s_next = np.asarray(self.f_d(s_t, u_t, self._params_dm(model_params))).ravel()
        else:
            s_next = np.full(2 * self.D, np.nan)
        return s_next, self.solve(s_next, refs, model_params, n_inv, var_ref=var_ref)

    # ------------------------------------------------------------------ internals
    def _shifted(self, u: np.ndarray) -> np.ndarray:
        return np.vstack([u[1:], u[-1:]])

    def _brake_plan(self, s0: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """``acceptance.brake_plan`` from the actuated velocities of s0 (2D,)."""
        v = s0[: self.D][self.layout.vel]
        return brake_plan(v, lo, hi, self.config.brake_dt, (self.H, self.U))

    def _result(self, u: np.ndarray, model_params: np.ndarray, q: np.ndarray,
                out: SolverOutcome, success: bool, fallback: str | None,
                timing: tuple[float, float]) -> PMPCResult:
        traj, th = self._trajectory_split, self._params_dm(model_params)
        args = (u.ravel(), q.copy())
        return PMPCResult(
            u=u, u0=u[0].copy(), status=out.status, success=success, fallback=fallback,
            iterations=out.iterations, solve_time_s=timing[0], solve_cpu_s=timing[1],
            solver=self.config.solver, converged=out.success,
            # evaluated on first access (csmbrl.control.plan): the cached theta DM, this solve's q
            trajectory_fn=lambda: traj(u=args[0], theta=th, q=args[1]))

    def _brake_invalid(self, s0: np.ndarray, model_params: np.ndarray, refs: np.ndarray,
                       n_inv: float, var_ref: np.ndarray, force_factor: float = 1.0) -> PMPCResult:
        H, U = self.H, self.U
        nan_h = np.full(H, np.nan)
        nan_hu = np.full((H, U), np.nan)
        u_min, u_max, Ks, Kt = nan_hu.copy(), nan_hu.copy(), nan_h.copy(), nan_hu.copy()
        beta = self.limits_config.beta_s
        # the tightest scaling Eq. 13 allows (the model or the state cannot be trusted), inside
        # the actuator's box also when the box does not contain 0
        lo = np.clip(beta * self.base_u_min, self.base_u_min, self.base_u_max)
        hi = np.clip(beta * self.base_u_max, self.base_u_min, self.base_u_max)
        u = self._brake_plan(s0, lo, hi)
        if np.all(np.isfinite(s0)) and math.isfinite(n_inv) and np.all(np.isfinite(var_ref)):
            lim0 = self.step_limits(s0, n_inv, var_ref, force_factor)
            u[0] = lim0.clip(u[0])
            u_min[0], u_max[0], Ks[0], Kt[0] = lim0.u_min, lim0.u_max, lim0.Ks, lim0.Kt
        else:
            u_min[0], u_max[0] = lo, hi
        bad = [n for n, a in (("state", s0), ("model_params (theta)", model_params),
                              ("refs", refs),
                              ("n_inv", np.array([n_inv])), ("var_ref", var_ref))
               if not np.all(np.isfinite(a))]
        status = "invalid_input: non-finite " + ", ".join(bad)
        _log.warning("pMPC: %s; braking fallback", status)
        self.reset()
        tr = {"states": np.full((H + 1, 2 * self.D), np.nan), "cost": math.nan, "Ks": Ks,
              "Kt": Kt, "u_min": u_min, "u_max": u_max, "sigma_p_norm": nan_h}
        return PMPCResult(
            u=u, u0=u[0].copy(), status=status, success=False, fallback="brake", iterations=0,
            solve_time_s=0.0, solver=self.config.solver, converged=False,
            trajectory_fn=lambda: tr)
