"""Calibration metrics against closed forms on synthetic Gaussian data."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from csmbrl.calibration import (
    LEVELS,
    calibration_metrics,
    coverage,
    nlpd,
    reliability,
    run_reliability,
    z_value,
)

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
    # the fields run_reliability reads from a csmbrl.results.TrialLog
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
