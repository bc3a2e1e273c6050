"""Bowl mixing with the 2-DoF arm (paper Sec. V-A): ``csmbrl/Mixing-v0``.

Scene (built by :meth:`MixingConfig.build` from ``models/mixing.xml`` and
``robots/mixing_arm.urdf`` with MjSpec): the planar arm (joints ``joint1``, ``joint2`` about z)
with its 0.5 m stick, a fixed bowl of 0.24 m inner diameter centred 0.45 m from the base along x,
filled with 900 spheres of 0.03 m (9 kg in all), a force sensor at ``ft_sensor`` and the net
contact force on the stick.

Resolution of the paper's geometry (decisions, all parameters of :class:`MixingConfig`):

- 900 spheres of 0.03 m occupy N pi d^3 / 6 = 0.0127 m^3; poured at the random loose packing
  fraction 0.58 into a 0.24 m bowl they form a pile h = 0.0127 / (0.58 pi 0.12^2) = 0.48 m
  deep, not a shallow layer. The bowl is therefore a deep cylinder: its floor lies
  ``tip_clearance`` = 0.04 m below the stick tip (more than one particle diameter, so particles
  pass under the tip and the stick never reaches the bottom), and its wall height is
  ``fill_ratio`` x pile height, capped ``rim_clearance`` = 0.03 m below the arm's mounting frame.
  The stick is immersed over most of its length, as in a pot of dense ingredients.
- The bowl centre is the point 0.45 m from the base along x (reachable; the circle of 0.1 m
  diameter around it keeps the tip 0.40 - 0.50 m from the base, well inside the arm's annulus
  0.05 - 0.65 m).
- The reference is a counter-clockwise circle at the stick-tip height, starting at +x of the
  centre; the start pose is its inverse kinematics at t = 0 (elbow branch theta_2 > 0).
- Actuators: velocity servos, kv = 20 Nm s/rad, force limit 20 Nm per joint (HEBI X8-class peak
  torque), so stirring the pile costs a measurable fraction of the available torque.
- Particle/stick friction 0.5 (food-like), contact solref (0.02 s, 1).
- Particle mass 10 g (9 kg / 900) for any ``n_particles`` unless ``total_mass`` is given, so a
  small test count is the same material, not 9 kg of heavier spheres.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import ClassVar

import mujoco
import numpy as np

from csmbrl.checks import is_real
from csmbrl.envs.base import ArmSceneEnv
from csmbrl.envs.references import CircleReference, FrameKinematics
from csmbrl.envs.scene import (
    BowlConfig,
    check_bowl_holds,
    collide_tool_only,
    pile_height,
)
from csmbrl.envs.simulation import SimulationConfig
from csmbrl.envs.task_config import ArmTaskConfig, SceneParts, check_arm_config

__all__ = ["MixingConfig", "MixingEnv", "build_mixing_spec"]

JOINTS = ("joint1", "joint2")
FRAME = "stick_tip"
MOUNT = "ft_sensor"  # the arm's sensor frame; the stick hangs from it
STICK = "stick"  # tool body: its origin coincides with ft_sensor (robots/mixing_arm.urdf)


@dataclass(frozen=True)
class MixingConfig(ArmTaskConfig):
    """Mixing task settings; defaults from the paper, Sec. V-A."""

    n_particles: int = 900  # N, spheres in the bowl
    particle_diameter: float = 0.03  # m
    total_mass: float | None = None  # kg, all particles; None = 0.01 kg each (9 kg / 900)
    particle_friction: float = 0.5  # sliding friction coefficient
    bowl_diameter: float = 0.24  # m, inner diameter
    bowl_center_x: float = 0.45  # m, bowl centre along x from the arm base
    tip_clearance: float = 0.04  # m, stick tip to bowl floor (the stick never touches it)
    fill_ratio: float = 1.1  # wall height / settled pile height
    rim_clearance: float = 0.03  # m, minimum gap from wall top to the arm's mounting frame
    wall_height: float = 0.0  # m above the floor; 0 = fill_ratio x pile height (auto)
    circle_diameter: float = 0.1  # m, reference circle diameter (Sec. V-A)
    period: float = 5.0  # s, reference period (Sec. V-A: 5 s in simulation)
    dt: float = 0.1  # s, env step interval (Sec. V-A)
    max_episode_steps: int = 100  # steps per trial (Sec. V-A)
    max_acceleration: float = 5.0  # rad/s^2, action bound |u| (physical acceleration limit)
    max_velocity: float = 3.0  # rad/s, actuator speed limit on v_cmd
    velocity_command: str = "measured"  # v_0 of each step's ramp: "measured" | "integrated"
    kv: float = 100.0  # Nm s/rad, velocity servo gain (10 Nm load -> 0.1 rad/s lag)
    force_limit: float = 30.0  # Nm, servo torque limit per joint
    settle_time: float = 1.5  # s of simulated time to settle the pile at reset
    sim: SimulationConfig = field(default_factory=SimulationConfig)
    urdf_path: str = ""  # URDF of the arm; "" = the shipped robots/mixing_arm.urdf
    scene_path: str = ""  # MJCF scene without the arm; "" = the shipped models/mixing.xml

    robot_name: ClassVar[str] = "mixing_arm"
    scene_name: ClassVar[str] = "mixing"
    particle_mass: ClassVar[float] = 0.01  # kg per particle when total_mass is None
    joints: ClassVar[tuple[str, ...]] = JOINTS
    frame_name: ClassVar[str] = FRAME
    tool_body: ClassVar[str] = STICK
    mount_body: ClassVar[str] = STICK

    def __post_init__(self) -> None:
        check_arm_config(self, ("bowl_diameter", "tip_clearance", "fill_ratio", "rim_clearance",
                                "period", "dt", "max_acceleration", "max_velocity", "kv",
                                "force_limit"))
        for name in ("circle_diameter", "settle_time", "wall_height"):
            v = getattr(self, name)
            if not (is_real(v) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not math.isfinite(self.bowl_center_x):
            raise ValueError(f"bowl_center_x must be finite, got {self.bowl_center_x!r}")
        if self.tip_clearance <= self.particle_diameter:
            raise ValueError("tip_clearance must exceed the particle diameter so particles "
                             "pass under the stick tip")
        if self.circle_diameter + 2 * 0.01 >= self.bowl_diameter:
            raise ValueError("the reference circle (plus the stick) must fit inside the bowl")

    # ------------------------------------------------------------------ scene hooks
    def bowls(self, kin: FrameKinematics) -> dict[str, BowlConfig]:
        """The deep bowl (see the module docstring), body ``bowl``."""
        return {"bowl": _bowl(self, kin)}

    def make_reference(self, kin: FrameKinematics, bowls: Mapping[str, BowlConfig]
                       ) -> CircleReference:
        """The circle around the bowl centre at the stick tip's height."""
        bowl = bowls["bowl"]
        tip_z = kin(np.zeros(2))[0][2]
        return CircleReference(kin, np.array([bowl.center_x, bowl.center_y, tip_z]),
                               self.circle_diameter, self.period)

    def prepare_robot(self, spec: mujoco.MjSpec) -> None:
        """Only the stick collides (the links move above the rim)."""
        collide_tool_only(spec, MOUNT, spec.worldbody.first_body().name)

    def start_keepout(self) -> float:
        """The stick's start position stays free of particles (stick radius + 0.6 d)."""
        return 0.01 + 0.6 * self.particle_diameter


def _bowl(config: MixingConfig, kin: FrameKinematics) -> BowlConfig:
    tip_z = kin(np.zeros(2))[0][2]
    mount_z = mujoco.MjData(kin.model)
    mujoco.mj_kinematics(kin.model, mount_z)
    mount = kin.model.body(MOUNT).id
    z_mount = float(mount_z.xpos[mount][2])
    floor_z = tip_z - config.tip_clearance
    if floor_z <= 0.011:
        raise ValueError(f"the stick tip at z = {tip_z:.3f} m leaves no room for the bowl floor")
    if config.wall_height > 0:
        wall = config.wall_height
    else:
        wall = max(config.fill_ratio * pile_height(config.particles, config.bowl_diameter),
                   config.tip_clearance + 2 * config.particle_diameter)
        wall = min(wall, z_mount - config.rim_clearance - floor_z)
    if floor_z + wall > z_mount - config.rim_clearance + 1e-12:
        raise ValueError(f"bowl rim at z = {floor_z + wall:.3f} m would hit the arm "
                         f"(mount at z = {z_mount:.3f} m)")
    if wall < config.tip_clearance + config.particle_diameter:
        raise ValueError("the bowl wall would not reach above the stick tip")
    bowl = BowlConfig(center_x=config.bowl_center_x, center_y=0.0,
                      diameter=config.bowl_diameter, floor_z=floor_z, wall_height=wall,
                      friction=config.particle_friction)
    check_bowl_holds(config.n_particles, bowl, config.particle_diameter, "mixing bowl")
    return bowl


def build_mixing_spec(config: MixingConfig, seed: int = 0
                      ) -> tuple[mujoco.MjSpec, BowlConfig, CircleReference]:
    """(MjSpec, bowl, reference) of ``config.build(seed)`` (kept for callers of the old API)."""
    parts = config.build(seed)
    return parts.spec, parts.bowls["bowl"], parts.reference  # type: ignore[return-value]


class MixingEnv(ArmSceneEnv):
    """The 2-DoF mixing task; see the module docstring for the scene and the conventions."""

    config_class = MixingConfig
    config: MixingConfig

    def _scene_built(self, parts: SceneParts) -> None:
        self.bowl = parts.bowls["bowl"]

    def particles_in_bowl(self) -> int:
        """Number of particles inside the bowl (centre within the bowl's cylinder)."""
        return int(self.bowl.contains(self.particle_positions(),
                                      margin=self.config.particle_diameter / 2).sum())
