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
    for name in ("pendulum_hold", "vertical_arm", "scooping_torque"):
        assert name in TASKS
        task = make_task(name)
        assert task.compensation is not None and task.name == name
    with pytest.raises(ValueError, match="torque range"):
        make_task("vertical_arm", n_particles=10)
