"""Contact-safe MBRL, the paper's Algorithm 1, with one-step-ahead pMPC planning (Sec. IV-A.4).

For n = 1..N_trial: reset; observe s_1; plan u* from s_1; then for j = 1..L_step:
apply u_j = u*(1); predict s_hat_{j+1} = f_d(s_j, u_j) (Eq. 9); plan u* from s_hat_{j+1} (Eq. 10
with the limits of Eqs. 11-14 at the planned states); observe s_{j+1}; store (s_j, u_j, s_{j+1}).
At the end of each trial the trial's log is written (:mod:`csmbrl.results`), then the LGM-FF
model is retrained on all samples so far (hyperparameters included); a run killed during the
refit keeps the trial, and its resume recomputes the refit from the trial files.

Conventions (docs/design.md):

- the task observes the coordinates of its ``StateLayout`` (an arm: [theta; theta_dot]); the
  state is mu = layout.embed(x) (an arm: [sin theta; cos theta; theta_dot]) with variance 0,
  s = [mu; 0] (2D,); the control applied, and logged, lies in the limits in force, inside the
  task's box and the env's action space;
- **untrained model** (first trial, no samples): the controls are seeded uniformly random
  inside the limits in force at the planning state (Ks, Kt from the prior variance of
  s_hat_{j+1}), because a zero-data model predicts no effect of u and the pMPC has no gradient;
- settings: ``baseline-1`` (alpha_s = alpha_t = 0), ``baseline-2`` (||Sigma_p|| replaced by 1/N,
  N = samples collected so far, N = 0 counted as 1), ``contact-safe`` (the paper's method);
  ln alpha = None means alpha = 0 (that mechanism off);
- ||Sigma_p|| is built from the predicted variances of f_d, by default latent + noise
  (``MBRLConfig.variance``; "latent" is the paper's literal Eq. 6), the definition whose
  intervals were calibrated on held-out trials (docs/model.md);
- determinism and resume: every random draw of trial n comes from ``SeedSequence([seed, n])``,
  each retraining builds a fresh model from the seed and all samples, and the pMPC's warm start
  is cleared at every trial start, so trial n depends only on (seed, samples of trials < n).
  A resumed run retrains from the saved samples and gives the same results as an uninterrupted
  one;
- run folder: owned by one run at a time (csmbrl.runlock); a new run refuses a folder holding
  another run's trials unless ``overwrite``; ``resume`` with a larger ``n_trials`` extends a run.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from csmbrl.checks import is_int, is_real
from csmbrl.dynamics import DynamicsModel, StateLayout
from csmbrl.limits import LimitsConfig, control_limits
from csmbrl.pmpc import PMPC, PMPCConfig
from csmbrl.results import (
    TrialLog,
    load_trials,
    prepare_run_dir,
    save_trial,
    trial_summary,
    write_summary,
)
from csmbrl.runlock import RunLock
from csmbrl.tasks import Task

logger = logging.getLogger(__name__)

SETTINGS = ("baseline-1", "baseline-2", "contact-safe")
#: what the model's predicted variances hold (MBRLConfig.variance)
VARIANCES = ("latent", "latent+noise")
_MODES = {"baseline-1": "unsafe", "baseline-2": "global", "contact-safe": "model"}


def format_ln_alpha(v: float | None) -> str:
    """ln alpha as text: ``off`` for None (alpha = 0), else the number (``6``, ``6.5``)."""
    return "off" if v is None else f"{v:g}"


def _normalise_numbers(config: Any) -> None:
    """numpy scalars -> int / float in place (config.json is JSON; bools were refused before)."""
    for f in fields(config):
        v = getattr(config, f.name)
        if is_int(v):
            object.__setattr__(config, f.name, int(v))
        elif is_real(v):
            object.__setattr__(config, f.name, float(v))


@dataclass(frozen=True)
class MBRLConfig:
    """Settings of Algorithm 1 (paper Sec. V defaults for the simulated mixing task)."""

    #: N_trial, number of trials (Algorithm 1)
    n_trials: int = 12
    #: L_step, steps per trial (Algorithm 1); one step lasts the task's dt
    n_steps: int = 100
    #: H, pMPC horizon in steps (Eq. 10)
    horizon: int = 3
    #: M, Fastfood frequencies per output model (docs/design.md: F = 2M features)
    n_features: int = 65
    #: "baseline-1" | "baseline-2" | "contact-safe" (Sec. V-B.2)
    setting: str = "contact-safe"
    #: ln alpha_s of Eq. 14 (1/variance, log); None: alpha_s = 0, scaling off
    ln_alpha_s: float | None = 6.0
    #: ln alpha_t of Eq. 14 (1/variance, log); None: alpha_t = 0, translating off
    ln_alpha_t: float | None = 6.0
    #: beta_s, minimum scaling (dimensionless), Eq. 14
    beta_s: float = 0.3
    #: gamma_t, velocity sensitivity (control units per velocity unit; dimensionless for the arms,
    #: whose control is the velocity change per step), Eq. 14; None: the task's (Task.gamma_t:
    #: 0.2 for the arms, derived from the env by gym_task)
    gamma_t: float | None = None
    #: seed of the run: model features, environment resets, random first-trial controls
    seed: int = 0
    #: regression targets of the dynamics model: "delta" (x_{t+1} - x_t) or "absolute" (Eq. 1)
    targets: str = "delta"
    #: what the predicted variances (hence ||Sigma_p|| of Eqs. 13-14) hold: "latent+noise"
    #: (var f + sigma_n^2, the predictive variance of an observed next state, Eq. 1; the one
    #: whose intervals were calibrated on held-out trials, docs/model.md) or "latent" (var f,
    #: Eqs. 2 and 6, the paper's literal definition)
    variance: str = "latent+noise"
    #: NLP solver of the pMPC (a name of csmbrl.solvers.SOLVERS; PMPCConfig's default)
    solver: str = PMPCConfig.solver
    #: how the pMPC's NLP is built: "MX", "SX" (f_d expanded) or "compiled" (C code), PMPCConfig
    pmpc_variant: str = "MX"
    #: solver tolerance of the pMPC (PMPCConfig.tol)
    solver_tol: float = 1e-6
    #: c, the pMPC minimises c x cost (PMPCConfig.cost_scale): same minimiser; c ~ 100 suits
    #: losses in metres with SQP, whose first Hessian guess is the identity (docs/pmpc.md)
    cost_scale: float = 1.0
    #: wall-clock budget of one pMPC solve (s; PMPCConfig.time_budget_s), e.g. the control
    #: period dt; None: none (runs stay bit-reproducible whatever the machine's load)
    time_budget_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("n_trials", "n_steps", "horizon", "n_features"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if self.setting not in SETTINGS:
            raise ValueError(f"setting must be one of {SETTINGS}, got {self.setting!r}")
        for name in ("ln_alpha_s", "ln_alpha_t"):
            v = getattr(self, name)
            if v is not None and not (is_real(v) and math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number or None (off), got {v!r}")
        if not is_int(self.seed) or self.seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {self.seed!r}")
        _normalise_numbers(self)
        if self.pmpc_variant not in ("MX", "SX", "compiled"):
            raise ValueError(f"pmpc_variant must be MX, SX or compiled, got {self.pmpc_variant!r}")
        if self.targets not in ("delta", "absolute"):
            raise ValueError(f"targets must be 'delta' or 'absolute', got {self.targets!r}")
        if self.variance not in VARIANCES:
            raise ValueError(f"variance must be one of {VARIANCES}, got {self.variance!r}")
        # beta_s, gamma_t are checked by LimitsConfig
        self.limits_config(-0.2, 0.2)
        # solver, variant, tolerance and cost scale are checked by PMPCConfig
        PMPCConfig(solver=self.solver, variant=self.pmpc_variant, tol=self.solver_tol,
                   cost_scale=self.cost_scale, time_budget_s=self.time_budget_s)

    @property
    def setting_name(self) -> str:
        """Readable name of the setting, e.g. ``contact-safe(ln_as=6,ln_at=6)``."""
        if self.setting == "baseline-1":
            return "baseline-1"
        return (f"{self.setting}(ln_as={format_ln_alpha(self.ln_alpha_s)},"
                f"ln_at={format_ln_alpha(self.ln_alpha_t)})")

    def limits_config(
        self, u_min: float | Sequence[float], u_max: float | Sequence[float],
        gamma_t: float = 0.2,
    ) -> LimitsConfig:
        """LimitsConfig of this setting with the task's base limits (Eqs. 11-14) and, unless
        this config sets its own, the task's ``gamma_t``."""
        lo = u_min if np.isscalar(u_min) else tuple(u_min)  # type: ignore[arg-type]
        hi = u_max if np.isscalar(u_max) else tuple(u_max)  # type: ignore[arg-type]
        g = gamma_t if self.gamma_t is None else self.gamma_t
        common = {"u_min": lo, "u_max": hi, "beta_s": self.beta_s, "gamma_t": g}
        if self.setting == "baseline-1":
            return LimitsConfig.unsafe(**common)
        return LimitsConfig.from_log(
            self.ln_alpha_s, self.ln_alpha_t, mode=_MODES[self.setting], **common
        )


@dataclass(frozen=True)
class RunResult:
    """Outcome of :func:`run_mbrl`: one summary record per trial (see results.trial_summary)
    and the per-step logs of the trials run or loaded."""

    trials: list[dict[str, Any]]
    logs: list[TrialLog]
    wall_time_s: float


def _trial_rng(seed: int, trial: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(trial)]))


class _Loop:
    """State shared by the trials of one run (model, pMPC, samples)."""

    def __init__(self, task: Task, config: MBRLConfig) -> None:
        self.task, self.config = task, config
        assert task.layout is not None  # Task.__post_init__ sets it
        self.layout: StateLayout = task.layout
        self.limits = config.limits_config(task.u_min, task.u_max, task.gamma_t)
        self.model = self._new_model()
        self.fd = self.model.fd_function()
        # braking fallback u = -v / brake_dt in the task's control units (Task.brake_dt: for the
        # arms, whose control is delta(v) per step, dt * action_scale = 1 stops them in one step)
        pmpc_config = PMPCConfig(horizon=config.horizon, solver=config.solver,
                                 variant=config.pmpc_variant, tol=config.solver_tol,
                                 cost_scale=config.cost_scale, brake_dt=task.brake_dt,
                                 time_budget_s=config.time_budget_s)
        # theta is an NLP parameter: the solver's f_d skips the derivatives in theta
        self.pmpc = PMPC.from_model(self.model, task.loss, self.limits, pmpc_config,
                                    loss_hessian=task.loss_hessian)
        self.theta = self.model.parameters()
        self.samples: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def _new_model(self) -> DynamicsModel:
        return DynamicsModel(
            self.layout, n_features=self.config.n_features, seed=self.config.seed,
            targets=self.config.targets, include_noise=self.config.variance == "latent+noise",
        )

    @property
    def n_samples(self) -> int:
        return sum(s[0].shape[0] for s in self.samples)

    def add_samples(self, mu: np.ndarray, u: np.ndarray, mu_next: np.ndarray) -> None:
        self.samples.append((mu, u, mu_next))

    def retrain(self) -> float:
        """Fit a fresh model on all samples (Algorithm 1: trainLGM); returns seconds taken."""
        t0 = time.perf_counter()
        S = np.vstack([s[0] for s in self.samples])
        U = np.vstack([s[1] for s in self.samples])
        S1 = np.vstack([s[2] for s in self.samples])
        self.model = self._new_model()
        self.model.fit(S, U, S1)
        self.theta = self.model.parameters()
        return time.perf_counter() - t0

    def state(self, obs: np.ndarray) -> np.ndarray:
        """s = [mu; 0] (2D,) of an observation."""
        mu = self.task.state_mean(obs)
        return np.concatenate([mu, np.zeros_like(mu)])

    def predict(self, s: np.ndarray, u: np.ndarray) -> np.ndarray:
        """s_hat_{t+1} = f_d(s_t, u_t) (Eq. 9), numpy (2D,)."""
        return self.pmpc.predict(s, u, self.theta)

    def plan(self, s_plan: np.ndarray, step: int, env: Any, rng: np.random.Generator,
             trained: bool) -> dict[str, Any]:
        """Control u_step planned from ``s_plan`` (s_1 observed, or s_hat_step) and its log entry.

        Baseline-2's 1/N counts the samples collected before u_step is applied: those of the
        earlier trials plus ``step`` of this trial (N = 0 counts as 1).
        """
        n_inv = 1.0 / max(self.n_samples + step, 1)
        lim = control_limits(self.layout, self.limits, s_plan, n_inv)
        if not trained:
            u = rng.uniform(lim.u_min, lim.u_max)
            return {"control": u, "u_min": lim.u_min, "u_max": lim.u_max, "Ks": lim.Ks,
                    "Kt": lim.Kt, "sigma_p_norm": lim.sigma_p_norm, "solve_time": 0.0,
                    "solver_status": "random", "success": True, "fallback": False,
                    "iterations": 0, "solve_cpu_time": 0.0}
        H, dt = self.config.horizon, self.task.dt
        # the loss of Eq. 10 is on s_hat_2..s_hat_{H+1}: the states after u_step .. u_{step+H-1}
        refs = np.vstack([self.task.reference(env, (step + k + 1) * dt) for k in range(H)])
        res = self.pmpc.solve(s_plan, refs, self.theta, n_inv=n_inv)
        u = np.asarray(res.u0, dtype=float).ravel()
        return {"control": u, "u_min": np.asarray(res.u_min)[0], "u_max": np.asarray(res.u_max)[0],
                "Ks": float(np.ravel(res.Ks)[0]), "Kt": np.asarray(res.Kt).reshape(H, -1)[0],
                "sigma_p_norm": lim.sigma_p_norm, "solve_time": float(res.solve_time_s),
                "solver_status": str(res.status), "success": bool(res.success),
                "fallback": res.fallback is not None, "iterations": int(res.iterations),
                "solve_cpu_time": float(res.solve_cpu_s)}

    def _applied(self, u: np.ndarray, space: Any) -> tuple[np.ndarray, np.ndarray]:
        """(control, env action) actually applied. The limits in force lie in the task's box,
        itself inside the action space (Task.check_env), so the clip below changes nothing but
        round-off of the cast; if it ever changed more, the log keeps the applied control."""
        raw = self.task.action(u)
        action = np.clip(raw, space.low, space.high).astype(space.dtype)
        if np.any(np.abs(action - raw) > 1e-6 * np.maximum(1.0, np.abs(raw))):
            logger.warning("control %s left the action space; applied %s", u, action)
            return action.astype(float) / self.task.action_scale, action
        return u, action

    def run_trial(self, env: Any, trial: int, progress: tqdm | None) -> TrialLog:
        """One trial of Algorithm 1; returns its log and stores its samples."""
        cfg, dt = self.config, self.task.dt
        rng = _trial_rng(cfg.seed, trial)
        env_seed = int(rng.integers(2**31 - 1))
        trained = self.model.is_trained
        self.pmpc.reset()
        obs, _ = env.reset(seed=env_seed)
        s = self.state(obs)
        entry = self.plan(s, 0, env, rng, trained)  # u* from the observed s_1
        rows: list[dict[str, Any]] = []
        for j in range(cfg.n_steps):
            u, action = self._applied(entry["control"], env.action_space)
            obs_next, _, terminated, truncated, info = env.step(action)
            t_next = (j + 1) * dt
            s_hat = self.predict(s, u)
            # one-step-ahead (Sec. IV-A.4): u_{j+1} from s_hat_{j+1} (none after the last step)
            nxt = self.plan(s_hat, j + 1, env, rng, trained) if j + 1 < cfg.n_steps else entry
            s_next = self.state(obs_next)
            m = self.task.metrics(obs_next, info, self.task.reference(env, t_next))
            rows.append({**entry, "control": u, "time": j * dt, "state": s, "predicted_next": s_hat,
                         "observed_next": s_next, "tracking_error": float(m.tracking_error),
                         "contact_force": float(m.contact_force),
                         "joint_torque": _joint_torque(info, len(u)),
                         "ee_position": np.asarray(m.ee_position, float).reshape(3),
                         "ref_position": np.asarray(m.ref_position, float).reshape(3)})
            s, entry = s_next, nxt
            if progress is not None:
                progress.update(1)
            if (terminated or truncated) and j + 1 < cfg.n_steps:
                logger.warning("trial %d ended by the environment after %d of %d steps",
                               trial, j + 1, cfg.n_steps)
                break
        arrays = {name: np.asarray([r[name] for r in rows]) for name in rows[0]}
        arrays["success"] = arrays["success"].astype(bool)
        arrays["fallback"] = arrays["fallback"].astype(bool)
        D = self.layout.D
        self.add_samples(arrays["state"][:, :D], arrays["control"], arrays["observed_next"][:, :D])
        return TrialLog(trial=trial, arrays=arrays)


def _joint_torque(info: dict[str, Any], k: int) -> np.ndarray:
    """(k,) N m actuator torque of the step from ``info["joint_torque"]`` (the csmbrl arm envs);
    NaN for an env that reports none (e.g. a plain gymnasium env), never a made-up value."""
    if "joint_torque" not in info:
        return np.full(k, np.nan)
    tau = np.asarray(info["joint_torque"], dtype=float).reshape(-1)
    if tau.shape != (k,):
        raise ValueError(f"info['joint_torque'] has shape {tau.shape}, expected ({k},)")
    return tau


def run_config_dict(task: Task, config: MBRLConfig) -> dict[str, Any]:
    """What ``config.json`` of a run holds: the MBRL config, the task and its metadata."""
    assert task.layout is not None
    return {**asdict(config), "task": task.name, "dt": task.dt, "n_joints": task.n_joints,
            "u_min": task.u_min, "u_max": task.u_max, "action_scale": task.action_scale,
            "setting_name": config.setting_name,
            "gamma_t_used": config.limits_config(task.u_min, task.u_max, task.gamma_t).gamma_t,
            "brake_dt": task.brake_dt,
            "layout": {"kinds": list(task.layout.kinds), "actuated": list(task.layout.actuated)},
            **dict(task.metadata)}


def run_mbrl(
    task: Task,
    config: MBRLConfig,
    out_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = False,
    overwrite: bool = False,
) -> RunResult:
    """Run Algorithm 1 on ``task``; write each finished trial to ``out_dir`` when given.

    With ``resume`` the finished trials in ``out_dir`` are loaded, the model is retrained from
    their samples and the run continues with the next trial (same results as uninterrupted;
    a larger ``config.n_trials`` extends a run). ``overwrite`` replaces another run's trials in
    ``out_dir``. ``out_dir`` is locked for the run (``RunLockedError`` if another run owns it).
    Returns the per-trial summaries and logs of all trials (loaded and new).
    """
    if not isinstance(task, Task):
        raise TypeError(f"task must be a csmbrl.tasks.Task, got {type(task).__name__}")
    if not isinstance(config, MBRLConfig):
        raise TypeError(f"config must be an MBRLConfig, got {type(config).__name__}")
    if resume and out_dir is None:
        raise ValueError("resume needs an out_dir to resume from")
    if out_dir is None:
        return _run(task, config, None, False, progress, False)
    with RunLock(out_dir):
        return _run(task, config, out_dir, resume, progress, overwrite)


def _run(task: Task, config: MBRLConfig, out_dir: str | Path | None, resume: bool,
         progress: bool, overwrite: bool) -> RunResult:
    t0 = time.perf_counter()
    loop = _Loop(task, config)
    logs: list[TrialLog] = []
    start = 0
    if out_dir is not None:
        start = prepare_run_dir(out_dir, run_config_dict(task, config), resume, overwrite)
        if start:
            logs = load_trials(out_dir, range(start))
            D = loop.layout.D
            for log in logs:
                loop.add_samples(log["state"][:, :D], log["control"], log["observed_next"][:, :D])
            loop.retrain()
    if start >= config.n_trials:
        logger.info("run already complete (%d trials)", start)
    env = task.make_env(config.n_steps)
    try:
        task.check_env(env)
        total = (config.n_trials - start) * config.n_steps
        with tqdm(total=total, disable=not progress, desc=config.setting_name, unit="step",
                  leave=False) as bar:
            for trial in range(start, config.n_trials):
                t_trial = time.perf_counter()
                log = loop.run_trial(env, trial, bar)
                logs.append(log)
                if out_dir is not None:  # before the refit: a failed or killed refit keeps it
                    save_trial(out_dir, log)
                    write_summary(out_dir)
                train_s = loop.retrain()
                rec = trial_summary(log)
                logger.info("trial %d: error %.2f cm, top-5%% force %.2f N, train %.2f s, %.1f s",
                            trial + 1, rec["tracking_error_cm"], rec["top5_force_n"], train_s,
                            time.perf_counter() - t_trial)
    finally:
        env.close()
    return RunResult(trials=[trial_summary(log) for log in logs], logs=logs,
                     wall_time_s=time.perf_counter() - t0)
