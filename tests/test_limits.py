"""Uncertainty-aware control limits (Eqs. 11-14): closed forms, limits, derivatives, modes."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csmbrl.control.limits import (
    NORM_EPS,
    LimitsConfig,
    control_limits,
    limits_function,
    n_positions,
    paper_gamma_t,
)
from csmbrl.model.layout import StateLayout

LAYOUT = StateLayout(2)
D = LAYOUT.D


def _state(theta: np.ndarray, v: np.ndarray, var: np.ndarray) -> np.ndarray:
    return np.concatenate([LAYOUT.from_angles(theta, v), var])


def _closed_form(cfg: LimitsConfig, s: np.ndarray, n_inv: float = 0.0):
    """Eqs. 11-14 written out directly from the paper (independent of csmbrl.control.limits)."""
    var_p = s[D:D + 4]  # sin, cos variances of the 2 joints
    v = s[4:6]
    r = {"unsafe": 0.0, "model": float(np.linalg.norm(var_p)), "global": n_inv}[cfg.mode]
    Ks = (1 - cfg.beta_s) * math.exp(-cfg.alpha_s * r) + cfg.beta_s
    Kt = (1 - math.exp(-cfg.alpha_t * r)) * cfg.gamma_t * v
    # Eqs. 11-12, then intersected with the base box [u_min, u_max]
    lo, hi = cfg.u_min, cfg.u_max
    return (np.minimum(np.maximum(Ks * lo - Kt, lo), hi),
            np.minimum(np.maximum(Ks * hi - Kt, lo), hi), Ks, Kt)


states = st.builds(
    lambda th, v, lv: _state(np.array(th), np.array(v), 10.0 ** np.array(lv)),
    st.lists(st.floats(-math.pi, math.pi), min_size=2, max_size=2),
    st.lists(st.floats(-3.0, 3.0), min_size=2, max_size=2),
    st.lists(st.floats(-9.0, 1.0), min_size=6, max_size=6),
)
configs = st.builds(
    lambda la_s, la_t, b, g, mode: LimitsConfig(alpha_s=math.exp(la_s), alpha_t=math.exp(la_t),
                                                beta_s=b, gamma_t=g, mode=mode),
    st.floats(-2.0, 10.0), st.floats(-2.0, 10.0), st.floats(0.05, 1.0), st.floats(0.0, 1.0),
    st.sampled_from(["unsafe", "model", "global"]),
)


@settings(max_examples=60, deadline=None)
@given(cfg=configs, s=states, n_inv=st.floats(0.0, 1.0))
def test_numpy_and_casadi_match_the_closed_form(cfg: LimitsConfig, s: np.ndarray,
                                                n_inv: float) -> None:
    lo, hi, Ks, Kt = _closed_form(cfg, s, n_inv)
    f = limits_function(LAYOUT, cfg)(s=s, n_inv=n_inv)
    lim = control_limits(LAYOUT, cfg, s, n_inv)
    # the smoothed norm differs from the norm by < NORM_EPS; alpha <= e^10 scales that to
    # < 2.3e-8 relative in the exponentials; round-off is ~1e-15
    tol = 3e-8
    for ref, num, sym in ((lo, lim.u_min, f["u_min"]), (hi, lim.u_max, f["u_max"]),
                          (Ks, lim.Ks, f["Ks"]), (Kt, lim.Kt, f["Kt"])):
        np.testing.assert_allclose(num, ref, rtol=0, atol=tol)
        np.testing.assert_allclose(np.asarray(sym).ravel(), np.ravel(num), rtol=0, atol=1e-14)
    # the feasible interval of one step is never empty and lies in the base box
    assert np.all(lim.u_min <= lim.u_max)
    assert np.all(lim.u_min >= cfg.u_min) and np.all(lim.u_max <= cfg.u_max)
    assert cfg.beta_s - 1e-15 <= lim.Ks <= 1.0 + 1e-15


def test_large_alpha_s_and_high_variance_shrink_to_beta_s_times_base() -> None:
    cfg = LimitsConfig(alpha_s=math.exp(10), alpha_t=0.0, beta_s=0.3)
    s = _state(np.array([0.4, -1.0]), np.array([0.7, -0.5]), np.full(6, 0.5))
    lim = control_limits(LAYOUT, cfg, s)
    # exp(-e^10 * 1) underflows to exactly 0: Ks = beta_s
    assert lim.Ks == 0.3
    np.testing.assert_allclose(lim.u_min, 0.3 * np.array([-0.2, -0.2]), rtol=1e-15)
    np.testing.assert_allclose(lim.u_max, 0.3 * np.array([0.2, 0.2]), rtol=1e-15)


def test_zero_variance_gives_the_base_limits() -> None:
    cfg = LimitsConfig()  # ln alpha = 6
    s = _state(np.array([0.1, 0.2]), np.array([2.0, -2.0]), np.zeros(6))
    lim = control_limits(LAYOUT, cfg, s)
    assert lim.Ks == 1.0 and np.all(lim.Kt == 0.0) and lim.sigma_p_norm == 0.0
    np.testing.assert_array_equal(lim.u_min, [-0.2, -0.2])
    np.testing.assert_array_equal(lim.u_max, [0.2, 0.2])


def test_translation_pushes_the_limits_against_the_velocity() -> None:
    cfg = LimitsConfig(alpha_s=0.0, alpha_t=math.exp(10), gamma_t=0.2)
    s = _state(np.zeros(2), np.array([1.5, -1.5]), np.full(6, 0.1))
    lim = control_limits(LAYOUT, cfg, s)
    # Kt = gamma_t v at saturated uncertainty: joint 1 (v > 0) shifted down, joint 2 up
    np.testing.assert_allclose(lim.Kt, [0.3, -0.3], rtol=1e-15)
    assert lim.u_max[0] < 0.0 < lim.u_min[1]  # only decelerating controls remain
    # Eqs. 11-12 give [-0.5, -0.1] and [0.1, 0.5]; the parts inside the box +-0.2 remain
    np.testing.assert_allclose(lim.u_min, [-0.2, 0.1], rtol=1e-14)
    np.testing.assert_allclose(lim.u_max, [-0.1, 0.2], rtol=1e-14)


def test_unsafe_mode_ignores_the_variance_and_global_mode_uses_n_inv() -> None:
    s = _state(np.zeros(2), np.array([1.0, 1.0]), np.full(6, 0.3))
    base = control_limits(LAYOUT, LimitsConfig.unsafe(), s)
    assert base.Ks == 1.0 and np.all(base.Kt == 0)
    g = LimitsConfig(alpha_s=math.exp(6), alpha_t=math.exp(6), mode="global")
    n_inv = 1.0 / 400.0
    lim = control_limits(LAYOUT, g, s, n_inv=n_inv)
    assert lim.Ks == pytest.approx(0.7 * math.exp(-math.exp(6) * n_inv) + 0.3, rel=1e-14)
    # the variance does not enter the global mode
    s2 = s.copy()
    s2[D:] = 1e-9
    assert control_limits(LAYOUT, g, s2, n_inv=n_inv).Ks == lim.Ks


@pytest.mark.parametrize("mode", ["model", "global"])
def test_jacobian_matches_central_differences(mode: str) -> None:
    cfg = LimitsConfig(alpha_s=math.exp(5), alpha_t=math.exp(6), mode=mode)
    f = limits_function(LAYOUT, cfg)
    s_sym, n_sym = ca.SX.sym("s", 2 * D), ca.SX.sym("n", 1)
    out = f(s=s_sym, n_inv=n_sym)
    y = ca.vertcat(out["u_min"], out["u_max"], out["Ks"], out["Kt"])
    x = ca.vertcat(s_sym, n_sym)
    J = ca.Function("J", [x], [ca.jacobian(y, x)])
    F = ca.Function("F", [x], [y])
    rng = np.random.default_rng(3)
    for _ in range(5):
        x0 = np.concatenate([_state(rng.uniform(-3, 3, 2), rng.uniform(-1, 1, 2),
                                    rng.uniform(1e-4, 2e-3, 6)), [rng.uniform(1e-4, 2e-3)]])
        # step h = 1e-7 on inputs ~1e-3: truncation ~h^2 |f'''| ~ 1e-14 * alpha^3 |..| ~ 1e-6,
        # round-off ~ eps / h ~ 1e-9; tolerance 1e-5 of the largest entry (~alpha ~ 400)
        h = 1e-7
        fd = np.column_stack([
            (np.asarray(F(x0 + h * e)).ravel() - np.asarray(F(x0 - h * e)).ravel()) / (2 * h)
            for e in np.eye(x0.size)
        ])
        Jn = np.asarray(J(x0))
        np.testing.assert_allclose(Jn, fd, rtol=0, atol=1e-5 * max(1.0, np.abs(Jn).max()))


def test_gradient_is_finite_at_zero_variance() -> None:
    f = limits_function(LAYOUT, LimitsConfig())
    s_sym = ca.SX.sym("s", 2 * D)
    g = ca.Function("g", [s_sym], [ca.jacobian(f(s=s_sym, n_inv=0)["Ks"], s_sym)])
    val = np.asarray(g(_state(np.zeros(2), np.zeros(2), np.zeros(6))))
    assert np.all(np.isfinite(val))
    assert NORM_EPS < 1e-9


def test_config_validation_and_helpers() -> None:
    cfg = LimitsConfig.from_log(6.0, None)
    assert cfg.alpha_s == pytest.approx(math.exp(6)) and cfg.alpha_t == 0.0
    assert cfg.ln_alpha_s == pytest.approx(6.0) and cfg.ln_alpha_t == -math.inf
    assert LimitsConfig.unsafe().is_unsafe and not LimitsConfig().is_unsafe
    lo, hi = LimitsConfig(u_min=(-0.1, -0.3), u_max=0.2).base_limits(2)
    np.testing.assert_array_equal(lo, [-0.1, -0.3])
    np.testing.assert_array_equal(hi, [0.2, 0.2])
    bad = [dict(u_min=0.2, u_max=0.1), dict(u_min=(-1, -1), u_max=(1, 1, 1)),
           dict(alpha_s=-1.0), dict(alpha_t=math.nan), dict(beta_s=0.0), dict(beta_s=1.5),
           dict(gamma_t=-0.1), dict(mode="safe"), dict(u_max=math.inf), dict(u_min=[])]
    for kwargs in bad:
        with pytest.raises(ValueError):
            LimitsConfig(**kwargs)
    with pytest.raises(ValueError, match="controls"):
        LimitsConfig(u_min=(-1, -1, -1), u_max=1).base_limits(2)


def test_bad_states_are_rejected() -> None:
    cfg = LimitsConfig()
    with pytest.raises(ValueError, match="shape"):
        control_limits(LAYOUT, cfg, np.zeros(6))
    s = _state(np.zeros(2), np.zeros(2), np.zeros(6))
    s[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        control_limits(LAYOUT, cfg, s)
    with pytest.raises(ValueError, match="n_inv"):
        control_limits(LAYOUT, cfg, np.zeros(12), n_inv=-1.0)
    with pytest.raises(TypeError):
        limits_function(object(), cfg)  # type: ignore[arg-type]


def test_translation_wholly_outside_the_box_collapses_to_the_braking_bound() -> None:
    # v = 3 rad/s > u_max / gamma_t = 1: Eq. 11 gives u_max = 0.2 - 0.6 = -0.4 < u_min = -0.2
    cfg = LimitsConfig(alpha_s=0.0, alpha_t=math.exp(10), gamma_t=0.2)
    s = _state(np.zeros(2), np.array([3.0, -3.0]), np.full(6, 0.1))
    lim = control_limits(LAYOUT, cfg, s)
    # joint 1 (v > 0): both bounds at -0.2, the hardest deceleration; joint 2 mirrored
    np.testing.assert_array_equal(lim.u_min, [-0.2, 0.2])
    np.testing.assert_array_equal(lim.u_max, [-0.2, 0.2])
    f = limits_function(LAYOUT, cfg)(s=s, n_inv=0.0)
    np.testing.assert_array_equal(f["u_min"].full().ravel(), lim.u_min)
    np.testing.assert_array_equal(f["u_max"].full().ravel(), lim.u_max)
    np.testing.assert_array_equal(lim.clip(np.array([0.15, np.nan])), [-0.2, 0.2])


# general layouts: a cart-pole (x [m], theta [rad], x_dot, theta_dot; only the cart actuated) and
# a 2-joint arm with one unactuated angle and a prismatic joint
CARTPOLE = StateLayout(kinds=("position", "angle", "velocity", "velocity"), actuated=(2,))
MIXED = StateLayout(kinds=("angle", "position", "angle", "velocity", "velocity", "velocity"),
                    actuated=(5, 3))


@st.composite
def general_cases(draw: st.DrawFn):
    layout = draw(st.sampled_from([LAYOUT, CARTPOLE, MIXED, StateLayout(4)]))
    U = layout.U
    lo = np.array(draw(st.lists(st.floats(-5.0, 1.0), min_size=U, max_size=U)))
    width = np.array(draw(st.lists(st.floats(1e-3, 6.0), min_size=U, max_size=U)))
    cfg = LimitsConfig(u_min=tuple(lo), u_max=tuple(lo + width),
                       alpha_s=math.exp(draw(st.floats(-2.0, 10.0))),
                       alpha_t=math.exp(draw(st.floats(-2.0, 10.0))),
                       beta_s=draw(st.floats(0.05, 1.0)), gamma_t=draw(st.floats(0.0, 10.0)),
                       mode=draw(st.sampled_from(["unsafe", "model", "global"])))
    mu = np.array(draw(st.lists(st.floats(-20.0, 20.0), min_size=layout.D,
                                max_size=layout.D)))
    var = 10.0 ** np.array(draw(st.lists(st.floats(-12.0, 2.0), min_size=layout.D,
                                         max_size=layout.D)))
    u = np.array(draw(st.lists(st.floats(-1e3, 1e3) | st.just(math.nan),
                               min_size=U, max_size=U)))
    return layout, cfg, np.concatenate([mu, var]), draw(st.floats(0.0, 1.0)), u


@pytest.mark.slow  # 150 property cases through CasADi and numpy
@settings(max_examples=150, deadline=None)
@given(case=general_cases())
def test_limits_in_force_never_leave_the_box(case) -> None:
    layout, cfg, s, n_inv, u = case
    lo, hi = cfg.base_limits(layout.U)
    lim = control_limits(layout, cfg, s, n_inv)
    f = limits_function(layout, cfg)(s=s, n_inv=n_inv)
    for num, sym in ((lim.u_min, f["u_min"]), (lim.u_max, f["u_max"]), (lim.Kt, f["Kt"])):
        np.testing.assert_allclose(sym.full().ravel(), num, rtol=1e-14, atol=1e-14)
    assert np.all(lo <= lim.u_min) and np.all(lim.u_min <= lim.u_max)
    assert np.all(lim.u_max <= hi)
    applied = lim.clip(u)
    assert np.all(lo <= applied) and np.all(applied <= hi) and lim.contains(applied)
    # Kt reads the actuated velocities only (Eq. 14)
    Ks = lim.Ks
    r = {"unsafe": 0.0, "model": lim.sigma_p_norm, "global": n_inv}[cfg.mode]
    mu_v = s[: layout.D][layout.vel]
    np.testing.assert_allclose(lim.Kt, (1 - math.exp(-cfg.alpha_t * r)) * cfg.gamma_t * mu_v,
                               rtol=1e-14, atol=1e-300)
    assert cfg.beta_s - 1e-15 <= Ks <= 1 + 1e-15


@settings(max_examples=60, deadline=None)
@given(b=st.floats(0.01, 5.0), v_max=st.floats(0.1, 20.0), frac=st.floats(-1.0, 1.0),
       beta=st.floats(0.05, 1.0), ln_a=st.floats(-2.0, 10.0), var=st.floats(1e-8, 10.0))
def test_paper_gamma_t_prevents_over_translation(b: float, v_max: float, frac: float,
                                                 beta: float, ln_a: float, var: float) -> None:
    """gamma_t = u_bound / v_max: up to the max velocity Eqs. 11-12 keep an interval of width
    >= beta_s u_bound inside the box +-b (the intersection never collapses)."""
    g = paper_gamma_t(-b, b, v_max)
    assert g == pytest.approx(b / v_max, rel=1e-15)
    cfg = LimitsConfig(u_min=-b, u_max=b, alpha_s=math.exp(ln_a), alpha_t=math.exp(ln_a),
                       beta_s=beta, gamma_t=g)
    mu = CARTPOLE.embed(np.array([0.0, 0.3, frac * v_max, -2.0]))  # x_dot = frac v_max
    s = np.concatenate([mu, [var, var, var, 0.0, 0.0]])
    lim = control_limits(CARTPOLE, cfg, s)
    assert lim.u_max[0] - lim.u_min[0] >= beta * b * (1 - 1e-12)


def test_paper_gamma_t_rule_and_validation() -> None:
    assert paper_gamma_t(-0.2, 0.2, 1.0) == pytest.approx(0.2)  # the arms (paper Sec. V)
    assert paper_gamma_t(-2.0, 2.0, 8.0) == pytest.approx(0.25)  # Pendulum-v1
    # per control: the smallest ratio, so no control is over-translated
    assert paper_gamma_t((-1.0, -3.0), (1.0, 3.0), (10.0, 10.0)) == pytest.approx(0.1)
    for bad in ((-1.0, 1.0, 0.0), (-1.0, 1.0, math.inf), ((-1.0, -1.0), 1.0, (1.0, 2.0, 3.0))):
        with pytest.raises(ValueError):
            paper_gamma_t(*bad)


# ------------------------------------------------------------------ measure "prior"
# (beyond the paper, docs/model.md): r = ||Sigma_p / Sigma_p^0||_2 / sqrt(n_pos)

PRIOR = dict(mode="model", measure="prior")
N_POS = n_positions(LAYOUT)


def _closed_form_prior(cfg: LimitsConfig, s: np.ndarray, var_ref: np.ndarray):
    """Eqs. 11-14 with r = RMS of Sigma_p / Sigma_p^0, written out directly."""
    r = float(np.sqrt(np.mean((s[D:D + 4] / var_ref) ** 2)))
    Ks = (1 - cfg.beta_s) * math.exp(-cfg.alpha_s * r) + cfg.beta_s
    Kt = (1 - math.exp(-cfg.alpha_t * r)) * cfg.gamma_t * s[4:6]
    lo, hi = cfg.u_min, cfg.u_max
    return (np.minimum(np.maximum(Ks * lo - Kt, lo), hi),
            np.minimum(np.maximum(Ks * hi - Kt, lo), hi), Ks, Kt, r)


var_refs = st.lists(st.floats(-6.0, 2.0), min_size=N_POS, max_size=N_POS).map(
    lambda lv: 10.0 ** np.array(lv))


@settings(max_examples=60, deadline=None)
@given(la_s=st.floats(-2.0, 6.0), la_t=st.floats(-2.0, 6.0), b=st.floats(0.05, 1.0),
       g=st.floats(0.0, 1.0), s=states, var_ref=var_refs)
def test_prior_measure_matches_its_closed_form(la_s: float, la_t: float, b: float, g: float,
                                               s: np.ndarray, var_ref: np.ndarray) -> None:
    cfg = LimitsConfig(alpha_s=math.exp(la_s), alpha_t=math.exp(la_t), beta_s=b, gamma_t=g,
                       **PRIOR)
    lo, hi, Ks, Kt, r = _closed_form_prior(cfg, s, var_ref)
    lim = control_limits(LAYOUT, cfg, s, var_ref=var_ref)
    f = limits_function(LAYOUT, cfg)(s=s, n_inv=0.0, var_ref=var_ref)
    # smoothing: |r - r_exact| <= eps (1 + r) / sqrt(n_pos) (+ round-off); alpha <= e^6
    # scales it in the exponentials
    tol_r = 2 * NORM_EPS * (1 + r) / math.sqrt(N_POS) + 1e-14 * r
    assert abs(lim.r - r) <= tol_r
    tol = 1e-14 + math.exp(6) * tol_r
    for ref, num, sym in ((lo, lim.u_min, f["u_min"]), (hi, lim.u_max, f["u_max"]),
                          (Ks, lim.Ks, f["Ks"]), (Kt, lim.Kt, f["Kt"]), (r, lim.r, f["r"])):
        np.testing.assert_allclose(num, ref, rtol=1e-12, atol=tol)
        np.testing.assert_allclose(np.asarray(sym).ravel(), np.ravel(num), rtol=1e-13,
                                   atol=1e-14)


def test_prior_measure_is_one_at_the_prior_and_zero_at_zero_variance() -> None:
    cfg = LimitsConfig(alpha_s=2.0, alpha_t=3.0, gamma_t=0.2, **PRIOR)
    var_ref = np.array([0.3, 0.7, 0.2, 1.1])
    s = _state(np.array([0.3, -0.2]), np.array([0.5, -1.0]), np.r_[var_ref, 0.4, 0.4])
    lim = control_limits(LAYOUT, cfg, s, var_ref=var_ref)
    f = limits_function(LAYOUT, cfg)(s=s, n_inv=0.0, var_ref=var_ref)
    # the same smoothed norm above and below: exactly 1
    assert lim.r == 1.0 and float(f["r"]) == 1.0
    assert lim.Ks == (1 - 0.3) * math.exp(-2.0) + 0.3
    np.testing.assert_array_equal(lim.Kt, (1 - math.exp(-3.0)) * 0.2 * np.array([0.5, -1.0]))
    zero = control_limits(LAYOUT, cfg, _state(np.zeros(2), np.ones(2), np.zeros(6)),
                          var_ref=var_ref)
    assert zero.r == 0.0 and zero.Ks == 1.0 and np.all(zero.Kt == 0.0)
    # the paper's measure at the same state: r = ||Sigma_p||_2 (variance units)
    paper = control_limits(LAYOUT, LimitsConfig(alpha_s=2.0), s, var_ref=var_ref)
    assert paper.r == pytest.approx(np.linalg.norm(var_ref), rel=1e-15, abs=2 * NORM_EPS)
    assert paper.r == paper.sigma_p_norm == lim.sigma_p_norm


@settings(max_examples=60, deadline=None)
@given(var_ref=var_refs, lv=st.lists(st.floats(-8.0, 2.0), min_size=N_POS, max_size=N_POS),
       t=st.floats(1.01, 100.0), la=st.floats(-2.0, 6.0), b=st.floats(0.05, 0.95),
       g=st.floats(0.01, 1.0), v=st.floats(0.01, 3.0), w=st.floats(1.01, 3.0))
def test_the_papers_properties_hold_under_the_prior_measure(var_ref, lv, t, la, b, g, v,
                                                              w) -> None:
    """A1-A4 (Ks) and B1-B4 (Kt) of paper Sec. IV-A.3 with r = ||Sigma_p|| / ||Sigma_p^0||."""
    a = math.exp(la)
    cfg = LimitsConfig(alpha_s=a, alpha_t=a, beta_s=b, gamma_t=g, **PRIOR)
    var_p = 10.0 ** np.array(lv)
    th = np.array([0.1, 0.2])

    def lim(var_p: np.ndarray, vel: float, c: LimitsConfig = cfg):
        s = _state(th, np.array([vel, -vel]), np.r_[var_p, 0.1, 0.1])
        return control_limits(LAYOUT, c, s, var_ref=var_ref)

    low, high = lim(var_p, v), lim(t * var_p, v)
    assert high.r > low.r > 0
    assert high.Ks <= low.Ks  # A1: Ks decreases with uncertainty
    assert b <= high.Ks <= low.Ks <= 1.0  # A2: the minimum beta_s
    assert lim(1e6 * var_ref, v).Ks == pytest.approx(b, abs=1e-12)  # r = 1e6: e^{-a r} ~ 0
    assert lim(np.zeros(N_POS), v).Ks == 1.0  # A3: 1 at zero variance
    bigger_a = lim(var_p, v, LimitsConfig(alpha_s=2 * a, alpha_t=a, beta_s=b, gamma_t=g,
                                          **PRIOR))
    assert bigger_a.Ks <= low.Ks  # A4: alpha_s tunes the sensitivity
    # B1: Kt grows with |mu_v| under uncertainty (and with the uncertainty)
    assert np.all(np.abs(lim(var_p, w * v).Kt) > np.abs(low.Kt))
    assert np.all(np.abs(high.Kt) >= np.abs(low.Kt)) and np.all(low.Kt * [1, -1] > 0)
    assert np.all(lim(np.zeros(N_POS), v).Kt == 0.0)  # B2: 0 at zero variance
    more_t = lim(var_p, v, LimitsConfig(alpha_s=a, alpha_t=2 * a, beta_s=b, gamma_t=g,
                                        **PRIOR))
    assert np.all(np.abs(more_t.Kt) >= np.abs(low.Kt))  # B3: alpha_t tunes it
    more_g = lim(var_p, v, LimitsConfig(alpha_s=a, alpha_t=a, beta_s=b, gamma_t=2 * g,
                                        **PRIOR))
    np.testing.assert_allclose(more_g.Kt, 2 * low.Kt, rtol=1e-14)  # B4: linear in gamma_t


def test_alpha_for_a_target_scaling_is_eq_13_solved() -> None:
    # "Ks = 0.5 where the model still has half its prior uncertainty"
    a = LimitsConfig.alpha_for(0.5, 0.5)
    assert a == math.log((1 - 0.3) / (0.5 - 0.3)) / 0.5
    cfg = LimitsConfig(alpha_s=a, **PRIOR)
    var_ref = np.array([0.2, 0.4, 0.1, 0.3])
    s = _state(np.zeros(2), np.zeros(2), np.r_[0.5 * var_ref, 0.0, 0.0])
    assert control_limits(LAYOUT, cfg, s, var_ref=var_ref).Ks == pytest.approx(0.5, rel=1e-11)
    assert LimitsConfig.alpha_for(0.8, 2.0, beta_s=0.5) == pytest.approx(math.log(0.5 / 0.3) / 2,
                                                                         rel=1e-15)
    assert LimitsConfig.alpha_for(1.0, 0.7) == 0.0
    for bad in ((0.3, 0.5), (0.2, 0.5), (1.1, 0.5), (0.5, 0.0), (0.5, -1.0), (math.nan, 0.5),
                (0.5, math.inf), (True, 0.5)):
        with pytest.raises(ValueError):
            LimitsConfig.alpha_for(*bad)
    with pytest.raises(ValueError, match="beta_s"):
        LimitsConfig.alpha_for(0.5, 0.5, beta_s=0.0)


def test_prior_jacobian_in_s_matches_central_differences() -> None:
    cfg = LimitsConfig(alpha_s=3.0, alpha_t=5.0, **PRIOR)
    f = limits_function(LAYOUT, cfg)
    s_sym = ca.SX.sym("s", 2 * D)
    rng = np.random.default_rng(5)
    var_ref = rng.uniform(0.05, 0.5, N_POS)
    out = f(s=s_sym, n_inv=0.0, var_ref=var_ref)
    y = ca.vertcat(out["u_min"], out["u_max"], out["Ks"], out["Kt"], out["r"])
    J = ca.Function("J", [s_sym], [ca.jacobian(y, s_sym)])
    F = ca.Function("F", [s_sym], [y])
    for _ in range(5):
        s0 = _state(rng.uniform(-3, 3, 2), rng.uniform(-1, 1, 2), rng.uniform(0.01, 0.2, 6))
        # h = 1e-6 on entries ~0.1: truncation ~h^2 alpha^3 ~ 1e-10, round-off ~eps / h ~ 1e-10
        h = 1e-6
        fd = np.column_stack([
            (np.asarray(F(s0 + h * e)).ravel() - np.asarray(F(s0 - h * e)).ravel()) / (2 * h)
            for e in np.eye(s0.size)])
        Jn = np.asarray(J(s0))
        np.testing.assert_allclose(Jn, fd, rtol=0, atol=1e-7 * max(1.0, np.abs(Jn).max()))
        # r = ||rho|| / sqrt(n), rho = Sigma_p / Sigma_p^0: d r / d Sigma_p = rho / (Sigma_p^0
        # ||rho|| sqrt(n))
        rho = s0[D:D + 4] / var_ref
        np.testing.assert_allclose(
            Jn[-1, D:D + 4], rho / (var_ref * np.linalg.norm(rho) * math.sqrt(N_POS)),
            rtol=1e-9)
    val = np.asarray(J(_state(np.zeros(2), np.zeros(2), np.zeros(6))))
    assert np.all(np.isfinite(val))  # finite at zero variance (the smoothing)


def test_the_paper_measure_ignores_var_ref_and_the_prior_one_needs_it() -> None:
    s = _state(np.array([0.2, 0.1]), np.array([0.4, -0.3]), np.full(6, 2e-3))
    paper = limits_function(LAYOUT, LimitsConfig())
    a = paper(s=s, n_inv=0.0, var_ref=np.ones(N_POS))
    b = paper(s=s, n_inv=0.0, var_ref=np.full(N_POS, 1e-3))
    for k in ("u_min", "u_max", "Ks", "Kt", "r"):
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))
    assert paper.sparsity_jac("var_ref", "u_max").nnz() == 0  # structurally unused
    ref = control_limits(LAYOUT, LimitsConfig(), s)
    given_ = control_limits(LAYOUT, LimitsConfig(), s, var_ref=np.full(N_POS, 5.0))
    assert (ref.Ks, ref.r) == (given_.Ks, given_.r)
    cfg = LimitsConfig(**PRIOR)
    with pytest.raises(ValueError, match="needs var_ref"):
        control_limits(LAYOUT, cfg, s)
    for bad, match in ((np.ones(3), "shape"), (np.r_[1.0, 1.0, 0.0, 1.0], "> 0"),
                       (np.r_[1.0, -1.0, 1.0, 1.0], "> 0"), (np.r_[1.0, np.nan, 1, 1], "NaN"),
                       (np.r_[1.0, np.inf, 1, 1], "NaN")):
        for c in (cfg, LimitsConfig()):  # checked wherever given
            with pytest.raises(ValueError, match=match):
                control_limits(LAYOUT, c, s, var_ref=bad)
    with pytest.raises(ValueError, match="measure"):
        LimitsConfig(measure="relative")
    assert LimitsConfig().measure == "paper" and n_positions(StateLayout(3)) == 6
    assert n_positions(MIXED) == 5 and n_positions(CARTPOLE) == 3


def test_prior_measure_is_unit_free_per_position_output() -> None:
    # a unit change of output i scales its predicted and its prior variance by c_i^2 alike
    cfg = LimitsConfig(alpha_s=2.5, alpha_t=4.0, **PRIOR)
    rng = np.random.default_rng(11)
    var_ref = rng.uniform(0.01, 1.0, N_POS)
    s = _state(rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2), rng.uniform(1e-4, 0.5, 6))
    base = control_limits(LAYOUT, cfg, s, var_ref=var_ref)
    c2 = np.array([2.0**-6, 2.0**4, 1.0, 2.0**10])  # powers of 2: exact in floating point
    scaled = s.copy()
    scaled[D:D + 4] *= c2
    lim = control_limits(LAYOUT, cfg, scaled, var_ref=var_ref * c2)
    assert lim.r == pytest.approx(base.r, rel=1e-15) and lim.Ks == pytest.approx(base.Ks)
    paper = LimitsConfig(alpha_s=2.5)  # the paper's ||Sigma_p||_2 is not
    assert control_limits(LAYOUT, paper, scaled).r != pytest.approx(
        control_limits(LAYOUT, paper, s).r, rel=1e-3)
