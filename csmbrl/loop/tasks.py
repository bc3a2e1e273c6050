"""What Algorithm 1 needs to know about a task: an environment, how its observation maps to the
state of Eq. 9, the stage loss of Eq. 10 and the reference over time.

Task
----
:class:`Task` is the one object the MBRL loop (:func:`csmbrl.loop.mbrl.run_mbrl`) talks to. It
wraps any gymnasium environment with a ``Box`` action space:

- ``layout``: a :class:`csmbrl.model.layout.StateLayout` declaring the observed coordinates x
  (angle, plain position or velocity each) and which velocities the controls drive; default
  ``StateLayout(n_joints)``, the arm x = [theta; theta_dot] with every joint actuated;
- ``observe(obs) -> x (n_x,)``: the coordinates of the layout (angles in rad); the loop forms
  mu = layout.embed(x) (angles as sin/cos), variance 0 for an observed state. For an arm layout
  ``observe`` may also return the pair ``(theta (k,), theta_dot (k,))``;
- ``loss``: a ``casadi.Function`` l(s (2D,), ref (R,)) -> (1,), the stage loss of Eq. 10;
- ``reference(env, t) -> ref (R,)``: the reference at time t (s) from the trial start;
- ``metrics(obs, info, ref) -> StepMetrics``: tracking error, contact force and the end-effector
  and reference positions after a step, for the logs and figures.

Builders
--------
:func:`mixing_task` and :func:`scooping_task` build the paper's two tasks on the ``csmbrl``
MuJoCo environments; :func:`gym_task` builds one for any other gymnasium environment and
derives its limits, gamma_t and braking fallback from the env (docs/own_env.md, examples/).
"""

from __future__ import annotations

import importlib
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import casadi as ca
import gymnasium as gym
import numpy as np

from csmbrl.checks import is_real
from csmbrl.control.limits import PAPER_U_MAX, check_compensation, paper_gamma_t
from csmbrl.model.layout import StateLayout

logger = logging.getLogger(__name__)

#: the paper's gamma_t (Sec. V) for the arms: u_max / v_max = 0.2 rad/s per step / 1 rad/s
PAPER_GAMMA_T = 0.2


class StepMetrics(NamedTuple):
    """Quantities logged after each step: ``tracking_error`` (m for the arms, task units
    otherwise), ``contact_force`` (N), ``ee_position`` (3,) and ``ref_position`` (3,) (m)."""

    tracking_error: float
    contact_force: float
    ee_position: np.ndarray
    ref_position: np.ndarray


def index_observer(
    angle_indices: Sequence[int], velocity_indices: Sequence[int]
) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Observation map obs -> (obs[angle_indices], obs[velocity_indices]) for envs whose
    observation holds the joint angles (rad) and velocities (rad/s) directly."""
    a = np.asarray(angle_indices, dtype=int)
    v = np.asarray(velocity_indices, dtype=int)
    if a.ndim != 1 or a.size == 0 or a.shape != v.shape:
        raise ValueError(
            f"need as many angle as velocity indices (>= 1), got {a.tolist()} and {v.tolist()}"
        )

    def observe(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        o = np.asarray(obs, dtype=float).ravel()
        if max(a.max(), v.max()) >= o.size:
            raise ValueError(f"observation of size {o.size} has no entry {max(a.max(), v.max())}")
        return o[a].copy(), o[v].copy()

    return observe


@dataclass(frozen=True)
class Task:
    """A task for Algorithm 1 (see the module docstring for the callables' contracts)."""

    #: name used in results folders and configs (e.g. "mixing")
    name: str
    #: factory of a fresh environment that runs at least ``n_steps`` steps per episode;
    #: called once per run (and once per resumed run)
    make_env: Callable[[int], gym.Env]
    #: U, number of controls (= actuated joints k of an arm, whose state mean has D = 3k entries)
    n_joints: int
    #: stage loss l(s (2D,), ref (R,)) -> (1,) of Eq. 10
    loss: ca.Function
    #: ref (R,) at time t (s) from the trial start
    reference: Callable[[gym.Env, float], np.ndarray]
    #: obs -> x (n_x,), the coordinates of ``layout`` (or (theta (k,), theta_dot (k,)) for an arm)
    observe: Callable[[np.ndarray], Any]
    #: (obs, info, ref) -> StepMetrics after a step
    metrics: Callable[[np.ndarray, Mapping[str, Any], np.ndarray], StepMetrics]
    #: Delta t, the step interval (s)
    dt: float
    #: base control limits u_min, u_max (Eqs. 11-12), in control units (rad/s for the arms: the
    #: velocity change per step, see ``action_scale``)
    u_min: float | tuple[float, ...] = -PAPER_U_MAX
    u_max: float | tuple[float, ...] = PAPER_U_MAX
    #: the env's action = control * action_scale. The arms' control is the paper's
    #: u = delta(theta_dot) per step (rad/s) and their env action the acceleration (rad/s^2), so
    #: action_scale = 1/dt; other envs take the control as their action (1.0)
    action_scale: float = 1.0
    #: JSON-able facts stored in the run's config.json (e.g. bowl_center, bowl_radius for Fig. 9)
    metadata: Mapping[str, Any] = field(default_factory=dict)
    #: the state layout (Eq. 9) of the coordinates ``observe`` returns; None: StateLayout(n_joints)
    layout: StateLayout | None = None
    #: gamma_t of Eq. 14 (control units per velocity unit): the paper's rule is control bound /
    #: max velocity (``limits.paper_gamma_t``); 0.2 for the arms (Sec. V). MBRLConfig.gamma_t,
    #: when set, overrides it
    gamma_t: float = PAPER_GAMMA_T
    #: braking fallback of the pMPC: u = -v / brake_dt on the actuated velocities v, clipped into
    #: the limits (velocity units per control unit). None: dt * action_scale, the control that
    #: stops a velocity-controlled joint in one step (1 for the arms, u = delta(v) per step)
    brake_dt: float | None = None
    #: optional PSD curvature model of the loss, (s, ref) -> (2D, 2D), for the Gauss-Newton
    #: solvers (``PMPC(loss_hessian=...)``; the arms: ``losses.pose_loss_hessian``); None: the
    #: loss's exact Hessian, lifted to PSD
    loss_hessian: ca.Function | None = None
    #: u_c(mu (D,)) -> (U,), the compensation the limits are centred on under
    #: ``MBRLConfig.limits.compensation`` (csmbrl.control.compensation); None: the task has none
    compensation: ca.Function | None = None

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise ValueError("task name must be a non-empty string")
        if not isinstance(self.n_joints, int) or self.n_joints < 1:
            raise ValueError(f"n_joints must be a positive int, got {self.n_joints!r}")
        if not isinstance(self.loss, ca.Function):
            raise TypeError(f"loss must be a casadi.Function, got {type(self.loss).__name__}")
        if self.layout is None:
            object.__setattr__(self, "layout", StateLayout(self.n_joints))
        if not isinstance(self.layout, StateLayout):
            raise TypeError(f"layout must be a StateLayout, got {type(self.layout).__name__}")
        if self.layout.U != self.n_joints:
            raise ValueError(f"layout has {self.layout.U} actuated entries, the task "
                             f"{self.n_joints} controls")
        D = self.layout.D
        if self.loss.n_in() != 2 or self.loss.n_out() != 1:
            raise ValueError("loss must take (s, ref) and return the stage loss only")
        if self.loss.size1_in(0) * self.loss.size2_in(0) != 2 * D:
            raise ValueError(
                f"loss input s must have {2 * D} entries for {self.layout!r}, "
                f"got {self.loss.size_in(0)}"
            )
        if self.loss.numel_out(0) != 1:
            raise ValueError(f"loss output must be a scalar, got {self.loss.size_out(0)}")
        if not (isinstance(self.dt, (int, float)) and np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive number of seconds, got {self.dt!r}")
        lo = np.broadcast_to(np.asarray(self.u_min, dtype=float), (self.n_joints,))
        hi = np.broadcast_to(np.asarray(self.u_max, dtype=float), (self.n_joints,))
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise ValueError(f"need finite u_min < u_max, got {self.u_min}, {self.u_max}")
        if not (isinstance(self.action_scale, (int, float)) and np.isfinite(self.action_scale)
                and self.action_scale > 0):
            raise ValueError(f"action_scale must be a positive number, got {self.action_scale!r}")
        g = self.gamma_t
        if not is_real(g) or not (0 <= g < math.inf):
            raise ValueError(f"gamma_t must be a finite number >= 0, got {g!r}")
        object.__setattr__(self, "gamma_t", float(g))
        if self.brake_dt is None:
            object.__setattr__(self, "brake_dt", float(self.dt * self.action_scale))
        b = self.brake_dt
        if not is_real(b) or not (0 < b < math.inf):
            raise ValueError(f"brake_dt must be a finite number > 0, got {b!r}")
        object.__setattr__(self, "brake_dt", float(b))
        check_compensation(self.compensation, self.layout)

    def state_mean(self, obs: np.ndarray) -> np.ndarray:
        """mu (D,) of an observation: ``layout.embed(observe(obs))`` (or, for an arm's
        ``(theta, theta_dot)`` pair, ``layout.from_angles``); ValueError when not finite."""
        x = self.observe(obs)
        lay = self.layout
        assert lay is not None  # set in __post_init__
        if isinstance(x, tuple) and len(x) == 2:
            mu = lay.from_angles(np.asarray(x[0], float).ravel(), np.asarray(x[1], float).ravel())
        else:
            mu = lay.embed(np.asarray(x, dtype=float).ravel())
        if not np.all(np.isfinite(mu)):
            raise ValueError(f"task {self.name}: observation gives a non-finite state {mu}")
        return mu

    def action(self, control: np.ndarray) -> np.ndarray:
        """The env action (U,) of a control (U,): control * action_scale."""
        return np.asarray(control, dtype=float) * self.action_scale

    @property
    def ref_size(self) -> int:
        """R, the number of entries of a reference."""
        return int(self.loss.numel_in(1))

    def check_env(self, env: gym.Env) -> None:
        """Raise ValueError when ``env``'s action space cannot carry this task's controls."""
        space = env.action_space
        if not isinstance(space, gym.spaces.Box):
            raise ValueError(f"task {self.name}: need a Box action space, got {space}")
        if space.shape != (self.n_joints,):
            raise ValueError(
                f"task {self.name}: action shape {space.shape} != ({self.n_joints},) joints"
            )
        lo = self.action(np.broadcast_to(np.asarray(self.u_min, dtype=float), space.shape))
        hi = self.action(np.broadcast_to(np.asarray(self.u_max, dtype=float), space.shape))
        if np.any(lo < space.low) or np.any(hi > space.high):
            raise ValueError(
                f"task {self.name}: limits [{self.u_min}, {self.u_max}] x action_scale "
                f"{self.action_scale} exceed the action space [{space.low}, {space.high}]"
            )


@dataclass(frozen=True)
class _GymFactory:
    """Environment factory of :func:`gym_task`: ``gym.make`` with the trial length as limit."""

    env_id: str
    env_kwargs: Mapping[str, Any]
    wrapper: Callable[[gym.Env], gym.Env] | None

    def __call__(self, n_steps: int) -> gym.Env:
        env = gym.make(self.env_id, max_episode_steps=n_steps, **self.env_kwargs)
        return env if self.wrapper is None else self.wrapper(env)


def gym_task(
    env_id: str,
    loss: ca.Function,
    reference: Callable[[gym.Env, float], np.ndarray],
    observe: Callable[[np.ndarray], Any],
    metrics: Callable[[np.ndarray, Mapping[str, Any], np.ndarray], StepMetrics],
    dt: float | None = None,
    u_min: float | tuple[float, ...] | None = None,
    u_max: float | tuple[float, ...] | None = None,
    name: str | None = None,
    wrapper: Callable[[gym.Env], gym.Env] | None = None,
    *,
    layout: StateLayout | None = None,
    action_scale: float = 1.0,
    gamma_t: float | None = None,
    velocity_bound: float | Sequence[float] | None = None,
    brake_dt: float | None = None,
    compensation: ca.Function | None = None,
    **env_kwargs: Any,
) -> Task:
    """Task on any registered gymnasium environment with a 1-D Box action space.

    Units: the control u is the env action divided by ``action_scale`` (default 1: u is the
    action, e.g. a torque in N m). Defaults derived from the env:

    - ``dt``: ``env.unwrapped.dt``;
    - ``u_min``, ``u_max``: the action space's bounds / action_scale (the actuator's box; the
      limits in force never leave it, csmbrl.control.limits);
    - ``layout``: ``StateLayout(k)`` for k = the action size (an arm: ``observe`` returns
      (theta, theta_dot)); pass a general layout for anything else (docs/own_env.md);
    - ``gamma_t`` (Eq. 14): the paper's rule u_bound / v_max (``limits.paper_gamma_t``) with
      ``velocity_bound`` v_max of the actuated velocities (their unit, scalar or (U,)); without
      either, the arms' 0.2 is kept and a warning says so (its unit is then control units per
      velocity unit, rarely what an env needs);
    - ``brake_dt``: the pMPC's braking fallback u = -v / brake_dt becomes the damping
      u = -gamma_t v (brake_dt = 1 / gamma_t): it opposes every actuated velocity, reaches the
      control bound at v_max under the paper's rule and is clipped into the limits. With
      gamma_t = 0 there is no velocity scale to brake with: pass ``brake_dt``.

    ``compensation`` mu (D,) -> u_c (U,): ``Task.compensation``, the limits' centre when a run
    asks for it. ``wrapper`` (e.g. a ``gym.Wrapper`` class changing the reset) is applied to
    every env made; ``env_kwargs`` go to ``gym.make``.
    """
    if not (isinstance(action_scale, (int, float)) and math.isfinite(action_scale)
            and action_scale > 0):
        raise ValueError(f"action_scale must be a positive number, got {action_scale!r}")
    probe = gym.make(env_id, **env_kwargs)
    try:
        space = probe.action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"{env_id}: need a 1-D Box action space, got {space}")
        k = int(space.shape[0])
        if dt is None:
            dt = getattr(probe.unwrapped, "dt", None)
            if dt is None:
                raise ValueError(f"{env_id} has no unwrapped.dt; pass dt")
        scale = float(action_scale)
        lo = tuple(float(x) / scale for x in space.low) if u_min is None else u_min
        hi = tuple(float(x) / scale for x in space.high) if u_max is None else u_max
    finally:
        probe.close()
    meta: dict[str, Any] = {}
    if gamma_t is None:
        if velocity_bound is not None:
            gamma_t = paper_gamma_t(lo, hi, velocity_bound)
            meta["gamma_t_rule"] = "u_bound / velocity_bound"
        else:
            gamma_t = PAPER_GAMMA_T
            logger.warning("%s: gamma_t not given and no velocity_bound to derive it from "
                           "(paper: u_bound / v_max); using the arms' %g", env_id, gamma_t)
            meta["gamma_t_rule"] = "arm default (no velocity_bound)"
    if velocity_bound is not None:
        meta["velocity_bound"] = np.broadcast_to(
            np.asarray(velocity_bound, dtype=float), (k,)).tolist()
    if brake_dt is None:
        if gamma_t <= 0:
            raise ValueError(f"{env_id}: gamma_t = 0 gives no braking scale; pass brake_dt "
                             "(u = -v / brake_dt)")
        brake_dt = 1.0 / gamma_t
    return Task(
        name=name or env_id.replace("/", "_"),
        make_env=_GymFactory(env_id, env_kwargs, wrapper),
        n_joints=k,
        loss=loss,
        reference=reference,
        observe=observe,
        metrics=metrics,
        dt=float(dt),
        u_min=lo,
        u_max=hi,
        action_scale=scale,
        metadata=meta,
        layout=layout,
        gamma_t=float(gamma_t),
        brake_dt=float(brake_dt),
        compensation=compensation,
    )


def _arm_metrics(obs: np.ndarray, info: Mapping[str, Any], ref: np.ndarray) -> StepMetrics:
    """Metrics of the csmbrl arm envs, read from their step info (docs/design.md)."""
    return StepMetrics(float(info["tracking_error"]), float(info["contact_force"]),
                       np.asarray(info["ee_position"], float),
                       np.asarray(info["ref_position"], float))


def _arm_reference(env: gym.Env, t: float) -> np.ndarray:
    """ref (12,) = [p_ref; vec(R_ref)] of the env's reference pose at time t."""
    from csmbrl.control.losses import reference_vector

    position, rotation = env.unwrapped.reference(t)  # type: ignore[attr-defined]
    return reference_vector(position, rotation)


@dataclass(frozen=True)
class _ArmEnvFactory:
    """Picklable factory of a csmbrl arm env that runs ``n_steps`` steps per trial."""

    env_id: str
    #: "module:ConfigClass" of the env's config dataclass
    config_class: str
    n_particles: int | None

    def __call__(self, n_steps: int) -> gym.Env:
        overrides: dict[str, Any] = {"max_episode_steps": n_steps}
        if self.n_particles is not None:
            overrides["n_particles"] = self.n_particles
        # gym.make keeps max_episode_steps for its TimeLimit wrapper; the env's own episode
        # length is a field of its config, passed as the env's ``config`` keyword
        module, name = self.config_class.split(":")
        config = getattr(importlib.import_module(module), name)(**overrides)
        return gym.make(self.env_id, max_episode_steps=n_steps, config=config)




def _arm_task(name: str, env_id: str, config_class: str, robot: str, frame: str,
              n_particles: int | None, metadata: Mapping[str, Any], u_max: float) -> Task:
    from csmbrl.control.losses import pose_loss, pose_loss_hessian
    from csmbrl.kinematics import load_robot

    rob = load_robot(robot)
    k = rob.nv
    factory = _ArmEnvFactory(env_id, config_class, n_particles)
    probe = factory(1)
    try:
        dt = float(probe.unwrapped.dt)  # type: ignore[attr-defined]
    finally:
        probe.close()
    fk = rob.fk_from_sincos(frame)
    loss = pose_loss(fk, k)
    return Task(name=name, make_env=factory, n_joints=k, loss=loss,
                loss_hessian=pose_loss_hessian(fk, k),
                reference=_arm_reference, observe=index_observer(range(k), range(k, 2 * k)),
                metrics=_arm_metrics, dt=dt, u_min=-u_max, u_max=u_max, action_scale=1.0 / dt,
                metadata={"n_particles": n_particles, **metadata})


def mixing_task(n_particles: int | None = None, u_max: float = PAPER_U_MAX) -> Task:
    """The simulated bowl-mixing task (paper Sec. V-A) on ``csmbrl/Mixing-v0``: 2-DoF arm, stick
    tip tracking a 0.1 m circle, loss Eq. 15 on the ``stick_tip`` frame, limits +-u_max (rad/s per
    0.1 s step; the env's acceleration action is u / dt)."""
    from csmbrl.envs.mixing import MixingConfig

    cfg = MixingConfig() if n_particles is None else MixingConfig(n_particles=n_particles)
    meta = {"bowl_center": [cfg.bowl_center_x, 0.0], "bowl_radius": cfg.bowl_diameter / 2}
    return _arm_task("mixing", "csmbrl/Mixing-v0", "csmbrl.envs.mixing:MixingConfig",
                     "mixing_arm", "stick_tip", n_particles, meta, u_max)


def scooping_task(n_particles: int | None = None, u_max: float = PAPER_U_MAX) -> Task:
    """The scooping task (paper Sec. V-C) on ``csmbrl/Scooping-v0``: 4-DoF arm, spoon pose
    tracking (position and orientation, Eq. 15 on ``spoon_bowl``), limits +-u_max (rad/s per
    0.2 s step; the env's acceleration action is u / dt)."""
    return _arm_task("scooping", "csmbrl/Scooping-v0", "csmbrl.envs.scooping:ScoopingConfig",
                     "scooping_arm", "spoon_bowl", n_particles, {}, u_max)


@dataclass(frozen=True)
class _TorqueTask:
    """Builder of a task of csmbrl.loop.torque_tasks, imported on first use (it imports this)."""

    name: str

    def __call__(self, n_particles: int | None = None, u_max: float = PAPER_U_MAX) -> Task:
        from csmbrl.loop.torque_tasks import TORQUE_TASKS

        return TORQUE_TASKS[self.name](n_particles=n_particles, u_max=u_max)


#: the paper's tasks and the torque-controlled ones that need a compensation (torque_tasks)
TASKS: dict[str, Callable[..., Task]] = {
    "mixing": mixing_task, "scooping": scooping_task,
    **{n: _TorqueTask(n) for n in ("pendulum_hold", "vertical_arm", "scooping_torque",
                                    "scooping_scene_torque")}}


def make_task(name: str, n_particles: int | None = None, u_max: float = PAPER_U_MAX) -> Task:
    """Task by name: ``"mixing"`` or ``"scooping"``; base limits +-``u_max`` (rad/s per step)."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known: {sorted(TASKS)}")
    if n_particles is not None and (not isinstance(n_particles, int) or n_particles < 1):
        raise ValueError(f"n_particles must be a positive int, got {n_particles!r}")
    if not (isinstance(u_max, (int, float)) and math.isfinite(u_max) and u_max > 0):
        raise ValueError(f"u_max must be a positive number (rad/s per step), got {u_max!r}")
    return TASKS[name](n_particles=n_particles, u_max=float(u_max))


class EpisodeResult(NamedTuple):
    """One episode of :func:`random_actions`: mean and final tracking error (task units), the
    steps run (fewer than asked when the env terminated) and the largest |control| applied."""

    mean_error: float
    final_error: float
    n_steps: int
    max_abs_control: float


def random_actions(task: Task, n_steps: int, n_episodes: int, seed: int = 0) -> list[EpisodeResult]:
    """The random-action reference of the examples: per episode, controls drawn uniformly from
    the task's box [u_min, u_max] (what the loop's first trial does at zero variance), env
    resets seeded from ``SeedSequence([seed, episode])``."""
    for name, v in (("n_steps", n_steps), ("n_episodes", n_episodes)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    lo = np.broadcast_to(np.asarray(task.u_min, dtype=float), (task.n_joints,))
    hi = np.broadcast_to(np.asarray(task.u_max, dtype=float), (task.n_joints,))
    env = task.make_env(n_steps)
    out = []
    try:
        task.check_env(env)
        for ep in range(n_episodes):
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), ep]))
            env.reset(seed=int(rng.integers(2**31 - 1)))
            errors, umax = [], 0.0
            for j in range(n_steps):
                u = rng.uniform(lo, hi)
                obs, _, terminated, truncated, info = env.step(
                    task.action(u).astype(env.action_space.dtype))
                ref = task.reference(env, (j + 1) * task.dt)
                errors.append(float(task.metrics(obs, info, ref).tracking_error))
                umax = max(umax, float(np.max(np.abs(u))))
                if terminated or truncated:
                    break
            out.append(EpisodeResult(float(np.mean(errors)), errors[-1], len(errors), umax))
    finally:
        env.close()
    return out
