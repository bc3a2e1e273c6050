"""MuJoCo scene frames vs Pinocchio frames of the same URDF (issue 3 item 4, issue 4 item 6)."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from csmbrl.envs.base import robot_urdf_path
from csmbrl.envs.mixing import MixingEnv
from csmbrl.envs.scene import load_urdf_spec
from csmbrl.envs.scooping import ScoopingEnv
from csmbrl.kinematics import load_robot

pytestmark = pytest.mark.mujoco

# Both libraries chain the same few double-precision rigid transforms: differences are rounding,
# ~10 eps = 2e-15 m; 1e-9 leaves six orders of margin and is far below the 1e-6 asked for.
TOL = 1e-9

ARMS = {
    "mixing_arm": (["joint1", "joint2"], ["ft_sensor", "stick", "stick_tip"]),
    "scooping_arm": (["base_yaw", "shoulder", "elbow", "wrist"], ["spoon", "spoon_bowl"]),
}


def _pinocchio_pose(robot: pin.Model, frame: str, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    data = robot.createData()
    pin.forwardKinematics(robot, data, q)
    pin.updateFramePlacements(robot, data)
    placement = data.oMf[robot.getFrameId(frame)]
    return placement.translation.copy(), placement.rotation.copy()


@pytest.mark.parametrize("name", sorted(ARMS))
def test_mujoco_bodies_match_pinocchio_frames(name: str) -> None:
    joints, frames = ARMS[name]
    robot = load_robot(name)
    model = load_urdf_spec(robot_urdf_path(name)).compile()
    data = mujoco.MjData(model)
    qadr = [model.jnt_qposadr[model.joint(j).id] for j in joints]
    # Pinocchio's configuration order follows its own joint order; map by name
    pin_index = [robot.model.joints[robot.model.getJointId(j)].idx_q for j in joints]
    rng = np.random.default_rng(11)
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, size=len(joints))
        data.qpos[qadr] = q
        mujoco.mj_kinematics(model, data)
        q_pin = pin.neutral(robot.model)
        q_pin[pin_index] = q
        for frame in frames:
            p, R = _pinocchio_pose(robot.model, frame, q_pin)
            body = model.body(frame).id
            np.testing.assert_allclose(data.xpos[body], p, atol=TOL)
            np.testing.assert_allclose(data.xmat[body].reshape(3, 3), R, atol=TOL)


def test_mixing_info_pose_matches_pinocchio_along_a_run() -> None:
    env = MixingEnv(n_particles=30, settle_time=0.3)
    robot = load_robot("mixing_arm")
    obs, info = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(10):
        q_pin = pin.neutral(robot.model)
        for j, qj in zip(["joint1", "joint2"], obs[:2], strict=True):
            q_pin[robot.model.joints[robot.model.getJointId(j)].idx_q] = qj
        p, R = _pinocchio_pose(robot.model, "stick_tip", q_pin)
        np.testing.assert_allclose(info["ee_position"], p, atol=TOL)
        np.testing.assert_allclose(info["ee_rotation"], R, atol=TOL)
        # the reference pose is reachable: Pinocchio FK of its joint angles reproduces it
        q_ref = pin.neutral(robot.model)
        q_ref[[robot.model.joints[robot.model.getJointId(j)].idx_q for j in ("joint1", "joint2")]] \
            = env.reference_joints(info["time"])
        p_ref, R_ref = _pinocchio_pose(robot.model, "stick_tip", q_ref)
        np.testing.assert_allclose(info["ref_position"], p_ref, atol=TOL)
        np.testing.assert_allclose(info["ref_rotation"], R_ref, atol=TOL)
        obs, _, _, _, info = env.step(rng.uniform(-1, 1, size=2))


def test_scooping_info_pose_matches_pinocchio_along_a_run() -> None:
    env = ScoopingEnv(n_particles=10, settle_time=0.2)
    robot = load_robot("scooping_arm")
    joints = ARMS["scooping_arm"][0]
    idx = [robot.model.joints[robot.model.getJointId(j)].idx_q for j in joints]
    obs, info = env.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(5):
        q_pin = pin.neutral(robot.model)
        q_pin[idx] = obs[:4]
        p, R = _pinocchio_pose(robot.model, "spoon_bowl", q_pin)
        np.testing.assert_allclose(info["ee_position"], p, atol=TOL)
        np.testing.assert_allclose(info["ee_rotation"], R, atol=TOL)
        q_ref = pin.neutral(robot.model)
        q_ref[idx] = env.reference_joints(info["time"])
        p_ref, R_ref = _pinocchio_pose(robot.model, "spoon_bowl", q_ref)
        np.testing.assert_allclose(info["ref_position"], p_ref, atol=TOL)
        np.testing.assert_allclose(info["ref_rotation"], R_ref, atol=TOL)
        obs, _, _, _, info = env.step(rng.uniform(-1, 1, size=4))
