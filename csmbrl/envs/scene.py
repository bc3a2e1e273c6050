"""MuJoCo scene building blocks: the scene file, the robot from its URDF, bowls, particles,
actuators, sensors.

A task scene is its MJCF file (``models/<task>.xml``: ground, lights, camera, bowls, the default
classes of bowls, particles and sensor sites) with the robot attached from its URDF (the single
source of truth for its geometry, masses and joints) and the parts a config sizes made with the
MjSpec API; no second, hand-written copy of the robot exists. Design decisions (all parameters
of the dataclasses below):

- **URDF import**: the URDF text gets a ``<mujoco><compiler fusestatic="false"/></mujoco>``
  extension in memory, so fixed-joint frames (``ft_sensor``, ``stick_tip``, ``spoon_bowl``) stay
  bodies of their own; a frame's pose in MuJoCo is then its body's pose, which is what
  Pinocchio's ``updateFramePlacements`` gives for the same URDF.
- **Attaching**: the robot's bodies hang from the scene's frame ``arm_mount``, which must be the
  world frame (Pinocchio places the URDF there); they keep their URDF names and come first among
  the world's bodies, the scene file's bodies after them (:func:`attach_arm`, :func:`add_bowl`).
- **Bowl**: built from primitives (a cylinder floor and a ring of ``n_wall_segments`` boxes)
  because MuJoCo collides meshes by their convex hull, which would fill the bowl. The boxes
  overlap tangentially so no particle fits between two of them.
- **Particles**: free spheres, condim 3 (sliding friction only; rolling friction would make
  the pile unrealistically stiff), mass = total mass / count.
- **Velocity control**: one MuJoCo velocity actuator per joint, torque = kv (v_cmd - v), with a
  force limit (Nm) so that contacts visibly slow the arm instead of being overpowered.
- **Tool force**: a MuJoCo contact sensor with ``reduce="netforce"`` over the subtree of the
  tool body (stick / spoon) gives the net contact force vector on the tool (N, world frame);
  a force sensor at the tool's mounting site gives the wrench's force part as an F/T sensor
  would measure it (contact + tool weight + inertia, in the sensor frame).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from csmbrl.envs.simulation import check_positive

__all__ = [
    "BowlConfig",
    "ParticleConfig",
    "ARM_MOUNT",
    "load_urdf_spec",
    "load_scene_spec",
    "attach_arm",
    "aim_camera",
    "add_bowl",
    "add_particles",
    "add_velocity_actuators",
    "add_motor_actuators",
    "add_tool_sensors",
    "collide_tool_only",
    "particle_lattice",
    "bowl_capacity",
    "check_bowl_holds",
    "lattice_height",
    "pile_height",
]

#: the scene file's frame the robot is attached at (its URDF world frame)
ARM_MOUNT = "arm_mount"
# temporary name affixes while the MjSpec attach copies (MuJoCo warns on an empty prefix)
_ARM_PREFIX = "urdf:"
_MOVED_SUFFIX = ":moved"
# camera eye relative to the point it looks at (m)
_CAMERA_OFFSET = np.array([0.9, -0.9, 0.8])

# Random loose packing fraction of equal spheres (Scott & Kilgour 1969: 0.60 - 0.64 for dense
# random packing, ~0.56 - 0.60 for loose); a poured pile sits at the loose end.
RANDOM_LOOSE_PACKING = 0.58


@dataclass(frozen=True)
class BowlConfig:
    """A fixed, flat-bottomed cylindrical bowl made of primitives.

    The bowl's floor top is at ``floor_z``; the walls rise ``wall_height`` above it.
    """

    center_x: float = 0.45  # bowl centre x (m), world frame
    center_y: float = 0.0  # bowl centre y (m)
    diameter: float = 0.24  # inner diameter (m), paper Sec. V-A
    floor_z: float = 0.06  # height of the floor's top surface (m)
    wall_height: float = 0.12  # wall height above the floor (m)
    wall_thickness: float = 0.03  # radial wall thickness (m); >= d so no sphere is pushed through
    n_wall_segments: int = 32  # boxes in the wall ring
    friction: float = 0.5  # sliding friction coefficient of bowl surfaces
    pedestal: bool = True  # a cylinder from the ground to the floor, for looks and support

    def __post_init__(self) -> None:
        for name in ("diameter", "floor_z", "wall_height", "wall_thickness", "friction"):
            check_positive(name, getattr(self, name))
        for name in ("center_x", "center_y"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)!r}")
        if not isinstance(self.n_wall_segments, int) or self.n_wall_segments < 8:
            raise ValueError(f"n_wall_segments must be an int >= 8, got {self.n_wall_segments!r}")

    @property
    def radius(self) -> float:
        """Inner radius (m)."""
        return self.diameter / 2

    @property
    def center(self) -> np.ndarray:
        """(3,) centre of the floor's top surface (m)."""
        return np.array([self.center_x, self.center_y, self.floor_z])

    @property
    def rim_z(self) -> float:
        """Height of the wall tops (m)."""
        return self.floor_z + self.wall_height

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) bool: points (N, 3) inside the bowl's cylinder, radius/height grown by margin."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        r = np.hypot(points[:, 0] - self.center_x, points[:, 1] - self.center_y)
        return ((r <= self.radius + margin) & (points[:, 2] >= self.floor_z - margin)
                & (points[:, 2] <= self.rim_z + margin))


@dataclass(frozen=True)
class ParticleConfig:
    """Equal spheres; paper Sec. V-A defaults: 900 spheres of 0.03 m, 9 kg in all."""

    n_particles: int = 900  # N, number of spheres
    diameter: float = 0.03  # particle diameter (m)
    total_mass: float = 9.0  # total mass of all particles (kg)
    friction: float = 0.5  # sliding friction coefficient (dimensionless)

    def __post_init__(self) -> None:
        if not isinstance(self.n_particles, (int, np.integer)) or isinstance(
                self.n_particles, bool) or self.n_particles < 0:
            raise ValueError(f"n_particles must be an int >= 0, got {self.n_particles!r}")
        for name in ("diameter", "total_mass", "friction"):
            check_positive(name, getattr(self, name))

    @property
    def mass(self) -> float:
        """Mass of one particle (kg)."""
        return self.total_mass / max(self.n_particles, 1)


def pile_height(particles: ParticleConfig, bowl_diameter: float,
                packing: float = RANDOM_LOOSE_PACKING) -> float:
    """h = N (pi d^3 / 6) / (packing * pi D^2 / 4) (m): height of the settled pile."""
    volume = particles.n_particles * math.pi * particles.diameter ** 3 / 6
    return volume / (packing * math.pi * bowl_diameter ** 2 / 4)


def bowl_capacity(bowl: BowlConfig, diameter: float,
                  packing: float = RANDOM_LOOSE_PACKING) -> int:
    """N_max = floor(packing (pi D^2 / 4) h_wall / (pi d^3 / 6)): the spheres of diameter d a
    bowl of inner diameter D holds when their settled pile (:func:`pile_height`) reaches the
    wall top h_wall."""
    volume = packing * math.pi * bowl.diameter ** 2 / 4 * bowl.wall_height
    return int(volume / (math.pi * diameter ** 3 / 6))


def check_bowl_holds(n_particles: int, bowl: BowlConfig, diameter: float, what: str) -> None:
    """ValueError (with the number) when ``n_particles`` exceed :func:`bowl_capacity`: refused
    before building a particle lattice that would take minutes and gigabytes."""
    cap = bowl_capacity(bowl, diameter)
    if n_particles > cap:
        raise ValueError(
            f"n_particles = {n_particles} exceeds what the {what} holds: at most {cap} spheres "
            f"of {diameter} m fit in its {bowl.diameter} m x {bowl.wall_height:.3f} m interior "
            f"(random loose packing {RANDOM_LOOSE_PACKING})")


def load_urdf_spec(urdf_path: str | Path) -> mujoco.MjSpec:
    """MjSpec of a URDF with fixed-joint frames kept as bodies (fusestatic off)."""
    path = Path(urdf_path)
    if not path.is_file():
        raise ValueError(f"URDF not found: {path}")
    text = path.read_text()
    match = re.search(r"<robot\b[^>]*>", text)
    if match is None:
        raise ValueError(f"{path} is not a URDF: no <robot> element")
    # our import settings replace any <mujoco> extension the URDF carries (MuJoCo allows one)
    ext = (f'<mujoco><compiler fusestatic="false" discardvisual="true" strippath="false" '
           f'balanceinertia="false" meshdir="{path.parent.resolve()}"/></mujoco>')
    body = re.sub(r"<mujoco\b.*?</mujoco>", "", text[match.end():], flags=re.DOTALL)
    text = text[: match.end()] + ext + body
    try:
        spec = mujoco.MjSpec.from_string(text)
    except ValueError as exc:
        raise ValueError(f"MuJoCo cannot parse URDF {path}: {exc}") from exc
    spec.modelname = path.stem
    # the URDF's visuals are gone now; keep the scene's own visual-only geoms and materials
    spec.compiler.discardvisual = False
    return spec


def load_scene_spec(path: str | Path) -> mujoco.MjSpec:
    """MjSpec of the scene file ``path`` (MJCF), e.g. ``models/mixing.xml``."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"scene file not found: {path}")
    try:
        return mujoco.MjSpec.from_file(str(path))
    except ValueError as exc:
        raise ValueError(f"MuJoCo cannot parse scene file {path}: {exc}") from exc


_NAMED_KINDS = (mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_GEOM,
                mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_CAMERA, mujoco.mjtObj.mjOBJ_LIGHT,
                mujoco.mjtObj.mjOBJ_FRAME)


def _strip(name: str, prefix: str = "", suffix: str = "") -> str:
    if prefix and name.startswith(prefix):
        name = name[len(prefix):]
    if suffix and name.endswith(suffix):
        name = name[: -len(suffix)]
    return name


def attach_arm(scene: mujoco.MjSpec, arm: mujoco.MjSpec, frame: str = ARM_MOUNT) -> None:
    """Attach the robot spec ``arm`` (from :func:`load_urdf_spec`) at the scene's ``frame``.

    The robot's elements keep their URDF names; ``frame`` must be the world frame (position 0,
    identity orientation), where Pinocchio's kinematics of the same URDF put the robot.
    """
    mount = scene.frame(frame)
    if mount is None:
        raise ValueError(f"the scene has no frame {frame!r} to attach the robot at")
    if (np.any(np.asarray(mount.pos) != 0) or not np.array_equal(mount.quat, [1, 0, 0, 0])
            or mount.alt.type != mujoco.mjtOrientation.mjORIENTATION_QUAT):
        raise ValueError(f"the scene's frame {frame!r} must be the world frame (pos 0, no "
                         "rotation): the robot's kinematics come from its URDF alone")
    scene.attach(arm, frame=mount, prefix=_ARM_PREFIX)
    # the robot's elements, its URDF meshes and materials, and the geoms' references to them
    for element in [*scene.bodies, *scene.joints, *scene.geoms, *scene.sites, *scene.cameras,
                    *scene.lights, *scene.frames, *scene.meshes, *scene.materials]:
        element.name = _strip(element.name, _ARM_PREFIX)
    for geom in scene.geoms:
        geom.meshname = _strip(geom.meshname, _ARM_PREFIX)
        geom.material = _strip(geom.material, _ARM_PREFIX)


def aim_camera(spec: mujoco.MjSpec, name: str, target: np.ndarray) -> None:
    """Put camera ``name`` 0.9 m in +x, 0.9 m in -y and 0.8 m above target (3,), looking at it."""
    camera = spec.camera(name)
    if camera is None:
        raise ValueError(f"the scene has no camera {name!r}")
    target = np.asarray(target, dtype=float)
    eye = target + _CAMERA_OFFSET
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    quat = np.zeros(4)
    # camera looks along -z of its frame: columns x = right, y = up, z = -forward
    mujoco.mju_mat2Quat(quat, np.column_stack([right, up, -forward]).ravel())
    camera.pos = eye
    camera.quat = quat


def _default(spec: mujoco.MjSpec, name: str) -> mujoco.MjsDefault:
    """The scene's default class ``name``, or its main class (MuJoCo's defaults) without it."""
    found = spec.find_default(name)
    return found if found is not None else spec.default


def _move_last(spec: mujoco.MjSpec, body: mujoco.MjsBody) -> mujoco.MjsBody:
    """Move ``body`` (a child of the world) behind all other bodies of the world; same names."""
    spec.copy_during_attach = True
    try:
        moved = spec.worldbody.add_frame().attach_body(body, "", _MOVED_SUFFIX)
    finally:
        spec.copy_during_attach = False
    spec.delete(body)
    moved.name = _strip(moved.name, suffix=_MOVED_SUFFIX)
    for kind in _NAMED_KINDS:
        for element in moved.find_all(kind):
            element.name = _strip(element.name, suffix=_MOVED_SUFFIX)
    return moved


def add_bowl(spec: mujoco.MjSpec, name: str, bowl: BowlConfig,
             guard_height: float = 0.0) -> mujoco.MjsBody:
    """The scene file's bowl body ``name``, moved to ``bowl.center`` and made to ``bowl``'s sizes.

    Its geoms ``{name}_floor``, ``{name}_wall{i}``, ``{name}_guard{i}`` and ``{name}_pedestal``
    are made anew: floor and walls in the body's childclass, with the first friction coefficient
    ``bowl.friction``; ``guard_height`` > 0 adds the guards (class ``bowl_guard``), continuing
    the wall that far above the rim, for settling only; the pedestal (class ``bowl_pedestal``)
    when ``bowl.pedestal``. Anything else of the body stays as the file has it.
    """
    template = spec.body(name)
    if template is None or template.parent.name != spec.worldbody.name:
        raise ValueError(f"the scene has no bowl body {name!r} in its worldbody")
    body = _move_last(spec, template)
    body.pos = bowl.center
    made = (f"{name}_floor", f"{name}_pedestal")
    for geom in list(body.geoms):
        if geom.name in made or geom.name.startswith((f"{name}_wall", f"{name}_guard")):
            spec.delete(geom)
    style = _default(spec, body.childclass) if body.childclass else spec.default
    t = bowl.wall_thickness
    outer = bowl.radius + t
    floor = body.add_geom(default=style, name=f"{name}_floor",
                          type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[outer, t / 2, 0],
                          pos=[0, 0, -t / 2])
    floor.friction = [bowl.friction, *floor.friction[1:]]
    n = bowl.n_wall_segments
    r_mid = bowl.radius + t / 2
    # tangential half-length covers the arc at the outer face plus 5 % overlap: no gaps
    half_len = 1.05 * outer * math.tan(math.pi / n)
    for i in range(n):
        phi = 2 * math.pi * i / n
        quat = [math.cos(phi / 2), 0, 0, math.sin(phi / 2)]
        wall = body.add_geom(default=style, name=f"{name}_wall{i}",
                             type=mujoco.mjtGeom.mjGEOM_BOX,
                             size=[t / 2, half_len, bowl.wall_height / 2],
                             pos=[r_mid * math.cos(phi), r_mid * math.sin(phi),
                                  bowl.wall_height / 2], quat=quat)
        wall.friction = [bowl.friction, *wall.friction[1:]]
    if guard_height > 0:
        # a ring above the rim, collidable only while the pile settles (the env switches it
        # off), so particles poured from above the rim cannot splash out
        guard = _default(spec, "bowl_guard")
        for i in range(n):
            phi = 2 * math.pi * i / n
            body.add_geom(default=guard, name=f"{name}_guard{i}", type=mujoco.mjtGeom.mjGEOM_BOX,
                          size=[t / 2, half_len, guard_height / 2],
                          pos=[r_mid * math.cos(phi), r_mid * math.sin(phi),
                               bowl.wall_height + guard_height / 2],
                          quat=[math.cos(phi / 2), 0, 0, math.sin(phi / 2)])
    if bowl.pedestal and bowl.floor_z - t > 1e-3:
        h = bowl.floor_z - t
        body.add_geom(default=_default(spec, "bowl_pedestal"), name=f"{name}_pedestal",
                      type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.6 * outer, h / 2, 0],
                      pos=[0, 0, -t - h / 2])
    return body


def lattice_height(n: int, bowl: BowlConfig, diameter: float) -> float:
    """Height above the floor (m) of the top sphere centre of :func:`particle_lattice`."""
    pts = particle_lattice(n, bowl, diameter, np.random.default_rng(0))
    return float(pts[:, 2].max() - bowl.floor_z) if n else 0.0


def particle_lattice(n: int, bowl: BowlConfig, diameter: float, rng: np.random.Generator,
                     exclude_xy: np.ndarray | None = None, exclude_radius: float = 0.0,
                     ) -> np.ndarray:
    """(n, 3) initial sphere centres: close-packed (ABC-stacked hexagonal) layers, lowest first.

    Neighbour spacing is s = 1.02 d, layers s sqrt(2/3) apart, so no two spheres start in
    contact and the column is as short as a lattice allows; a uniform jitter of up to 0.005 d
    per axis (from ``rng``) breaks the symmetry so the pile settles into a random packing; the
    partial top layer uses sites drawn at random from ``rng``.
    Centres closer than ``exclude_radius`` (m) to ``exclude_xy`` (2,) are skipped (the stick).
    """
    if n == 0:
        return np.zeros((0, 3))
    s = 1.02 * diameter
    r_max = bowl.radius - diameter / 2 - 0.01 * diameter
    if r_max <= 0:
        raise ValueError(f"particle diameter {diameter} m does not fit the bowl")
    n_side = int(r_max / s) + 2
    pts: list[tuple[float, float, float]] = []
    k = 0
    while len(pts) < n:
        # ABC stacking: each layer shifted by one third of the hexagonal cell diagonal
        ox, oy = (k % 3) * s / 2, (k % 3) * s / (2 * math.sqrt(3))
        z = bowl.floor_z + diameter / 2 + 0.01 * diameter + k * s * math.sqrt(2 / 3)
        before = len(pts)
        for j in range(-2 * n_side, 2 * n_side + 1):
            for i in range(-2 * n_side, 2 * n_side + 1):
                x = (i + 0.5 * (j % 2)) * s + ox
                y = j * s * math.sqrt(3) / 2 + oy
                if math.hypot(x, y) > r_max:
                    continue
                if exclude_xy is not None and math.hypot(
                        bowl.center_x + x - exclude_xy[0], bowl.center_y + y - exclude_xy[1]
                ) < exclude_radius:
                    continue
                pts.append((bowl.center_x + x, bowl.center_y + y, z))
        if len(pts) == before:
            raise ValueError("no particle fits in one layer of the bowl")
        k += 1
    # the top layer is partial: spread its spheres over random sites (not one side of the bowl)
    top = np.arange(before, len(pts))
    keep = np.concatenate([np.arange(before), np.sort(rng.choice(top, n - before, replace=False))])
    pos = np.array(pts)[keep]
    pos += rng.uniform(-0.005 * diameter, 0.005 * diameter, size=pos.shape)
    return pos


def add_particles(spec: mujoco.MjSpec, positions: np.ndarray,
                  particles: ParticleConfig) -> list[str]:
    """Free spheres ``particle{i}`` at positions (N, 3) in the scene's class ``particle``, of
    the config's radius, mass and first friction coefficient; returns their body names."""
    style = _default(spec, "particle")
    names = []
    for i, p in enumerate(np.asarray(positions, dtype=float)):
        body = spec.worldbody.add_body(name=f"particle{i}", pos=p)
        body.add_freejoint(name=f"particle{i}_free")
        geom = body.add_geom(default=style, name=f"particle{i}_geom",
                             size=[particles.diameter / 2, 0, 0], mass=particles.mass)
        geom.friction = [particles.friction, *geom.friction[1:]]
        names.append(body.name)
    return names


def add_velocity_actuators(spec: mujoco.MjSpec, joints: list[str], kv: float,
                           force_limit: float) -> None:
    """Velocity servo per joint: tau = clip(kv (ctrl - qdot), -force_limit, force_limit)."""
    check_positive("kv", kv)
    check_positive("force_limit", force_limit)
    for joint in joints:
        act = spec.add_actuator(name=f"{joint}_velocity", target=joint,
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_velocity(kv=kv)
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-force_limit, force_limit]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
        joint_spec = spec.joint(joint)
        # the URDF effort limit becomes actuatorfrcrange; keep it from clipping below ours
        joint_spec.actfrclimited = mujoco.mjtLimited.mjLIMITED_FALSE


def add_motor_actuators(spec: mujoco.MjSpec, joints: list[str]) -> None:
    """Torque motor per joint, ``{joint}_motor``: tau = ctrl in [-effort, effort] N m, the URDF
    effort limit (MuJoCo's URDF import stores it as the joint's actuator force range)."""
    for joint in joints:
        joint_spec = spec.joint(joint)
        effort = float(joint_spec.actfrcrange[1])
        check_positive(f"effort limit of {joint}", effort)
        act = spec.add_actuator(name=f"{joint}_motor", target=joint,
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_motor()
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = [-effort, effort]


def add_tool_sensors(spec: mujoco.MjSpec, mount_body: str, tool_body: str) -> None:
    """Force sensor ``tool_ft`` at site ``ft_sensor_site`` (origin of mount_body, the scene's
    class ``ft_sensor``); contact sensor ``tool_contact``.

    ``tool_ft``: force (3,) in the site frame that mount_body's subtree exerts on its parent
    (sign as MuJoCo's force sensor); ``tool_contact``: [found, net contact force (3,)] on the
    subtree of tool_body, world frame.
    """
    body = spec.body(mount_body)
    if body is None:
        raise ValueError(f"URDF has no frame/link {mount_body!r} for the force sensor")
    if spec.body(tool_body) is None:
        raise ValueError(f"URDF has no link {tool_body!r} for the tool")
    body.add_site(default=_default(spec, "ft_sensor"), name="ft_sensor_site")
    spec.add_sensor(name="tool_ft", type=mujoco.mjtSensor.mjSENS_FORCE,
                    objtype=mujoco.mjtObj.mjOBJ_SITE, objname="ft_sensor_site")
    contact = spec.add_sensor(name="tool_contact", type=mujoco.mjtSensor.mjSENS_CONTACT,
                              objtype=mujoco.mjtObj.mjOBJ_XBODY, objname=tool_body)
    # intprm = [data bits (found=1 | force=2), reduce (netforce=3), num (1 slot)]; the
    # contact sensor's output is then [found, fx, fy, fz].
    contact.intprm[0] = 3
    contact.intprm[1] = 3
    contact.intprm[2] = 1


def collide_tool_only(spec: mujoco.MjSpec, tool_body: str, robot_root: str) -> int:
    """Make the robot's geoms outside tool_body's subtree collision-free; returns their count.

    For an arm whose links move above the scene (the mixing arm at 0.6 m over a pile that
    ends below the rim), link contacts never happen in the task; removing them lets the
    particles start in a lattice that overlaps the links' volume and fall into the bowl.
    """
    tool = spec.body(tool_body)
    root = spec.body(robot_root)
    if tool is None or root is None:
        raise ValueError(f"no body {tool_body!r} or {robot_root!r} in the spec")
    keep = {b.name for b in tool.find_all(mujoco.mjtObj.mjOBJ_BODY)} | {tool.name}
    count = 0
    for body in [root, *root.find_all(mujoco.mjtObj.mjOBJ_BODY)]:
        if body.name in keep:
            continue
        for geom in body.geoms:
            geom.contype = 0
            geom.conaffinity = 0
            count += 1
    return count
