"""Task adapters: control units of the arms (u = delta(theta_dot) per step, action = u / dt)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from csmbrl.loop.tasks import PAPER_U_MAX, make_task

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


def _pendulum_parts():
    """A minimal Pendulum-v1 adapter: observe -> (theta, theta_dot), loss 1 - cos(theta - ref)."""
    import math

    import casadi as ca

    from csmbrl.loop.tasks import StepMetrics

    s, ref = ca.SX.sym("s", 6), ca.SX.sym("ref", 1)
    loss = ca.Function("l", [s, ref], [1 - (s[1] * ca.cos(ref) + s[0] * ca.sin(ref))])

    def observe(obs):
        return np.array([math.atan2(obs[1], obs[0])]), np.array([obs[2]])

    def metrics(obs, info, r):
        return StepMetrics(0.0, 0.0, np.zeros(3), np.zeros(3))

    return loss, (lambda env, t: np.array([math.pi])), observe, metrics


def test_gym_task_defaults_from_the_env_and_the_paper_rule() -> None:
    from csmbrl.loop.tasks import gym_task

    parts = _pendulum_parts()
    # an existing caller (no new keywords): the action space's box, the arms' gamma_t 0.2
    old = gym_task("Pendulum-v1", *parts)
    assert (old.u_min, old.u_max, old.action_scale) == ((-2.0,), (2.0,), 1.0)
    assert old.gamma_t == 0.2 and old.brake_dt == pytest.approx(1 / 0.2)
    assert old.layout.is_arm and old.layout.U == 1
    # the paper's rule from a velocity bound: gamma_t = 2 N m / 8 rad/s; braking -gamma_t v
    ruled = gym_task("Pendulum-v1", *parts, velocity_bound=8.0)
    assert ruled.gamma_t == pytest.approx(0.25) and ruled.brake_dt == pytest.approx(4.0)
    assert ruled.metadata["velocity_bound"] == [8.0]
    # a control in units of half the torque: the box and the rule follow the scale
    half = gym_task("Pendulum-v1", *parts, action_scale=2.0, velocity_bound=8.0)
    assert half.u_max == (1.0,) and half.gamma_t == pytest.approx(1.0 / 8.0)
    np.testing.assert_array_equal(half.action(np.array([1.0])), [2.0])
    explicit = gym_task("Pendulum-v1", *parts, gamma_t=0.05, velocity_bound=8.0)
    assert explicit.gamma_t == 0.05
    with pytest.raises(ValueError, match="brake_dt"):
        gym_task("Pendulum-v1", *parts, gamma_t=0.0)
    assert gym_task("Pendulum-v1", *parts, gamma_t=0.0, brake_dt=0.5).brake_dt == 0.5
    with pytest.raises(ValueError, match="action_scale"):
        gym_task("Pendulum-v1", *parts, action_scale=0.0)
    with pytest.raises(ValueError, match="v_max"):
        gym_task("Pendulum-v1", *parts, velocity_bound=0.0)


def test_mbrl_config_gamma_t_overrides_the_task() -> None:
    from csmbrl.loop.mbrl import MBRLConfig

    assert MBRLConfig().limits_config(-2.0, 2.0, 0.25).gamma_t == 0.25  # the task's
    assert MBRLConfig(gamma_t=0.1).limits_config(-2.0, 2.0, 0.25).gamma_t == 0.1


def test_task_layout_and_state_mean() -> None:
    from csmbrl.loop.tasks import gym_task
    from csmbrl.model.layout import StateLayout

    loss, reference, _, metrics = _pendulum_parts()
    # a 1-joint pendulum declared kind by kind, observe returning x = [theta, theta_dot]
    lay = StateLayout(kinds=("angle", "velocity"), actuated=(1,))
    task = gym_task("Pendulum-v1", loss, reference, lambda o: np.array([0.5, o[2]]), metrics,
                    layout=lay, gamma_t=0.25)
    np.testing.assert_allclose(task.state_mean(np.array([1.0, 0.0, -3.0])),
                               [np.sin(0.5), np.cos(0.5), -3.0])
    with pytest.raises(ValueError, match="non-finite"):
        task.state_mean(np.array([1.0, 0.0, np.nan]))
    two = StateLayout(kinds=("angle", "angle", "velocity", "velocity"), actuated=(2, 3))
    with pytest.raises(ValueError, match="actuated"):
        gym_task("Pendulum-v1", loss, reference, lambda o: o, metrics, layout=two)
