"""Torque-controlled tasks that need a compensation to hold a pose (csmbrl.control.compensation).

Torque arms (``csmbrl.envs.torque_arm``, no gravcomp, motor box = the URDF effort limits):
``vertical_arm`` (the 2-DoF mixing arm in a vertical plane) and ``scooping_torque`` (the 4-DoF
scooping arm), loss l = sum_j (1 - cos(theta_j - theta_ref_j)), tracking error the frame's
position error (m), ``Task.compensation`` the URDF's gravity torque g(theta) by RNEA
(csmbrl.gravity), gamma_t = min_j effort_j / v_max_j by the paper's rule.
``scooping_scene_torque``: the scooping scene itself (bowls, particles, the paper's path and
loss) with ``ScoopingConfig(actuation="torque", gravity_compensation=False)``.

Pendulum hold (gymnasium's Pendulum-v1, theta = 0 upright, torque box [-2, 2] N m, dt = 0.05 s):

    theta_dot' = theta_dot + (3 g / (2 l) sin theta + 3 / (m l^2) u) dt,   m = l = 1, g = 10

so the torque that holds theta at rest is u_c = -(m g l / 2) sin theta = -5 mu_sin (the
feed-forward in closed form). The reference theta_ref = pi - 0.35 rad holds the pendulum 0.35
rad off hanging, which takes 5 sin 0.35 = 1.71 N m of the 2 N m box; limits centred on 0 and
scaled by Ks = beta_s = 0.3 allow 0.6 N m only, the pendulum then sags to asin(0.6 / 5) = 0.12
rad off hanging (docs/pmpc.md, "Centred limits").
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import casadi as ca
import gymnasium as gym
import numpy as np

from csmbrl.control.compensation import feedforward_compensation, gravity_compensation
from csmbrl.control.limits import PAPER_U_MAX, paper_gamma_t
from csmbrl.loop.tasks import StepMetrics, Task, gym_task, index_observer
from csmbrl.model.layout import StateLayout

__all__ = ["pendulum_hold_task", "pendulum_angle_loss", "pendulum_angle_metrics",
           "PendulumHangingStart", "torque_arm_task", "scooping_scene_task", "TORQUE_TASKS",
           "PENDULUM_HOLD_OFFSET",
           "PENDULUM_MGL_2"]

#: theta_ref = pi - 0.35 rad: 0.35 rad off hanging, holding torque 5 sin 0.35 = 1.71 N m < 2
PENDULUM_HOLD_OFFSET = 0.35
#: m g l / 2 of Pendulum-v1 (N m): m = 1 kg, l = 1 m, g = 10 m/s^2 (the env's defaults)
PENDULUM_MGL_2 = 5.0
#: Pendulum-v1's speed bound (rad/s, its observation space): gamma_t = 2 / 8 by the paper's rule
_VELOCITY_BOUND = 8.0
#: half-width of the hanging start (rad) drawn by the env's seeded generator
_START_SPREAD = 0.2


def _reference(env: gym.Env, t: float) -> np.ndarray:
    return np.array([math.pi - PENDULUM_HOLD_OFFSET])


def _observe(obs: np.ndarray) -> np.ndarray:
    """obs [cos, sin, theta_dot] -> x = [theta, theta_dot] (StateLayout(1))."""
    return np.array([math.atan2(obs[1], obs[0]), float(obs[2])])


def pendulum_angle_loss() -> ca.Function:
    """l(s (6,), ref (1,)) = 1 - cos(theta - theta_ref) = 1 - (cos th cos r + sin th sin r), a
    1-joint state [sin; cos; theta_dot; variances]."""
    s, ref = ca.SX.sym("s", 6), ca.SX.sym("ref", 1)
    return ca.Function("hold_loss", [s, ref], [1.0 - (s[1] * ca.cos(ref) + s[0] * ca.sin(ref))],
                       ["s", "ref"], ["l"])


def pendulum_angle_metrics(obs: np.ndarray, info: Mapping[str, Any],
                           ref: np.ndarray) -> StepMetrics:
    """Pendulum-v1's obs [cos, sin, theta_dot]: |theta - theta_ref| (rad), no contact force, tip
    and reference tip positions (m, unit length)."""
    theta = math.atan2(obs[1], obs[0])
    err = abs(math.remainder(theta - float(ref[0]), 2.0 * math.pi))
    tip = np.array([math.sin(theta), math.cos(theta), 0.0])
    ref_tip = np.array([math.sin(ref[0]), math.cos(ref[0]), 0.0])
    return StepMetrics(err, 0.0, tip, ref_tip)


class PendulumHangingStart(gym.Wrapper):
    """Pendulum-v1 reset to theta = pi +- 0.2 rad (hanging) at rest, drawn from the env's seeded
    generator (the env itself resets anywhere on the circle)."""

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(**kwargs)
        theta = math.pi + self.unwrapped.np_random.uniform(-_START_SPREAD, _START_SPREAD)
        self.unwrapped.state = np.array([theta, 0.0])  # type: ignore[attr-defined]
        return np.array([math.cos(theta), math.sin(theta), 0.0], dtype=np.float32), {}


def pendulum_hold_task() -> Task:
    """Pendulum-v1 held at theta_ref = pi - 0.35 rad (module docstring): torque box +-2 N m,
    gamma_t = 2 / 8, ``Task.compensation`` u_c = -(m g l / 2) sin theta."""
    layout = StateLayout(1)
    comp = feedforward_compensation(layout, lambda mu: -PENDULUM_MGL_2 * mu[layout.sin],
                                    name="pendulum_holding_torque")
    return gym_task("Pendulum-v1", pendulum_angle_loss(), _reference, _observe,
                    pendulum_angle_metrics, name="pendulum_hold", wrapper=PendulumHangingStart,
                    layout=layout, velocity_bound=_VELOCITY_BOUND, compensation=comp)


@dataclass(frozen=True)
class _TorqueArmFactory:
    """Picklable factory of a TorqueArmEnv that runs ``n_steps`` steps per trial."""

    config: Any

    def __call__(self, n_steps: int) -> gym.Env:
        from csmbrl.envs.torque_arm import TorqueArmEnv

        env = TorqueArmEnv(replace(self.config, max_episode_steps=n_steps))
        return gym.wrappers.TimeLimit(env, max_episode_steps=n_steps)


def _joint_loss(k: int) -> ca.Function:
    """l(s (6k,), ref (k,)) = sum_j 1 - cos(theta_j - ref_j) = sum_j 1 - (c c_r + s s_r)."""
    s, ref = ca.SX.sym("s", 6 * k), ca.SX.sym("ref", k)
    l_sum = ca.sum1(1.0 - (s[k:2 * k] * ca.cos(ref) + s[:k] * ca.sin(ref)))
    return ca.Function("joint_loss", [s, ref], [l_sum], ["s", "ref"], ["l"])


def _info_metrics(obs: np.ndarray, info: Mapping[str, Any], ref: np.ndarray) -> StepMetrics:
    return StepMetrics(float(info["tracking_error"]), float(info["contact_force"]),
                       np.asarray(info["ee_position"], float),
                       np.asarray(info["ref_position"], float))


@dataclass(frozen=True)
class _Hold:
    """Reference of a pose hold: theta_ref (k,) at every time."""

    target: tuple[float, ...]

    def __call__(self, env: gym.Env, t: float) -> np.ndarray:
        return np.asarray(self.target, dtype=float)


def torque_arm_task(config: Any, name: str) -> Task:
    """Task on ``TorqueArmEnv(config)`` (a :class:`csmbrl.envs.torque_arm.TorqueArmConfig`):
    torque box +-effort (N m), braking u = -gamma_t v, ``Task.compensation`` g(theta)."""
    from csmbrl.kinematics import load_robot

    robot = load_robot(config.robot)
    k = robot.nv
    layout = StateLayout(k)
    effort = np.asarray(robot.model.effortLimit, dtype=float)
    gamma_t = paper_gamma_t(-effort, effort, np.asarray(robot.model.velocityLimit, dtype=float))
    return Task(name=name, make_env=_TorqueArmFactory(config), n_joints=k, loss=_joint_loss(k),
                reference=_Hold(tuple(config.target)),
                observe=index_observer(range(k), range(k, 2 * k)), metrics=_info_metrics,
                dt=float(config.dt), u_min=tuple(-effort), u_max=tuple(effort), layout=layout,
                gamma_t=gamma_t, brake_dt=1.0 / gamma_t,
                compensation=gravity_compensation(robot, layout, gravity=config.gravity),
                metadata={"gravity": list(config.gravity), "target": list(config.target)})


@dataclass(frozen=True)
class _ScoopingSceneFactory:
    """``csmbrl/Scooping-v0`` with torque motors and no gravcomp, ``n_steps`` steps a trial."""

    n_particles: int | None

    def __call__(self, n_steps: int) -> gym.Env:
        from csmbrl.envs.scooping import ScoopingConfig

        extra = {} if self.n_particles is None else {"n_particles": self.n_particles}
        config = ScoopingConfig(max_episode_steps=n_steps, actuation="torque",
                                gravity_compensation=False, **extra)
        return gym.make("csmbrl/Scooping-v0", max_episode_steps=n_steps, config=config)


def _pose_reference(env: gym.Env, t: float) -> np.ndarray:
    """ref (12,) = [p_ref; vec(R_ref)] of the scene's reference pose at time t."""
    from csmbrl.control.losses import reference_vector

    position, rotation = env.unwrapped.reference(t)  # type: ignore[attr-defined]
    return reference_vector(position, rotation)


def scooping_scene_task(n_particles: int | None = None) -> Task:
    """The scooping scene (bowls, particles, the paper's scoop-and-pour path, loss Eq. 15 on
    ``spoon_bowl``) with torque motors (box = the URDF effort limits, N m) and no gravcomp;
    ``Task.compensation`` the URDF's gravity g(theta); dt = 0.2 s."""
    from csmbrl.control.losses import pose_loss, pose_loss_hessian
    from csmbrl.kinematics import load_robot

    robot = load_robot("scooping_arm")
    k = robot.nv
    layout = StateLayout(k)
    effort = np.asarray(robot.model.effortLimit, dtype=float)
    gamma_t = paper_gamma_t(-effort, effort, np.asarray(robot.model.velocityLimit, dtype=float))
    fk = robot.fk_from_sincos("spoon_bowl")
    return Task(name="scooping_scene_torque", make_env=_ScoopingSceneFactory(n_particles),
                n_joints=k, loss=pose_loss(fk, k), loss_hessian=pose_loss_hessian(fk, k),
                reference=_pose_reference, observe=index_observer(range(k), range(k, 2 * k)),
                metrics=_info_metrics, dt=0.2, u_min=tuple(-effort), u_max=tuple(effort),
                layout=layout, gamma_t=gamma_t, brake_dt=1.0 / gamma_t,
                compensation=gravity_compensation(robot, layout),
                metadata={"n_particles": n_particles, "actuation": "torque"})


def _registered(build: Any) -> Any:
    """make_task's signature: the torque tasks' box is the actuators', not +-u_max."""

    def task(n_particles: int | None = None, u_max: float = PAPER_U_MAX) -> Task:
        if n_particles is not None or u_max != PAPER_U_MAX:
            raise ValueError("the torque tasks have no particles and their control box is the "
                             "actuators' torque range: leave n_particles and u_max unset")
        return build()

    return task


def _scooping_scene(n_particles: int | None = None, u_max: float = PAPER_U_MAX) -> Task:
    if u_max != PAPER_U_MAX:
        raise ValueError("the torque tasks' control box is the actuators' torque range: leave "
                         "u_max unset")
    return scooping_scene_task(n_particles)


def _vertical_arm() -> Task:
    from csmbrl.envs.torque_arm import TorqueArmConfig

    return torque_arm_task(TorqueArmConfig.vertical_2dof(), "vertical_arm")


def _scooping_torque() -> Task:
    from csmbrl.envs.torque_arm import TorqueArmConfig

    return torque_arm_task(TorqueArmConfig.scooping_4dof(), "scooping_torque")


#: name -> builder with make_task's signature (csmbrl.loop.tasks.TASKS lists them)
TORQUE_TASKS: dict[str, Any] = {"pendulum_hold": _registered(pendulum_hold_task),
                                "vertical_arm": _registered(_vertical_arm),
                                "scooping_torque": _registered(_scooping_torque),
                                "scooping_scene_torque": _scooping_scene}
