"""A torque-controlled arm from its URDF with no gravity compensation (``TorqueArmEnv``).

Scene: the robot of a URDF alone (MuJoCo's URDF import, :func:`csmbrl.envs.scene.load_urdf_spec`),
one motor actuator per joint whose torque box is the URDF effort limit (N m), ``gravcomp = 0`` on
every body, contacts off (the arm moves in free space). The env holds a pose:

    obs = [theta (k,); theta_dot (k,)],   action = tau (k,) N m in [-effort, effort],
    tracking_error = ||p(theta) - p(theta_ref)|| (m) of ``frame`` after the step.

Presets (:meth:`TorqueArmConfig.vertical_2dof`, :meth:`TorqueArmConfig.scooping_4dof`):

- the 2-DoF mixing arm in a vertical plane: its joints turn about z, so gravity
  (0, -9.81, 0) m/s^2 lies in the plane of motion, the same as the arm mounted on a wall; it
  starts hanging (theta = (-pi/2, 0), pointing along -y) and holds theta_ref = (0, 0), stretched
  horizontally, where the gravity torque is largest (4.4 N m at joint1, 1.2 N m at joint2);
- the 4-DoF scooping arm (gravity -z) without MuJoCo's gravcomp, from q = 0 to a raised pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from csmbrl.envs.scene import load_urdf_spec
from csmbrl.kinematics import load_robot

__all__ = ["TorqueArmConfig", "TorqueArmEnv"]


def _vector(value: Any, n: int, name: str) -> tuple[float, ...]:
    arr = np.asarray(value, dtype=float).ravel()
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be {n} finite numbers, got {value!r}")
    return tuple(float(x) for x in arr)


@dataclass(frozen=True)
class TorqueArmConfig:
    """Settings of :class:`TorqueArmEnv`; see the presets for the demonstrations."""

    #: robot name or URDF path (csmbrl.kinematics.load_robot)
    robot: str = "mixing_arm"
    #: frame whose position the tracking error measures
    frame: str = "stick_tip"
    #: g0 (3,), gravity in the URDF's world frame (m/s^2)
    gravity: tuple[float, ...] = (0.0, -9.81, 0.0)
    #: theta_0 (k,), start pose (rad), plus a uniform +-start_spread per joint
    start: tuple[float, ...] = (0.0, 0.0)
    #: theta_ref (k,), the pose to hold (rad)
    target: tuple[float, ...] = (0.0, 0.0)
    #: half-width of the uniform start perturbation (rad)
    start_spread: float = 0.05
    #: Delta t, env step (s)
    dt: float = 0.05
    #: h, MuJoCo physics step (s); dt / h physics steps per env step
    timestep: float = 0.002
    #: viscous joint damping (N m s / rad) added to the URDF's, 0: none
    damping: float = 1.0
    #: steps per episode (gymnasium truncation)
    max_episode_steps: int = 100

    def __post_init__(self) -> None:
        robot = load_robot(self.robot)
        k = robot.nv
        for name in ("start", "target"):
            object.__setattr__(self, name, _vector(getattr(self, name), k, name))
        object.__setattr__(self, "gravity", _vector(self.gravity, 3, "gravity"))
        for name in ("dt", "timestep"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")
        if abs(self.dt / self.timestep - round(self.dt / self.timestep)) > 1e-9:
            raise ValueError(f"dt {self.dt} must be a multiple of timestep {self.timestep}")
        for name in ("start_spread", "damping"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not isinstance(self.max_episode_steps, int) or self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be an int >= 1, got "
                             f"{self.max_episode_steps!r}")
        robot.frame_id(self.frame)  # ValueError naming close matches

    @classmethod
    def vertical_2dof(cls, **kwargs: Any) -> TorqueArmConfig:
        """The 2-DoF mixing arm in a vertical plane (module docstring)."""
        return cls(**kwargs)

    @classmethod
    def scooping_4dof(cls, **kwargs: Any) -> TorqueArmConfig:
        """The 4-DoF scooping arm under gravity -z without gravcomp: q = 0 to a raised pose."""
        base = {"robot": "scooping_arm", "frame": "spoon_bowl", "gravity": (0.0, 0.0, -9.81),
                "start": (0.0, -0.6, 0.9, -0.3), "target": (0.0, -0.6, 0.9, -0.3)}
        return cls(**{**base, **kwargs})


class TorqueArmEnv(gym.Env):
    """Torque-controlled arm holding a pose (module docstring); ``config`` a TorqueArmConfig."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, config: TorqueArmConfig | None = None) -> None:
        self.config = config if config is not None else TorqueArmConfig()
        cfg = self.config
        self.robot = load_robot(cfg.robot)
        k = self.robot.nv
        spec = load_urdf_spec(self.robot.urdf_path)
        spec.option.gravity = list(cfg.gravity)
        spec.option.timestep = cfg.timestep
        spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        effort = np.asarray(self.robot.model.effortLimit, dtype=float)
        for body in spec.worldbody.find_all(mujoco.mjtObj.mjOBJ_BODY):
            body.gravcomp = 0.0
        for j, name in enumerate(self.robot.joint_names):
            act = spec.add_actuator(name=f"{name}_motor", target=name,
                                    trntype=mujoco.mjtTrn.mjTRN_JOINT)
            act.set_to_motor()
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.ctrlrange = [-effort[j], effort[j]]
            spec.joint(name).damping = spec.joint(name).damping + cfg.damping
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self._qpos = np.array([self.model.joint(n).qposadr[0] for n in self.robot.joint_names])
        self._qvel = np.array([self.model.joint(n).dofadr[0] for n in self.robot.joint_names])
        self._n_sub = int(round(cfg.dt / cfg.timestep))
        self.dt = cfg.dt
        self.effort = effort
        self.action_space = gym.spaces.Box(-effort, effort, dtype=np.float64)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2 * k,), dtype=np.float64)
        self.ref_position = self.robot.forward_kinematics(
            cfg.frame, self.robot.configuration(np.asarray(cfg.target)))[0]

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.data.qpos[self._qpos], self.data.qvel[self._qvel]])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        spread = self.config.start_spread
        self.data.qpos[self._qpos] = np.asarray(self.config.start) + self.np_random.uniform(
            -spread, spread, self.robot.nv)
        mujoco.mj_forward(self.model, self.data)
        return self._obs(), {}

    def set_state(self, theta: np.ndarray, theta_dot: np.ndarray) -> None:
        """Put the joints at ``theta`` (k,) rad with velocities ``theta_dot`` (k,) rad/s."""
        k = self.robot.nv
        self.data.qpos[self._qpos] = _vector(theta, k, "theta")
        self.data.qvel[self._qvel] = _vector(theta_dot, k, "theta_dot")
        mujoco.mj_forward(self.model, self.data)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        tau = np.clip(np.asarray(action, dtype=float).ravel(), -self.effort, self.effort)
        self.data.ctrl[:] = tau
        for _ in range(self._n_sub):
            mujoco.mj_step(self.model, self.data)
        obs = self._obs()
        theta = obs[: self.robot.nv]
        ee = self.robot.forward_kinematics(self.config.frame, self.robot.configuration(theta))[0]
        err = float(np.linalg.norm(ee - self.ref_position))
        info = {"tracking_error": err, "contact_force": 0.0, "ee_position": ee,
                "ref_position": self.ref_position.copy(),
                "joint_torque": np.asarray(self.data.actuator_force, dtype=float).copy()}
        return obs, -err, False, False, info
