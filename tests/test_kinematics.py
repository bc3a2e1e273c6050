"""CasADi forward kinematics (csmbrl.kinematics) against Pinocchio, MuJoCo and closed forms.

Tolerances: a chain of <= 10 joints composes <= 20 double-precision 3x3 products, so the
CasADi and Pinocchio evaluations of the same recursion differ by ~20 * 3 * eps ~ 1e-14; the
issue's 1e-10 keeps four orders of margin. Central differences with step h on O(1) functions err
by ~h^2 / 6 |f'''| + eps / h ~ 2e-10 at h = 1e-6, hence 1e-7 for those checks.
"""

from __future__ import annotations

import math
from pathlib import Path

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from csmbrl.kinematics import Robot, load_robot, orientation_error

FK_TOL = 1e-10
FD_STEP = 1e-6
FD_TOL = 1e-7

# (name, locked joints) -- full and reduced models; revolute, continuous, prismatic and unaligned
# joints all occur: ur5/talos_arm (RY/RZ/RX), panda (RZ, PY, prismatic unaligned), kinova and
# double_pendulum_continuous (continuous RUBZ/RUBX), finger_edu (revolute about -x).
ROBOTS = [
    ("mixing_arm", None),
    ("scooping_arm", None),
    ("scooping_arm", {"base_yaw": 0.4}),
    ("ur5", None),
    (
        "ur5",
        {
            "shoulder_pan_joint": 0.3,
            "wrist_1_joint": -1.0,
            "wrist_2_joint": 0.5,
            "wrist_3_joint": 0.0,
        },
    ),
    ("panda", None),
    (
        "panda",
        {
            "panda_joint3": 0.2,
            "panda_joint5": -0.4,
            "panda_joint7": 0.7,
            "panda_finger_joint1": 0.02,
            "panda_finger_joint2": 0.01,
        },
    ),
    ("talos_arm", None),
    ("kinova", None),
    ("kinova", {"j2s6s200_joint_1": 2.5, "j2s6s200_joint_6": -0.3}),
    ("double_pendulum_continuous", None),
    ("double_pendulum", None),
    ("finger_edu", None),
]


def random_theta(robot: Robot, rng: np.random.Generator) -> np.ndarray:
    """Joint coordinates drawn uniformly inside the limits (clipped to +-pi where unbounded)."""
    lo, hi = robot.position_limits
    return rng.uniform(np.maximum(lo, -math.pi), np.minimum(hi, math.pi))


def vee(S: np.ndarray) -> np.ndarray:
    """(3,) vector of a skew-symmetric 3x3 matrix."""
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


def rot(axis: np.ndarray, angle: float) -> np.ndarray:
    return pin.AngleAxis(angle, axis / np.linalg.norm(axis)).matrix()


def _robot_id(param: tuple[str, dict[str, float] | None]) -> str:
    return f"{param[0]}-{'reduced' if param[1] else 'full'}"


@pytest.fixture(scope="module", params=ROBOTS, ids=_robot_id)
def robot(request: pytest.FixtureRequest) -> Robot:
    name, locked = request.param
    return load_robot(name, locked)


def test_fk_equals_pinocchio_for_every_frame(robot: Robot) -> None:
    """Every frame's oMf equals forwardKinematics + updateFramePlacements at random q."""
    rng = np.random.default_rng(1)
    data = robot.model.createData()
    thetas = [random_theta(robot, rng) for _ in range(5)]
    worst = 0.0
    for frame in robot.frame_names:
        fk = robot.fk_function(frame)
        fid = robot.frame_id(frame)
        for theta in thetas:
            q = robot.configuration(theta)
            pin.forwardKinematics(robot.model, data, q)
            pin.updateFramePlacements(robot.model, data)
            p, R = fk(q)
            ref = data.oMf[fid]
            worst = max(worst, np.abs(np.asarray(p).ravel() - ref.translation).max())
            worst = max(worst, np.abs(np.asarray(R) - ref.rotation).max())
    assert worst < FK_TOL


def test_jacobian_equals_pinocchio_frame_jacobian(robot: Robot) -> None:
    """d(p, R)/dtheta of the CasADi FK = computeFrameJacobian(LOCAL_WORLD_ALIGNED)."""
    rng = np.random.default_rng(2)
    data = robot.model.createData()
    frame = robot.frame_names[-1]  # the tip-most frame of the last branch
    fid = robot.frame_id(frame)
    theta = ca.SX.sym("theta", robot.nv)
    p, R = robot.fk_from_angles(frame)(theta)
    # angular velocity w = vee(dR/dt R'), column i: vee(dR/dtheta_i R')
    ang_cols = [
        ca.vertcat(S[2, 1], S[0, 2], S[1, 0])
        for S in (
            ca.mtimes(ca.jacobian(ca.vec(R), theta)[:, i].reshape((3, 3)), R.T)
            for i in range(robot.nv)
        )
    ]
    jac = ca.Function("frame_jacobian", [theta], [ca.jacobian(p, theta), ca.horzcat(*ang_cols)])
    for _ in range(5):
        th = random_theta(robot, rng)
        J = pin.computeFrameJacobian(
            robot.model, data, robot.configuration(th), fid, pin.LOCAL_WORLD_ALIGNED
        )
        J_lin, J_ang = (np.asarray(x) for x in jac(th))
        assert np.abs(J_lin - J[:3]).max() < FK_TOL
        assert np.abs(J_ang - J[3:]).max() < FK_TOL


def test_reduced_model_equals_full_model_with_locked_values() -> None:
    """FK of the reduced UR5 = FK of the full UR5 with the locked joints at their values."""
    locked = {"shoulder_pan_joint": 0.3, "elbow_joint": -1.2, "wrist_3_joint": 2.0}
    full, reduced = load_robot("ur5"), load_robot("ur5", locked)
    assert reduced.nq == 3 and reduced.joint_names == [
        "shoulder_lift_joint",
        "wrist_1_joint",
        "wrist_2_joint",
    ]
    rng = np.random.default_rng(3)
    for _ in range(5):
        th = random_theta(reduced, rng)
        th_full = np.array([locked.get(n, 0.0) for n in full.joint_names])
        th_full[[full.joint_names.index(n) for n in reduced.joint_names]] = th
        p_r, R_r = reduced.forward_kinematics("tool0", reduced.configuration(th))
        p_f, R_f = full.forward_kinematics("tool0", full.configuration(th_full))
        assert np.abs(p_r - p_f).max() < FK_TOL and np.abs(R_r - R_f).max() < FK_TOL


def test_mixing_arm_closed_form() -> None:
    """Planar two-link arm: tip = (0.35 c1 + 0.30 c12, 0.35 s1 + 0.30 s12, 0.1), stick vertical."""
    arm = load_robot("mixing_arm")
    assert arm.joint_names == ["joint1", "joint2"]
    rng = np.random.default_rng(4)
    for th in rng.uniform(-math.pi, math.pi, size=(10, 2)):
        planar = np.array(
            [
                0.35 * math.cos(th[0]) + 0.30 * math.cos(th[0] + th[1]),
                0.35 * math.sin(th[0]) + 0.30 * math.sin(th[0] + th[1]),
            ]
        )
        R_ref = rot(np.array([0.0, 0.0, 1.0]), th[0] + th[1])
        for frame, z in (("stick_tip", 0.1), ("ft_sensor", 0.6)):
            p, R = arm.forward_kinematics(frame, th)
            assert np.abs(p - np.r_[planar, z]).max() < FK_TOL
            assert np.abs(R - R_ref).max() < FK_TOL


def test_scooping_arm_closed_form() -> None:
    """Yaw, then three pitches in a vertical plane: r = sum l_i cos(phi_i), z = 0.35 - sum ..."""
    arm = load_robot("scooping_arm")
    assert arm.joint_names == ["base_yaw", "shoulder", "elbow", "wrist"]
    rng = np.random.default_rng(5)
    lo, hi = arm.position_limits
    for th in rng.uniform(lo, hi, size=(10, 4)):
        phi = np.cumsum(th[1:])  # pitch of upper arm, forearm, wrist + spoon
        lengths = np.array([0.3, 0.3, 0.08 + 0.175])  # wrist link + spoon bowl offset
        r = lengths @ np.cos(phi)
        z = 0.35 - lengths @ np.sin(phi)  # positive pitch about +y lowers the link
        p, R = arm.forward_kinematics("spoon_bowl", th)
        assert np.abs(p - [r * math.cos(th[0]), r * math.sin(th[0]), z]).max() < FK_TOL
        R_ref = rot(np.array([0.0, 0.0, 1.0]), th[0]) @ rot(np.array([0.0, 1.0, 0.0]), phi[-1])
        assert np.abs(R - R_ref).max() < FK_TOL


@pytest.mark.mujoco
@pytest.mark.parametrize("name", ["mixing_arm", "scooping_arm"])
def test_mujoco_urdf_import_matches_pinocchio(name: str) -> None:
    """MuJoCo's own import of the same URDF keeps every link as a body at the same pose."""
    import mujoco  # the one test here that needs MuJoCo (marker mujoco)

    arm = load_robot(name)
    model = mujoco.MjModel.from_xml_path(str(arm.urdf_path))
    data = mujoco.MjData(model)
    assert model.nq == arm.nq
    assert [model.joint(i).name for i in range(model.njnt)] == arm.joint_names
    links = [f.name for f in arm.model.frames if f.type == pin.FrameType.BODY]
    rng = np.random.default_rng(6)
    for _ in range(5):
        th = random_theta(arm, rng)
        data.qpos[:] = th
        mujoco.mj_kinematics(model, data)
        for link in links:
            body = model.body(link)  # KeyError if MuJoCo fused the link away
            p, R = arm.forward_kinematics(link, th)
            assert np.abs(data.xpos[body.id] - p).max() < FK_TOL
            assert np.abs(data.xmat[body.id].reshape(3, 3) - R).max() < FK_TOL


def test_fk_from_sincos_uses_atan2_and_has_the_right_jacobian() -> None:
    """fk_from_sincos(r [sin; cos]) = fk(theta) for any r > 0; its Jacobian = central FD."""
    arm = load_robot("scooping_arm")
    f = arm.fk_from_sincos("spoon_bowl")
    assert f.name_in() == ["sincos"] and f.name_out() == ["position", "rotation"]
    rng = np.random.default_rng(7)
    th = random_theta(arm, rng)
    radius = rng.uniform(0.5, 2.0, size=4)  # moment matching shrinks (sin, cos) off the circle
    x0 = np.r_[radius * np.sin(th), radius * np.cos(th)]
    p, R = f(x0)
    p_ref, R_ref = arm.forward_kinematics("spoon_bowl", th)
    assert np.abs(np.asarray(p).ravel() - p_ref).max() < FK_TOL
    assert np.abs(np.asarray(R) - R_ref).max() < FK_TOL
    x = ca.SX.sym("x", 8)
    px, Rx = f(x)
    J = np.asarray(ca.Function("J", [x], [ca.jacobian(ca.vertcat(px, ca.vec(Rx)), x)])(x0))
    for i in range(8):
        e = np.zeros(8)
        e[i] = FD_STEP
        fp, fm = (
            np.concatenate([np.asarray(v).ravel(order="F") for v in f(x0 + s * e)])
            for s in (1.0, -1.0)
        )
        assert np.abs(J[:, i] - (fp - fm) / (2 * FD_STEP)).max() < FD_TOL


def test_continuous_joint_configuration_roundtrip() -> None:
    """Continuous joints: q = (cos, sin) and back; fk_from_angles(theta) = fk(q(theta))."""
    robot = load_robot("kinova")
    assert robot.nq == 9 and robot.nv == 6 and robot.joint_types.count("continuous") == 3
    th = np.array([3.0, 1.0, 2.0, -2.5, 1.5, -3.0])
    q = robot.configuration(th)
    assert np.abs(robot.angles(q) - th).max() < FK_TOL
    p, R = robot.fk_from_angles("j2s6s200_end_effector")(th)
    p_ref, R_ref = robot.forward_kinematics("j2s6s200_end_effector", q)
    assert np.abs(np.asarray(p).ravel() - p_ref).max() < FK_TOL
    assert np.abs(np.asarray(R) - R_ref).max() < FK_TOL


URDF_ALL_JOINTS = """<?xml version="1.0"?>
<robot name="all_joints">
  <link name="base"/>
  <link name="a"/><link name="b"/><link name="c"/><link name="d"/><link name="e"/><link name="tip"/>
  <joint name="rev_unaligned" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0.1 -0.2 0.3" rpy="0.3 -0.2 0.1"/><axis xyz="1 2 -0.5"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="cont_unaligned" type="continuous"><parent link="a"/><child link="b"/>
    <origin xyz="0.2 0 0.1" rpy="0 0.5 0"/><axis xyz="0 -1 1"/></joint>
  <joint name="prism_unaligned" type="prismatic"><parent link="b"/><child link="c"/>
    <origin xyz="0 0.1 0" rpy="0.2 0 0"/><axis xyz="1 1 1"/>
    <limit lower="-0.5" upper="0.5" effort="1" velocity="1"/></joint>
  <joint name="prism_z" type="prismatic"><parent link="c"/><child link="d"/>
    <origin xyz="0 0 0.2"/><axis xyz="0 0 1"/>
    <limit lower="-0.5" upper="0.5" effort="1" velocity="1"/></joint>
  <joint name="rev_neg_y" type="revolute"><parent link="d"/><child link="e"/>
    <origin xyz="0.3 0 0" rpy="0 0 0.7"/><axis xyz="0 -1 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="tool" type="fixed"><parent link="e"/><child link="tip"/>
    <origin xyz="0.05 0.02 -0.1" rpy="1.0 0.2 -0.3"/></joint>
</robot>
"""


def test_every_joint_type_against_pinocchio(tmp_path: Path) -> None:
    """Unaligned revolute/continuous/prismatic, aligned prismatic and a negative axis."""
    path = tmp_path / "all_joints.urdf"
    path.write_text(URDF_ALL_JOINTS)
    robot = load_robot(path)
    types = {j.shortname() for j in robot.model.joints[1:]}
    assert {
        "JointModelRevoluteUnaligned",
        "JointModelRevoluteUnboundedUnaligned",
        "JointModelPrismaticUnaligned",
        "JointModelPZ",
    } <= types
    data = robot.model.createData()
    fid = robot.frame_id("tip")
    rng = np.random.default_rng(8)
    for _ in range(10):
        q = robot.configuration(random_theta(robot, rng))
        pin.framesForwardKinematics(robot.model, data, q)
        p, R = robot.forward_kinematics("tip", q)
        assert np.abs(p - data.oMf[fid].translation).max() < FK_TOL
        assert np.abs(R - data.oMf[fid].rotation).max() < FK_TOL
    with pytest.raises(ValueError, match="prismatic"):
        robot.fk_from_sincos("tip")


def test_orientation_error_closed_form_and_gradient() -> None:
    """e = ||R - R_ref||_F = 2 sqrt(2) sin(phi / 2); d e / d angle = central FD; 0 gradient at 0."""
    rng = np.random.default_rng(9)
    axis = rng.normal(size=3)
    R_ref = rot(rng.normal(size=3), 1.1)
    for phi in (0.3, 1.7, 3.0):
        R = R_ref @ rot(axis, phi)
        assert abs(orientation_error(R, R_ref) - 2 * math.sqrt(2) * math.sin(phi / 2)) < FK_TOL
        assert abs(float(orientation_error(ca.DM(R), R_ref)) - orientation_error(R, R_ref)) < FK_TOL
    a = ca.SX.sym("a")
    # R(a) = R_ref exp(a [n]x), Rodrigues in CasADi
    n = axis / np.linalg.norm(axis)
    K = ca.DM([[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]])
    R_a = ca.mtimes(ca.DM(R_ref), ca.DM.eye(3) + ca.sin(a) * K + (1 - ca.cos(a)) * ca.mtimes(K, K))
    e = orientation_error(R_a, R_ref)
    grad = ca.Function("g", [a], [e, ca.gradient(e, a), ca.hessian(e, a)[0]])
    for a0 in (0.4, -1.2, 2.5):
        val, g, _ = grad(a0)
        fd = (float(grad(a0 + FD_STEP)[0]) - float(grad(a0 - FD_STEP)[0])) / (2 * FD_STEP)
        assert abs(float(g) - fd) < FD_TOL
        assert abs(float(g) - math.sqrt(2) * math.cos(a0 / 2) * np.sign(a0)) < FK_TOL
    val, g, h = grad(0.0)
    assert float(val) == 0.0 and float(g) == 0.0 and np.isfinite(float(h))
    with pytest.raises(ValueError, match="3, 3"):
        orientation_error(np.eye(2), np.eye(3))
    with pytest.raises(ValueError, match="NaN"):
        orientation_error(np.full((3, 3), np.nan), np.eye(3))


def test_load_by_path_and_example_robot_data_location(tmp_path: Path) -> None:
    """Paths (str or Path) load; example-robot-data is found inside the installed package."""
    by_name = load_robot("mixing_arm")
    by_path = load_robot(by_name.urdf_path)
    assert by_path.joint_names == by_name.joint_names
    assert load_robot(str(by_name.urdf_path)).nq == 2
    panda = load_robot("panda")
    assert "site-packages" in str(panda.urdf_path) or "dist-packages" in str(panda.urdf_path)
    assert panda.urdf_path.is_file() and panda.nq == 9
    assert load_robot("ur5_joint_limited_robot").nq == 6  # any URDF by its file stem
    meshes = panda.mesh_paths()
    assert meshes and all(p.is_file() for p in meshes.values())
    assert all(uri.startswith("package://") for uri in meshes)
    with pytest.raises(FileNotFoundError, match="package_dirs"):
        panda.resolve_uri("package://example-robot-data/robots/no_such_mesh.stl")


def test_user_package_dirs_and_relative_mesh_paths(tmp_path: Path) -> None:
    """package://pkg/rel resolves as dir/pkg/rel in the given package_dirs; plain paths next to
    the URDF."""
    (tmp_path / "pkgs" / "my_arm" / "meshes").mkdir(parents=True)
    (tmp_path / "pkgs" / "my_arm" / "meshes" / "link.stl").write_text("solid x\nendsolid x\n")
    (tmp_path / "urdf").mkdir()
    (tmp_path / "urdf" / "tip.obj").write_text("v 0 0 0\n")
    urdf = tmp_path / "urdf" / "arm.urdf"
    urdf.write_text(
        "<robot name='arm'><link name='a'/><link name='b'><visual><geometry>"
        "<mesh filename='package://my_arm/meshes/link.stl'/></geometry></visual><collision>"
        "<geometry><mesh filename='tip.obj'/></geometry></collision></link>"
        "<joint name='j' type='continuous'><parent link='a'/><child link='b'/>"
        "<axis xyz='0 0 1'/></joint></robot>"
    )
    with pytest.raises(FileNotFoundError, match="package://my_arm"):
        load_robot(urdf).mesh_paths()
    robot = load_robot(urdf, package_dirs=[tmp_path / "pkgs"])
    assert robot.mesh_paths() == {
        "package://my_arm/meshes/link.stl": tmp_path / "pkgs" / "my_arm" / "meshes" / "link.stl",
        "tip.obj": tmp_path / "urdf" / "tip.obj",
    }


def test_errors_are_clear(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="not found"):
        load_robot(tmp_path / "missing.urdf")
    with pytest.raises(ValueError, match="unknown robot 'ur55'.*did you mean"):
        load_robot("ur55")
    with pytest.raises(TypeError, match="robot name or a URDF path"):
        load_robot(5)  # type: ignore[arg-type]
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'>")
    with pytest.raises(ValueError, match="not valid XML"):
        load_robot(bad)
    bad.write_text("<sdf><model/></sdf>")
    with pytest.raises(ValueError, match="root element is <sdf>"):
        load_robot(bad)
    bad.write_text(
        "<robot name='x'><link name='a'/><joint name='j' type='revolute'><parent link='a'/>"
        "<child link='missing'/><axis xyz='0 0 1'/>"
        "<limit lower='-1' upper='1' effort='1' velocity='1'/></joint></robot>"
    )
    with pytest.raises(ValueError, match="Pinocchio cannot build it"):
        load_robot(bad)
    bad.write_text(
        "<robot name='x'><link name='a'/><link name='b'/><joint name='j' type='planar'>"
        "<parent link='a'/><child link='b'/><axis xyz='0 0 1'/></joint></robot>"
    )
    with pytest.raises(ValueError, match="joint 'j' has Pinocchio type JointModelPlanar"):
        load_robot(bad)
    bad.write_text("<robot name='x'><link name='a'/></robot>")
    with pytest.raises(ValueError, match="no movable joint"):
        load_robot(bad)

    arm = load_robot("mixing_arm")
    with pytest.raises(ValueError, match="no frame 'stick_tipp'.*stick_tip"):
        arm.fk_function("stick_tipp")
    with pytest.raises(TypeError, match="frame_name must be a str"):
        arm.fk_function(3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="no joint 'joint3'"):
        load_robot("mixing_arm", {"joint3": 0.0})
    with pytest.raises(ValueError, match="leaves mixing_arm with no joint"):
        load_robot("mixing_arm", {"joint1": 0.0, "joint2": 0.1})
    with pytest.raises(ValueError, match="outside its limits"):
        load_robot("mixing_arm", {"joint1": 4.0})
    with pytest.raises(ValueError, match="not finite"):
        load_robot("mixing_arm", {"joint1": float("nan")})
    with pytest.raises(TypeError, match="real number"):
        load_robot("mixing_arm", {"joint1": "0.1"})  # type: ignore[dict-item]
    with pytest.raises(TypeError, match="map joint names"):
        load_robot("mixing_arm", [("joint1", 0.0)])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        arm.forward_kinematics("stick_tip", np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        arm.forward_kinematics("stick_tip", np.array([0.0, np.nan]))
    with pytest.raises(ValueError, match="prismatic"):
        load_robot("panda").fk_from_sincos("panda_hand")
