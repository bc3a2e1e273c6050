"""Task adapters: control units of the arms (u = delta(theta_dot) per step, action = u / dt)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from csmbrl.tasks import PAPER_U_MAX, make_task

pytestmark = pytest.mark.mujoco


@pytest.mark.parametrize("name", ["mixing", "scooping"])
def test_arm_control_is_velocity_change_per_step(name: str) -> None:
    task = make_task(name, n_particles=3)
    env = task.make_env(2)
    try:
        task.check_env(env)
        assert task.action_scale == pytest.approx(1.0 / task.dt)
        u = np.full(task.n_joints, PAPER_U_MAX)
        obs, _ = env.reset(seed=0)
        v0 = obs[task.n_joints:].copy()
        np.testing.assert_allclose(task.action(u), u / task.dt, rtol=0, atol=0)
        _, _, _, _, info = env.step(task.action(u))
        # the env ramps the servo command from the measured velocity by action * dt = u
        np.testing.assert_allclose(info["commanded_velocity"], v0 + u, rtol=0, atol=1e-12)
    finally:
        env.close()


def test_limits_beyond_the_action_space_are_refused() -> None:
    task = make_task("mixing", n_particles=3)
    env = task.make_env(2)
    try:
        too_big = dataclasses.replace(task, u_min=-1.0, u_max=1.0)  # 10 rad/s^2 > the env's 5
        with pytest.raises(ValueError, match="exceed the action space"):
            too_big.check_env(env)
    finally:
        env.close()


@pytest.mark.parametrize("scale", [0.0, -1.0, float("nan")])
def test_bad_action_scale_raises(scale: float) -> None:
    task = make_task("mixing", n_particles=3)
    with pytest.raises(ValueError, match="action_scale"):
        dataclasses.replace(task, action_scale=scale)
