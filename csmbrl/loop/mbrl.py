"""Contact-safe MBRL, the paper's Algorithm 1, with one-step-ahead pMPC planning (Sec. IV-A.4).

Algorithm
---------
For n = 1..N_trial: reset; observe s_1; plan u* from s_1; then for j = 1..L_step:
apply u_j = u*(1); predict s_hat_{j+1} = f_d(s_j, u_j) (Eq. 9); plan u* from s_hat_{j+1} (Eq. 10
with the limits of Eqs. 11-14 at the planned states); observe s_{j+1}; store (s_j, u_j, s_{j+1}).
At the end of each trial the trial's log is written (:mod:`csmbrl.loop.results`), then the LGM-FF
model is retrained on all samples so far (hyperparameters included); a run killed during the
refit keeps the trial, and its resume recomputes the refit from the trial files.

Conventions
-----------
Those of docs/design.md:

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
  intervals were calibrated on held-out trials (docs/model.md).

Determinism and resume
----------------------
Every random draw of trial n comes from ``SeedSequence([seed, n])``, each retraining builds a
fresh model from the seed and all samples, and the pMPC's warm start is cleared at every trial
start, so trial n depends only on (seed, samples of trials < n). A resumed run retrains from
the saved samples and gives the same results as an uninterrupted one.

Run folder
----------
Owned by one run at a time (csmbrl.loop.runlock); a new run refuses a folder holding another
run's trials unless ``overwrite``; ``resume`` with a larger ``n_trials`` extends a run.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from csmbrl.checks import is_int
from csmbrl.control.pmpc import PMPCConfig
from csmbrl.loop.config import FLAT_KEYS, SETTINGS, MBRLConfig, format_ln_alpha
from csmbrl.loop.controller import ContactSafeController, ControlStep
from csmbrl.loop.results import (
    StepRecord,
    TrialLog,
    load_trials,
    prepare_run_dir,
    record_environment,
    save_trial,
    trial_summary,
    write_summary,
)
from csmbrl.loop.runlock import RunLock
from csmbrl.loop.tasks import Task
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.layout import StateLayout

__all__ = ["SETTINGS", "MBRLConfig", "RunResult", "format_ln_alpha", "run_config_dict",
           "run_mbrl", "upgrade_run_config"]

logger = logging.getLogger(__name__)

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
    """State shared by the trials of one run (controller, samples)."""

    def __init__(self, task: Task, config: MBRLConfig) -> None:
        self.task, self.config = task, config
        assert task.layout is not None  # Task.__post_init__ sets it
        self.layout: StateLayout = task.layout
        self.controller = ContactSafeController.for_task(task, config, self._new_model())
        self.samples: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def _new_model(self) -> DynamicsModel:
        return DynamicsModel(self.layout, seed=self.config.seed, config=self.config.model)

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
        model = self._new_model()
        model.fit(S, U, S1)
        self.controller.set_model(model)
        return time.perf_counter() - t0

    def state(self, obs: np.ndarray) -> np.ndarray:
        """s = [mu; 0] (2D,) of an observation."""
        mu = self.task.state_mean(obs)
        return np.concatenate([mu, np.zeros_like(mu)])

    def refs(self, env: Any, step: int) -> np.ndarray | None:
        """References (H, R) of a plan for u_step: the loss of Eq. 10 is on s_hat_2..s_hat_{H+1},
        the states after u_step .. u_{step+H-1}; None while the model is untrained (no plan)."""
        if not self.controller.trained:
            return None
        H, dt = self.controller.horizon, self.task.dt
        return np.vstack([self.task.reference(env, (step + k + 1) * dt) for k in range(H)])

    def plan(self, s_plan: np.ndarray, step: int, env: Any,
             rng: np.random.Generator) -> ControlStep:
        """u_step planned from ``s_plan`` (s_1 observed, or s_hat_step). Baseline-2's N counts
        the samples collected before u_step is applied: those of the earlier trials plus
        ``step`` of this trial (N = 0 counts as 1). No force is measured before the first
        step (kappa = 1)."""
        return self.controller.act(s_plan, self.refs(env, step),
                                   n_samples=self.n_samples + step, rng=rng)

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
        self.controller.reset()
        obs, _ = env.reset(seed=env_seed)
        s = self.state(obs)
        step = self.plan(s, 0, env, rng)  # u* from the observed s_1
        force_at_s: float | None = None  # measured force at s (none before the first step)
        rows: list[StepRecord] = []
        for j in range(cfg.n_steps):
            u, action = self._applied(step.control, env.action_space)
            obs_next, _, terminated, truncated, info = env.step(action)
            t_next = (j + 1) * dt
            # one-step-ahead (Sec. IV-A.4): u_{j+1} from s_hat_{j+1} (none after the last step)
            # the force measured at s_j is what a robot knows while it plans (force_at_s)
            if j + 1 < cfg.n_steps:
                s_hat, nxt = self.controller.plan_ahead(
                    s, u, self.refs(env, j + 1), n_samples=self.n_samples + j + 1, rng=rng,
                    contact_force=force_at_s)
            else:
                s_hat, nxt = self.controller.predict(s, u), step
            s_next = self.state(obs_next)
            m = self.task.metrics(obs_next, info, self.task.reference(env, t_next))
            rows.append(StepRecord(
                time=j * dt, state=s, control=u, u_min=step.u_min, u_max=step.u_max,
                Ks=step.Ks, Kt=step.Kt, sigma_p_norm=step.sigma_p_norm, predicted_next=s_hat,
                observed_next=s_next, tracking_error=float(m.tracking_error),
                contact_force=float(m.contact_force), joint_torque=_joint_torque(info, len(u)),
                ee_position=np.asarray(m.ee_position, float).reshape(3),
                ref_position=np.asarray(m.ref_position, float).reshape(3),
                solve_time=step.solve_time, solver_status=step.solver_status,
                success=step.success, fallback=step.fallback,
                solve_cpu_time=step.solve_cpu_time, iterations=step.iterations,
                u_c=np.zeros_like(u) if step.u_c is None else step.u_c,
                force_factor=step.force_factor))
            # the newest force, measured after u_j, acts on u_{j+1} before it is applied
            force_at_s = float(m.contact_force)
            s, step = s_next, self.controller.guard(nxt, force_at_s, s_next)
            if progress is not None:
                progress.update(1)
            if (terminated or truncated) and j + 1 < cfg.n_steps:
                logger.warning("trial %d ended by the environment after %d of %d steps",
                               trial, j + 1, cfg.n_steps)
                break
        log = TrialLog.from_steps(trial, rows)
        D = self.layout.D
        self.add_samples(log["state"][:, :D], log["control"], log["observed_next"][:, :D])
        return log


def _joint_torque(info: dict[str, Any], k: int) -> np.ndarray:
    """(k,) N m actuator torque of the step from ``info["joint_torque"]`` (the csmbrl arm envs);
    NaN for an env that reports none (e.g. a plain gymnasium env), never a made-up value."""
    if "joint_torque" not in info:
        return np.full(k, np.nan)
    tau = np.asarray(info["joint_torque"], dtype=float).reshape(-1)
    if tau.shape != (k,):
        raise ValueError(f"info['joint_torque'] has shape {tau.shape}, expected ({k},)")
    return tau


def _pmpc_config(task: Task, config: MBRLConfig) -> PMPCConfig:
    """The run's PMPCConfig (as ContactSafeController.for_task builds it): the braking fallback
    u = -v / brake_dt in the task's control units (``Task.brake_dt``)."""
    return replace(config.pmpc, brake_dt=task.brake_dt)


def _task_facts(task: Task, config: MBRLConfig) -> dict[str, Any]:
    assert task.layout is not None
    return {"task": task.name, "dt": task.dt, "n_joints": task.n_joints, "u_min": task.u_min,
            "u_max": task.u_max, "action_scale": task.action_scale,
            "gamma_t_used": config.limits_config(task.u_min, task.u_max, task.gamma_t).gamma_t,
            "brake_dt": task.brake_dt,
            "layout": {"kinds": list(task.layout.kinds), "actuated": list(task.layout.actuated)},
            **dict(task.metadata)}


def run_config_dict(task: Task, config: MBRLConfig) -> dict[str, Any]:
    """What ``config.json`` of a run holds: the nested MBRL config (``MBRLConfig.to_dict``, with
    the pMPC settings as used), ``setting_name``, and the task's facts at the top level (``task``
    name, ``dt``, ``n_joints``, base limits ``u_min``/``u_max``, ``action_scale``,
    ``gamma_t_used``, ``brake_dt``, ``layout``, metadata)."""
    cfg = replace(config, pmpc=_pmpc_config(task, config)).to_dict()
    cfg.pop("task")  # the task settings are in the facts (name, n_particles, u_max)
    return {**cfg, "setting_name": config.setting_name, **_task_facts(task, config)}


def upgrade_run_config(stored: dict[str, Any]) -> dict[str, Any]:
    """A stored ``config.json`` in the current form: the flat form of files written before the
    configs were composed (``horizon``, ``n_features``, ``pmpc_variant`` ... at the top level)
    and nested files missing fields added since (their defaults) read as today's nested form.
    The task facts are kept as stored; facts added since that an older run's settings imply are
    filled in (``brake_dt`` = dt x action_scale, ``gamma_t_used`` = its gamma_t, the arm
    ``layout`` of its n_joints); the pMPC's ``brake_dt`` is the one the loop used."""
    config = MBRLConfig.from_dict(stored)
    config_keys = (set(config.to_dict()) - {"task"}) | set(FLAT_KEYS) | {"setting_name"}
    facts = {k: v for k, v in stored.items() if k not in config_keys}
    if "dt" in facts:
        facts.setdefault("brake_dt", float(facts["dt"]) * float(facts.get("action_scale", 1.0)))
        config = replace(config, pmpc=replace(config.pmpc, brake_dt=float(facts["brake_dt"])))
    if config.limits.gamma_t is not None:
        facts.setdefault("gamma_t_used", config.limits.gamma_t)
    if is_int(facts.get("n_joints")) and "layout" not in facts:
        arm = StateLayout(int(facts["n_joints"]))
        facts["layout"] = {"kinds": list(arm.kinds), "actuated": list(arm.actuated)}
    cfg = config.to_dict()
    cfg.pop("task")
    return {**cfg, "setting_name": config.setting_name, **facts}


def run_mbrl(
    task: Task | None,
    config: MBRLConfig,
    out_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = False,
    overwrite: bool = False,
) -> RunResult:
    """Run Algorithm 1 on ``task`` (None: the task ``config.task`` names); write each finished
    trial to ``out_dir`` when given.

    With ``resume`` the finished trials in ``out_dir`` are loaded, the model is retrained from
    their samples and the run continues with the next trial (same results as uninterrupted;
    a larger ``config.n_trials`` extends a run). ``overwrite`` replaces another run's trials in
    ``out_dir``. ``out_dir`` is locked for the run (``RunLockedError`` if another run owns it).
    Returns the per-trial summaries and logs of all trials (loaded and new).
    """
    if not isinstance(config, MBRLConfig):
        raise TypeError(f"config must be an MBRLConfig, got {type(config).__name__}")
    if task is None:
        if config.task is None:
            raise ValueError("run_mbrl needs a Task or config.task (TaskSettings)")
        task = config.task.make()
    elif not isinstance(task, Task):
        raise TypeError(f"task must be a csmbrl.loop.tasks.Task, got {type(task).__name__}")
    elif config.task is not None:
        raise ValueError("give the task either as a Task object or as config.task, not both")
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
        start = prepare_run_dir(out_dir, run_config_dict(task, config), resume, overwrite,
                                upgrade=upgrade_run_config)
        if start < config.n_trials:  # this session writes trials: record what it ran on
            record_environment(out_dir, start)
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
