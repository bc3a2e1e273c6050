"""LGM-FF regression (csmbrl.model.lgmff): evidence, its gradient, fit/predict, and an exact GP."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.stats import multivariate_normal

from csmbrl.model.features import FastfoodFeatures
from csmbrl.model.lgmff import LGMFF, LGMFFConfig, log_marginal_likelihood

EPS = np.finfo(float).eps


def arm_delta(X: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """A known smooth map (N, 8) -> (N, 6): one step of a damped two-joint arm on the paper's
    state [sin th; cos th; th_dot] with control u = acceleration, as state changes."""
    th = np.arctan2(X[:, 0:2], X[:, 2:4])
    v, u = X[:, 4:6], X[:, 6:8]
    acc = u - 0.5 * np.sin(th) - 0.2 * np.sin(th[:, ::-1] + th) - 0.1 * v
    v_next = v + acc * dt
    th_next = th + 0.5 * (v + v_next) * dt
    return np.hstack([np.sin(th_next) - np.sin(th), np.cos(th_next) - np.cos(th), v_next - v])


def arm_inputs(rng: np.random.Generator, n: int) -> np.ndarray:
    th = rng.uniform(-np.pi, np.pi, (n, 2))
    return np.hstack([np.sin(th), np.cos(th), rng.uniform(-1.5, 1.5, (n, 2)),
                      rng.uniform(-0.2, 0.2, (n, 2))])


def test_evidence_equals_direct_gaussian_process_with_feature_kernel() -> None:
    rng = np.random.default_rng(0)
    N, D, M = 60, 3, 10
    Z = rng.standard_normal((N, D))
    y = np.sin(Z[:, 0]) + 0.1 * rng.standard_normal(N)
    omega = FastfoodFeatures(D, M, seed=1).omega
    for log_hyp in (np.array([0.1, -0.3, 0.5, 0.2, np.log(0.05)]),
                    np.array([-1.0, 1.0, 0.0, -0.5, np.log(1.0)])):
        value, _ = log_marginal_likelihood(omega, Z, y, log_hyp)
        ell, sf2, sn2 = np.exp(log_hyp[:D]), np.exp(log_hyp[D]), np.exp(log_hyp[D + 1])
        Phi = FastfoodFeatures(D, M, seed=1).transform(Z, ell)
        C = sf2 * Phi @ Phi.T + sn2 * np.eye(N)
        direct = multivariate_normal(np.zeros(N), C).logpdf(y)
        # both are exact in float64; cond(C) <= 1 + sf2 N / sn2 ~ 1e4 bounds the round-off
        assert abs(value - direct) <= 1e4 * N * EPS * max(1.0, abs(direct))


def test_evidence_gradient_matches_central_differences() -> None:
    rng = np.random.default_rng(1)
    N, D, M = 80, 4, 12
    Z = rng.standard_normal((N, D))
    y = np.cos(Z @ rng.standard_normal(D)) + 0.05 * rng.standard_normal(N)
    omega = FastfoodFeatures(D, M, seed=2).omega
    log_hyp = np.concatenate([rng.uniform(-0.5, 0.8, D), [0.3, np.log(0.02)]])
    _, grad = log_marginal_likelihood(omega, Z, y, log_hyp)
    h = 1e-5
    fd = np.array([
        (log_marginal_likelihood(omega, Z, y, log_hyp + h * e)[0]
         - log_marginal_likelihood(omega, Z, y, log_hyp - h * e)[0]) / (2 * h)
        for e in np.eye(D + 2)
    ])
    # truncation h^2 |f'''| / 6 and round-off eps |f| / h: both ~1e-9 for |f| ~ 1e2
    np.testing.assert_allclose(grad, fd, rtol=0, atol=1e-6 * max(1.0, np.abs(grad).max()))


def test_predict_matches_bayesian_linear_regression_closed_form() -> None:
    rng = np.random.default_rng(2)
    N, D, E = 150, 2, 2
    X = rng.uniform(-2, 2, (N, D))
    Y = np.stack([np.sin(X[:, 0]) + X[:, 1], np.cos(X.sum(1))], 1) + 0.05 * rng.standard_normal(
        (N, E))
    model = LGMFF(n_features=15, seed=3, max_iter=30).fit(X, Y)
    Xs = rng.uniform(-2, 2, (20, D))
    mean, var = model.predict(Xs)
    assert mean.shape == var.shape == (20, E)
    feats = model.features(D, E)
    for i in range(E):
        # Eq. 4-6 in raw form: A = Phi Phi'/sn2 + I/sf2, w = A^-1 Phi y / sn2
        ell = model.lengthscales_[i]
        sf2 = model.signal_var_[i] / model.y_std_[i] ** 2
        sn2 = model.noise_var_[i] / model.y_std_[i] ** 2
        Phi = feats[i].transform((X - model.x_mean_) / model.x_std_, ell)
        Ps = feats[i].transform((Xs - model.x_mean_) / model.x_std_, ell)
        y = (Y[:, i] - model.y_mean_[i]) / model.y_std_[i]
        A = Phi.T @ Phi / sn2 + np.eye(Phi.shape[1]) / sf2
        w = np.linalg.solve(A, Phi.T @ y) / sn2
        np.testing.assert_allclose(mean[:, i], model.y_mean_[i] + model.y_std_[i] * Ps @ w,
                                   rtol=1e-8, atol=1e-10)
        var_ref = model.y_std_[i] ** 2 * np.einsum("nf,nf->n", Ps, np.linalg.solve(A, Ps.T).T)
        np.testing.assert_allclose(var[:, i], var_ref, rtol=1e-7, atol=1e-14)
    assert np.all(var >= 0)


def test_learned_noise_matches_the_true_noise() -> None:
    rng = np.random.default_rng(3)
    N, sigma = 600, 0.1
    X = rng.uniform(-2, 2, (N, 1))
    Y = np.sin(2 * X) + sigma * rng.standard_normal((N, 1))
    model = LGMFF(n_features=20, seed=0).fit(X, Y)
    # a variance estimate from N residuals has relative standard error sqrt(2/N) = 5.8%;
    # allow 5 of them, plus the F = 40 degrees of freedom the fit absorbs (F/N = 7%)
    assert abs(model.noise_var_[0] / sigma**2 - 1.0) <= 5 * np.sqrt(2 / N) + 40 / N


def test_moment_match_and_casadi_function_agree_with_predict_at_zero_variance() -> None:
    rng = np.random.default_rng(4)
    N, D = 120, 3
    X = rng.standard_normal((N, D))
    Y = np.stack([np.sin(X[:, 0]), X[:, 1] * X[:, 2]], 1)
    model = LGMFF(n_features=12, seed=1, max_iter=25).fit(X, Y)
    x = rng.standard_normal(D)
    mean_p, var_p = model.predict(x[None, :])
    mean_m, var_m = model.moment_match(x, np.zeros(D))
    Gmax = np.abs(model.moment_params().Gamma).max()
    # <Q, Gamma> - mean^2 vs y_std^2 sn2 phi' Abar^-1 phi: 4M^2 terms of size <= max|Gamma|
    tol = 1e3 * EPS * (4 * 12**2) * Gmax
    np.testing.assert_allclose(mean_m, mean_p[0], rtol=0, atol=tol)
    np.testing.assert_allclose(var_m, var_p[0], rtol=0, atol=tol)
    var_in = rng.uniform(0.01, 0.2, D)
    f = model.casadi_function()
    assert f.name_in() == ["mu", "var"] and f.name_out() == ["mean", "var", "cov"]
    out = f.call([x, var_in])
    m_ref, v_ref = model.moment_match(x, var_in)
    np.testing.assert_allclose(np.array(out[0]).ravel(), m_ref, rtol=0, atol=tol)
    np.testing.assert_allclose(np.array(out[1]).ravel(), v_ref, rtol=0, atol=tol)
    fsx = model.casadi_function(kind="SX")
    assert isinstance(fsx, ca.Function)
    np.testing.assert_allclose(np.array(fsx.call([x, var_in])[1]).ravel(), v_ref, rtol=0,
                               atol=tol)


def test_same_seed_same_model_and_fixed_frequencies_across_refits() -> None:
    rng = np.random.default_rng(5)
    X = rng.standard_normal((50, 2))
    Y = np.sin(X[:, :1])
    a = LGMFF(n_features=8, seed=7, max_iter=10).fit(X, Y)
    b = LGMFF(n_features=8, seed=7, max_iter=10).fit(X, Y)
    np.testing.assert_array_equal(a.predict(X)[0], b.predict(X)[0])
    omega = a.features(2, 1)[0].omega
    a.fit(X[:30], Y[:30])
    assert a.features(2, 1)[0].omega is omega
    np.testing.assert_array_equal(a.packed_parameters(), a.moment_params().pack())


@pytest.mark.slow
def test_warm_started_refit_starts_from_the_previous_optimum() -> None:
    rng = np.random.default_rng(8)
    X = arm_inputs(rng, 500)
    Y = arm_delta(X) + 0.01 * rng.standard_normal((500, 6))
    model = LGMFF(n_features=20, seed=1).fit(X, Y)
    first_lml, first_iter = model.log_marginal_likelihood_, model.n_iter_
    model.fit(X, Y)
    # same data: the search resumes at its own stopping point, and L-BFGS-B's line search
    # only accepts decreases of -log p, so the evidence cannot drop (and little work is left)
    assert model.n_iter_.sum() < first_iter.sum()
    assert np.all(model.log_marginal_likelihood_ >= first_lml - 1e-9 * np.abs(first_lml))
    cold = LGMFF(n_features=20, seed=1, warm_start=False).fit(X, Y).fit(X, Y)
    np.testing.assert_array_equal(cold.n_iter_, first_iter)  # cold refits repeat the search


# an irrelevant input drives its length-scale to the upper bound, which sklearn warns about
@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")
def test_paper_size_held_out_error_within_1_5x_of_exact_gp() -> None:
    # N = 1200, D = 8, 6 outputs of a known smooth function; the exact GP uses the same ARD
    # squared-exponential family, learns its hyperparameters by maximising its own evidence
    # (on 200 of the samples, to keep the O(N^3) search short: 2.2 s against 8.4 s on 400, with
    # the same held-out errors to +-10 %, LGMFF / GP 0.95-1.10 against 0.98-1.07), then
    # conditions on all 1200.
    # sklearn imported here: the quick tests of this module do not pay for its import
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    rng = np.random.default_rng(6)
    N, E = 1200, 6
    X = arm_inputs(rng, N)
    F_true = arm_delta(X)
    noise = 0.05 * F_true.std(0)
    Y = F_true + noise * rng.standard_normal((N, E))
    Xt = arm_inputs(rng, 400)
    Ft = arm_delta(Xt)
    model = LGMFF(n_features=65, seed=0).fit(X, Y)
    mean, _ = model.predict(Xt)
    err_lgmff = np.sqrt(np.mean((mean - Ft) ** 2, axis=0))
    Z = (X - model.x_mean_) / model.x_std_
    Zt = (Xt - model.x_mean_) / model.x_std_
    sub = rng.choice(N, 200, replace=False)
    err_gp = np.empty(E)
    for i in range(E):
        y = (Y[:, i] - model.y_mean_[i]) / model.y_std_[i]
        kernel = (ConstantKernel(1.0, (1e-4, 1e2))
                  * RBF(np.full(8, np.sqrt(8.0)), (1e-2, 1e3))
                  + WhiteKernel(1e-2, (1e-6, 10.0)))
        learned = GaussianProcessRegressor(kernel).fit(Z[sub], y[sub]).kernel_
        gp = GaussianProcessRegressor(learned, optimizer=None).fit(Z, y)
        pred = model.y_mean_[i] + model.y_std_[i] * gp.predict(Zt)
        err_gp[i] = np.sqrt(np.mean((pred - Ft[:, i]) ** 2))
    assert np.all(err_lgmff <= 1.5 * err_gp), err_lgmff / err_gp


def test_bad_inputs_raise() -> None:
    rng = np.random.default_rng(7)
    X = rng.standard_normal((10, 2))
    Y = rng.standard_normal((10, 1))
    with pytest.raises(ValueError, match="n_features"):
        LGMFF(n_features=0)
    with pytest.raises(TypeError, match="seed"):
        LGMFF(seed=1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="noise_floor"):
        LGMFFConfig(noise_floor=0.0)
    with pytest.raises(ValueError, match="lengthscale_bounds"):
        LGMFFConfig(lengthscale_bounds=(1.0, 0.5))
    with pytest.raises(ValueError, match="max_iter"):
        LGMFFConfig(max_iter=0)
    m = LGMFF(n_features=4, max_iter=3)
    with pytest.raises(ValueError, match="not fitted"):
        m.predict(X)
    with pytest.raises(ValueError, match="zero samples"):
        m.fit(np.zeros((0, 2)), np.zeros((0, 1)))
    with pytest.raises(ValueError, match="NaN or inf"):
        m.fit(np.where(X > 1, np.inf, X), Y)
    with pytest.raises(ValueError, match="Y contains NaN"):
        m.fit(X, np.full((10, 1), np.nan))
    with pytest.raises(ValueError, match="2-D"):
        m.fit(X[:, 0], Y)
    with pytest.raises(ValueError, match="same number of rows"):
        m.fit(X, Y[:5])
    m.fit(X, Y)
    with pytest.raises(ValueError, match="shape"):
        m.predict(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="variances must be >= 0"):
        m.moment_match(np.zeros(2), np.array([-1.0, 0.0]))


def test_fit_runs_blas_on_one_thread_and_restores_the_callers_setting(monkeypatch) -> None:
    """The hyperparameter search sees one BLAS thread whatever the caller set (csmbrl.model.lgmff:
    on a busy machine OpenBLAS's threads spin-wait), and the caller's setting is back after."""
    from threadpoolctl import threadpool_info, threadpool_limits

    import csmbrl.model.lgmff as lgmff_module

    def blas_threads() -> list[int]:
        return [int(i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"]

    seen: list[list[int]] = []
    real = lgmff_module.minimize

    def spy(*args, **kwargs):
        seen.append(blas_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(lgmff_module, "minimize", spy)
    rng = np.random.default_rng(2)
    X = arm_inputs(rng, 60)
    with threadpool_limits(limits=2, user_api="blas"):
        outer = blas_threads()
        assert outer, "numpy's BLAS is not visible to threadpoolctl"
        LGMFF(n_features=8, seed=0, max_iter=5).fit(X, arm_delta(X))
        assert blas_threads() == outer
    assert seen and all(n == 1 for threads in seen for n in threads)
