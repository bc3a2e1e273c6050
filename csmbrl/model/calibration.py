"""Calibration of Gaussian predictions: is a predicted variance worth what it says?

Scores
------
For predictions y ~ N(m, v) (elementwise, arrays of one shape) and realised values y:

- negative log predictive density  NLPD = mean of 0.5 ln(2 pi v) + (y - m)^2 / (2 v);
- coverage of the central p interval  c(p) = fraction of |y - m| <= z_p sqrt(v),
  z_p = Phi^-1((1 + p) / 2) (z = 0.674, 0.994, 1.960 for p = 50, 68, 95%);
- sharpness  mean_std = mean of sqrt(v), against  rmse = sqrt(mean (y - m)^2);
- z_rms = sqrt(mean (y - m)^2 / v): 1 for calibrated variances, and z_rms^2 is the factor the
  variances would have to be multiplied by to match the realised squared errors.

Reading them
------------
For a calibrated predictor c(p) = p at every p (the reliability diagram is the diagonal),
z_rms = 1, and the NLPD is as low as the predictor's mean allows. Over-confidence (v too small)
shows as c(p) < p and z_rms > 1.

Sources
-------
``predicted_next`` / ``observed_next`` of a run folder (csmbrl.loop.results) hold exactly such
predictions: :func:`run_reliability` reads them for ``csmbrl plot``. :func:`sample_rollout` is
the Monte Carlo reference for H-step predictions of f_d (Eq. 7): it propagates samples through
functions drawn from the LGM-FF weight posterior, with or without the two approximations moment
matching makes (a Gaussian with diagonal covariance at every step; weights independent from one
step to the next).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import special

from .moments import MomentParams

__all__ = ["LEVELS", "z_value", "nlpd", "coverage", "calibration_metrics", "reliability",
           "run_reliability", "lag_correlation", "sample_rollout"]

#: nominal levels of the reliability diagram (central intervals)
LEVELS = tuple(round(0.05 * i, 2) for i in range(1, 20))


def z_value(p: float) -> float:
    """z_p = Phi^-1((1 + p) / 2), the half-width in standard deviations of the central p
    interval of a Gaussian; p in (0, 1)."""
    p = float(p)
    if not 0.0 < p < 1.0:
        raise ValueError(f"interval level p must lie in (0, 1), got {p}")
    return float(math.sqrt(2.0) * special.erfinv(p))


def _check(mean: Any, var: Any, y: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    m, v, t = (np.asarray(a, dtype=float) for a in (mean, var, y))
    if not m.shape == v.shape == t.shape:
        raise ValueError(f"mean, var and y need one shape, got {m.shape}, {v.shape}, {t.shape}")
    if m.size == 0:
        raise ValueError("no prediction to score")
    if not (np.all(np.isfinite(m)) and np.all(np.isfinite(v)) and np.all(np.isfinite(t))):
        raise ValueError("mean, var and y must be finite")
    if np.any(v <= 0):
        raise ValueError("predicted variances must be > 0 (a zero variance has no density)")
    return m, v, t


def nlpd(mean: Any, var: Any, y: Any) -> float:
    """Mean negative log density of y under N(mean, var), elementwise (nats per entry)."""
    m, v, t = _check(mean, var, y)
    return float(np.mean(0.5 * np.log(2.0 * np.pi * v) + 0.5 * (t - m) ** 2 / v))


def coverage(mean: Any, var: Any, y: Any, p: float) -> float:
    """Fraction of entries with |y - mean| <= z_p sqrt(var) (central p interval)."""
    m, v, t = _check(mean, var, y)
    return float(np.mean(np.abs(t - m) <= z_value(p) * np.sqrt(v)))


def reliability(mean: Any, var: Any, y: Any,
                levels: Sequence[float] = LEVELS) -> tuple[np.ndarray, np.ndarray]:
    """(levels (L,), observed coverage (L,)) of the central intervals: the reliability diagram."""
    m, v, t = _check(mean, var, y)
    z = np.abs(t - m) / np.sqrt(v)
    lv = np.asarray(levels, dtype=float)
    return lv, np.array([float(np.mean(z <= z_value(p))) for p in lv])


def calibration_metrics(mean: Any, var: Any, y: Any) -> dict[str, float]:
    """``nlpd``, ``coverage_50/68/95``, ``mean_std``, ``rmse``, ``z_rms`` and ``n`` (entries)."""
    m, v, t = _check(mean, var, y)
    e2 = (t - m) ** 2
    return {"nlpd": nlpd(m, v, t), "coverage_50": coverage(m, v, t, 0.5),
            "coverage_68": coverage(m, v, t, 0.6827), "coverage_95": coverage(m, v, t, 0.95),
            "mean_std": float(np.mean(np.sqrt(v))), "rmse": float(np.sqrt(np.mean(e2))),
            "z_rms": float(np.sqrt(np.mean(e2 / v))), "n": int(m.size)}


def run_reliability(logs: Sequence[Any], positions: slice | None = None,
                    levels: Sequence[float] = LEVELS) -> tuple[np.ndarray, np.ndarray, int]:
    """Reliability of a run's one-step predictions (levels, coverage, entries scored).

    ``logs``: trial logs (csmbrl.loop.results.TrialLog) with ``predicted_next`` (L, 2D) = [mean;
    var] and ``observed_next`` (L, 2D). Steps whose controls were random (the untrained model of
    trial 1, solver status ``random``) are left out, and so are entries predicted with zero
    variance. ``positions``: the entries of mu scored (default: all D).
    """
    means, vars_, ys = [], [], []
    for log in logs:
        pred, obs = np.asarray(log["predicted_next"]), np.asarray(log["observed_next"])
        D = pred.shape[1] // 2
        trained = np.asarray(log["solver_status"]).astype(str) != "random"
        sel = positions if positions is not None else slice(0, D)
        m, v, y = pred[trained, :D][:, sel], pred[trained, D:][:, sel], obs[trained, :D][:, sel]
        ok = v > 0
        means.append(m[ok])
        vars_.append(v[ok])
        ys.append(y[ok])
    if not means or sum(a.size for a in means) == 0:
        raise ValueError("no trained-model prediction with a positive variance in these logs")
    m, v, y = np.concatenate(means), np.concatenate(vars_), np.concatenate(ys)
    lv, cov = reliability(m, v, y, levels)
    return lv, cov, int(m.size)


def lag_correlation(z: Any, lag: int = 1) -> float:
    """Mean over the columns of z (L, n) of the correlation between z_t and z_{t+lag} along
    the rows (time). For standardised one-step errors of a trial: 0 when the errors are
    independent from step to step (what an H-step variance built from per-step terms
    assumes), rho for an AR(1) error e_{t+1} = rho e_t + noise. Columns without variance are
    skipped; nan when none is left."""
    a = np.asarray(z, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or not (isinstance(lag, (int, np.integer)) and 1 <= lag < a.shape[0] - 1):
        raise ValueError(f"z must be (L, n) with L > lag + 1, lag >= 1; got {a.shape}, {lag!r}")
    if not np.all(np.isfinite(a)):
        raise ValueError("z must be finite")
    x, y = a[:-lag] - a[:-lag].mean(axis=0), a[lag:] - a[lag:].mean(axis=0)
    den = np.sqrt(np.sum(x * x, axis=0) * np.sum(y * y, axis=0))
    ok = den > 0
    return float(np.mean(np.sum(x * y, axis=0)[ok] / den[ok])) if np.any(ok) else float("nan")


def _weight_sampler(mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean (2M,), factor (2M, 2M)) with factor factor' = cov (eigenvalues clipped at 0)."""
    lam, V = np.linalg.eigh((cov + cov.T) / 2)
    return mean, V * np.sqrt(np.maximum(lam, 0.0))[None, :]


def sample_rollout(params: MomentParams, weight_mean: np.ndarray, weight_cov: np.ndarray,
                   x0: np.ndarray, u: np.ndarray, *, targets: str = "delta",
                   noise_var: np.ndarray | None = None, n_samples: int = 2000,
                   weights: str = "per-step", covariance: str = "full",
                   rng: np.random.Generator | int = 0, chunk: int = 16) -> np.ndarray:
    """Samples (S, N, D) of x_H after H steps of the LGM-FF model from x_0 (variance 0).

    Step h of sample j: z = [x_h; u_h], f_i = y_mean_i + w_i' phi_i(z) with
    phi_i(z) = M^-1/2 [cos(W_i z + b_i); sin(W_i z + b_i)] and w_i ~ N(weight_mean_i,
    weight_cov_i) (``LGMFF.weight_posterior``); x_{h+1} = x_h + f + e (``targets="delta"``) or
    f + e (``"absolute"``), e ~ N(0, diag(noise_var)) (no noise when None).

    - ``weights="per-step"``: w is drawn anew at every step, the assumption of moment matching
      (Eq. 6 adds tr(A^-1 Q) at each step, as if each step's function were independent);
      ``"per-rollout"``: one function per sample path over the H steps (the Bayesian
      predictive of the H-step map).
    - ``covariance="full"``: the joint sample cloud is propagated as it is; ``"diagonal"``:
      after every step but the last it is replaced by independent Gaussians with the cloud's
      per-entry mean and variance, the approximation f_d makes (its state holds mean and
      per-entry variance only), so per-step + diagonal reproduces f_d's moments.

    Args:
        params: (E = D outputs, M, D + U) moment parameters, ``DynamicsModel.moment_params()``.
        weight_mean, weight_cov: (D, 2M), (D, 2M, 2M) weight posterior in output units.
        x0: (N, D) start states; u: (N, H, U) controls.
        n_samples: S; rng: seed or generator; chunk: windows per batch (memory S x chunk x M).
    """
    if weights not in ("per-step", "per-rollout"):
        raise ValueError(f"weights must be 'per-step' or 'per-rollout', got {weights!r}")
    if covariance not in ("full", "diagonal"):
        raise ValueError(f"covariance must be 'full' or 'diagonal', got {covariance!r}")
    if targets not in ("delta", "absolute"):
        raise ValueError(f"targets must be 'delta' or 'absolute', got {targets!r}")
    E, M, DU = params.W.shape
    x0, u = np.asarray(x0, dtype=float), np.asarray(u, dtype=float)
    if x0.ndim != 2 or x0.shape[1] != E or u.ndim != 3 or u.shape[0] != x0.shape[0] \
            or u.shape[2] != DU - E or u.shape[1] < 1:
        raise ValueError(f"x0 must be (N, {E}) and u (N, H >= 1, {DU - E}), got {x0.shape}, "
                         f"{u.shape}")
    if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(u))):
        raise ValueError("x0 and u must be finite")
    if weight_mean.shape != (E, 2 * M) or weight_cov.shape != (E, 2 * M, 2 * M):
        raise ValueError(f"weight posterior must be ({E}, {2 * M}) and ({E}, {2 * M}, "
                         f"{2 * M}), got {weight_mean.shape}, {weight_cov.shape}")
    if not (isinstance(n_samples, (int, np.integer)) and n_samples >= 2):
        raise ValueError(f"n_samples must be an int >= 2, got {n_samples!r}")
    nv = np.zeros(E) if noise_var is None else np.asarray(noise_var, dtype=float)
    if nv.shape != (E,) or np.any(nv < 0) or not np.all(np.isfinite(nv)):
        raise ValueError(f"noise_var must be None or ({E},) finite >= 0, got {nv!r}")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    samplers = [_weight_sampler(weight_mean[i], weight_cov[i]) for i in range(E)]
    S, N, H = int(n_samples), x0.shape[0], u.shape[1]

    def draw() -> list[np.ndarray]:  # (S, 2M) weights per output
        return [m + gen.standard_normal((S, 2 * M)) @ F.T for m, F in samplers]

    fixed = draw() if weights == "per-rollout" else None
    out = np.empty((S, N, E))
    for lo in range(0, N, chunk):
        sl = slice(lo, min(N, lo + chunk))
        x = np.broadcast_to(x0[sl], (S, *x0[sl].shape)).copy()  # (S, n, E)
        for h in range(H):
            w = fixed if fixed is not None else draw()
            z = np.concatenate([x, np.broadcast_to(u[sl, h], (S, *u[sl, h].shape))], axis=2)
            f = np.empty_like(x)
            for i in range(E):
                arg = z @ params.W[i].T + params.b[i]  # (S, n, M)
                f[..., i] = params.y_mean[i] + (np.einsum("snm,sm->sn", np.cos(arg),
                                                          w[i][:, :M])
                                                + np.einsum("snm,sm->sn", np.sin(arg),
                                                            w[i][:, M:])) / np.sqrt(M)
            x = (x + f if targets == "delta" else f) + gen.standard_normal(x.shape) * np.sqrt(nv)
            if covariance == "diagonal" and h + 1 < H:
                x = x.mean(axis=0) + x.std(axis=0) * gen.standard_normal(x.shape)
        out[:, sl] = x
    return out
