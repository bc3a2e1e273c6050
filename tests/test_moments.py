"""Analytic moment matching (csmbrl.model.moments) against Monte Carlo, limits and each other."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csmbrl.model.moments import (
    MomentParams,
    build_moment_function,
    moment_expressions,
    moment_jacobian_expressions,
    n_params_per_output,
)
from csmbrl.model.moments_numpy import feature_moments_numpy, moment_match_numpy

# Monte Carlo checks: an estimate of a mean from n iid samples has standard error sd / sqrt(n);
# 5 standard errors make a false failure a < 1e-6 event per checked number.
N_SIGMA = 5.0
N_MC = 1_000_000
EPS = np.finfo(float).eps


def random_params(rng: np.random.Generator, E: int, M: int, D: int, scale: float = 1.0
                  ) -> MomentParams:
    """Random but valid parameters: Gamma = w w' + B B' / (2M) is symmetric PSD."""
    W = scale * rng.standard_normal((E, M, D))
    b = rng.uniform(-np.pi, np.pi, (E, M))
    w = rng.standard_normal((E, 2 * M))
    B = rng.standard_normal((E, 2 * M, 2 * M))
    Gamma = np.einsum("ei,ej->eij", w, w) + np.einsum("eik,ejk->eij", B, B) / (2 * M)
    return MomentParams(W=W, b=b, w=w, Gamma=Gamma, y_mean=rng.standard_normal(E))


def features(W: np.ndarray, b: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """phi(z) = M^-1/2 [cos(W z + b); sin(W z + b)] per row of Z (n, D) -> (n, 2M)."""
    M = W.shape[0]
    arg = Z @ W.T + b
    phi = np.empty((Z.shape[0], 2 * M))
    np.cos(arg, out=phi[:, :M])
    np.sin(arg, out=phi[:, M:])
    phi /= np.sqrt(M)
    return phi


def mc_samples(rng: np.random.Generator, mu: np.ndarray, Sigma: np.ndarray, n: int
               ) -> np.ndarray:
    return rng.multivariate_normal(mu, Sigma, size=n, method="cholesky")


@pytest.mark.slow  # 1e6-sample Monte Carlo reference
@pytest.mark.parametrize("full_cov", [False, True])
def test_feature_moments_match_monte_carlo(full_cov: bool) -> None:
    rng = np.random.default_rng(11)
    M, D = 5, 3
    W = rng.standard_normal((M, D))
    b = rng.uniform(-np.pi, np.pi, M)
    mu = rng.standard_normal(D)
    if full_cov:
        A = rng.standard_normal((D, D))
        Sigma = 0.3 * A @ A.T
        spread = Sigma
    else:
        spread = rng.uniform(0.05, 0.8, D)
        Sigma = np.diag(spread)
    q, Q = feature_moments_numpy(W, b, mu, spread)
    F = 2 * M
    s1, s2 = np.zeros(F), np.zeros(F)
    p1, p2 = np.zeros((F, F)), np.zeros((F, F))
    n_chunk = 100_000
    for _ in range(N_MC // n_chunk):
        phi = features(W, b, mc_samples(rng, mu, Sigma, n_chunk))
        s1 += phi.sum(0)
        s2 += (phi**2).sum(0)
        p1 += phi.T @ phi
        p2 += (phi**2).T @ (phi**2)
    q_mc, Q_mc = s1 / N_MC, p1 / N_MC
    q_se = np.sqrt((s2 / N_MC - q_mc**2) / N_MC)
    Q_se = np.sqrt(np.maximum(p2 / N_MC - Q_mc**2, 0) / N_MC)
    # a zero-variance entry (never here: all features vary) would have se 0; floor at eps
    assert np.all(np.abs(q - q_mc) <= N_SIGMA * q_se + 10 * EPS)
    assert np.all(np.abs(Q - Q_mc) <= N_SIGMA * Q_se + 10 * EPS)


@pytest.mark.slow  # 1e6-sample Monte Carlo reference
@pytest.mark.parametrize("full_cov", [False, True])
def test_mean_var_cov_match_monte_carlo(full_cov: bool) -> None:
    rng = np.random.default_rng(12)
    E, M, D = 2, 6, 3
    params = random_params(rng, E, M, D, scale=0.8)
    mu = rng.standard_normal(D)
    if full_cov:
        A = rng.standard_normal((D, D))
        Sigma = 0.2 * A @ A.T
        spread = Sigma
    else:
        spread = rng.uniform(0.05, 0.6, D)
        Sigma = np.diag(spread)
    mean, var, cov = moment_match_numpy(params, mu, spread)
    n_chunk = 100_000
    for i in range(E):
        sums = np.zeros(6)
        cross = np.zeros((D, 2))
        for _ in range(N_MC // n_chunk):
            Z = mc_samples(rng, mu, Sigma, n_chunk)
            phi = features(params.W[i], params.b[i], Z)
            f = phi @ params.w[i]
            g = np.sum((phi @ params.Gamma[i]) * phi, axis=1)  # E_w[(w'phi)^2] at z
            sums += [f.sum(), (f**2).sum(), g.sum(), (g**2).sum(), (g * f).sum(), n_chunk]
            dz = Z - mu
            cross += np.stack([(dz * f[:, None]).sum(0), (dz**2 * f[:, None] ** 2).sum(0)], 1)
        f1, f2, g1, g2, gf, n = sums / N_MC
        n = N_MC
        mean_mc = params.y_mean[i] + f1
        assert abs(mean[i] - mean_mc) <= N_SIGMA * np.sqrt((f2 - f1**2) / n)
        # var = E[g] - E[f]^2; delta method: se of mean(g - 2 f1 f)
        var_mc = g1 - f1**2
        var_se = np.sqrt((g2 - 4 * f1 * gf + 4 * f1**2 * f2 - (g1 - 2 * f1**2) ** 2) / n)
        assert abs(var[i] - var_mc) <= N_SIGMA * var_se
        # Cov(z, f) = E[(z - mu) f] (mu known exactly); se from E[(z - mu)^2 f^2]
        cov_mc = cross[:, 0] / N_MC
        cov_se = np.sqrt((cross[:, 1] / N_MC - cov_mc**2) / N_MC)
        assert np.all(np.abs(cov[:, i] - cov_mc) <= N_SIGMA * cov_se)


def test_zero_variance_is_deterministic_prediction() -> None:
    rng = np.random.default_rng(13)
    E, M, D = 3, 7, 4
    params = random_params(rng, E, M, D)
    mu = rng.standard_normal(D)
    f_mx = build_moment_function(E, M, D)
    casadi_out = [np.array(o) for o in f_mx.call([mu, np.zeros(D), params.pack()])]
    for mean, var, cov in (moment_match_numpy(params, mu, np.zeros(D)), casadi_out):
        for i in range(E):
            phi = features(params.W[i], params.b[i], mu[None, :])[0]
            f = phi @ params.w[i]
            direct_var = phi @ (params.Gamma[i] - np.outer(params.w[i], params.w[i])) @ phi
            # sums of 2M (mean) and 4M^2 (var) float64 terms of size <= max|w|, max|Gamma|
            tol_mean = 8 * M * EPS * (1 + np.abs(params.w[i]).max())
            tol_var = 16 * M * M * EPS * np.abs(params.Gamma[i]).max()
            assert abs(np.ravel(mean)[i] - params.y_mean[i] - f) <= tol_mean
            assert abs(np.ravel(var)[i] - max(direct_var, 0)) <= tol_var
        assert np.all(cov == 0.0)


def test_small_variance_approaches_deterministic_limit() -> None:
    rng = np.random.default_rng(14)
    E, M, D = 2, 6, 3
    params = random_params(rng, E, M, D)
    mu = rng.standard_normal(D)
    m0, v0, _ = moment_match_numpy(params, mu, np.zeros(D))
    errors = []
    for eps_var in (1e-2, 1e-3, 1e-4):
        m1, v1, _ = moment_match_numpy(params, mu, np.full(D, eps_var))
        errors.append(np.abs(np.concatenate([m1 - m0, v1 - v0])).max())
    # moments are smooth in the variance: the change is O(eps_var), shrinking 10x per step
    assert errors[1] < errors[0] / 5 and errors[2] < errors[1] / 5


@pytest.mark.parametrize("full_cov", [False, True])
def test_sx_mx_numpy_agree(full_cov: bool) -> None:
    rng = np.random.default_rng(15)
    E, M, D = 3, 9, 5
    params = random_params(rng, E, M, D)
    mu = rng.standard_normal(D)
    A = rng.standard_normal((D, D))
    spread = 0.2 * A @ A.T if full_cov else rng.uniform(0, 0.5, D)
    ref = moment_match_numpy(params, mu, spread)
    for kind in ("MX", "SX"):
        f = build_moment_function(E, M, D, full_cov=full_cov, kind=kind)
        out = f.call([mu, spread, params.pack()])
        # different but exact summation orders over <= 4M^2 terms of size <= max|Gamma|
        tol = 64 * M * M * EPS * max(1.0, np.abs(params.Gamma).max())
        for got, want in zip(out, ref, strict=True):
            np.testing.assert_allclose(np.array(got).reshape(np.shape(want)), want, rtol=0,
                                       atol=tol)


def test_partially_uncertain_inputs_equal_zero_padded_variance() -> None:
    rng = np.random.default_rng(16)
    E, M, D, Dv = 2, 6, 5, 3
    params = random_params(rng, E, M, D)
    mu = rng.standard_normal(D)
    var = rng.uniform(0.1, 0.5, Dv)
    f = build_moment_function(E, M, D, n_uncertain=Dv)
    mean, out_var, cov = (np.array(o) for o in f.call([mu, var, params.pack()]))
    m_ref, v_ref, c_ref = moment_match_numpy(params, mu, np.concatenate([var, np.zeros(D - Dv)]))
    tol = 64 * M * M * EPS * np.abs(params.Gamma).max()
    np.testing.assert_allclose(mean.ravel(), m_ref, atol=tol, rtol=0)
    np.testing.assert_allclose(out_var.ravel(), v_ref, atol=tol, rtol=0)
    np.testing.assert_allclose(cov, c_ref[:Dv], atol=tol, rtol=0)


def test_derivatives_match_central_differences() -> None:
    rng = np.random.default_rng(17)
    E, M, D = 2, 6, 3
    params = random_params(rng, E, M, D)
    theta = params.pack()
    mu = rng.standard_normal(D)
    var = rng.uniform(0.2, 0.6, D)
    f = build_moment_function(E, M, D)
    mu_s, var_s = ca.MX.sym("mu", D), ca.MX.sym("var", D)
    mean, out_var, _ = f(mu_s, var_s, theta)
    x = ca.vertcat(mu_s, var_s)
    jac = ca.Function("jac_moments", [mu_s, var_s], [ca.jacobian(ca.vertcat(mean, out_var), x)])
    J = np.array(jac(mu, var))
    h = 1e-5
    x0 = np.concatenate([mu, var])
    J_fd = np.zeros_like(J)
    for k in range(2 * D):
        d = np.zeros(2 * D)
        d[k] = h
        up = np.concatenate(moment_match_numpy(params, (x0 + d)[:D], (x0 + d)[D:])[:2])
        dn = np.concatenate(moment_match_numpy(params, (x0 - d)[:D], (x0 - d)[D:])[:2])
        J_fd[:, k] = (up - dn) / (2 * h)
    # central differences: truncation h^2 |f'''| / 6 ~ 1e-10 |f|, round-off eps |f| / h ~ 1e-11
    scale = max(1.0, np.abs(J).max())
    np.testing.assert_allclose(J, J_fd, rtol=0, atol=1e-7 * scale)


@pytest.mark.parametrize("n_uncertain", [3, 2])
def test_hand_written_jacobians_match_ad_and_central_differences(n_uncertain: int) -> None:
    rng = np.random.default_rng(29)
    M, D = 7, 3
    params = random_params(rng, 1, M, D)
    theta = params.pack()
    mu = rng.standard_normal(D)
    var = rng.uniform(0.2, 0.6, n_uncertain)
    mu_s, var_s = ca.MX.sym("mu", D), ca.MX.sym("var", n_uncertain)
    x = ca.vertcat(mu_s, var_s)
    values = moment_expressions(mu_s, var_s, ca.DM(theta), M)
    hand = moment_jacobian_expressions(mu_s, var_s, ca.DM(theta), M)
    ad = [ca.jacobian(v, x) for v in values]
    f = ca.Function("moments_and_jacobians", [mu_s, var_s], [*values, *hand, *ad])
    out = [np.array(o) for o in f(mu, var)]
    # the same values and Jacobians (mean, var, cov) as moment_expressions and reverse-mode AD,
    # up to summation-order round-off (1e3 eps relative to the largest entry)
    for k in range(3):
        np.testing.assert_allclose(out[3 + k], out[k], rtol=0,
                                   atol=1e3 * EPS * max(1.0, np.abs(out[k]).max()))
        scale = max(1.0, np.abs(out[9 + k]).max())
        np.testing.assert_allclose(out[6 + k], out[9 + k], rtol=0, atol=1e3 * EPS * scale)
    # and central differences of the numpy twin (mean, var rows)
    h = 1e-5
    x0 = np.concatenate([mu, var])
    pad = D - n_uncertain
    cols = []
    for d in h * np.eye(D + n_uncertain):
        up, dn = ((x0 + d), (x0 - d))
        fu = moment_match_numpy(params, up[:D], np.concatenate([up[D:], np.zeros(pad)]))[:2]
        fd = moment_match_numpy(params, dn[:D], np.concatenate([dn[D:], np.zeros(pad)]))[:2]
        cols.append((np.concatenate(fu) - np.concatenate(fd)) / (2 * h))
    J_fd = np.column_stack(cols)
    J = np.vstack([out[6], out[7]])
    # truncation h^2 |f'''| / 6 ~ 1e-10 |f|, round-off eps |f| / h ~ 1e-11
    np.testing.assert_allclose(J, J_fd, rtol=0, atol=1e-7 * max(1.0, np.abs(J).max()))


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    var_scale=st.floats(0.0, 20.0),
    mu_scale=st.floats(0.0, 10.0),
)
def test_variance_never_negative(seed: int, var_scale: float, mu_scale: float) -> None:
    rng = np.random.default_rng(seed)
    E, M, D = 2, 5, 3
    params = random_params(rng, E, M, D, scale=2.0)
    mu = mu_scale * rng.standard_normal(D)
    var = var_scale * rng.uniform(0, 1, D)
    _, v_np, _ = moment_match_numpy(params, mu, var)
    out = build_moment_function(E, M, D).call([mu, var, params.pack()])
    assert np.all(v_np >= 0)
    assert np.all(np.array(out[1]) >= 0)
    assert np.all(np.isfinite(np.array(out[1])))


def test_pack_unpack_roundtrip_and_sizes() -> None:
    rng = np.random.default_rng(18)
    E, M, D = 3, 4, 2
    params = random_params(rng, E, M, D)
    theta = params.pack()
    assert theta.shape == (MomentParams.n_params(E, M, D),)
    assert MomentParams.n_params(E, M, D) == E * n_params_per_output(M, D)
    back = MomentParams.unpack(theta, E, M, D)
    for name in ("W", "b", "w", "Gamma", "y_mean"):
        # pair weights 1 and 2 and halves are exact in binary; Gamma = sums of two halves
        np.testing.assert_allclose(getattr(back, name), getattr(params, name), rtol=0,
                                   atol=4 * EPS * np.abs(getattr(params, name)).max())


def test_bad_inputs_raise() -> None:
    rng = np.random.default_rng(19)
    params = random_params(rng, 2, 3, 2)
    with pytest.raises(ValueError, match="shape"):
        MomentParams(W=params.W, b=params.b[:, :2], w=params.w, Gamma=params.Gamma,
                     y_mean=params.y_mean)
    with pytest.raises(ValueError, match="NaN"):
        MomentParams(W=params.W * np.nan, b=params.b, w=params.w, Gamma=params.Gamma,
                     y_mean=params.y_mean)
    G = params.Gamma.copy()
    G[0, 0, 1] += 1.0
    with pytest.raises(ValueError, match="symmetric"):
        MomentParams(W=params.W, b=params.b, w=params.w, Gamma=G, y_mean=params.y_mean)
    with pytest.raises(ValueError, match="theta"):
        MomentParams.unpack(np.zeros(5), 2, 3, 2)
    with pytest.raises(ValueError, match="variances must be >= 0"):
        moment_match_numpy(params, np.zeros(2), np.array([0.1, -0.1]))
    with pytest.raises(ValueError, match="mu"):
        moment_match_numpy(params, np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="NaN"):
        moment_match_numpy(params, np.array([np.nan, 0.0]), np.ones(2))
    with pytest.raises(ValueError, match="positive semi-definite"):
        moment_match_numpy(params, np.zeros(2), np.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(ValueError, match="M"):
        build_moment_function(2, 0, 2)
    with pytest.raises(TypeError, match="E"):
        build_moment_function(2.0, 3, 2)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_uncertain"):
        build_moment_function(2, 3, 2, n_uncertain=3)
    with pytest.raises(ValueError, match="kind"):
        build_moment_function(2, 3, 2, kind="DM")  # type: ignore[arg-type]
