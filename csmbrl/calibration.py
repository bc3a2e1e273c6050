"""Calibration of Gaussian predictions: is a predicted variance worth what it says?

For predictions y ~ N(m, v) (elementwise, arrays of one shape) and realised values y:

- negative log predictive density  NLPD = mean of 0.5 ln(2 pi v) + (y - m)^2 / (2 v);
- coverage of the central p interval  c(p) = fraction of |y - m| <= z_p sqrt(v),
  z_p = Phi^-1((1 + p) / 2) (z = 0.674, 0.994, 1.960 for p = 50, 68, 95%);
- sharpness  mean_std = mean of sqrt(v), against  rmse = sqrt(mean (y - m)^2);
- z_rms = sqrt(mean (y - m)^2 / v): 1 for calibrated variances, and z_rms^2 is the factor the
  variances would have to be multiplied by to match the realised squared errors.

For a calibrated predictor c(p) = p at every p (the reliability diagram is the diagonal), z_rms
= 1, and the NLPD is as low as the predictor's mean allows. Over-confidence (v too small) shows
as c(p) < p and z_rms > 1.

``predicted_next`` / ``observed_next`` of a run folder (csmbrl.results) hold exactly such
predictions: :func:`run_reliability` reads them for ``csmbrl plot``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import special

__all__ = ["LEVELS", "z_value", "nlpd", "coverage", "calibration_metrics", "reliability",
           "run_reliability"]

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

    ``logs``: trial logs (csmbrl.results.TrialLog) with ``predicted_next`` (L, 2D) = [mean;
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
