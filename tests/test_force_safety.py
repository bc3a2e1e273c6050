"""The measured-force factor of the limits (csmbrl.control.force_safety, beyond the paper).

Closed forms of kappa (Eq. F1) and of the limits with it (Eq. F2) on hand-computed cases, their
properties over seeded random draws (inside the box, non-empty, the next speed only falling
as kappa falls), the box under every force fault, the pMPC's bounds and fallbacks
inside the force limits, and the controller reacting to a force spike within one step.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import casadi as ca
import numpy as np
import pytest

from csmbrl.control.force_safety import (
    RECOMMENDED_MIXING,
    ForceSafetyConfig,
    force_factor,
    force_limits,
)
from csmbrl.control.limits import ControlLimits, LimitsConfig
from csmbrl.control.pmpc import PMPCConfig
from csmbrl.loop.controller import ContactSafeController
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.layout import StateLayout

ON = ForceSafetyConfig(threshold_n=50.0, gain=0.05, beta_f=0.1)
BOX = 0.2
LO, HI = np.full(2, -BOX), np.full(2, BOX)
ARM = StateLayout(2)
M = 4  # few features: the same graph as M = 65, cheap to build and solve


def _lim(Ks: float, Kt: np.ndarray) -> ControlLimits:
    kt = np.asarray(Kt, dtype=float)
    return ControlLimits(u_min=np.clip(Ks * LO - kt, LO, HI), u_max=np.clip(Ks * HI - kt, LO, HI),
                         Ks=Ks, Kt=kt, sigma_p_norm=0.0, r=0.0)


# ------------------------------------------------------------------ closed forms
def test_force_factor_closed_form() -> None:
    assert force_factor(ON, 0.0) == 1.0
    assert force_factor(ON, 50.0) == 1.0  # at the threshold: unchanged
    # 20 N above F_0 at alpha_F = 0.05 / N: exp(-1)
    assert force_factor(ON, 70.0) == pytest.approx(math.exp(-1.0), rel=1e-15)
    assert force_factor(ON, np.array([150.0])) == pytest.approx(math.exp(-5.0), rel=1e-15)
    assert force_factor(ON, None) == 1.0  # nothing measured yet
    assert force_factor(ForceSafetyConfig(), 1e6) == 1.0  # off


@pytest.mark.parametrize("bad", [math.nan, -1.0, -1e-12, math.inf, -math.inf])
def test_force_factor_of_a_failed_sensor_is_zero(bad: float) -> None:
    assert force_factor(ON, bad) == 0.0


def test_force_factor_of_a_huge_force_is_zero_without_overflow() -> None:
    assert force_factor(ON, 1e300) == 0.0
    with pytest.raises(ValueError, match="scalar"):
        force_factor(ON, [1.0, 2.0])


def test_force_limits_closed_form() -> None:
    # Ks = 0.8, Kt = 0.1 v (c_m = 0.1 <= gamma_t), v = (0.2, -0.1), kappa = 0.5, beta_F = 0.1,
    # gamma_F = 1: Ks^F = 0.8 (0.1 + 0.9 * 0.5) = 0.44, Kt^F = 0.5 * 0.1 v + 0.5 * v = 0.55 v
    v = np.array([0.2, -0.1])
    out = force_limits(_lim(0.8, 0.1 * v), 0.5, v, LO, HI, ON, 1.0)
    np.testing.assert_allclose(out.Kt, [0.11, -0.055], rtol=1e-14)
    assert out.Ks == pytest.approx(0.44, rel=1e-15)
    # u_max^F = 0.44 * 0.2 - Kt^F = (-0.022, 0.143), u_min^F = -0.088 - Kt^F = (-0.198, -0.033)
    np.testing.assert_allclose(out.u_max, [-0.022, 0.143], rtol=1e-12)
    np.testing.assert_allclose(out.u_min, [-0.198, -0.033], rtol=1e-12)
    # a translation past the box: clipped into it (the box bound nearest the interval)
    fast = force_limits(_lim(1.0, np.zeros(2)), 0.0, np.array([0.5, 0.0]), LO, HI, ON, 1.0)
    np.testing.assert_allclose(fast.u_min, [-0.2, -0.02], rtol=1e-12)
    np.testing.assert_allclose(fast.u_max, [-0.2, 0.02], rtol=1e-12)


def test_force_limits_keep_the_compensation_centre() -> None:
    # limits centred on u_c* = (0.05, -0.1) (docs/pmpc.md): Ks^F u + (1 - Ks^F) u_c* - Kt^F with
    # the same Ks^F = 0.44 and Kt^F = 0.55 v as above; at Ks^F = 1 (kappa = 1) lim itself
    v, u_c = np.array([0.2, -0.1]), np.array([0.05, -0.1])
    lim = dataclasses.replace(_lim(0.8, 0.1 * v), u_c=u_c)
    out = force_limits(lim, 0.5, v, LO, HI, ON, 1.0)
    shift = 0.56 * u_c  # (1 - 0.44) u_c*
    np.testing.assert_allclose(out.u_max, np.clip(np.array([-0.022, 0.143]) + shift, LO, HI),
                               rtol=1e-12)
    np.testing.assert_allclose(out.u_min, np.clip(np.array([-0.198, -0.033]) + shift, LO, HI),
                               rtol=1e-12)
    np.testing.assert_array_equal(out.u_c, u_c)
    assert np.all(out.u_min <= out.u_max) and np.all(out.u_min >= LO) and np.all(out.u_max <= HI)


def test_kappa_one_is_the_limits_of_eqs_11_14() -> None:
    lim = _lim(0.7, np.array([0.01, -0.02]))
    assert force_limits(lim, 1.0, np.array([0.1, -0.2]), LO, HI, ON, 1.0) is lim


def test_kappa_zero_centres_the_limits_on_braking() -> None:
    # kappa = 0: Kt^F = gamma_F v, the limits are -v +- Ks beta_F 0.2: the braking control -v
    # (the pMPC's fallback with brake_dt = 1) in the middle
    v = np.array([0.15, -0.05])
    out = force_limits(_lim(0.9, np.array([0.01, -0.002])), 0.0, v, LO, HI, ON, 1.0)
    np.testing.assert_allclose(out.u_max, -v + 0.9 * 0.1 * 0.2, rtol=1e-12)
    np.testing.assert_allclose(out.u_min, -v - 0.9 * 0.1 * 0.2, rtol=1e-12)


# ------------------------------------------------------------------ properties (Monte Carlo)
def test_properties_over_random_draws() -> None:
    """2000 seeded draws, velocities up to 7.5x the box: inside the box and non-empty; for
    kappa_2 < kappa_1 the largest next speed |v + u| allowed falls, and projecting a control of
    the limits at kappa_1 onto those at kappa_2 never raises its next speed."""
    rng = np.random.default_rng(7)
    gamma_t, gamma_f = 0.2, 1.0  # gamma_F = 1 / brake_dt, brake_dt = 1: v_next = v + u
    for _ in range(2000):
        v = rng.uniform(-1.5, 1.5, 2) * rng.integers(0, 2, 2)  # some joints at rest
        Ks = rng.uniform(0.3, 1.0)
        lim = _lim(Ks, rng.uniform(0.0, gamma_t) * v)
        k1 = rng.uniform(0.0, 1.0)
        k2 = rng.uniform(0.0, k1)
        cfg = dataclasses.replace(ON, beta_f=rng.uniform(0.01, 1.0))
        a, b = (force_limits(lim, k, v, LO, HI, cfg, gamma_f) for k in (k1, k2))
        for out in (a, b):
            assert np.all(out.u_min <= out.u_max)
            assert np.all(out.u_min >= LO) and np.all(out.u_max <= HI)

        def top_speed(out: ControlLimits, v: np.ndarray = v) -> np.ndarray:
            return np.maximum(np.abs(v + out.u_min), np.abs(v + out.u_max))

        assert np.all(top_speed(b) <= top_speed(a) + 1e-15)
        u = rng.uniform(a.u_min, a.u_max)
        assert np.all(np.abs(v + b.clip(u)) <= np.abs(v + u) + 1e-15)
        # the stop is reached where the limits at kappa_1 reached it
        stops = (a.u_min <= -v) & (-v <= a.u_max)
        assert np.all((b.u_min <= -v)[stops] & (-v <= b.u_max)[stops])


def test_config_validation() -> None:
    for bad in ({"threshold_n": -1.0}, {"threshold_n": math.nan}, {"gain": 0.0},
                {"beta_f": 0.0}, {"beta_f": 1.5}, {"gamma_f": -0.1}, {"threshold_n": True},
                {"recovery": 0.0}, {"recovery": 1.5}):
        with pytest.raises(ValueError):
            ForceSafetyConfig(**bad)  # type: ignore[arg-type]
    assert not ForceSafetyConfig().enabled and RECOMMENDED_MIXING.enabled
    assert ForceSafetyConfig(gamma_f=None).gamma_for(0.5) == 2.0


# ------------------------------------------------------------------ pMPC and controller
def _transitions(seed: int, n: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random smooth transitions of a 2-joint arm (a damped double integrator)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, 4))
    u = rng.uniform(-BOX, BOX, (n, 2))
    x1 = x.copy()
    x1[:, 2:] = 0.9 * x[:, 2:] + u
    x1[:, :2] += 0.1 * x1[:, 2:]
    return ARM.embed(x), u, ARM.embed(x1)


def _loss() -> ca.Function:
    s, ref = ca.SX.sym("s", 2 * ARM.D), ca.SX.sym("ref", ARM.D)
    return ca.Function("l", [s, ref], [ca.sumsqr(s[: ARM.D] - ref)], ["s", "ref"], ["l"])


@functools.cache
def _controller(fallback: str = "brake", budget: float | None = None) -> ContactSafeController:
    model = DynamicsModel(ARM, n_features=M, seed=0).fit(*_transitions(1))
    limits = LimitsConfig.from_log(6.0, 6.0, u_min=-BOX, u_max=BOX, gamma_t=0.2)
    return ContactSafeController(model, _loss(), limits,
                                 PMPCConfig(horizon=5, brake_dt=1.0, fallback=fallback,
                                            time_budget_s=budget), force_safety=ON)


def _state(v: np.ndarray) -> np.ndarray:
    mu = ARM.from_angles(np.array([0.3, -0.4]), v)
    return np.concatenate([mu, np.zeros_like(mu)])


def _refs(c: ContactSafeController) -> np.ndarray:
    return np.tile(ARM.from_angles(np.array([1.0, 0.5]), np.zeros(2)), (c.horizon, 1))


@pytest.mark.parametrize("force", [0.0, 60.0, 120.0, 1e9, math.nan, -3.0, math.inf])
def test_plan_inside_the_force_limits_and_the_box(force: float) -> None:
    c = _controller()
    c.reset()
    s = _state(np.array([0.4, -0.3]))
    step = c.act(s, _refs(c), contact_force=force)
    kappa = force_factor(ON, force)
    assert step.force_factor == kappa
    expect = c.pmpc.step_limits(s, 1.0, c.var_ref, kappa)
    np.testing.assert_array_equal(step.u_min, expect.u_min)
    np.testing.assert_array_equal(step.u_max, expect.u_max)
    assert np.all(step.u_min <= step.control) and np.all(step.control <= step.u_max)
    assert np.all(np.abs(step.control) <= BOX)


@pytest.mark.parametrize("fallback", ["brake", "shifted_plan"])
def test_every_fallback_lies_in_the_force_limits(fallback: str) -> None:
    # a time budget no evaluation fits in: every solve fails and falls back
    c = _controller(fallback, budget=1e-9)
    c.reset()
    s = _state(np.array([0.5, 0.2]))
    first = c.act(s, _refs(c))  # a previous plan under the limits without force
    assert first.fallback and first.force_factor == 1.0
    for force in (80.0, 500.0, math.nan):
        step = c.act(s, _refs(c), contact_force=force)
        lim = c.pmpc.step_limits(s, 1.0, c.var_ref, force_factor(ON, force))
        assert step.fallback and lim.contains(step.control)
        # never a faster next velocity than the limits without force allow
        v = s[4:6]
        assert np.all(np.abs(v + step.control) <=
                      np.maximum(np.abs(v + first.u_min), np.abs(v + first.u_max)))
    # a non-finite input brakes inside the force limits as well
    bad = _refs(c).copy()
    bad[0, 0] = math.nan
    res = c.pmpc.solve(s, bad, c.model_params, var_ref=c.var_ref, force_factor=0.0)
    assert res.fallback == "brake"
    assert c.pmpc.step_limits(s, 0.0, c.var_ref, 0.0).contains(res.u0)


def test_guard_reacts_to_a_spike_within_one_step() -> None:
    """A plan made at kappa = 1 and a spike measured just before it is applied: the control sent
    is inside the braking limits of kappa(F), and its next speed is not above the planned one."""
    c = _controller()
    c.reset()
    v = np.array([0.35, -0.25])
    s = _state(v)
    step = c.act(s, _refs(c), contact_force=10.0)
    assert step.force_factor == 1.0
    guarded = c.guard(step, 150.0)
    kappa = math.exp(-0.05 * 100.0)
    assert guarded.force_factor == pytest.approx(kappa, rel=1e-15)
    expect = force_limits(step.model_limits, kappa, v, LO, HI, ON, 1.0)  # type: ignore[arg-type]
    np.testing.assert_array_equal(guarded.u_min, expect.u_min)
    np.testing.assert_array_equal(guarded.u_max, expect.u_max)
    assert expect.contains(guarded.control)
    assert np.all(np.abs(v + guarded.control) <= np.abs(v + step.control))
    # a lower force afterwards never loosens what was planned
    assert c.guard(step, 10.0) is step
    assert c.guard(guarded, 10.0) is guarded
    assert c.guard(step, math.nan).force_factor == 0.0


def test_force_off_is_the_paper_controller() -> None:
    c = _controller()
    off = ContactSafeController(c.model, _loss(), c.limits_config,
                                PMPCConfig(horizon=5, brake_dt=1.0))
    s = _state(np.array([0.3, 0.1]))
    a = off.act(s, _refs(off), contact_force=1e6)
    b = off.guard(a, 1e6)
    assert b is a and a.force_factor == 1.0


def test_force_safety_checks_its_conditions() -> None:
    model = DynamicsModel(ARM, n_features=M, seed=0)
    limits = LimitsConfig.from_log(6.0, 6.0, u_min=-BOX, u_max=BOX, gamma_t=0.2)
    for gamma_f in (0.1, 1.5):  # weaker than gamma_t = 0.2; reversing the velocity
        with pytest.raises(ValueError, match="gamma_F"):
            ContactSafeController(model, _loss(), limits, PMPCConfig(horizon=3, brake_dt=1.0),
                                  force_safety=dataclasses.replace(ON, gamma_f=gamma_f))
    shifted = LimitsConfig.from_log(6.0, 6.0, u_min=0.05, u_max=BOX, gamma_t=0.2)
    with pytest.raises(ValueError, match="containing 0"):
        ContactSafeController(model, _loss(), shifted, PMPCConfig(horizon=3, brake_dt=1.0),
                              force_safety=ON)


def test_guard_brakes_from_the_measured_velocity() -> None:
    """With the measured state the braking translation uses its velocities (the young model's
    predicted one can be far off): the control sent lies in Eq. F2's limits at the measured v,
    and its next speed is not raised, or is the slowest those limits allow."""
    c = _controller()
    c.reset()
    v_plan, v_meas = np.array([0.02, -0.01]), np.array([0.3, -0.25])
    step = c.act(_state(v_plan), _refs(c))
    kappa = math.exp(-0.05 * 40.0)
    guarded = c.guard(step, 90.0, _state(v_meas))
    expect = force_limits(step.model_limits, kappa, v_meas, LO, HI, ON, 1.0)  # type: ignore
    np.testing.assert_array_equal(guarded.u_min, expect.u_min)
    np.testing.assert_array_equal(guarded.u_max, expect.u_max)
    before, after = np.abs(v_meas + step.control), np.abs(v_meas + guarded.control)
    slowest = np.where((v_meas + expect.u_min) * (v_meas + expect.u_max) <= 0, 0.0,
                       np.minimum(np.abs(v_meas + expect.u_min), np.abs(v_meas + expect.u_max)))
    assert np.all((after <= before) | np.isclose(after, slowest, rtol=0, atol=1e-15))


def test_kappa_recovers_by_rho_per_step() -> None:
    """Eq. F3: after a spike (kappa 0) a force under F_0 reopens the limits by rho = 0.25 per
    control step, planned or guarded; reset forgets it."""
    c = _controller()
    c.reset()
    s, refs = _state(np.array([0.1, 0.0])), _refs(c)
    assert c.act(s, refs, contact_force=1e4).force_factor < 1e-200  # exp(-0.05 x 9950)
    seen = [c.act(s, refs, contact_force=0.0).force_factor for _ in range(5)]
    assert seen == [0.25, 0.5, 0.75, 1.0, 1.0]
    step = c.act(s, refs, contact_force=0.0)
    assert c.guard(step, 1e4).force_factor < 1e-200  # the guard's kappa is remembered too
    assert c.act(s, refs, contact_force=0.0).force_factor == 0.25
    c.reset()
    assert c.act(s, refs, contact_force=0.0).force_factor == 1.0
