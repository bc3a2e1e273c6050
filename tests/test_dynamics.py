"""Reformulated dynamics f_d (csmbrl.model.dynamics, paper Eq. 9) against Monte Carlo and limits."""

from __future__ import annotations

import functools
import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csmbrl.control.limits import NORM_EPS, LimitsConfig, control_limits
from csmbrl.loop.config import MBRLConfig
from csmbrl.model.dynamics import DynamicsConfig, DynamicsModel
from csmbrl.model.layout import StateLayout
from csmbrl.model.lgmff import LGMFFConfig

N_SIGMA = 5.0  # 5 standard errors: a false failure is a < 1e-6 event per checked number
EPS = np.finfo(float).eps
LAYOUT = StateLayout(2)


def arm_transitions(rng: np.random.Generator, n: int, dt: float = 0.1
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(S, U, S_next) of a damped two-joint arm in the paper's state layout."""
    th = rng.uniform(-np.pi, np.pi, (n, 2))
    v = rng.uniform(-1.0, 1.0, (n, 2))
    u = rng.uniform(-0.2, 0.2, (n, 2))
    acc = u - 0.5 * np.sin(th) - 0.1 * v
    v_next = v + acc * dt
    th_next = th + 0.5 * (v + v_next) * dt
    return LAYOUT.from_angles(th, v), u, LAYOUT.from_angles(th_next, v_next)


@functools.lru_cache(maxsize=4)
def trained(targets: str = "delta", seed: int = 0, n: int = 300) -> DynamicsModel:
    """A fitted model predicting the latent variance var f, the moments the references check."""
    S, U, S_next = arm_transitions(np.random.default_rng(seed), n)
    return DynamicsModel(LAYOUT, n_features=20, seed=seed, targets=targets, include_noise=False,
                         max_iter=40).fit(S, U, S_next)


def test_state_layout_indices_and_angles() -> None:
    lay = StateLayout(3)
    assert (lay.D, lay.U) == (9, 3)
    assert (lay.pos, lay.vel) == (slice(0, 6), slice(6, 9))
    th = np.array([0.3, -2.0, 3.0])
    mu = lay.from_angles(th, np.array([0.1, 0.2, 0.3]))
    np.testing.assert_allclose(mu[:3], np.sin(th), rtol=0, atol=0)
    np.testing.assert_allclose(lay.angles(mu), th, rtol=0, atol=4 * EPS)
    # a mean off the unit circle (moment matching shrinks it) still gives the angle
    np.testing.assert_allclose(lay.angles(np.concatenate([0.5 * mu[:6], mu[6:]])), th, atol=4 * EPS)
    x = ca.MX.sym("mu", 9)
    f = ca.Function("angles", [x], [lay.angles(x)])
    np.testing.assert_allclose(np.array(f(mu)).ravel(), th, rtol=0, atol=4 * EPS)
    with pytest.raises(ValueError, match="n_joints"):
        StateLayout(0)
    with pytest.raises(ValueError, match="shape"):
        lay.angles(np.zeros(4))


@pytest.mark.parametrize("targets", ["delta", "absolute"])
def test_untrained_model_predicts_prior(targets: str) -> None:
    model = DynamicsModel(LAYOUT, n_features=10, targets=targets, prior_signal_var=0.5)
    assert not model.is_trained and model.n_samples == 0
    theta = model.parameters()
    assert theta.shape == (model.n_params,)
    mu = LAYOUT.from_angles(np.array([0.4, -1.0]), np.array([0.2, -0.1]))
    var = np.full(6, 0.01)
    s_next = model.predict(np.concatenate([mu, var]), np.array([0.1, -0.1]))
    # zero weights: no predicted change; tr(Q) = 1 so the latent variance is sigma_f^2 exactly,
    # up to exp(S_ii - s_i) = exp(round-off of s_i) on the diagonal
    expect_mu = mu if targets == "delta" else np.zeros(6)
    expect_var = var + 0.5 if targets == "delta" else np.full(6, 0.5)
    np.testing.assert_allclose(s_next[:6], expect_mu, rtol=0, atol=0)
    np.testing.assert_allclose(s_next[6:], expect_var, rtol=0, atol=1e3 * EPS)


@pytest.mark.slow
@pytest.mark.parametrize("targets", ["delta", "absolute"])
def test_fd_matches_monte_carlo_through_trained_model(targets: str) -> None:
    model = trained(targets)
    rng = np.random.default_rng(21)
    mu = LAYOUT.from_angles(np.array([0.7, -2.2]), np.array([0.4, -0.3]))
    var = np.array([0.004, 0.01, 0.006, 0.003, 0.02, 0.03])
    u = np.array([0.1, -0.15])
    s_next = model.predict(np.concatenate([mu, var]), u)
    # x ~ N(mu, diag var); the latent next state given x is y ~ N(base + m(x), v(x)), base = x
    # (delta) or 0 (absolute). Write y = x + r(x) + sqrt(v) eps with r = base + m - x (small in
    # both modes); the noise eps and x's known moments are integrated out exactly (x is its own
    # control variate), so only r(x) is sampled:
    #   E[y]   = mu + E[r]
    #   Var[y] = var + E[h],  h = 2 (x - mu)(r - E r) + (r - E r)^2 + v
    # Each estimator is a sample mean; its standard error is std / sqrt(n). At n = 2e5 this is
    # 1e-4..1.1e-3 of Var[y], below the sqrt(2 / 1e6) = 1.4e-3 of a plain 1e6-sample variance.
    n = 200_000
    X = mu + np.sqrt(var) * rng.standard_normal((n, 6))
    mean, lat = model.model.predict(np.hstack([X, np.tile(u, (n, 1))]))
    r = mean if targets == "delta" else mean - X
    rc = r - r.mean(0)
    h = 2.0 * (X - mu) * rc + rc**2 + lat
    assert np.all(np.abs(s_next[:6] - (mu + r.mean(0))) <= N_SIGMA * r.std(0) / np.sqrt(n))
    assert np.all(np.abs(s_next[6:] - (var + h.mean(0))) <= N_SIGMA * h.std(0) / np.sqrt(n))


def test_zero_variance_limit_is_deterministic_prediction() -> None:
    model = trained("delta")
    rng = np.random.default_rng(22)
    S, U, _ = arm_transitions(rng, 5)
    out = model.predict(np.hstack([S, np.zeros((5, 6))]), U)
    mean, lat = model.model.predict(np.hstack([S, U]))
    Gmax = np.abs(model.moment_params().Gamma).max()
    tol = 1e3 * EPS * 4 * 20**2 * max(1.0, Gmax)  # 4M^2 terms of size <= max|Gamma|
    np.testing.assert_allclose(out[:, :6], S + mean, rtol=0, atol=tol)
    np.testing.assert_allclose(out[:, 6:], lat, rtol=0, atol=tol)


def test_theta_is_an_input_retraining_keeps_the_function() -> None:
    rng = np.random.default_rng(23)
    model = DynamicsModel(LAYOUT, n_features=12, seed=1, max_iter=20)
    f0 = model.fd_function()
    S, U, S_next = arm_transitions(rng, 150)
    model.fit(S, U, S_next)
    f1 = model.fd_function()
    theta1 = model.parameters()
    s = np.concatenate([S[0], np.full(6, 1e-3)])
    first = np.array(f1(s, U[0], theta1)).ravel()
    S2, U2, S2_next = arm_transitions(rng, 150)
    model.fit(S2, U2, 0.9 * S2_next)  # a different system
    assert model.fd_function() is f1 is f0
    theta2 = model.parameters()
    assert not np.array_equal(theta1, theta2)
    second = np.array(f1(s, U[0], theta2)).ravel()
    assert np.abs(second - first).max() > 1e-3
    np.testing.assert_array_equal(np.array(f1(s, U[0], theta1)).ravel(), first)
    np.testing.assert_allclose(model.predict(s, U[0]), second, rtol=0, atol=0)


def test_sx_and_mx_fd_agree_and_jacobian_matches_central_differences() -> None:
    model = trained("delta")
    theta = model.parameters()
    f_mx = model.fd_function("MX")
    f_sx = model.fd_function("SX")
    assert f_mx.name() == "f_d" and f_mx.name_in() == ["s", "u", "theta"]
    assert f_mx.name_out() == ["s_next"]
    s = np.concatenate([LAYOUT.from_angles(np.array([1.0, 0.3]), np.array([0.2, 0.5])),
                        np.array([0.01, 0.02, 0.01, 0.005, 0.03, 0.01])])
    u = np.array([0.05, -0.1])
    a = np.array(f_mx(s, u, theta)).ravel()
    b = np.array(f_sx(s, u, theta)).ravel()
    Gmax = np.abs(model.moment_params().Gamma).max()
    np.testing.assert_allclose(a, b, rtol=0, atol=1e3 * EPS * 4 * 20**2 * max(1.0, Gmax))
    s_sym, u_sym = ca.MX.sym("s", 12), ca.MX.sym("u", 2)
    x = ca.vertcat(s_sym, u_sym)
    jac = ca.Function("jac_fd", [s_sym, u_sym],
                      [ca.jacobian(f_mx(s_sym, u_sym, theta), x)])
    J = np.array(jac(s, u))
    h = 1e-6
    x0 = np.concatenate([s, u])
    J_fd = np.empty_like(J)
    for k in range(14):
        d = np.zeros(14)
        d[k] = h
        up = np.array(f_mx((x0 + d)[:12], (x0 + d)[12:], theta)).ravel()
        dn = np.array(f_mx((x0 - d)[:12], (x0 - d)[12:], theta)).ravel()
        J_fd[:, k] = (up - dn) / (2 * h)
    # truncation h^2 |f'''| / 6 ~ 1e-12, round-off eps |f| / h ~ 1e-10 for |f| ~ 1
    np.testing.assert_allclose(J, J_fd, rtol=0, atol=1e-7 * max(1.0, np.abs(J).max()))


def test_jacobian_with_respect_to_theta_matches_central_differences() -> None:
    # f_d carries a custom Jacobian for all inputs: check the theta block along random
    # directions against central differences
    S, U, S_next = arm_transitions(np.random.default_rng(3), 200)
    model = DynamicsModel(LAYOUT, n_features=8, seed=0, include_noise=True,
                          max_iter=20).fit(S, U, S_next)
    theta = model.parameters()
    f = model.fd_function()
    s = np.concatenate([S[5], np.array([0.01, 0.02, 0.01, 0.005, 0.03, 0.01])])
    th_sym = ca.MX.sym("theta", theta.size)
    jt = ca.Function("jac_theta", [th_sym], [ca.jacobian(f(s, U[5], th_sym), th_sym)])
    J = np.array(jt(theta).full())
    assert J.shape == (12, theta.size)
    rng = np.random.default_rng(4)
    h = 1e-6
    for _ in range(4):
        d = rng.standard_normal(theta.size) * np.maximum(np.abs(theta), 1e-3)
        fd = (np.array(f(s, U[5], theta + h * d)).ravel()
              - np.array(f(s, U[5], theta - h * d)).ravel()) / (2 * h)
        # truncation h^2 |f'''| |d|^3 / 6 and round-off eps |f| / h, both < 1e-8 here
        np.testing.assert_allclose(J @ d, fd, rtol=1e-6, atol=1e-8)


def test_second_derivatives_through_the_custom_jacobian_match_central_differences() -> None:
    # exact-Hessian solvers differentiate f_d's custom Jacobian once more
    model = trained("delta")
    theta = model.parameters()
    f = model.fd_function()
    s = np.concatenate([LAYOUT.from_angles(np.array([0.2, -0.9]), np.array([0.3, 0.1])),
                        np.full(6, 0.01)])
    u = ca.MX.sym("u", 2)
    y = ca.sumsqr(f(f(s, u, theta), u, theta))  # two steps, as in a horizon
    hess = ca.Function("hess_fd", [u], [ca.hessian(y, u)[0]])
    grad = ca.Function("grad_fd", [u], [ca.gradient(y, u)])
    u0 = np.array([0.05, -0.1])
    H = np.array(hess(u0))
    h = 1e-5
    H_fd = np.column_stack([
        (np.array(grad(u0 + h * e)).ravel() - np.array(grad(u0 - h * e)).ravel()) / (2 * h)
        for e in np.eye(2)
    ])
    # truncation h^2 |f''''| / 6 and round-off eps |g| / h: both < 1e-9 here
    np.testing.assert_allclose(H, H_fd, rtol=1e-6, atol=1e-9)


def _central_jacobian(f: ca.Function, s: np.ndarray, u: np.ndarray, theta: np.ndarray,
                      h: float = 1e-6) -> np.ndarray:
    """(12, 14) central differences of f_d with respect to x = [s; u]."""
    x0 = np.concatenate([s, u])
    cols = []
    for d in h * np.eye(14):
        up = np.array(f((x0 + d)[:12], (x0 + d)[12:], theta)).ravel()
        dn = np.array(f((x0 - d)[:12], (x0 - d)[12:], theta)).ravel()
        cols.append((up - dn) / (2 * h))
    return np.column_stack(cols)


@functools.lru_cache(maxsize=1)
def trained_noisy() -> DynamicsModel:
    S, U, S_next = arm_transitions(np.random.default_rng(0), 300)
    return DynamicsModel(LAYOUT, n_features=20, seed=0, include_noise=True,
                         max_iter=40).fit(S, U, S_next)


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["delta", "absolute", "noise"])
def test_fd_without_theta_derivatives_matches_default_in_s_and_u(variant: str) -> None:
    model = trained_noisy() if variant == "noise" else trained(variant)
    theta = model.parameters()
    exact = model.fd_function()
    fast = model.fd_function(theta_derivatives=False)
    assert fast is not exact and fast.name_in() == exact.name_in()
    assert model.fd_function(theta_derivatives=False) is fast  # cached like the default
    s = np.concatenate([LAYOUT.from_angles(np.array([-0.4, 2.1]), np.array([0.3, -0.6])),
                        np.array([0.02, 0.01, 0.005, 0.03, 0.01, 0.02])])
    u = np.array([-0.1, 0.15])
    # the same forward graph: bit-identical values
    np.testing.assert_array_equal(np.array(fast(s, u, theta)), np.array(exact(s, u, theta)))
    s_sym, u_sym, th_sym = ca.MX.sym("s", 12), ca.MX.sym("u", 2), ca.MX.sym("theta", theta.size)
    jacs = [ca.Function("jac_su", [s_sym, u_sym, th_sym],
                        [ca.jacobian(f(s_sym, u_sym, th_sym), ca.vertcat(s_sym, u_sym))])
            for f in (exact, fast)]
    J_exact, J_fast = (np.array(j(s, u, theta)) for j in jacs)
    # the same reverse sweeps restricted to (z, var): equal up to summation-order round-off
    scale = max(1.0, np.abs(J_exact).max())
    np.testing.assert_allclose(J_fast, J_exact, rtol=0, atol=1e3 * EPS * scale)
    # truncation h^2 |f'''| / 6 ~ 1e-12, round-off eps |f| / h ~ 1e-10 for |f| ~ 1
    np.testing.assert_allclose(J_fast, _central_jacobian(fast, s, u, theta), rtol=0,
                               atol=1e-7 * scale)
    # the theta block is a constant zero (no work), and only in this variant
    jt = ca.jacobian(fast(s_sym, u_sym, th_sym), th_sym)
    assert jt.shape == (12, theta.size) and jt.is_zero()
    assert not ca.jacobian(exact(s_sym, u_sym, th_sym), th_sym).is_constant()
    with pytest.raises(TypeError, match="theta_derivatives"):
        model.fd_function(theta_derivatives=0)  # type: ignore[arg-type]


def test_fd_without_theta_derivatives_hessian_in_u_matches_central_differences() -> None:
    # Ipopt's exact Hessian differentiates the (s, u) Jacobian once more, through a horizon
    model = trained("delta")
    theta = model.parameters()
    f = model.fd_function(theta_derivatives=False)
    s = np.concatenate([LAYOUT.from_angles(np.array([1.3, -0.2]), np.array([-0.2, 0.4])),
                        np.full(6, 0.02)])
    u1, u2 = ca.MX.sym("u1", 2), ca.MX.sym("u2", 2)
    u = ca.vertcat(u1, u2)
    y = ca.sumsqr(f(f(s, u1, theta), u2, theta))  # a 2-step rollout, two controls
    hess = ca.Function("hess_fd", [u], [ca.hessian(y, u)[0]])
    grad = ca.Function("grad_fd", [u], [ca.gradient(y, u)])
    u0 = np.array([0.05, -0.1, 0.12, 0.03])
    H = np.array(hess(u0))
    h = 1e-5
    H_fd = np.column_stack([
        (np.array(grad(u0 + h * e)).ravel() - np.array(grad(u0 - h * e)).ravel()) / (2 * h)
        for e in np.eye(4)
    ])
    # truncation h^2 |g'''| / 6 and round-off eps |g| / h: both < 1e-9 here
    np.testing.assert_allclose(H, H_fd, rtol=1e-6, atol=1e-9)
    # and the same Hessian as through the exact f_d (round-off of different sweep orders)
    g = model.fd_function()
    y_exact = ca.sumsqr(g(g(s, u1, theta), u2, theta))
    H_exact = np.array(ca.Function("hess_exact", [u], [ca.hessian(y_exact, u)[0]])(u0))
    np.testing.assert_allclose(H, H_exact, rtol=0, atol=1e3 * EPS * max(1.0, np.abs(H).max()))


@settings(max_examples=30, deadline=None)
@given(
    th=st.lists(st.floats(-np.pi, np.pi), min_size=2, max_size=2),
    vel=st.lists(st.floats(-2.0, 2.0), min_size=2, max_size=2),
    var=st.lists(st.floats(0.0, 2.0), min_size=6, max_size=6),
    u=st.lists(st.floats(-0.5, 0.5), min_size=2, max_size=2),
)
def test_fd_variance_never_negative(th: list, vel: list, var: list, u: list) -> None:
    model = trained("delta")
    s = np.concatenate([LAYOUT.from_angles(np.array(th), np.array(vel)), var])
    out = model.predict(s, np.array(u))
    assert np.all(np.isfinite(out))
    assert np.all(out[6:] >= 0)


def test_include_noise_adds_learned_noise() -> None:
    S, U, _ = arm_transitions(np.random.default_rng(0), 300)
    noisy = trained_noisy()
    s = np.concatenate([S[3], np.full(6, 1e-3)])
    diff = noisy.predict(s, U[3])[6:] - trained("delta").predict(s, U[3])[6:]
    np.testing.assert_allclose(diff, noisy.model.noise_var_, rtol=1e-9, atol=1e-15)


def test_one_default_variance_for_the_model_the_loop_and_the_paper_preset() -> None:
    # the model a user builds and the loop's model predict the same variance (var f + sigma_n^2)
    assert DynamicsConfig().include_noise
    assert DynamicsModel(LAYOUT, n_features=5).config == DynamicsConfig(lgmff=LGMFFConfig(5))
    assert MBRLConfig().model == DynamicsConfig() and MBRLConfig().variance == "latent+noise"
    paper = DynamicsConfig.paper(n_features=65)
    assert (paper.targets, paper.include_noise, paper.n_features) == ("absolute", False, 65)
    assert DynamicsConfig.paper(targets="delta").targets == "delta"  # kwargs override the preset


def test_bad_inputs_raise() -> None:
    model = DynamicsModel(LAYOUT, n_features=5)
    S, U, S_next = arm_transitions(np.random.default_rng(1), 10)
    with pytest.raises(TypeError, match="StateLayout"):
        DynamicsModel(2)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="targets"):
        DynamicsConfig(targets="next")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="prior_signal_var"):
        DynamicsModel(LAYOUT, prior_signal_var=0.0)
    with pytest.raises(ValueError, match="n_features"):
        DynamicsModel(LAYOUT, n_features=0)
    with pytest.raises(ValueError, match="S must have shape"):
        model.fit(S[:, :4], U, S_next)
    with pytest.raises(ValueError, match="U must have shape"):
        model.fit(S, U[:, :1], S_next)
    with pytest.raises(ValueError, match="same number of rows"):
        model.fit(S, U[:5], S_next)
    with pytest.raises(ValueError, match="zero samples"):
        model.fit(S[:0], U[:0], S_next[:0])
    with pytest.raises(ValueError, match="NaN"):
        model.fit(S, U, np.where(S_next > 0.5, np.nan, S_next))
    s = np.concatenate([S[0], np.zeros(6)])
    with pytest.raises(ValueError, match="s must have shape"):
        model.predict(s[:10], U[0])
    with pytest.raises(ValueError, match="u must have shape"):
        model.predict(s, U[0, :1])
    with pytest.raises(ValueError, match="variance"):
        model.predict(np.concatenate([S[0], -np.ones(6)]), U[0])
    with pytest.raises(ValueError, match="NaN"):
        model.predict(np.full(12, np.nan), U[0])
    with pytest.raises(ValueError, match="kind"):
        model.fd_function("DM")


@pytest.mark.parametrize("variant", ["delta", "absolute", "noise"])
def test_fused_linearization_equals_fd_and_its_jacobian(variant: str) -> None:
    model = trained_noisy() if variant == "noise" else trained(variant)
    theta = model.parameters()
    f = model.fd_function(theta_derivatives=False)
    s = np.concatenate([LAYOUT.from_angles(np.array([0.7, -1.9]), np.array([-0.2, 0.5])),
                        np.array([0.01, 0.02, 0.004, 0.02, 0.03, 0.01])])
    u = np.array([0.12, -0.05])
    s_sym, u_sym = ca.MX.sym("s", 12), ca.MX.sym("u", 2)
    jac = ca.Function("j", [s_sym, u_sym], [ca.jacobian(f(s_sym, u_sym, theta), s_sym),
                                            ca.jacobian(f(s_sym, u_sym, theta), u_sym)])
    J_s, J_u = (np.array(a) for a in jac(s, u))
    value, L_s, L_u = (np.array(a) for a in model.fd_linearization()(s, u, theta))
    # the same expressions in one pass (sums in another order): equal to round-off
    scale = max(1.0, np.abs(J_s).max())
    np.testing.assert_allclose(value.ravel(), np.array(f(s, u, theta)).ravel(), rtol=0,
                               atol=1e3 * EPS)
    np.testing.assert_allclose(L_s, J_s, rtol=0, atol=1e3 * EPS * scale)
    np.testing.assert_allclose(L_u, J_u, rtol=0, atol=1e3 * EPS * scale)
    mu, M_s, M_u = (np.array(a) for a in model.fd_linearization(mean_only=True)(s, u, theta))
    # the mean part alone (no pair terms): same numbers to round-off, and against central
    # differences (truncation h^2 |f'''| / 6 ~ 1e-12 at h = 1e-6, round-off eps / h ~ 1e-10)
    np.testing.assert_allclose(mu.ravel(), value.ravel()[:6], rtol=0, atol=1e2 * EPS)
    np.testing.assert_allclose(M_s, J_s[:6], rtol=0, atol=1e3 * EPS * scale)
    np.testing.assert_allclose(M_u, J_u[:6], rtol=0, atol=1e3 * EPS * scale)
    fd = _central_jacobian(f, s, u, theta)
    np.testing.assert_allclose(np.hstack([M_s, M_u]), fd[:6], rtol=0, atol=1e-7 * scale)
    with pytest.raises(TypeError, match="mean_only"):
        model.fd_linearization(mean_only=1)  # type: ignore[arg-type]


# ------------------------------------------------------------------ Sigma^0 of measure "prior"

def _limits_prior(alpha_s: float = 2.0, alpha_t: float = 3.0) -> LimitsConfig:
    return LimitsConfig(alpha_s=alpha_s, alpha_t=alpha_t, gamma_t=0.2, measure="prior")


@pytest.mark.parametrize(("targets", "noise"), [("delta", True), ("absolute", False)])
def test_untrained_model_has_r_one_one_step_from_a_measured_state(targets: str,
                                                                  noise: bool) -> None:
    model = DynamicsModel(LAYOUT, n_features=10, targets=targets, include_noise=noise,
                          prior_signal_var=0.37)
    np.testing.assert_array_equal(model.prior_variance(), np.full(6, 0.37))
    cfg = _limits_prior()
    var_ref = model.prior_variance()[LAYOUT.pos]
    for th, v, u in (([0.4, -1.0], [0.2, -0.1], [0.1, -0.1]), ([2.0, 0.3], [-0.7, 0.5], [0, 0])):
        s = np.concatenate([LAYOUT.from_angles(np.array(th), np.array(v)), np.zeros(6)])
        s_next = model.predict(s, np.array(u, dtype=float))
        lim = control_limits(LAYOUT, cfg, s_next, var_ref=var_ref)
        # the predicted variance is sigma_f^2 up to round-off (test_untrained_model_predicts_prior)
        assert lim.r == pytest.approx(1.0, abs=1e-13)
        assert lim.Ks == pytest.approx((1 - cfg.beta_s) * math.exp(-cfg.alpha_s) + cfg.beta_s,
                                       abs=1e-13)
        mu_v = s_next[:6][LAYOUT.vel]
        np.testing.assert_allclose(lim.Kt, (1 - math.exp(-cfg.alpha_t)) * 0.2 * mu_v,
                                   rtol=1e-12, atol=1e-15)
        # the measured state itself: r = 0, the base limits
        assert control_limits(LAYOUT, cfg, s, var_ref=var_ref).Ks == 1.0


def test_trained_prior_variance_is_the_fitted_signal_and_noise_variance() -> None:
    latent, noisy = trained("delta"), trained_noisy()
    for model in (latent, noisy):
        lg = model.model
        D_in = LAYOUT.D + LAYOUT.U
        sf2 = np.array([np.exp(f.log_hyp[D_in]) for f in lg._fits]) * lg.y_std_**2
        sn2 = np.array([np.exp(f.log_hyp[D_in + 1]) for f in lg._fits]) * lg.y_std_**2
        expect = sf2 + sn2 if model.config.include_noise else sf2
        np.testing.assert_allclose(model.prior_variance(), expect, rtol=1e-15)
        assert model.prior_variance().shape == (LAYOUT.D,)
        assert np.all(model.prior_variance() > 0)


def test_prior_measure_is_invariant_to_the_units_of_the_positions() -> None:
    """Positions' data in another unit (x c): Sigma_p and Sigma_p^0 scale by c^2, r and the
    limits stay; the paper's ||Sigma_p||_2 scales by c^2. Powers of 2 keep the standardised
    data, hence the fit, bit-identical; the smoothing eps leaves ~eps / ||Sigma_p|| in r."""
    lay = StateLayout(kinds=("position", "angle", "velocity", "velocity"), actuated=(2,))
    rng = np.random.default_rng(1)
    n = 80
    x = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-2, 2, n), rng.uniform(-1, 1, n),
                         rng.uniform(-1, 1, n)])
    u = rng.uniform(-0.3, 0.3, (n, 1))
    x1 = x.copy()
    x1[:, 2] += u[:, 0]
    x1[:, 0] += 0.1 * x1[:, 2]
    x1[:, 3] += 0.1 * np.sin(x[:, 1])
    x1[:, 1] += 0.1 * x1[:, 3]
    S, S1 = lay.embed(x), lay.embed(x1)
    cfg = _limits_prior()
    out = {}
    for c in (1.0, 2.0**10, 2.0**-4):
        scale = np.ones(lay.D)
        scale[lay.pos] = c
        model = DynamicsModel(lay, n_features=8, seed=0).fit(S * scale, u, S1 * scale)
        var_ref = model.prior_variance()[lay.pos]
        s = np.concatenate([lay.embed(np.array([0.2, 0.4, 0.3, -0.1])) * scale, np.zeros(lay.D)])
        s1 = model.predict(s, np.array([0.1]))
        s2 = model.predict(s1, np.array([-0.2]))  # two steps: input variances scale too
        out[c] = [control_limits(lay, cfg, st_, var_ref=var_ref) for st_ in (s1, s2)]
        for lim, st_ in zip(out[c], (s1, s2), strict=True):
            paper = control_limits(lay, LimitsConfig(), st_)
            assert paper.r == paper.sigma_p_norm == lim.sigma_p_norm
    for c in (2.0**10, 2.0**-4):
        for ref, lim in zip(out[1.0], out[c], strict=True):
            tol = 4 * NORM_EPS * (1 / ref.sigma_p_norm + 1 / lim.sigma_p_norm) + 1e-12
            assert lim.r == pytest.approx(ref.r, rel=tol)
            np.testing.assert_allclose(lim.sigma_p_norm, c**2 * ref.sigma_p_norm, rtol=1e-12,
                                       atol=2 * (1 + c**2) * NORM_EPS)
            for k in ("u_min", "u_max", "Kt", "Ks"):
                np.testing.assert_allclose(getattr(lim, k), getattr(ref, k), rtol=0,
                                           atol=3 * tol * max(1.0, abs(ref.r)))
