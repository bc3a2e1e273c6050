"""Scene configs of the arm tasks and the one recipe that builds a scene from them.

:meth:`ArmTaskConfig.build` is a template method: every arm scene is its scene file
(``models/<task>.xml``: ground, lights, camera, bowls, default classes) with the robot attached
from its URDF, the bowls made to the config's sizes, a particle pile poured into the first bowl,
a velocity servo per joint and the tool's force and contact sensors, in that order, with the
solver and contact settings of ``config.sim`` applied last to the whole scene
(:meth:`SimulationConfig.apply`, the one place they are set). A task config (``MixingConfig``,
``ScoopingConfig``) supplies only what differs between tasks, through the hooks

- ``bowls(kin)``: the bowls by body name, the particles' bowl first;
- ``make_reference(kin, bowls)``: the tool reference;
- ``prepare_robot(spec)``: changes to the robot bodies (gravity compensation, tool-only
  collisions), applied before anything else is added;
- ``camera_target(bowls)``, ``start_keepout()``: where the camera looks and the particles'
  keep-out radius around the tool's start position;

and the class constants ``robot_name``, ``scene_name``, ``particle_mass``, ``joints``,
``frame_name``, ``tool_body`` and ``mount_body``. The env (:class:`csmbrl.envs.base.ArmSceneEnv`)
reads the rest of what it needs (dt, limits, servo, settling) from the config's fields.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol

import mujoco
import numpy as np

from csmbrl.checks import is_real
from csmbrl.envs.references import FrameKinematics
from csmbrl.envs.scene import (
    BowlConfig,
    ParticleConfig,
    add_bowl,
    add_motor_actuators,
    add_particles,
    add_tool_sensors,
    add_velocity_actuators,
    aim_camera,
    attach_arm,
    lattice_height,
    load_scene_spec,
    load_urdf_spec,
    particle_lattice,
)
from csmbrl.envs.simulation import SimulationConfig
from csmbrl.resources import robot_urdf, scene_mjcf

__all__ = ["ArmTaskConfig", "Reference", "SceneParts", "check_arm_config"]

class Reference(Protocol):
    """A task reference: pose of the tool frame and joint angles at time t (s)."""

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), rotation (3, 3)) at time t."""
        ...

    def joint_positions(self, t: float) -> np.ndarray:
        """(k,) joint angles that reach the reference at time t."""
        ...


@dataclass(frozen=True)
class SceneParts:
    """What :meth:`ArmTaskConfig.build` made: the spec (not compiled), the reference, the bowls
    by body name (the particles' bowl first) and the particles' body names."""

    spec: mujoco.MjSpec
    reference: Reference
    bowls: Mapping[str, BowlConfig]
    particle_bodies: tuple[str, ...]

    @property
    def pile_bowl(self) -> BowlConfig:
        """The bowl the particles are poured into."""
        return next(iter(self.bowls.values()))


class ArmTaskConfig:
    """Mixin of the task configs (frozen dataclasses with the fields annotated here): the URDF,
    the scene file, the particle set and the scene recipe :meth:`build` (module docstring)."""

    robot_name: ClassVar[str]
    scene_name: ClassVar[str]  # the shipped scene file models/<scene_name>.xml
    particle_mass: ClassVar[float]  # kg per particle when total_mass is None
    joints: ClassVar[tuple[str, ...]]  # actuated joints, in action order
    frame_name: ClassVar[str]  # tool frame of the reference and of ee_position
    tool_body: ClassVar[str]  # body whose subtree's contact force is the tool force
    mount_body: ClassVar[str]  # body at whose origin the F/T sensor sits
    # fields of the dataclasses that use the mixin (annotations only: not fields here)
    urdf_path: str
    scene_path: str
    n_particles: int
    particle_diameter: float
    total_mass: float | None
    particle_friction: float
    dt: float
    max_episode_steps: int
    max_acceleration: float
    max_velocity: float
    velocity_command: str
    kv: float
    force_limit: float
    settle_time: float
    sim: SimulationConfig
    #: "velocity" (the paper's servos, every scene's default) | "torque" (motors, the URDF
    #: effort box; a field of the configs that offer it, e.g. ScoopingConfig)
    actuation: str = "velocity"

    @property
    def urdf(self) -> Path:
        """Resolved URDF path: ``urdf_path``, or the shipped robots/<robot_name>.urdf."""
        return Path(self.urdf_path) if self.urdf_path else robot_urdf(self.robot_name)

    @property
    def scene(self) -> Path:
        """Resolved scene file: ``scene_path``, or the shipped models/<scene_name>.xml."""
        return Path(self.scene_path) if self.scene_path else scene_mjcf(self.scene_name)

    @property
    def particles(self) -> ParticleConfig:
        """The particle set; total mass ``particle_mass`` x N unless ``total_mass`` is given."""
        total = self.total_mass
        if total is None:
            total = self.particle_mass * max(self.n_particles, 1)
        return ParticleConfig(self.n_particles, self.particle_diameter, total,
                              self.particle_friction)

    # ------------------------------------------------------------------ the template method
    def build(self, seed: int = 0) -> SceneParts:
        """The task's scene as an MjSpec (particles at their unsettled start of ``seed``)."""
        kin = FrameKinematics(self.urdf, list(self.joints), self.frame_name)
        bowls = dict(self.bowls(kin))
        if not bowls:
            raise ValueError("a task scene needs at least one bowl")
        reference = self.make_reference(kin, bowls)
        arm = load_urdf_spec(self.urdf)
        self.prepare_robot(arm)  # before anything else exists: robot bodies only
        spec = load_scene_spec(self.scene)
        attach_arm(spec, arm)
        spec.modelname = self.urdf.stem  # the compiled scene is named after its robot
        aim_camera(spec, "overview", self.camera_target(bowls))
        for i, (name, bowl) in enumerate(bowls.items()):
            guard = 0.0
            if i == 0:  # the guard ring keeps the poured pile in while it settles
                guard = lattice_height(self.n_particles, bowl, self.particle_diameter) \
                    + self.particle_diameter - bowl.wall_height
            add_bowl(spec, name, bowl, guard_height=max(guard, 0.0))
        parts = SceneParts(spec, reference, bowls,
                           tuple(f"particle{i}" for i in range(self.n_particles)))
        add_particles(spec, self.particle_start(seed, parts), self.particles)
        if self.actuation == "torque":
            add_motor_actuators(spec, list(self.joints))
        else:
            add_velocity_actuators(spec, list(self.joints), self.kv, self.force_limit)
        add_tool_sensors(spec, self.mount_body, self.tool_body)
        # solver options and every contact setting, in one place
        self.sim.apply(spec, [f"{b}_geom" for b in parts.particle_bodies])
        return parts

    def particle_start(self, seed: int, parts: SceneParts) -> np.ndarray:
        """(N, 3) unsettled particle centres of ``seed``: the lattice in the pile bowl, keeping
        ``start_keepout()`` (m) clear around the tool frame's start position."""
        keepout = self.start_keepout()
        start = parts.reference.pose(0.0)[0]
        return particle_lattice(self.n_particles, parts.pile_bowl, self.particle_diameter,
                                np.random.default_rng(seed),
                                exclude_xy=start[:2] if keepout > 0 else None,
                                exclude_radius=keepout)

    # ------------------------------------------------------------------ hooks
    def bowls(self, kin: FrameKinematics) -> Mapping[str, BowlConfig]:
        """The scene's bowls by body name, the particles' bowl first."""
        raise NotImplementedError

    def make_reference(self, kin: FrameKinematics, bowls: Mapping[str, BowlConfig]
                       ) -> Reference:
        """The tool reference."""
        raise NotImplementedError

    def prepare_robot(self, spec: mujoco.MjSpec) -> None:
        """Change the robot of a freshly loaded URDF spec, before it joins the scene (default:
        nothing)."""

    def camera_target(self, bowls: Mapping[str, BowlConfig]) -> np.ndarray:
        """(3,) point the ``overview`` camera looks at (default: above the first bowl)."""
        return next(iter(bowls.values())).center + np.array([0.0, 0.0, 0.15])

    def start_keepout(self) -> float:
        """Radius (m) around the tool's start position kept free of particles (default 0)."""
        return 0.0


def check_arm_config(config: Any, positive: tuple[str, ...]) -> None:
    """Checks shared by the task configs: ``velocity_command``, ``total_mass`` (None or > 0),
    the particle fields (``config.particles``), ``sim``, ``max_episode_steps`` and the fields
    named in ``positive`` (> 0)."""
    if config.velocity_command not in ("measured", "integrated"):
        raise ValueError("velocity_command must be 'measured' or 'integrated', got "
                         f"{config.velocity_command!r}")
    mass = config.total_mass
    if mass is not None and not (is_real(mass) and math.isfinite(mass)
                                 and mass > 0):
        raise ValueError(f"total_mass must be None or positive, got {mass!r}")
    config.particles  # noqa: B018  (validates the particle fields)
    for name in positive:
        v = getattr(config, name)
        if not (is_real(v) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive finite number, got {v!r}")
    if not isinstance(config.max_episode_steps, int) or config.max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be an int >= 1, got "
                         f"{config.max_episode_steps!r}")
    if not isinstance(config.sim, SimulationConfig):
        raise TypeError("sim must be a SimulationConfig")
