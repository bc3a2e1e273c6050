"""Velocity-controlled arm in a MuJoCo scene, behind the gymnasium API (paper Sec. V-A).

Control (paper Sec. V-A, u = delta(theta_dot) / dt): the action u (k,) is a joint acceleration
(rad/s^2). Over one env step of length dt the commanded velocity ramps linearly,
v_cmd(t + s) = v_0 + u s for s in (0, dt]; MuJoCo velocity servos with a force limit track
v_cmd, so a contact that needs more than the limit slows the arm. The ramp starts from
v_0 = the measured joint velocity at the start of the step (``velocity_command="measured"``,
default): the next state then depends on the observed (theta, theta_dot) and u only, which is
what a model of s_{t+1} = f(s_t, u_t) can learn, and a blocked arm does not wind up a hidden
command that it releases later. ``velocity_command="integrated"`` starts from the previous
command instead (v_cmd += u dt per step, an integrator hidden from the observation).
v_cmd saturates at +-``max_velocity`` (the actuator's speed limit); the action itself is never
clipped: an action outside the Box, of the wrong shape, or non-finite raises ValueError.

Torque control (``actuation="torque"``, a scene option, off by default): the action is the
motor torque (k,) N m inside the URDF effort box, held over the step (no servo, no ramp).

Observation: [theta (k); theta_dot (k)] float64 (raw joint angles, not wrapped).
Info: ``contact_force`` (N): magnitude of the net contact force on the tool (stick / spoon),
averaged over the physics steps of the env step (a force sensor with a dt averaging window;
instantaneous granular contact forces are spiky); ``contact_force_peak`` (N) its maximum over
the step; ``sensor_force`` (3,) the force sensor at the tool mount, site frame, averaged the
same way; ``joint_torque`` (k,) (N m) the velocity servos' torque per joint (MuJoCo's
``actuator_force``), averaged the same way: net of gravity compensation, because a scene that
compensates gravity (scooping) has MuJoCo apply it as a passive joint force outside the servos,
as the paper's gravity-compensated arm reports its torques (Fig. 11-12); ``ee_position`` (3,),
``ee_rotation`` (3, 3) of the tool frame at the end of the step;
``ref_position`` (3,), ``ref_rotation`` (3, 3) the reference at that time; ``tracking_error``
(m) = ||ref_position - ee_position||; ``time`` (s) since reset; ``commanded_velocity`` (k,).

Reset: the arm at the reference's start pose, the particles in a settled pile. Settling
(``settle_time`` of simulated time with the arm held) runs once per (scene config, seed) and
its state is cached in memory; a reset without a seed reuses the last settled pile. MuJoCo is
deterministic on one thread, so the same seed gives bit-identical trajectories.

Instability (non-finite qpos/qvel, or MuJoCo's mjWARN_BADQACC, after which MuJoCo would
silently reset the state) raises ``SimulationUnstableError``.
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict
from dataclasses import fields, replace
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from csmbrl.envs.task_config import ArmTaskConfig, Reference, SceneParts, check_arm_config
from csmbrl.resources import robot_urdf

__all__ = ["ArmSceneEnv", "ArmTaskConfig", "SimulationUnstableError", "Reference",
           "SETTLED_CACHE_SIZE", "check_arm_config", "robot_urdf_path", "settled_cache_len"]


logger = logging.getLogger(__name__)

#: settled particle states kept per process (least recently used evicted): each holds a
#: scene's qpos/qvel/qacc_warmstart (~0.1 MB at 900 particles), one per (scene, seed) reset
SETTLED_CACHE_SIZE = 32
# (scene key, seed) -> (qpos, qvel, qacc_warmstart), oldest use first
_SETTLED: OrderedDict[tuple[Any, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = \
    OrderedDict()


def settled_cache_len() -> int:
    """Number of settled particle states held (at most :data:`SETTLED_CACHE_SIZE`)."""
    return len(_SETTLED)


class SimulationUnstableError(RuntimeError):
    """The MuJoCo simulation diverged (NaN/inf state or a bad-acceleration warning)."""


def robot_urdf_path(name: str) -> Path:
    """Path of the shipped ``robots/<name>.urdf`` (package data, csmbrl.resources)."""
    return robot_urdf(name)


class ArmSceneEnv(gym.Env):
    """Base of the task envs: a scene built by ``config.build()`` (the template method of
    :class:`~csmbrl.envs.task_config.ArmTaskConfig`), its joints, tool frame and reference.

    A subclass names its config class (``config_class``); keyword overrides replace fields of
    the config (unknown names raise ``TypeError``). :meth:`_scene_built` lets it keep what it
    needs of the built parts (e.g. its bowls).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    config_class: ClassVar[type[ArmTaskConfig]]

    def __init__(self, config: ArmTaskConfig | None = None, render_mode: str | None = None,
                 **overrides: Any) -> None:
        cls = self.config_class
        config = config if config is not None else cls()
        if not isinstance(config, cls):
            raise TypeError(f"config must be a {cls.__name__}, got {type(config).__name__}")
        unknown = set(overrides) - {f.name for f in fields(cls)}  # type: ignore[arg-type]
        if unknown:
            raise TypeError(f"unknown {type(self).__name__} options {sorted(unknown)}")
        config = replace(config, **overrides)  # type: ignore[type-var]
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = config
        parts = config.build()
        self._parts = parts
        self._scene_built(parts)
        model = parts.spec.compile()
        self.velocity_command = config.velocity_command
        n_sub = config.dt / model.opt.timestep
        if abs(n_sub - round(n_sub)) > 1e-9 or round(n_sub) < 1:
            raise ValueError(f"dt = {config.dt} s is not a multiple of the timestep "
                             f"{model.opt.timestep} s")
        self.model = model
        self.data = mujoco.MjData(model)
        self.dt = float(config.dt)
        self.n_substeps = int(round(n_sub))
        joints = list(config.joints)
        self.n_joints = len(joints)
        self.joint_names = joints
        self.frame_name = config.frame_name
        self.urdf_path = Path(config.urdf)
        self.max_episode_steps = int(config.max_episode_steps)
        self.max_acceleration = float(config.max_acceleration)
        self.max_velocity = float(config.max_velocity)
        self.render_mode = render_mode
        self._reference = parts.reference
        self._settle_time = float(config.settle_time)
        self._settle_iterations = int(config.sim.settle_iterations)
        self._scene_key = config
        self._render_size = (480, 640)
        self._renderer: mujoco.Renderer | None = None

        jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in joints]
        if min(jids) < 0:
            raise ValueError(f"scene lacks one of the joints {joints}")
        self._qadr = np.array([model.jnt_qposadr[j] for j in jids])
        self._vadr = np.array([model.jnt_dofadr[j] for j in jids])
        self._frame_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, self.frame_name)
        if self._frame_body < 0:
            raise ValueError(f"scene has no frame {self.frame_name!r}")
        tool_body = config.tool_body
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, tool_body) < 0:
            raise ValueError(f"scene has no tool body {tool_body!r}")
        self.tool_body = tool_body
        #: "velocity" (action = acceleration, servos) | "torque" (action = motor torque, N m)
        self.actuation = config.actuation
        kind = "motor" if self.actuation == "torque" else "velocity"
        self._act = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR,
                                                f"{j}_{kind}") for j in joints])
        if self._act.min() < 0:
            raise ValueError(f"scene lacks the {kind} actuators")
        self._contact_adr = model.sensor_adr[model.sensor("tool_contact").id]
        self._ft_adr = model.sensor_adr[model.sensor("tool_ft").id]
        self._particle_bodies = np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b)
             for b in parts.particle_bodies], dtype=int)
        # settling guards (see scene.add_bowl): collidable only while settling
        self._guards = np.array([i for i in range(model.ngeom)
                                 if "_guard" in (model.geom(i).name or "")], dtype=int)
        self._guard_contype = model.geom_contype[self._guards].copy()
        self._guard_conaffinity = model.geom_conaffinity[self._guards].copy()
        self._set_guards(False)

        k = self.n_joints
        high = np.full(k, self.max_acceleration)
        if self.actuation == "torque":  # the motors' box, the URDF effort limits
            high = model.actuator_ctrlrange[self._act, 1].copy()
        self.action_space = gym.spaces.Box(-high, high, dtype=np.float64)
        obs_high = np.concatenate([np.full(k, np.inf), np.full(k, np.inf)])
        self.observation_space = gym.spaces.Box(-obs_high, obs_high, dtype=np.float64)

        self._v_cmd = np.zeros(k)
        self._t0 = 0.0
        self._steps = 0
        self._pile_seed: int | None = None

    def _scene_built(self, parts: SceneParts) -> None:
        """Hook: keep what the subclass needs of the built scene (default: nothing)."""

    # ------------------------------------------------------------------ public API
    def reference(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Reference tool pose at time t (s) since reset: (position (3,), rotation (3, 3))."""
        if not math.isfinite(t):
            raise ValueError(f"reference time must be finite, got {t!r}")
        return self._reference.pose(float(t))

    def reference_joints(self, t: float) -> np.ndarray:
        """(k,) joint angles (rad) that put the tool exactly on the reference at time t (s)."""
        if not math.isfinite(t):
            raise ValueError(f"reference time must be finite, got {t!r}")
        return self._reference.joint_positions(float(t))

    @property
    def time(self) -> float:
        """Simulated time since the last reset (s)."""
        return self.data.time - self._t0

    def particle_positions(self) -> np.ndarray:
        """(N, 3) particle centres (m), world frame."""
        return self.data.xpos[self._particle_bodies].copy()

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Arm at the start pose, particles settled; returns (observation, info)."""
        super().reset(seed=seed)
        if seed is not None:
            if not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ValueError(f"seed must be an int >= 0, got {seed!r}")
            self._pile_seed = int(seed)
        elif self._pile_seed is None:
            self._pile_seed = int(self.np_random.integers(2**31 - 1))
        qpos, qvel, warmstart = self._settled_state(self._pile_seed)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = qpos
        self.data.qvel[:] = qvel
        # the solver's warm start of the settled pile: the first step then converges like
        # any other (a cold start needs more iterations for a deep pile)
        self.data.qacc_warmstart[:] = warmstart
        self.data.ctrl[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self._t0 = self.data.time
        self._v_cmd = np.zeros(self.n_joints)
        self._steps = 0
        force = np.linalg.norm(self.data.sensordata[self._contact_adr + 1:
                                                    self._contact_adr + 4])
        sensor = self.data.sensordata[self._ft_adr:self._ft_adr + 3].copy()
        return self._observation(), self._info(force, force, sensor,
                                               self.data.actuator_force[self._act])

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply the joint acceleration ``action`` (k,) rad/s^2 for dt seconds."""
        u = self._check_action(action)
        m, d = self.model, self.data
        if self.actuation == "torque":
            d.ctrl[self._act] = u  # held over the step
        if self.velocity_command == "measured":
            v0 = np.clip(d.qvel[self._vadr], -self.max_velocity, self.max_velocity)
        else:
            v0 = self._v_cmd.copy()
        force_sum, force_peak = 0.0, 0.0
        sensor_sum = np.zeros(3)
        torque_sum = np.zeros(self.n_joints)
        for j in range(1, self.n_substeps + 1):
            v = np.clip(v0 + u * (self.dt * j / self.n_substeps),
                        -self.max_velocity, self.max_velocity)
            if self.actuation != "torque":
                d.ctrl[self._act] = v
            mujoco.mj_step(m, d)
            f = math.sqrt(float(np.dot(d.sensordata[self._contact_adr + 1:self._contact_adr + 4],
                                       d.sensordata[self._contact_adr + 1:self._contact_adr + 4])))
            force_sum += f
            force_peak = max(force_peak, f)
            sensor_sum += d.sensordata[self._ft_adr:self._ft_adr + 3]
            # the servo torque mj_step applied over this physics step (from its start state)
            torque_sum += d.actuator_force[self._act]
        self._v_cmd = v
        self._check_stable()
        # mj_step leaves xpos/xmat at the pre-integration state; make poses match qpos
        mujoco.mj_kinematics(m, d)
        self._steps += 1
        info = self._info(force_sum / self.n_substeps, force_peak,
                          sensor_sum / self.n_substeps, torque_sum / self.n_substeps)
        reward = -info["tracking_error"]
        truncated = self._steps >= self.max_episode_steps
        return self._observation(), reward, False, truncated, info

    def render(self) -> np.ndarray | None:
        """(H, W, 3) uint8 image from the ``overview`` camera (render_mode="rgb_array")."""
        if self.render_mode is None:
            return None
        if self._renderer is None:
            h, w = self._render_size
            try:
                self._renderer = mujoco.Renderer(self.model, height=h, width=w)
            except mujoco.FatalError as exc:
                raise RuntimeError(
                    "no OpenGL context for offscreen rendering: set MUJOCO_GL=egl (or osmesa, "
                    "Debian package libosmesa6) before mujoco is imported") from exc
        self._renderer.update_scene(self.data, camera="overview")
        return self._renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ helpers
    def _check_action(self, action: Any) -> np.ndarray:
        try:
            u = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"action must be a numeric array, got {type(action).__name__}") \
                from exc
        if u.shape != (self.n_joints,):
            raise ValueError(f"action must have shape ({self.n_joints},), got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError(f"action must be finite, got {u}")
        if np.any(np.abs(u) > self.action_space.high):
            raise ValueError(f"action {u} outside the action box +-{self.action_space.high} "
                             f"({'N m' if self.actuation == 'torque' else 'rad/s^2'})")
        return u

    def _check_stable(self) -> None:
        d = self.data
        # MuJoCo resets the state itself after these warnings, which would hide the divergence
        w = mujoco.mjtWarning
        bad = {name: d.warning[code].number for name, code in (
            ("qacc", w.mjWARN_BADQACC), ("qvel", w.mjWARN_BADQVEL), ("qpos", w.mjWARN_BADQPOS))}
        if any(bad.values()) or not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            raise SimulationUnstableError(
                f"MuJoCo simulation unstable at t = {self.time:.3f} s (bad-state warnings "
                f"{bad}); reduce the timestep or the particle count")

    def _observation(self) -> np.ndarray:
        return np.concatenate([self.data.qpos[self._qadr], self.data.qvel[self._vadr]])

    def _info(self, force: float, peak: float, sensor: np.ndarray,
              torque: np.ndarray) -> dict[str, Any]:
        t = self.time
        ref_p, ref_r = self._reference.pose(t)
        ee_p = self.data.xpos[self._frame_body].copy()
        ee_r = self.data.xmat[self._frame_body].reshape(3, 3).copy()
        return {
            "contact_force": float(force),
            "contact_force_peak": float(peak),
            "sensor_force": np.asarray(sensor, dtype=float).copy(),
            "joint_torque": np.asarray(torque, dtype=float).copy(),
            "ee_position": ee_p,
            "ee_rotation": ee_r,
            "ref_position": ref_p,
            "ref_rotation": ref_r,
            "tracking_error": float(np.linalg.norm(ref_p - ee_p)),
            "time": float(t),
            "commanded_velocity": self._v_cmd.copy(),
        }

    def _set_guards(self, on: bool) -> None:
        self.model.geom_contype[self._guards] = self._guard_contype if on else 0
        self.model.geom_conaffinity[self._guards] = self._guard_conaffinity if on else 0

    def _hold_arm(self, q: np.ndarray) -> None:
        self.data.qpos[self._qadr] = q
        self.data.qvel[self._vadr] = 0.0

    def _settled_state(self, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        key = (self._scene_key, seed)
        if key not in _SETTLED:
            mujoco.mj_resetData(self.model, self.data)
            if len(self._particle_bodies):
                adr = self.model.jnt_qposadr[self.model.body_jntadr[self._particle_bodies]]
                start = np.asarray(self.config.particle_start(seed, self._parts), dtype=float)
                self.data.qpos[adr[:, None] + np.arange(3)] = start
                self.data.qpos[adr[:, None] + np.arange(3, 7)] = [1.0, 0.0, 0.0, 0.0]
            q0 = self._reference.joint_positions(0.0)
            self._hold_arm(q0)
            mujoco.mj_forward(self.model, self.data)
            n = int(round(self._settle_time / self.model.opt.timestep))
            self._set_guards(True)
            iterations = self.model.opt.iterations
            self.model.opt.iterations = self._settle_iterations
            try:
                for _ in range(n):
                    mujoco.mj_step(self.model, self.data)
                    self._hold_arm(q0)  # the arm is held still while the pile settles
            finally:
                self._set_guards(False)
                self.model.opt.iterations = iterations
            self._check_stable()
            _SETTLED[key] = (self.data.qpos.copy(), self.data.qvel.copy(),
                             self.data.qacc_warmstart.copy())
            logger.info("settled %d particles (seed %d) in %.2f s simulated",
                        len(self._particle_bodies), seed, self._settle_time)
            while len(_SETTLED) > SETTLED_CACHE_SIZE:
                _SETTLED.popitem(last=False)
        _SETTLED.move_to_end(key)
        return _SETTLED[key]
