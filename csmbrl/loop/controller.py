"""The contact-safe controller of Algorithm 1, shared by the run loop and a robot driver.

Contents
--------
One object holds what a step of Algorithm 1 needs: the pMPC of Eq. 10 (built once with
:meth:`csmbrl.control.pmpc.PMPC.from_model`), the current model's weights theta, the limits of
Eqs. 11-14 and the policy of the untrained model.

Per control period
------------------
    s_t       = [mu(joint_angles, joint_velocities); 0]                     (2D,)  measured
    u_t       = act(s_t, refs)                              first control, planned from s_t
    s_hat_t+1, u_t+1 = plan_ahead(s_t, u_t, refs')          while u_t runs (Sec. IV-A.4):
              s_hat_{t+1} = f_d(s_t, u_t, theta) (Eq. 9), then u_{t+1} planned from it

``refs`` (H, R) are the references of s_hat_2 .. s_hat_{H+1} of the plan (Eq. 10), i.e. of the
states after u, u+1, ..., u+H-1 have run.

Untrained model
---------------
With no samples yet, a zero-data model predicts no effect of u, so the pMPC has no gradient;
``act`` then draws u uniformly inside the limits in force at the planning state (Ks, Kt from the
prior variance) from the ``rng`` it is given (solver status ``"random"``).

The limits' measure "prior" (``LimitsConfig.measure``) reads Sigma_p^0 = the current model's
``prior_variance()[layout.pos]`` (``var_ref``), passed to every evaluation of the limits and
every solve, the random controls' included.

Measured force (beyond the paper)
---------------------------------
With a :class:`csmbrl.control.force_safety.ForceSafetyConfig` that sets a threshold, the tool
force F measured at the planning time (``contact_force`` of :meth:`act` / :meth:`plan_ahead`)
gives kappa(F) (Eq. F1; rising by at most rho per step, Eq. F3), which tightens step 1's limits
of the plan (Eq. F2); :meth:`guard` applies the newest measurement, F_{t+1} and s_{t+1} at the
end of the period, to the planned u_{t+1} before it is sent: kappa = min(kappa of the plan,
kappa(F_{t+1})) and u_{t+1} projected onto those limits (docs/pmpc.md). Off by default.

Safety
------
Every control returned lies within the limits at the state it was planned from, the force
factor included (``PMPCResult.u0``'s contract; the random policy draws inside them). The loop
(:mod:`csmbrl.loop.mbrl`) and ``examples/robot_driver.py`` both drive this class.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import casadi as ca
import numpy as np

from csmbrl.control.force_safety import ForceSafetyConfig, force_factor, force_limits
from csmbrl.control.limits import ControlLimits, LimitsConfig, control_limits
from csmbrl.control.pmpc import PMPC, PMPCConfig, PMPCResult
from csmbrl.loop.config import MBRLConfig
from csmbrl.loop.tasks import Task
from csmbrl.model.dynamics import DynamicsModel

__all__ = ["ContactSafeController", "ControlStep"]


@dataclass(frozen=True)
class ControlStep:
    """One control and the limits in force for it (Eqs. 11-14 at the planning state).

    ``control``, ``u_min``, ``u_max``, ``Kt`` (U,); ``Ks``, ``sigma_p_norm`` floats;
    ``solve_time`` s (0 for random controls); ``solver_status`` ("random" for the untrained
    model's controls); ``success``; ``fallback`` (the pMPC's safe fallback was used);
    ``iterations``, ``solve_cpu_time`` s of the solve (0 for random controls); ``result`` the
    full pMPC solve (None for random controls); ``u_c`` (U,) the limits' centre (zeros without
    a compensation); ``force_factor`` kappa of the measured force (Eq. F1, 1 when off) the
    limits include; ``state`` (2D,) the planning state and ``model_limits`` the limits of
    Eqs. 11-14 there without the force factor (for :meth:`ContactSafeController.guard`)."""

    control: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    Ks: float
    Kt: np.ndarray
    sigma_p_norm: float
    solve_time: float
    solver_status: str
    success: bool
    fallback: bool
    iterations: int = 0
    solve_cpu_time: float = 0.0
    result: PMPCResult | None = None
    u_c: np.ndarray | None = None
    force_factor: float = 1.0
    state: np.ndarray | None = None
    model_limits: ControlLimits | None = None


class ContactSafeController:
    """Contact-safe pMPC controller (Algorithm 1) of a k-joint arm.

    Args:
        model: the dynamics model (trained or not); :meth:`set_model` swaps in a refit one.
        loss: stage loss l(s (2D,), ref (R,)) -> (1,) of Eq. 10.
        limits_config: the limits of Eqs. 11-14 with the base limits in control units.
        pmpc_config: horizon, solver and fallback settings (default ``PMPCConfig()``).
        loss_hessian: the loss's Gauss-Newton Hessian for the "sqp-gn" / "ipopt-gn" solvers
            (``Task.loss_hessian``; see ``PMPC.from_model``).
        compensation: u_c(mu (D,)) -> (U,), the centre of the limits (e.g.
            ``csmbrl.control.compensation.gravity_compensation``); None: centred on 0.
        force_safety: the measured-force factor (beyond the paper; default off).
    """

    def __init__(self, model: DynamicsModel, loss: ca.Function, limits_config: LimitsConfig,
                 pmpc_config: PMPCConfig | None = None,
                 loss_hessian: ca.Function | None = None,
                 compensation: ca.Function | None = None,
                 force_safety: ForceSafetyConfig | None = None) -> None:
        if not isinstance(model, DynamicsModel):
            raise TypeError(f"model must be a DynamicsModel, got {type(model).__name__}")
        self.layout = model.layout
        self.limits_config = limits_config
        # theta is an NLP parameter: the solver's f_d skips the derivatives in theta
        self.pmpc = PMPC.from_model(model, loss, limits_config, pmpc_config,
                                    loss_hessian=loss_hessian, compensation=compensation)
        self.compensation = compensation
        self.force_safety = force_safety if force_safety is not None else ForceSafetyConfig()
        self.pmpc.set_force_safety(self.force_safety)
        self._kappa_applied = 1.0  # kappa of the last control handed out (Eq. F3's memory)
        self.set_model(model)

    @classmethod
    def for_task(cls, task: Task, config: MBRLConfig,
                 model: DynamicsModel | None = None) -> ContactSafeController:
        """The controller a run of ``config`` on ``task`` uses: limits ``config.limits`` with the
        task's base limits (and the task's gamma_t unless ``config.limits.gamma_t`` is set),
        ``config.pmpc`` with the task's braking fallback u = -v / brake_dt (``Task.brake_dt``:
        dt x action_scale by default, the control that stops the joints in one step; 1 for the
        arms, whose control is delta(v) per step), ``model`` (default: an untrained
        ``DynamicsModel`` of ``config.model`` on the task's layout, seed ``config.seed``),
        with ``config.limits.compensation``, the task's ``Task.compensation`` as the limits'
        centre (ValueError when the task has none), and the measured-force factor
        ``config.force``."""
        assert task.layout is not None  # Task.__post_init__ sets it
        if model is None:
            model = DynamicsModel(task.layout, seed=config.seed, config=config.model)
        pmpc_config = replace(config.pmpc, brake_dt=task.brake_dt)
        limits = config.limits_config(task.u_min, task.u_max, task.gamma_t)
        compensation = None
        if config.limits.compensation:
            if task.compensation is None:
                raise ValueError(f"task {task.name} has no compensation to centre the limits on "
                                 "(Task.compensation); set compensation=false")
            compensation = task.compensation
        return cls(model, task.loss, limits, pmpc_config, task.loss_hessian, compensation,
                   config.force)

    # ------------------------------------------------------------------ model and state
    def set_model(self, model: DynamicsModel) -> None:
        """Use ``model``'s weights from now on (after a refit); same layout and settings as the
        model the pMPC was built with (the NLP's f_d is shared)."""
        if not isinstance(model, DynamicsModel) or model.layout != self.layout:
            raise ValueError(f"model must be a DynamicsModel of layout {self.layout}")
        self.model = model
        #: theta (P,), the model weights the pMPC and f_d are evaluated with
        self.model_params = model.parameters()
        #: Sigma_p^0 (n_pos,), the model's prior position variances (the limits' measure "prior")
        self.var_ref = np.asarray(model.prior_variance()[self.layout.pos], dtype=float)

    @property
    def trained(self) -> bool:
        """True once the model has been fitted (the pMPC plans; else random controls)."""
        return self.model.is_trained

    @property
    def horizon(self) -> int:
        """H, the plan's length in steps (Eq. 10): ``refs`` has H rows."""
        return self.pmpc.H

    def reset(self) -> None:
        """Start of a trial / of a robot run: forget the previous plan (warm start) and the
        force factor's memory (Eq. F3)."""
        self.pmpc.reset()
        self._kappa_applied = 1.0

    def state(self, joint_angles: np.ndarray, joint_velocities: np.ndarray) -> np.ndarray:
        """s = [sin theta; cos theta; theta_dot; 0] (2D,) of an arm's measurement (variance 0;
        the arm layout, ``StateLayout(k)``; other layouts: ``[layout.embed(x); 0]``)."""
        mu = self.layout.from_angles(np.asarray(joint_angles, float),
                                     np.asarray(joint_velocities, float))
        if not np.all(np.isfinite(mu)):
            raise ValueError(f"measurement gives a non-finite state: {mu}")
        return np.concatenate([mu, np.zeros_like(mu)])

    def limits_at(self, s: np.ndarray, n_samples: int = 0) -> ControlLimits:
        """Limits (Eqs. 11-14) at state ``s`` (2D,); baseline-2's r = 1/N with N = n_samples
        collected before the control is applied (N = 0 counts as 1); measure "prior" with the
        current model's Sigma_p^0 (``var_ref``)."""
        return control_limits(self.layout, self.limits_config, s, _n_inv(n_samples),
                              self.var_ref, self.compensation)

    def predict(self, s: np.ndarray, u: np.ndarray) -> np.ndarray:
        """s_hat_{t+1} = f_d(s_t, u_t, theta) (Eq. 9), (2D,)."""
        return self.pmpc.predict(s, u, self.model_params)

    # ------------------------------------------------------------------ planning
    def act(self, s: np.ndarray, refs: np.ndarray | None = None, *, n_samples: int = 0,
            rng: np.random.Generator | None = None,
            contact_force: float | None = None) -> ControlStep:
        """The control to apply at the state ``s`` (2D,) (measured, or s_hat predicted).

        Trained model: the pMPC's first control for ``refs`` (H, R), the references of the
        states after this control and the H - 1 next ones. Untrained model: a uniform draw
        from ``rng`` inside the limits at ``s`` (``refs`` unused). ``n_samples``: samples
        collected before this control runs (baseline-2's N). ``contact_force`` (N): the tool
        force measured last (None: none yet); with the force factor on, kappa(F) tightens the
        limits (Eq. F2)."""
        n_inv = _n_inv(n_samples)
        model_lim = control_limits(self.layout, self.limits_config, s, n_inv, self.var_ref,
                                   self.compensation)
        kappa = self._recovered(force_factor(self.force_safety, contact_force))
        self._kappa_applied = kappa
        lim = model_lim if kappa == 1.0 else \
            self.pmpc.step_limits(s, n_inv, self.var_ref, kappa)
        extra = {"force_factor": kappa, "state": np.array(s, dtype=float),
                 "model_limits": model_lim}
        if not self.trained:
            if rng is None:
                raise ValueError("the untrained model's policy draws random controls: pass rng")
            u = rng.uniform(lim.u_min, lim.u_max)
            return ControlStep(u, lim.u_min, lim.u_max, lim.Ks, lim.Kt, lim.sigma_p_norm, 0.0,
                               "random", True, False, u_c=_centre(lim), **extra)
        if refs is None:
            raise ValueError(f"a trained model plans: pass refs ({self.horizon}, R)")
        res = self.pmpc.solve(s, refs, self.model_params, n_inv=n_inv, var_ref=self.var_ref,
                              force_factor=kappa)
        # step 1's limits are the numpy ones at s the solve clipped u0 to (the same as
        # res.u_min[0] ...; those would evaluate the logged trajectory, csmbrl.control.plan)
        return ControlStep(np.asarray(res.u0, dtype=float).ravel(), lim.u_min, lim.u_max,
                           float(lim.Ks), np.asarray(lim.Kt, dtype=float), lim.sigma_p_norm,
                           float(res.solve_time_s), str(res.status), bool(res.success),
                           res.fallback is not None, int(res.iterations),
                           float(res.solve_cpu_s), res, _centre(lim), **extra)

    def plan_ahead(self, s_t: np.ndarray, u_t: np.ndarray, refs: np.ndarray | None = None, *,
                   n_samples: int = 0, rng: np.random.Generator | None = None,
                   contact_force: float | None = None) -> tuple[np.ndarray, ControlStep]:
        """One-step-ahead planning (Algorithm 1, Sec. IV-A.4): while ``u_t`` runs from the
        measured ``s_t``, predict s_hat_{t+1} = f_d(s_t, u_t) and plan u_{t+1} from it.
        ``refs`` (H, R): references of the states after u_{t+1} .. u_{t+H}; ``n_samples``:
        samples collected before u_{t+1} runs; ``contact_force`` (N): the force measured at
        s_t (:meth:`act`). Returns (s_hat_{t+1}, the step of u_{t+1})."""
        s_hat = self.predict(s_t, u_t)
        return s_hat, self.act(s_hat, refs, n_samples=n_samples, rng=rng,
                               contact_force=contact_force)

    def _recovered(self, kappa: float) -> float:
        """kappa_t = min(kappa(F), kappa_{t-1} + rho) (Eq. F3); kappa when the factor is off."""
        if not self.force_safety.enabled:
            return kappa
        return min(kappa, self._kappa_applied + self.force_safety.recovery)

    def guard(self, step: ControlStep, contact_force: float | None,
              s_measured: np.ndarray | None = None) -> ControlStep:
        """``step`` under the newest force measurement, just before its control is applied.

        kappa = min(step.force_factor, kappa(F)) (Eq. F1): when it is below the plan's, the
        control is projected onto the limits of Eq. F2 with that kappa, the braking
        translation taken from the measured velocities of ``s_measured`` (2D,) where given
        (else from the plan's state): the next speed is then either not raised or the slowest
        those limits allow. Otherwise ``step`` is returned unchanged. A NaN / negative force
        gives kappa = 0 (brake)."""
        kappa = min(step.force_factor, force_factor(self.force_safety, contact_force))
        if kappa >= step.force_factor:
            return step
        if step.state is None or step.model_limits is None:
            raise ValueError("guard needs a step made by act / plan_ahead (its state and the "
                             "limits of Eqs. 11-14 there)")
        pm = self.pmpc
        state = step.state if s_measured is None else np.asarray(s_measured, dtype=float)
        v = state[: self.layout.D][self.layout.vel]
        lim = force_limits(step.model_limits, kappa, v, pm.base_u_min, pm.base_u_max,
                           self.force_safety, self.force_safety.gamma_for(pm.config.brake_dt))
        self._kappa_applied = kappa
        return replace(step, control=lim.clip(step.control), u_min=lim.u_min, u_max=lim.u_max,
                       Ks=float(lim.Ks), Kt=np.asarray(lim.Kt, dtype=float), force_factor=kappa)


def _centre(lim: ControlLimits) -> np.ndarray:
    """u_c* (U,) of the limits, zeros where they are centred on 0."""
    return np.zeros_like(lim.u_min) if lim.u_c is None else np.asarray(lim.u_c, dtype=float)


def _n_inv(n_samples: Any) -> float:
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or \
            n_samples < 0:
        raise ValueError(f"n_samples must be an int >= 0, got {n_samples!r}")
    return 1.0 / max(int(n_samples), 1)
