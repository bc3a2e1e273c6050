"""General state layouts (Eq. 8): angles embedded as sin/cos, plain positions, velocities,
actuated entries; the k-joint arm is the special case StateLayout(k)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csmbrl.control.limits import LimitsConfig, control_limits, limits_function
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.fd import build_fd_function
from csmbrl.model.layout import StateLayout

CARTPOLE = StateLayout(kinds=("position", "angle", "velocity", "velocity"), actuated=(2,))


@pytest.mark.parametrize("k", [1, 2, 4])
def test_arm_layout_is_the_general_layout_of_actuated_angles(k: int) -> None:
    arm = StateLayout(k)
    general = StateLayout(kinds=("angle",) * k + ("velocity",) * k, actuated=range(k, 2 * k))
    assert arm == general and hash(arm) == hash(general) and general.is_arm
    assert repr(general) == f"StateLayout(n_joints={k})" and general.n_joints == k
    # the index sets of design.md: sin, cos, pos = [sin; cos], vel = theta_dot, all slices
    assert (arm.D, arm.U) == (3 * k, k)
    assert (arm.sin, arm.cos) == (slice(0, k), slice(k, 2 * k))
    assert (arm.pos, arm.vel) == (slice(0, 2 * k), slice(2 * k, 3 * k))
    rng = np.random.default_rng(k)
    th, v = rng.uniform(-3, 3, (5, k)), rng.uniform(-2, 2, (5, k))
    np.testing.assert_array_equal(arm.from_angles(th, v),
                                  np.concatenate([np.sin(th), np.cos(th), v], axis=1))
    np.testing.assert_array_equal(general.embed(np.hstack([th, v])), arm.from_angles(th, v))
    assert StateLayout(general) == arm  # copy


def test_cartpole_layout_indices_embedding_and_inverse() -> None:
    lay = CARTPOLE
    # mu = [sin th; cos th; x; x_dot; th_dot]
    assert (lay.D, lay.U, lay.n_x) == (5, 1, 4) and not lay.is_arm
    assert lay.pos == slice(0, 3) and lay.vel == slice(3, 4) and lay.velocities == slice(3, 5)
    x = np.array([[0.3, -0.1, 1.5, -2.0], [-1.0, 3.0, 0.0, 0.5]])
    mu = lay.embed(x)
    np.testing.assert_array_equal(mu[0], [math.sin(-0.1), math.cos(-0.1), 0.3, 1.5, -2.0])
    np.testing.assert_allclose(lay.coordinates(mu), x, rtol=0, atol=1e-15)
    np.testing.assert_allclose(lay.angles(mu), x[:, 1:2], rtol=0, atol=1e-15)
    with pytest.raises(AttributeError, match="n_joints"):
        _ = lay.n_joints
    assert "kinds" in repr(lay) and lay != StateLayout(1)


def test_actuated_order_and_non_contiguous_velocities() -> None:
    # controls drive joint 3 then joint 1; joint 2 passive
    lay = StateLayout(kinds=("angle", "angle", "angle", "velocity", "velocity", "velocity"),
                      actuated=(5, 3))
    assert lay.vel == [8, 6]  # mu = [sin (3); cos (3); v1; v2; v3]: v3 at 8, v1 at 6
    mu = lay.embed(np.array([0.1, 0.2, 0.3, 10.0, 20.0, 30.0]))
    np.testing.assert_array_equal(mu[lay.vel], [30.0, 10.0])
    lim = control_limits(lay, LimitsConfig(alpha_t=math.exp(10), alpha_s=0.0, u_min=-1.0,
                                           u_max=1.0, gamma_t=0.01),
                         np.concatenate([mu, np.ones(lay.D)]))
    np.testing.assert_allclose(lim.Kt, [0.3, 0.1], rtol=1e-14)


@pytest.mark.parametrize("kwargs, err", [
    ({"kinds": ("angle", "velocity"), "actuated": (0,)}, ValueError),  # not a velocity
    ({"kinds": ("angle", "speed"), "actuated": (1,)}, ValueError),
    ({"kinds": ("angle", "velocity"), "actuated": ()}, ValueError),
    ({"kinds": ("angle", "velocity"), "actuated": (1, 1)}, ValueError),
    ({"kinds": ("angle", "velocity"), "actuated": (2,)}, ValueError),
    ({"kinds": ("angle", "velocity")}, TypeError),
    ({"kinds": ("angle", "velocity"), "actuated": (True,)}, TypeError),
])
def test_bad_layouts_raise(kwargs: dict, err: type) -> None:
    with pytest.raises(err):
        StateLayout(**kwargs)


def test_arm_layout_gives_the_same_numbers_through_model_and_limits() -> None:
    """StateLayout(2) and the same layout declared kind by kind: same f_d, theta, limits."""
    arm = StateLayout(2)
    general = StateLayout(kinds=("angle", "angle", "velocity", "velocity"), actuated=(2, 3))
    rng = np.random.default_rng(0)
    S = arm.from_angles(rng.uniform(-1, 1, (40, 2)), rng.uniform(-1, 1, (40, 2)))
    U = rng.uniform(-0.2, 0.2, (40, 2))
    S1 = S + 0.01 * rng.standard_normal(S.shape)
    a = DynamicsModel(arm, n_features=5, seed=1).fit(S, U, S1)
    b = DynamicsModel(general, n_features=5, seed=1).fit(S, U, S1)
    assert a.fd_function() is b.fd_function()
    np.testing.assert_array_equal(a.parameters(), b.parameters())
    s = np.concatenate([S[3], np.full(6, 1e-3)])
    cfg = LimitsConfig()
    for lay in (arm, general):
        lim = control_limits(lay, cfg, s)
        ref = control_limits(arm, cfg, s)
        np.testing.assert_array_equal(lim.u_min, ref.u_min)
        np.testing.assert_array_equal(lim.u_max, ref.u_max)


@settings(max_examples=20, deadline=None)
@given(x=st.lists(st.floats(-3.0, 3.0), min_size=4, max_size=4),
       u=st.floats(-3.0, 3.0), lv=st.floats(-8.0, 0.0))
def test_general_layout_fd_and_limits_have_the_layout_sizes(x: list, u: float, lv: float) -> None:
    fd = build_fd_function(CARTPOLE, 3, "delta", False)
    mu = CARTPOLE.embed(np.array(x))
    s = np.concatenate([mu, np.full(5, 10.0 ** lv)])
    out = np.asarray(fd(s, [u], DynamicsModel(CARTPOLE, n_features=3).parameters())).ravel()
    assert out.shape == (10,) and np.all(out[5:] >= 0)
    lim = limits_function(CARTPOLE, LimitsConfig(u_min=-3.0, u_max=3.0))(s=s, n_inv=0)
    assert lim["u_min"].shape == (1, 1) and float(lim["u_min"]) >= -3.0


@pytest.mark.mujoco
@pytest.mark.parametrize("name, k", [("mixing", 2), ("scooping", 4)])
def test_arm_runs_are_unchanged_under_the_general_layout(name: str, k: int) -> None:
    """The 2-DoF and 4-DoF arm tasks give the same numbers, seed for seed, when their layout is
    declared kind by kind (a general layout) instead of StateLayout(k)."""
    from dataclasses import replace

    from csmbrl.loop.mbrl import MBRLConfig, run_mbrl
    from csmbrl.loop.tasks import make_task

    task = make_task(name, n_particles=3)
    general = StateLayout(kinds=("angle",) * k + ("velocity",) * k, actuated=range(k, 2 * k))
    cfg = MBRLConfig(n_trials=2, n_steps=6, n_features=4, seed=5)
    a = run_mbrl(task, cfg).logs
    b = run_mbrl(replace(task, layout=general), cfg).logs
    for la, lb in zip(a, b, strict=True):
        for field in ("state", "control", "predicted_next", "observed_next", "u_min", "u_max",
                      "Ks", "Kt", "sigma_p_norm", "tracking_error"):
            np.testing.assert_array_equal(la[field], lb[field], err_msg=field)
    assert not np.all(a[1]["solver_status"] == "random")  # the second trial is planned
