"""Calibration metrics against closed forms on synthetic Gaussian data."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from csmbrl.model.calibration import (
    LEVELS,
    calibration_metrics,
    coverage,
    lag_correlation,
    nlpd,
    reliability,
    run_reliability,
    sample_rollout,
    z_value,
)
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.layout import StateLayout
from csmbrl.model.moments import MomentParams

N = 200_000  # samples: binomial std of a coverage <= 0.5 / sqrt(N) = 0.0011


def _gaussian_data(scale: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """y ~ N(m, v) with heteroscedastic v; the predictor claims variance scale^2 v."""
    rng = np.random.default_rng(seed)
    m = rng.normal(size=N)
    v = np.exp(rng.uniform(-12.0, 0.0, size=N))  # variances over 5 decades, as in f_d
    y = m + np.sqrt(v) * rng.normal(size=N)
    return m, scale**2 * v, y


def test_z_values_are_the_gaussian_quantiles() -> None:
    for p in (0.5, 0.6827, 0.95, 0.99):
        assert z_value(p) == pytest.approx(stats.norm.ppf((1 + p) / 2), rel=1e-12)
    assert z_value(0.6827) == pytest.approx(1.0, abs=1e-4)  # the 1-sigma interval
    for bad in (0.0, 1.0, -0.1):
        with pytest.raises(ValueError):
            z_value(bad)


def test_nlpd_of_one_point_is_the_gaussian_density() -> None:
    assert nlpd([1.0], [4.0], [2.0]) == pytest.approx(-stats.norm.logpdf(2.0, 1.0, 2.0),
                                                      rel=1e-14)


@pytest.mark.parametrize("scale", [1.0, 0.3, 3.0])
def test_metrics_match_closed_forms(scale: float) -> None:
    # predicted var = scale^2 v for y ~ N(m, v): with e = (y - m) / sqrt(v) ~ N(0, 1),
    # coverage(p) = P(|e| <= z_p scale) = erf(z_p scale / sqrt 2),
    # E NLPD = E[0.5 ln(2 pi scale^2 v)] + 1 / (2 scale^2), z_rms -> 1 / scale
    m, var, y = _gaussian_data(scale)
    v = var / scale**2
    out = calibration_metrics(m, var, y)
    for key, p in (("coverage_50", 0.5), ("coverage_68", 0.6827), ("coverage_95", 0.95)):
        expected = math.erf(z_value(p) * scale / math.sqrt(2.0))
        assert out[key] == pytest.approx(expected, abs=5 * 0.5 / math.sqrt(N)), key
        assert coverage(m, var, y, p) == out[key]
    expected_nlpd = float(np.mean(0.5 * np.log(2 * np.pi * var))) + 0.5 / scale**2
    # 0.5 e^2 / scale^2 has std sqrt(0.5) / scale^2 per sample
    assert out["nlpd"] == pytest.approx(expected_nlpd, abs=5 * math.sqrt(0.5 / N) / scale**2)
    # z_rms = sqrt(mean e^2) / scale: relative std sqrt(0.5 / N)
    assert out["z_rms"] == pytest.approx(1.0 / scale, rel=5 * math.sqrt(0.5 / N))
    assert out["mean_std"] == pytest.approx(float(np.mean(np.sqrt(var))), rel=1e-12)
    # rmse^2 = mean of v e^2; its std per sample is sqrt(2) v
    assert out["rmse"] ** 2 == pytest.approx(float(np.mean(v)),
                                             abs=5 * math.sqrt(2 * np.mean(v**2) / N))
    assert out["n"] == N


def test_calibrated_prediction_has_the_lowest_expected_nlpd() -> None:
    m, var, y = _gaussian_data(1.0, seed=1)
    best = nlpd(m, var, y)
    for s in (0.5, 0.8, 1.25, 2.0):
        assert nlpd(m, s**2 * var, y) > best


def test_reliability_is_the_diagonal_for_calibrated_variances() -> None:
    m, var, y = _gaussian_data(1.0, seed=2)
    levels, cov = reliability(m, var, y)
    np.testing.assert_allclose(levels, LEVELS)
    np.testing.assert_allclose(cov, levels, atol=5 * 0.5 / math.sqrt(N))
    _, low = reliability(m, 0.25 * var, y)  # over-confident: below the diagonal everywhere
    assert np.all(low < levels)


def test_run_reliability_reads_trained_steps_of_run_logs() -> None:
    rng = np.random.default_rng(3)
    L, D = 400, 3
    mean = rng.normal(size=(L, D))
    var = np.exp(rng.uniform(-8, -2, size=(L, D)))
    obs = mean + np.sqrt(var) * rng.normal(size=(L, D))
    status = np.array(["random"] * 100 + ["Solve_Succeeded"] * 300)
    obs[:100] += 100.0  # random-control steps would ruin the score if they were counted
    # the fields run_reliability reads from a csmbrl.loop.results.TrialLog
    log = {"predicted_next": np.hstack([mean, var]),
           "observed_next": np.hstack([obs, np.zeros((L, D))]), "solver_status": status}
    levels, cov, n = run_reliability([log])
    assert n == 300 * D
    np.testing.assert_allclose(cov, reliability(mean[100:], var[100:], obs[100:])[1])
    _, _, n_pos = run_reliability([log], positions=slice(0, 2))
    assert n_pos == 300 * 2


def test_bad_inputs_raise() -> None:
    with pytest.raises(ValueError, match="shape"):
        nlpd([0.0, 1.0], [1.0], [0.0, 1.0])
    with pytest.raises(ValueError, match="> 0"):
        coverage([0.0], [0.0], [0.0], 0.5)
    with pytest.raises(ValueError, match="finite"):
        calibration_metrics([np.nan], [1.0], [0.0])
    with pytest.raises(ValueError, match="no prediction"):
        nlpd([], [], [])


# ------------------------------------------------------------ Monte Carlo rollouts of LGM-FF
M_SMALL = 8  # frequencies: a small model, so its posterior is wide (30 samples)


def _small_model(include_noise: bool = True) -> DynamicsModel:
    """A 1-joint arm (D = 3, U = 1) fitted on 30 transitions of a damped pendulum: wide enough
    a posterior for Monte Carlo to see every term of the moment-matched variance."""
    rng = np.random.default_rng(7)
    th, dth, u = rng.uniform(-1, 1, 30), rng.uniform(-1, 1, 30), rng.uniform(-0.2, 0.2, 30)
    dth1 = 0.95 * dth + u - 0.1 * np.sin(th) + 0.01 * rng.normal(size=30)
    th1 = th + 0.1 * dth1
    lay = StateLayout(1)
    S, S1 = lay.from_angles(th[:, None], dth[:, None]), lay.from_angles(th1[:, None],
                                                                        dth1[:, None])
    return DynamicsModel(lay, n_features=M_SMALL, seed=0,
                         include_noise=include_noise).fit(S, u[:, None], S1)


def _fd_rollout(dyn: DynamicsModel, theta: np.ndarray, x0: np.ndarray,
                u: np.ndarray) -> np.ndarray:
    f = dyn.fd_function()
    s = np.concatenate([x0, np.zeros_like(x0)])
    for h in range(u.shape[0]):
        s = np.array(f(s, u[h], theta)).ravel()
    return s


def _assert_moments(samples: np.ndarray, s_ref: np.ndarray, n_sigma: float = 5.0) -> None:
    """Sample mean and variance (S, D) against f_d's (2D,), within n_sigma Monte Carlo
    standard errors: sqrt(v / S) for the mean, sqrt((m4 - v^2) / S) for the variance."""
    S, D = samples.shape
    mean, var = s_ref[:D], s_ref[D:]
    c = samples - samples.mean(axis=0)
    m4 = np.mean(c**4, axis=0)
    np.testing.assert_array_less(np.abs(samples.mean(axis=0) - mean), n_sigma * np.sqrt(var / S))
    np.testing.assert_array_less(np.abs(samples.var(axis=0) - var),
                                 n_sigma * np.sqrt(np.maximum(m4 - var**2, 0) / S) + 1e-15)


def test_weight_posterior_reproduces_predict() -> None:
    dyn = _small_model()
    p = dyn.moment_params()
    wm, wc = dyn.model.weight_posterior()
    np.testing.assert_allclose(wc, wc.transpose(0, 2, 1))
    # Gamma (Eq. 6) = E[w w'] = cov + mean mean'
    np.testing.assert_allclose(wc + np.einsum("ei,ej->eij", wm, wm), p.Gamma, rtol=1e-9,
                               atol=1e-12 * np.abs(p.Gamma).max())
    Z = np.random.default_rng(1).normal(size=(5, 4))
    mean, var = dyn.model.predict(Z)
    for i in range(3):
        arg = Z @ p.W[i].T + p.b[i]
        phi = np.hstack([np.cos(arg), np.sin(arg)]) / np.sqrt(M_SMALL)
        np.testing.assert_allclose(p.y_mean[i] + phi @ wm[i], mean[:, i], rtol=1e-10,
                                   atol=1e-12)
        np.testing.assert_allclose(np.einsum("nf,fg,ng->n", phi, wc[i], phi), var[:, i],
                                   rtol=1e-8)


@pytest.mark.slow  # 4 Monte Carlo references of 1e5 samples
def test_one_step_samples_match_fd_in_every_mode() -> None:
    # from a known state one step is Gaussian: mean w'phi, var phi' cov phi + sigma_n^2
    dyn = _small_model()
    theta = dyn.parameters()
    wm, wc = dyn.model.weight_posterior()
    x0, u = np.array([0.3, 0.95, 0.2]), np.array([[0.1]])
    ref = _fd_rollout(dyn, theta, x0, u)
    for weights in ("per-step", "per-rollout"):
        for cov in ("full", "diagonal"):
            x = sample_rollout(dyn.moment_params(), wm, wc, x0[None], u[None],
                               noise_var=dyn.model.noise_var_, n_samples=100_000,
                               weights=weights, covariance=cov, rng=3)
            _assert_moments(x[:, 0], ref)


@pytest.mark.slow
def test_per_step_diagonal_samples_reproduce_the_fd_rollout() -> None:
    # f_d (Eq. 7) is exact moment matching of one step from N(mu, diag var): a cloud re-drawn
    # from that diagonal Gaussian after every step, with fresh weights, has f_d's moments
    dyn = _small_model()
    theta = dyn.parameters()
    wm, wc = dyn.model.weight_posterior()
    x0 = np.array([[0.3, 0.95, 0.2], [-0.5, 0.87, -0.6]])
    u = np.array([[[0.1], [-0.2], [0.15]], [[0.0], [0.2], [0.2]]])
    x = sample_rollout(dyn.moment_params(), wm, wc, x0, u, noise_var=dyn.model.noise_var_,
                       n_samples=200_000, weights="per-step", covariance="diagonal", rng=4)
    for n in range(2):
        ref = _fd_rollout(dyn, theta, x0[n], u[n])
        assert np.all(ref[3:] > 1e-6)  # a wide posterior: the check is not of a point mass
        _assert_moments(x[:, n], ref)


def test_degenerate_posterior_gives_the_mean_function_rollout() -> None:
    # weight covariance 0 and no noise: every sample path is the posterior-mean function's
    # rollout, which f_d gives exactly with Gamma = w w' (variance stays 0)
    dyn = _small_model(include_noise=False)
    p = dyn.moment_params()
    wm, wc = dyn.model.weight_posterior()
    point = MomentParams(W=p.W, b=p.b, w=p.w, Gamma=np.einsum("ei,ej->eij", p.w, p.w),
                         y_mean=p.y_mean)
    theta = np.concatenate([point.pack(), np.zeros(3)])
    x0, u = np.array([0.3, 0.95, 0.2]), np.array([[0.1], [-0.2], [0.15]])
    ref = _fd_rollout(dyn, theta, x0, u)
    np.testing.assert_allclose(ref[3:], 0.0, atol=1e-12)
    for weights in ("per-step", "per-rollout"):
        x = sample_rollout(point, wm, np.zeros_like(wc), x0[None], u[None], n_samples=4,
                           weights=weights)
        np.testing.assert_allclose(x[:, 0], np.broadcast_to(ref[:3], (4, 3)), rtol=1e-10,
                                   atol=1e-12)


def test_sample_rollout_rejects_bad_input() -> None:
    dyn = _small_model()
    p = dyn.moment_params()
    wm, wc = dyn.model.weight_posterior()
    x0, u = np.zeros((1, 3)), np.zeros((1, 2, 1))
    with pytest.raises(ValueError, match="weights"):
        sample_rollout(p, wm, wc, x0, u, weights="fixed")
    with pytest.raises(ValueError, match="covariance"):
        sample_rollout(p, wm, wc, x0, u, covariance="block")
    with pytest.raises(ValueError, match="x0 must be"):
        sample_rollout(p, wm, wc, np.zeros((1, 4)), u)
    with pytest.raises(ValueError, match="finite"):
        sample_rollout(p, wm, wc, np.full((1, 3), np.nan), u)
    with pytest.raises(ValueError, match="noise_var"):
        sample_rollout(p, wm, wc, x0, u, noise_var=-np.ones(3))


def test_lag_correlation_of_ar1_errors_is_rho() -> None:
    # e_{t+1} = rho e_t + sqrt(1 - rho^2) n_t is stationary with unit variance and corr rho^k
    # at lag k; the sample correlation has std ~ sqrt((1 - rho^2) / L) at lag 1
    rng = np.random.default_rng(5)
    L, n = 20_000, 3
    for rho in (0.0, 0.6, -0.3):
        e = np.empty((L, n))
        e[0] = rng.normal(size=n)
        for t in range(L - 1):
            e[t + 1] = rho * e[t] + math.sqrt(1 - rho**2) * rng.normal(size=n)
        assert lag_correlation(e) == pytest.approx(rho, abs=5 * math.sqrt(1 / (n * L)))
        assert lag_correlation(e, lag=2) == pytest.approx(rho**2, abs=5 * math.sqrt(1 / (n * L)))
    const = np.hstack([np.ones((50, 1)), rng.normal(size=(50, 1))])  # a constant column: skipped
    assert lag_correlation(const) == pytest.approx(lag_correlation(const[:, 1:]), rel=1e-12)
    with pytest.raises(ValueError):
        lag_correlation(np.zeros((2, 1)))
