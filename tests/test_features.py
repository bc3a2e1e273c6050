"""Fastfood features (csmbrl.model.features): construction, fixed draws, convergence to the
ARD kernel."""

from __future__ import annotations

import numpy as np
import pytest

from csmbrl.model.features import FastfoodFeatures

N_SIGMA = 5.0  # 5 standard errors: a false failure is a < 1e-6 event per checked number


def ard_se_kernel(X1: np.ndarray, X2: np.ndarray, ell: np.ndarray) -> np.ndarray:
    d = (X1[:, None, :] - X2[None, :, :]) / ell
    return np.exp(-0.5 * np.sum(d * d, axis=-1))


def test_shapes_padding_and_fixed_draws() -> None:
    f = FastfoodFeatures(5, 13, seed=3)
    assert f.omega.shape == (13, 5)
    assert f.padded_dim == 8
    assert FastfoodFeatures(8, 4).padded_dim == 8
    assert FastfoodFeatures(1, 4).padded_dim == 1
    np.testing.assert_array_equal(f.omega, FastfoodFeatures(5, 13, seed=3).omega)
    assert not np.array_equal(f.omega, FastfoodFeatures(5, 13, seed=4).omega)
    g = FastfoodFeatures(5, 13, seed=np.random.default_rng(3))
    np.testing.assert_array_equal(g.omega, f.omega)
    with pytest.raises(ValueError):
        f.omega[0, 0] = 1.0  # read-only: frequencies are fixed once drawn


def test_frequencies_and_transform_closed_forms() -> None:
    rng = np.random.default_rng(0)
    f = FastfoodFeatures(3, 7, seed=1)
    ell = np.array([0.5, 2.0, 4.0])
    np.testing.assert_array_equal(f.frequencies(ell), f.omega / ell)
    X = rng.standard_normal((11, 3))
    Phi = f.transform(X, ell)
    W = f.omega / ell
    np.testing.assert_allclose(Phi[:, :7], np.cos(X @ W.T) / np.sqrt(7), rtol=0, atol=1e-15)
    np.testing.assert_allclose(Phi[:, 7:], np.sin(X @ W.T) / np.sqrt(7), rtol=0, atol=1e-15)
    # cos^2 + sin^2 = 1 for each of the M frequencies, so phi'phi = M / M = 1 (k(x, x) = 1)
    np.testing.assert_allclose(np.sum(Phi**2, axis=1), 1.0, rtol=0, atol=1e-14)


def test_rows_have_gaussian_second_moments() -> None:
    # E[omega_m omega_m'] = I_D for every row when the rows are marginally N(0, I): averaged
    # over independent seeds, whose per-seed averages give the standard error.
    D, M, n_seeds = 6, 64, 400
    per_seed = np.array([
        (lambda om: om.T @ om / M)(FastfoodFeatures(D, M, seed=s).omega) for s in range(n_seeds)
    ])
    mean = per_seed.mean(0)
    se = per_seed.std(0, ddof=1) / np.sqrt(n_seeds)
    assert np.all(np.abs(mean - np.eye(D)) <= N_SIGMA * se)
    # squared row norms over the padded d = 8 columns are chi^2_8 by construction: mean 8
    norms = np.concatenate([
        np.sum(FastfoodFeatures(8, 64, seed=s).omega ** 2, axis=1) for s in range(50)
    ])
    assert abs(norms.mean() - 8.0) <= N_SIGMA * np.sqrt(2 * 8 / norms.size)


def test_kernel_is_unbiased_for_the_ard_squared_exponential() -> None:
    # E_omega[cos(w'(x - x'))] = exp(-||(x - x')/l||^2 / 2) when w ~ N(0, diag(1/l^2)).
    rng = np.random.default_rng(5)
    D, M, n_seeds = 3, 16, 600
    ell = np.array([0.7, 1.5, 3.0])
    X = rng.standard_normal((6, D))
    K = ard_se_kernel(X, X, ell)
    est = np.array([FastfoodFeatures(D, M, seed=s).kernel(X, X, ell) for s in range(n_seeds)])
    se = est.std(0, ddof=1) / np.sqrt(n_seeds)
    off = ~np.eye(6, dtype=bool)  # the diagonal is exactly 1 in both (no spread to test)
    assert np.all(np.abs(est.mean(0) - K)[off] <= N_SIGMA * se[off])
    np.testing.assert_allclose(np.diag(est.mean(0)), 1.0, rtol=0, atol=1e-14)


@pytest.mark.slow  # 100 feature maps up to M = 2048
def test_kernel_converges_to_ard_squared_exponential_as_features_grow() -> None:
    # Monte Carlo rate: the RMS error of a mean of M (nearly independent) cosines falls as
    # M^-1/2, i.e. slope -1/2 in log-log; accept [-0.7, -0.3] for the spread of 20 seeds.
    rng = np.random.default_rng(6)
    D = 4
    ell = np.array([0.5, 1.0, 2.0, 1.5])
    X = rng.standard_normal((15, D))
    K = ard_se_kernel(X, X, ell)
    Ms = np.array([8, 32, 128, 512, 2048])
    rms = []
    for M in Ms:
        errs = [FastfoodFeatures(D, int(M), seed=s).kernel(X, X, ell) - K for s in range(20)]
        rms.append(np.sqrt(np.mean(np.square(errs))))
    slope = np.polyfit(np.log(Ms), np.log(rms), 1)[0]
    assert -0.7 <= slope <= -0.3
    # variance of one cosine is (1 + k(2d) - 2 k(d)^2) / 2 <= 1, so RMS <= 1/sqrt(M) for iid
    # frequencies; Fastfood's within-block coupling is allowed a factor 2 above that.
    assert rms[-1] <= 2.0 / np.sqrt(Ms[-1])


def test_bad_inputs_raise() -> None:
    with pytest.raises(ValueError, match="n_features"):
        FastfoodFeatures(3, 0)
    with pytest.raises(ValueError, match="input_dim"):
        FastfoodFeatures(0, 3)
    with pytest.raises(TypeError, match="n_features"):
        FastfoodFeatures(3, 2.5)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="seed"):
        FastfoodFeatures(3, 4, seed="a")  # type: ignore[arg-type]
    f = FastfoodFeatures(3, 4)
    with pytest.raises(ValueError, match="shape"):
        f.transform(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="NaN"):
        f.transform(np.full((2, 3), np.nan))
    with pytest.raises(ValueError, match="lengthscales"):
        f.transform(np.zeros((2, 3)), np.array([1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="lengthscales"):
        f.frequencies(-1.0)
