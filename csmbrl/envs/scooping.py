"""Scooping with the 4-DoF arm (paper Sec. V-B): ``csmbrl/Scooping-v0``.

Scene (built by :meth:`ScoopingConfig.build` from ``models/scooping.xml`` and
``robots/scooping_arm.urdf`` with MjSpec): the arm (``base_yaw`` about z; ``shoulder``,
``elbow``, ``wrist`` about y) on its pedestal with a spoon, a source bowl filled with particles
and an empty target bowl on the table (z = 0), both at ``bowl_distance`` from the base, at yaw
-``bowl_yaw`` (source) and +``bowl_yaw`` (target).

Decisions (all parameters of :class:`ScoopingConfig`):

- The paper's real task scoops pieces of straw; here 300 spheres of 0.015 m, 0.3 kg in all
  (1 g each), in bowls of 0.18 m inner diameter with 0.06 m walls: the poured pile is
  N pi d^3 / 6 / (0.58 pi D^2 / 4) = 0.04 m deep, and the spoon's bowl (0.07 x 0.05 m,
  0.015 m walls) holds about a dozen.
- Gravity compensation: every robot body has ``gravcomp = 1``, so MuJoCo cancels the arm's
  weight as a passive joint force (qfrc_gravcomp, outside the servo torque limits), as the
  paper's gravity-compensated velocity control does.
- Velocity servos kv = 50 Nm s/rad, force limit 20 Nm per joint. Options (off by default):
  ``gravity_compensation=False`` (no gravcomp) and ``actuation="torque"`` (motors with the URDF
  effort box, 20 / 40 / 20 / 10 N m), the torque-controlled arm of ``scooping_scene_torque``.
- Joint armature (reflected rotor inertia of geared actuators such as the paper's HEBI arm)
  ``joint_armature``, default kv h / 2 = 0.125 kg m^2 at the 0.005 s physics step h. Without it
  the wrist (0.0032 kg m^2 about its axis) falls into a period-2 limit cycle of the saturated
  servo after a contact jolt: the clamped torque +-tau_max flips the velocity by
  tau_max h / M = 31 rad/s per physics step, which keeps the servo saturated (|v| ~ 15 rad/s
  at every step end, the position nearly still). Such a cycle needs tau_max h / M >= 2 tau_max
  / kv, i.e. M <= kv h / 2; the default armature puts every joint above that.
- Reference: a scripted joint path through task-space knots (yaw, radial distance and height of
  the spoon-bowl frame, spoon pitch phi below horizontal), solved by the closed-form planar
  3-link IK (elbow up), joined by C^2 quintic smoothsteps in joint space (see references.py), so
  positions and orientations are exactly reachable: hover over the source bowl, dip the tilted
  spoon into the pile, drag and level it, lift, turn to the target bowl, tilt to pour, level.
  The path lasts 13 s = 65 steps x 0.2 s (paper: 65 steps of 0.2 s).
- Counts: ``particles_transferred`` = particles whose centre lies inside the target bowl's
  cylinder; ``particles_spilled`` = particles below the rim height outside both bowls' cylinders
  (on the table).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import mujoco
import numpy as np

from csmbrl.envs.base import ArmSceneEnv
from csmbrl.envs.references import FrameKinematics, JointPathReference
from csmbrl.envs.scene import BowlConfig, check_bowl_holds
from csmbrl.envs.simulation import SimulationConfig
from csmbrl.envs.task_config import ArmTaskConfig, SceneParts, check_arm_config

__all__ = ["ScoopingConfig", "ScoopingEnv", "build_scooping_spec", "scoop_knots"]

JOINTS = ("base_yaw", "shoulder", "elbow", "wrist")
FRAME = "spoon_bowl"
SPOON = "spoon"  # tool body; its origin is the wrist flange, where the F/T sensor sits

# task-space knots: time (s), yaw sign (-1 source, +1 target), radial offset from the bowl
# centre (m), height of the spoon-bowl frame above the table (m), spoon pitch phi (rad)
_KNOTS = (
    (0.0, -1, -0.03, 0.15, 0.0),  # hover over the source bowl, spoon level
    (2.0, -1, -0.01, 0.035, 0.7),  # dip the tilted spoon into the pile
    (4.0, -1, 0.02, 0.03, 0.3),  # drag forward through the pile
    (5.5, -1, 0.0, 0.06, -0.15),  # level and tilt back: the load stays in the spoon
    (7.0, -1, 0.0, 0.16, -0.15),  # lift clear of the rim
    (9.5, 1, 0.0, 0.16, -0.15),  # turn to the target bowl
    (11.5, 1, 0.0, 0.13, 1.4),  # tilt to pour
    (13.0, 1, 0.0, 0.15, 0.0),  # level
)


@dataclass(frozen=True)
class ScoopingConfig(ArmTaskConfig):
    """Scooping task settings (paper Sec. V-B; scene sizes chosen, see the module docstring)."""

    n_particles: int = 300  # N, particles in the source bowl
    particle_diameter: float = 0.015  # m
    total_mass: float | None = None  # kg, all particles; None = 0.001 kg each (0.3 kg / 300)
    particle_friction: float = 0.5  # sliding friction coefficient
    bowl_diameter: float = 0.18  # m, inner diameter of both bowls
    bowl_wall_height: float = 0.06  # m
    bowl_distance: float = 0.45  # m, bowl centres from the base axis
    bowl_yaw: float = 0.5  # rad, source bowl at -yaw, target bowl at +yaw
    dt: float = 0.2  # s, env step interval (Sec. V-B)
    max_episode_steps: int = 65  # steps per trial (Sec. V-B)
    max_acceleration: float = 5.0  # rad/s^2, action bound |u|
    max_velocity: float = 2.0  # rad/s, actuator speed limit on v_cmd (shoulder's URDF limit)
    velocity_command: str = "measured"  # v_0 of each step's ramp: "measured" | "integrated"
    kv: float = 50.0  # Nm s/rad, velocity servo gain
    force_limit: float = 20.0  # Nm, servo torque limit per joint
    #: kg m^2, armature of every arm joint; None: kv * sim.timestep / 2 (module docstring)
    joint_armature: float | None = None
    settle_time: float = 1.0  # s of simulated time to settle the pile at reset
    #: gravcomp = 1 on every robot body (MuJoCo cancels the arm's weight); False: none
    gravity_compensation: bool = True
    #: "velocity" (servos, the paper's) | "torque" (motors, box = the URDF effort limits)
    actuation: str = "velocity"
    sim: SimulationConfig = field(default_factory=SimulationConfig)
    urdf_path: str = ""  # URDF of the arm; "" = the shipped robots/scooping_arm.urdf
    scene_path: str = ""  # MJCF scene without the arm; "" = the shipped models/scooping.xml

    robot_name: ClassVar[str] = "scooping_arm"
    scene_name: ClassVar[str] = "scooping"
    particle_mass: ClassVar[float] = 0.001  # kg per particle when total_mass is None
    joints: ClassVar[tuple[str, ...]] = JOINTS
    frame_name: ClassVar[str] = FRAME
    tool_body: ClassVar[str] = SPOON
    mount_body: ClassVar[str] = SPOON

    def __post_init__(self) -> None:
        check_arm_config(self, ("bowl_diameter", "bowl_wall_height", "bowl_distance", "bowl_yaw",
                                "dt", "max_acceleration", "max_velocity", "kv", "force_limit"))
        if self.actuation not in ("velocity", "torque"):
            raise ValueError(f"actuation must be 'velocity' or 'torque', got {self.actuation!r}")
        if not isinstance(self.gravity_compensation, bool):
            raise TypeError(f"gravity_compensation must be a bool, got "
                            f"{self.gravity_compensation!r}")
        if not (math.isfinite(self.settle_time) and self.settle_time >= 0):
            raise ValueError(f"settle_time must be >= 0, got {self.settle_time!r}")
        a = self.joint_armature
        if a is not None and not (isinstance(a, (int, float, np.floating)) and not
                                  isinstance(a, bool) and math.isfinite(a) and a >= 0):
            raise ValueError(f"joint_armature must be None or a finite number >= 0, got {a!r}")
        gap = 2 * self.bowl_distance * math.sin(self.bowl_yaw) - self.bowl_diameter
        if gap <= 0.02:
            raise ValueError(f"the bowls overlap or touch (gap {gap:.3f} m): increase "
                             "bowl_yaw or bowl_distance")

    def bowl(self, side: int) -> BowlConfig:
        """Source (side = -1) or target (side = +1) bowl, floor 0.01 m thick on the table."""
        yaw = side * self.bowl_yaw
        return BowlConfig(center_x=self.bowl_distance * math.cos(yaw),
                          center_y=self.bowl_distance * math.sin(yaw),
                          diameter=self.bowl_diameter, floor_z=0.01,
                          wall_height=self.bowl_wall_height, wall_thickness=0.01,
                          friction=self.particle_friction, pedestal=False)

    # ------------------------------------------------------------------ scene hooks
    def bowls(self, kin: FrameKinematics) -> dict[str, BowlConfig]:
        """The filled source bowl, then the empty target bowl."""
        source = self.bowl(-1)
        check_bowl_holds(self.n_particles, source, self.particle_diameter, "source bowl")
        return {"source_bowl": source, "target_bowl": self.bowl(1)}

    def make_reference(self, kin: FrameKinematics, bowls: Mapping[str, BowlConfig]
                       ) -> JointPathReference:
        """The scripted scoop-and-pour joint path (:func:`scoop_knots`)."""
        return JointPathReference(kin, *scoop_knots(self, kin))

    @property
    def armature(self) -> float:
        """kg m^2, the armature of every arm joint (``joint_armature`` or kv h / 2)."""
        if self.joint_armature is not None:
            return float(self.joint_armature)
        return self.kv * self.sim.timestep / 2

    def prepare_robot(self, spec: mujoco.MjSpec) -> None:
        """Gravity-compensated arm (unless ``gravity_compensation`` is False) with joint
        armature (only the robot's bodies exist when this runs)."""
        for body in spec.worldbody.find_all(mujoco.mjtObj.mjOBJ_BODY):
            body.gravcomp = 1.0 if self.gravity_compensation else 0.0
        for joint in self.joints:
            spec.joint(joint).armature = self.armature

    def camera_target(self, bowls: Mapping[str, BowlConfig]) -> np.ndarray:
        """Between the base and the two bowls."""
        return np.array([0.35, 0.0, 0.1])


def _planar_ik(kin: FrameKinematics, yaw: float, r: float, z: float, phi: float) -> np.ndarray:
    """(4,) joints putting the spoon-bowl frame at radial r, height z, pitch phi (elbow up).

    In the arm's vertical plane, with angles measured downwards from horizontal: wrist point
    w = (r, z) - L3 (cos phi, -sin phi); cos q_e = (|w - s|^2 - l1^2 - l2^2) / (2 l1 l2).
    """
    anchors = [kin.joint_anchor(i) for i in range(4)]
    tip = kin(np.zeros(4))[0]
    chain = [anchors[1], anchors[2], anchors[3], tip]
    for a, b in zip(chain[:-1], chain[1:], strict=True):
        if abs(a[1] - b[1]) > 1e-9 or abs(a[2] - b[2]) > 1e-9 or b[0] <= a[0]:
            raise ValueError("scooping IK needs a chain stretched along +x at q = 0")
    l1, l2, l3 = (b[0] - a[0] for a, b in zip(chain[:-1], chain[1:], strict=True))
    sx, sz = anchors[1][0], anchors[1][2]
    wx = r - l3 * math.cos(phi) - sx
    wy = -(z + l3 * math.sin(phi) - sz)  # positive downwards
    c = (wx * wx + wy * wy - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    if not -1 < c < 1:
        raise ValueError(f"scooping knot (r={r:.3f}, z={z:.3f}, phi={phi:.2f}) is out of reach")
    qe = math.acos(c)  # > 0: forearm turned down relative to the upper arm, elbow up
    qs = math.atan2(wy, wx) - math.atan2(l2 * math.sin(qe), l1 + l2 * math.cos(qe))
    return np.array([yaw, qs, qe, phi - qs - qe])


def scoop_knots(config: ScoopingConfig, kin: FrameKinematics) -> tuple[np.ndarray, np.ndarray]:
    """(times (K,), joint knots (K, 4)) of the scripted scoop-and-pour path."""
    times, knots = [], []
    for t, side, dr, z, phi in _KNOTS:
        times.append(t)
        knots.append(_planar_ik(kin, side * config.bowl_yaw, config.bowl_distance + dr, z, phi))
    return np.array(times), np.array(knots)


def build_scooping_spec(config: ScoopingConfig, seed: int = 0
                        ) -> tuple[mujoco.MjSpec, BowlConfig, BowlConfig, JointPathReference]:
    """(MjSpec, source, target, reference) of ``config.build(seed)`` (the old API)."""
    parts = config.build(seed)
    return (parts.spec, parts.bowls["source_bowl"], parts.bowls["target_bowl"],
            parts.reference)  # type: ignore[return-value]


class ScoopingEnv(ArmSceneEnv):
    """The 4-DoF scooping task; info adds ``particles_transferred`` and ``particles_spilled``."""

    config_class = ScoopingConfig
    config: ScoopingConfig

    def _scene_built(self, parts: SceneParts) -> None:
        self.source_bowl = parts.bowls["source_bowl"]
        self.target_bowl = parts.bowls["target_bowl"]

    def particle_counts(self) -> tuple[int, int]:
        """(transferred, spilled) particle counts, see the module docstring."""
        p = self.particle_positions()
        margin = self.config.particle_diameter / 2
        in_target = self.target_bowl.contains(p, margin)
        in_source = self.source_bowl.contains(p, margin)

        def footprint(b: BowlConfig) -> np.ndarray:
            return np.hypot(p[:, 0] - b.center_x, p[:, 1] - b.center_y) <= b.radius + margin

        outside = ~footprint(self.source_bowl) & ~footprint(self.target_bowl)
        spilled = outside & (p[:, 2] < self.source_bowl.rim_z) & ~in_target & ~in_source
        return int(in_target.sum()), int(spilled.sum())

    def _info(self, force: float, peak: float, sensor: np.ndarray,
              torque: np.ndarray) -> dict[str, Any]:
        info = super()._info(force, peak, sensor, torque)
        info["particles_transferred"], info["particles_spilled"] = self.particle_counts()
        return info
