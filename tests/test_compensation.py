"""Limits centred on a compensation u_c(mu) (csmbrl.control.limits, .compensation) and the
generalized gravity behind it (csmbrl.gravity): closed forms, the actuator box under faults,
finite differences, Pinocchio and MuJoCo as references."""

from __future__ import annotations

import math

import casadi as ca
import gymnasium as gym
import numpy as np
import pinocchio as pin
import pytest

from csmbrl.control.compensation import feedforward_compensation, gravity_compensation
from csmbrl.control.limits import LimitsConfig, control_limits, limits_function
from csmbrl.gravity import gravity_function
from csmbrl.kinematics import load_robot
from csmbrl.loop.torque_tasks import PENDULUM_HOLD_OFFSET, PENDULUM_MGL_2, pendulum_hold_task
from csmbrl.model.layout import StateLayout

LAYOUT = StateLayout(2)
#: a torque box of the 2-DoF arm's URDF effort limits (N m)
BOX = LimitsConfig(u_min=(-20.0, -10.0), u_max=(20.0, 10.0), gamma_t=20.0 / 3.0)
#: the arm's 2-DoF in a vertical plane: gravity in the plane its z joint axes turn in (m/s^2)
PLANE_GRAVITY = (0.0, -9.81, 0.0)


def _state(rng: np.random.Generator, var_scale: float) -> np.ndarray:
    theta, theta_dot = rng.uniform(-math.pi, math.pi, 2), rng.uniform(-3.0, 3.0, 2)
    mu = LAYOUT.from_angles(theta, theta_dot)
    return np.concatenate([mu, var_scale * rng.uniform(0.0, 1.0, LAYOUT.D)])


def _gravity_comp() -> ca.Function:
    return gravity_compensation(load_robot("mixing_arm"), LAYOUT, gravity=PLANE_GRAVITY)


def _affine(a: np.ndarray, b: np.ndarray) -> ca.Function:
    """u_c(mu) = a + B mu, a test compensation with a known derivative."""
    mu = ca.SX.sym("mu", LAYOUT.D)
    return ca.Function("affine", [mu], [ca.DM(a) + ca.mtimes(ca.DM(b), mu)], ["mu"], ["u_c"])


def test_centred_limits_match_their_closed_form() -> None:
    rng = np.random.default_rng(0)
    comp = _gravity_comp()
    fn = limits_function(LAYOUT, BOX, compensation=comp)
    lo, hi = BOX.base_limits(2)
    for _ in range(50):
        s = _state(rng, 1e-3)
        lim = control_limits(LAYOUT, BOX, s, compensation=comp)
        plain = control_limits(LAYOUT, BOX, s)
        assert (lim.Ks, lim.r) == (plain.Ks, plain.r)  # Eqs. 13-14 unchanged
        np.testing.assert_array_equal(lim.Kt, plain.Kt)
        u_c = np.clip(np.asarray(comp(s[: LAYOUT.D])).ravel(), lo, hi)
        np.testing.assert_array_equal(lim.u_c, u_c)
        Ks, Kt = lim.Ks, lim.Kt
        np.testing.assert_allclose(lim.u_min, np.clip(u_c + Ks * (lo - u_c) - Kt, lo, hi),
                                   rtol=0, atol=1e-12)
        np.testing.assert_allclose(lim.u_max, np.clip(u_c + Ks * (hi - u_c) - Kt, lo, hi),
                                   rtol=0, atol=1e-12)
        out = fn(s=s, n_inv=0.0, var_ref=np.ones(4))
        np.testing.assert_allclose(np.asarray(out["u_min"]).ravel(), lim.u_min, atol=1e-12)
        np.testing.assert_allclose(np.asarray(out["u_max"]).ravel(), lim.u_max, atol=1e-12)


def test_zero_compensation_gives_todays_limits_bit_identically() -> None:
    rng = np.random.default_rng(1)
    zero = _affine(np.zeros(2), np.zeros((2, LAYOUT.D)))
    for cfg in (LimitsConfig(), BOX, LimitsConfig.unsafe(), LimitsConfig(mode="global")):
        plain_fn = limits_function(LAYOUT, cfg)
        zero_fn = limits_function(LAYOUT, cfg, compensation=zero)
        for _ in range(20):
            s = _state(rng, 1e-2)
            a = control_limits(LAYOUT, cfg, s, 0.1)
            b = control_limits(LAYOUT, cfg, s, 0.1, compensation=zero)
            np.testing.assert_array_equal(a.u_min, b.u_min)
            np.testing.assert_array_equal(a.u_max, b.u_max)
            fa = plain_fn(s=s, n_inv=0.1, var_ref=np.ones(4))
            fb = zero_fn(s=s, n_inv=0.1, var_ref=np.ones(4))
            for key in ("u_min", "u_max", "Ks", "Kt"):
                np.testing.assert_array_equal(np.asarray(fa[key]), np.asarray(fb[key]))


def test_scaling_keeps_the_centre_and_the_box() -> None:
    # at Kt = 0 (zero velocity) the centred interval holds u_c*, has width Ks (u_max - u_min)
    # and is the box itself at Ks = 1 (A2, A3); Ks < 1 needs a variance
    rng = np.random.default_rng(2)
    comp = _gravity_comp()
    lo, hi = BOX.base_limits(2)
    for var in (0.0, 1e-3, 1.0):
        s = _state(rng, var)
        s[LAYOUT.vel] = 0.0
        lim = control_limits(LAYOUT, BOX, s, compensation=comp)
        assert np.all(lim.u_min <= lim.u_c) and np.all(lim.u_c <= lim.u_max)
        np.testing.assert_allclose(lim.u_max - lim.u_min, lim.Ks * (hi - lo), rtol=1e-12)
        if var == 0.0:
            assert lim.Ks == 1.0
            np.testing.assert_array_equal(lim.u_min, lo)
            np.testing.assert_array_equal(lim.u_max, hi)


def test_actuator_box_holds_under_faults() -> None:
    lo, hi = BOX.base_limits(2)
    rng = np.random.default_rng(3)
    huge = _affine(np.array([1e12, -1e12]), np.zeros((2, LAYOUT.D)))
    fn = limits_function(LAYOUT, BOX, compensation=huge)
    for _ in range(20):
        s = _state(rng, 1e-2)
        lim = control_limits(LAYOUT, BOX, s, compensation=huge)
        np.testing.assert_array_equal(lim.u_c, [hi[0], lo[1]])  # clipped into the box
        assert np.all(lo <= lim.u_min) and np.all(lim.u_max <= hi)
        assert np.all(lim.u_min <= lim.u_max)
        out = fn(s=s, n_inv=0.0, var_ref=np.ones(4))
        assert np.all(lo <= np.asarray(out["u_min"]).ravel())
        assert np.all(np.asarray(out["u_max"]).ravel() <= hi)
    s = _state(rng, 1e-2)
    s[0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        control_limits(LAYOUT, BOX, s, compensation=_gravity_comp())
    mu = ca.SX.sym("mu", LAYOUT.D)
    nan_comp = ca.Function("nan", [mu], [ca.vertcat(mu[0] * np.nan, 0.0)])
    with pytest.raises(ValueError, match="compensation u_c is not finite"):
        control_limits(LAYOUT, BOX, _state(rng, 1e-2), compensation=nan_comp)
    with pytest.raises(ValueError, match="compensation must map"):
        limits_function(LAYOUT, BOX, compensation=ca.Function("w", [mu], [mu]))
    with pytest.raises(TypeError, match="casadi.Function"):
        control_limits(LAYOUT, BOX, _state(rng, 1e-2), compensation=np.zeros(2))  # type: ignore


def test_centred_limits_derivatives_match_finite_differences() -> None:
    rng = np.random.default_rng(4)
    # an affine u_c well inside the box, so no clip is active and the limits are smooth
    comp = _affine(np.array([2.0, -1.0]), 0.5 * rng.normal(size=(2, LAYOUT.D)))
    cfg = LimitsConfig(u_min=-20.0, u_max=20.0, gamma_t=0.2)
    fn = limits_function(LAYOUT, cfg, compensation=comp)
    s_sym = ca.SX.sym("s", 2 * LAYOUT.D)
    out = fn(s=s_sym, n_inv=0.0, var_ref=np.ones(4))
    both = ca.vertcat(out["u_min"], out["u_max"])
    jac = ca.Function("limits_jac", [s_sym], [ca.jacobian(both, s_sym)])
    val = ca.Function("val", [s_sym], [both])
    s0 = _state(rng, 1e-3)
    J = np.asarray(jac(s0))
    h = 1e-6  # central differences: error O(h^2 |d3|) ~ 1e-10 for these smooth terms
    J_fd = np.column_stack([(np.asarray(val(s0 + h * e)) - np.asarray(val(s0 - h * e))).ravel()
                            / (2 * h) for e in np.eye(s0.size)])
    np.testing.assert_allclose(J, J_fd, rtol=1e-6, atol=1e-6)
    assert np.any(np.abs(J[:, : LAYOUT.D]) > 0.1)  # u_c's dependence on mu is in it


@pytest.mark.parametrize("name, gravity", [("mixing_arm", PLANE_GRAVITY), ("scooping_arm", None),
                                           ("ur5", None)])
def test_gravity_matches_pinocchio(name: str, gravity: tuple[float, ...] | None) -> None:
    robot = load_robot(name)
    g_fn = gravity_function(robot, gravity)
    model = robot.model.copy()
    if gravity is not None:
        model.gravity.linear = np.asarray(gravity)
    data = model.createData()
    rng = np.random.default_rng(5)
    for _ in range(10):
        theta = rng.uniform(-math.pi, math.pi, robot.nv)
        ref = pin.computeGeneralizedGravity(model, data, robot.configuration(theta))
        assert np.max(np.abs(ref)) > 0.1  # a non-trivial reference
        np.testing.assert_allclose(np.asarray(g_fn(theta)).ravel(), ref, rtol=1e-10, atol=1e-10)


@pytest.mark.mujoco
@pytest.mark.parametrize("name, gravity", [("mixing_arm", PLANE_GRAVITY), ("scooping_arm", None)])
def test_gravity_matches_mujoco_at_rest(name: str, gravity: tuple[float, ...] | None) -> None:
    import mujoco

    from csmbrl.envs.scene import load_urdf_spec

    robot = load_robot(name)
    g_fn = gravity_function(robot, gravity)
    model = load_urdf_spec(robot.urdf_path).compile()
    if gravity is not None:
        model.opt.gravity[:] = gravity
    data = mujoco.MjData(model)
    joints = [model.joint(n).qposadr[0] for n in robot.joint_names]
    rng = np.random.default_rng(6)
    for _ in range(10):
        theta = rng.uniform(-math.pi, math.pi, robot.nv)
        data.qpos[:], data.qvel[:] = 0.0, 0.0
        data.qpos[joints] = theta
        mujoco.mj_forward(model, data)
        # at zero velocity MuJoCo's bias force is the gravity force alone
        np.testing.assert_allclose(np.asarray(g_fn(theta)).ravel(), data.qfrc_bias[joints],
                                   rtol=1e-8, atol=1e-8)


def test_gravity_compensation_reads_the_angles_from_sin_cos() -> None:
    robot = load_robot("scooping_arm")
    layout = StateLayout(4)
    comp = gravity_compensation(robot, layout, scale=2.0)
    theta = np.random.default_rng(7).uniform(-1.0, 1.0, 4)
    mu = layout.from_angles(theta, np.zeros(4))
    np.testing.assert_allclose(np.asarray(comp(mu)).ravel(),
                               2.0 * np.asarray(gravity_function(robot)(theta)).ravel(),
                               rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="StateLayout"):
        gravity_compensation(robot, LAYOUT)


def test_pendulum_feedforward_holds_pendulum_v1() -> None:
    # u = u_c(theta_ref) keeps Pendulum-v1 at theta_ref: theta_dot stays 0 to round-off
    task = pendulum_hold_task()
    theta = math.pi - PENDULUM_HOLD_OFFSET
    mu = task.layout.from_angles(np.array([theta]), np.zeros(1))  # type: ignore[union-attr]
    u_c = float(np.asarray(task.compensation(mu)).ravel()[0])  # type: ignore[misc]
    assert u_c == pytest.approx(-PENDULUM_MGL_2 * math.sin(theta), rel=1e-12)
    assert abs(u_c) < 2.0  # inside the torque box
    env = gym.make("Pendulum-v1")
    env.reset(seed=0)
    env.unwrapped.state = np.array([theta, 0.0])  # type: ignore[attr-defined]
    for _ in range(20):
        obs, *_ = env.step(np.array([u_c], dtype=np.float32))
    assert abs(obs[2]) < 1e-4  # float32 action: u_c to 1e-7, 20 steps of 0.05 s x 3 u
    bad = StateLayout(1)
    with pytest.raises(ValueError, match="entries"):
        feedforward_compensation(bad, lambda mu: ca.vertcat(mu[0], mu[1]))


def test_the_nlp_and_the_controller_use_the_centre() -> None:
    from csmbrl.loop.controller import ContactSafeController
    from csmbrl.loop.mbrl import MBRLConfig
    from csmbrl.loop.tasks import gym_task

    task = pendulum_hold_task()
    cfg = MBRLConfig(n_features=10, seed=0).override({"compensation": True})
    ctrl = ContactSafeController.for_task(task, cfg)
    theta = math.pi - PENDULUM_HOLD_OFFSET
    mu = task.layout.from_angles(np.array([theta]), np.zeros(1))  # type: ignore[union-attr]
    # the prior variance one step ahead: Ks < 1, so the centre matters
    s = ctrl.predict(np.concatenate([mu, np.zeros(3)]), np.zeros(1))
    lim = ctrl.limits_at(s)
    assert lim.Ks < 0.5 and lim.u_c is not None
    assert lim.u_min[0] < -PENDULUM_MGL_2 * math.sin(theta) < lim.u_max[0]  # holds
    plain = ContactSafeController.for_task(task, cfg.override({"compensation": False}))
    assert plain.limits_at(s).u_min[0] > -PENDULUM_MGL_2 * math.sin(theta)  # cannot hold
    refs = np.full((ctrl.horizon, 1), theta)
    res = ctrl.pmpc.solve(s, refs, ctrl.model_params, var_ref=ctrl.var_ref)
    assert lim.contains(res.u0)
    for k in range(ctrl.horizon):  # steps 2..H: the NLP's constraints at the predicted states
        at = ctrl.limits_at(res.states[k])
        np.testing.assert_allclose(res.u_min[k], at.u_min, atol=1e-9)
        np.testing.assert_allclose(res.u_max[k], at.u_max, atol=1e-9)
    bare = gym_task("Pendulum-v1", task.loss, task.reference, task.observe, task.metrics,
                    velocity_bound=8.0)
    with pytest.raises(ValueError, match="no compensation"):
        ContactSafeController.for_task(bare, cfg)
