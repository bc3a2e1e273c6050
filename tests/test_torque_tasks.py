"""Torque-controlled tasks without gravity compensation (csmbrl.envs.torque_arm,
csmbrl.loop.torque_tasks): the motor box, the gravity the env simulates and the registry."""

from __future__ import annotations

import numpy as np
import pytest

from csmbrl.gravity import gravity_function
from csmbrl.loop.tasks import TASKS, make_task

pytestmark = pytest.mark.mujoco


@pytest.mark.parametrize("name", ["vertical_arm", "scooping_torque"])
def test_torque_arm_holds_with_g_and_sags_without(name: str) -> None:
    from csmbrl.envs.torque_arm import TorqueArmEnv

    task = make_task(name)
    env = task.make_env(5)
    base = env.unwrapped
    assert isinstance(base, TorqueArmEnv)
    effort = np.asarray(base.robot.model.effortLimit)
    np.testing.assert_array_equal(env.action_space.high, effort)  # the URDF effort box
    np.testing.assert_array_equal(task.u_max, effort)
    target = task.reference(env, 0.0)
    g = np.asarray(gravity_function(base.robot, base.config.gravity)(target)).ravel()
    assert np.max(np.abs(g)) > 1.0  # gravity acts in the plane of motion
    np.testing.assert_allclose(np.asarray(task.compensation(task.layout.from_angles(  # type: ignore
        target, np.zeros_like(target)))).ravel(), g, rtol=1e-12)
    env.reset(seed=0)
    base.set_state(target, np.zeros_like(target))
    obs, *_ = env.step(g)  # the holding torque: at rest to round-off of the integration
    assert np.max(np.abs(obs[task.n_joints:])) < 1e-6
    base.set_state(target, np.zeros_like(target))
    obs, *_ = env.step(np.zeros(task.n_joints))  # no torque: it falls, no gravcomp
    assert np.max(np.abs(obs[task.n_joints:])) > 0.1
    env.close()


def test_torque_tasks_are_registered_with_their_compensation() -> None:
    for name in ("pendulum_hold", "vertical_arm", "scooping_torque", "scooping_scene_torque"):
        assert name in TASKS
        task = make_task(name)
        assert task.compensation is not None and task.name == name
    with pytest.raises(ValueError, match="torque range"):
        make_task("vertical_arm", n_particles=10)


def test_scooping_scene_torque_option_holds_with_g_and_sags_without() -> None:
    from csmbrl.envs.scooping import ScoopingConfig, ScoopingEnv
    from csmbrl.kinematics import load_robot

    default = ScoopingEnv(ScoopingConfig(n_particles=20))
    assert default.actuation == "velocity"  # the paper's servos stay the default
    np.testing.assert_array_equal(default.action_space.high, np.full(4, 5.0))
    default.close()
    env = ScoopingEnv(ScoopingConfig(n_particles=20, actuation="torque",
                                     gravity_compensation=False))
    robot = load_robot("scooping_arm")
    np.testing.assert_array_equal(env.action_space.high, robot.model.effortLimit)
    obs, _ = env.reset(seed=0)
    g = np.asarray(gravity_function(robot)(obs[:4])).ravel()
    obs1, *_ = env.step(g)  # the URDF's gravity holds the scene's arm (the spoon in free air)
    assert np.max(np.abs(obs1[4:])) < 1e-6
    env.reset(seed=0)
    obs2, *_ = env.step(np.zeros(4))
    assert np.max(np.abs(obs2[4:])) > 0.1  # no gravcomp: it falls
    with pytest.raises(ValueError, match="action box"):
        env.step(robot.model.effortLimit * 1.01)
    env.close()
    with pytest.raises(ValueError, match="actuation"):
        ScoopingConfig(actuation="force")
