"""The numpy twin of the moment matching (paper Eqs. 5-6): q, Q and <Q, Gamma> formed explicitly.

Maths (one output, z ~ N(mu, Sigma), W (M, D), b (M,)):

    q = E[phi(z)] (2M,),  Q = E[phi phi'] (2M, 2M)  (csmbrl.model.moments, module docstring)
    mean = y_mean + w'q,  var = <Q, Gamma> - (w'q)^2,
    cov = Sigma W' (e * (w_s*c - w_c*sn)) / sqrt(M)

Contract: the same numbers as ``csmbrl.model.moments.build_moment_function`` from the full
Gamma instead of its pair form, so each checks the other; ``LGMFF.moment_match`` uses it.
"""

from __future__ import annotations

import numpy as np

from csmbrl.model.moments import MomentParams

__all__ = ["feature_moments_numpy", "moment_match_numpy"]


def _check_gaussian(mu: np.ndarray, spread: np.ndarray, D: int) -> tuple[np.ndarray, np.ndarray]:
    """Validate mu (D,) and a variance (D,) or covariance (D, D); return mu, Sigma."""
    mu = np.asarray(mu, dtype=float)
    spread = np.asarray(spread, dtype=float)
    if mu.shape != (D,):
        raise ValueError(f"mu must have shape ({D},), got {mu.shape}")
    if not np.all(np.isfinite(mu)):
        raise ValueError("mu contains NaN or inf")
    if not np.all(np.isfinite(spread)):
        raise ValueError("variance/covariance contains NaN or inf")
    if spread.shape == (D,):
        if np.any(spread < 0):
            raise ValueError(f"variances must be >= 0, got {spread}")
        return mu, np.diag(spread)
    if spread.shape == (D, D):
        if not np.allclose(spread, spread.T):
            raise ValueError("covariance Sigma must be symmetric")
        if np.linalg.eigvalsh(spread).min() < -1e-12 * max(1.0, np.abs(spread).max()):
            raise ValueError("covariance Sigma must be positive semi-definite")
        return mu, spread
    raise ValueError(f"variance must have shape ({D},) or covariance ({D}, {D}), got "
                     f"{spread.shape}")


def feature_moments_numpy(
    W: np.ndarray, b: np.ndarray, mu: np.ndarray, Sigma: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """q = E[phi(z)] (2M,) and Q = E[phi phi'] (2M, 2M) for z ~ N(mu, Sigma), W (M, D), b (M,)."""
    W = np.asarray(W, dtype=float)
    M, D = W.shape
    mu, Sigma = _check_gaussian(mu, Sigma, D)
    m = W @ mu + np.asarray(b, dtype=float)
    S = W @ Sigma @ W.T
    s = np.diag(S)
    e = np.exp(-s / 2)
    c, sn = np.cos(m), np.sin(m)
    h = (s[:, None] + s[None, :]) / 2
    E_plus, E_minus = np.exp(S - h), np.exp(-S - h)
    Cp, Cm = (E_plus + E_minus) / 2, (E_plus - E_minus) / 2
    v = np.concatenate([c, sn])
    u = np.concatenate([sn, -c])
    Q = (np.kron(np.ones((2, 2)), Cp) * np.outer(v, v)
         + np.kron(np.ones((2, 2)), Cm) * np.outer(u, u)) / M
    q = np.concatenate([e * c, e * sn]) / np.sqrt(M)
    return q, Q


def moment_match_numpy(
    params: MomentParams, mu: np.ndarray, var_or_Sigma: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean (E,), var (E,), cov (D, E)) of the latent outputs for z ~ N(mu, diag(var) | Sigma).

    Numpy twin of ``build_moment_function``: builds q and Q explicitly (see module docstring).
    """
    E, M, D = params.shape
    mu, Sigma = _check_gaussian(mu, var_or_Sigma, D)
    mean = np.empty(E)
    var = np.empty(E)
    cov = np.empty((D, E))
    for i in range(E):
        W = params.W[i]
        q, Q = feature_moments_numpy(W, params.b[i], mu, Sigma)
        f_bar = params.w[i] @ q
        mean[i] = params.y_mean[i] + f_bar
        var[i] = max(float(np.sum(Q * params.Gamma[i])) - f_bar**2, 0.0)
        m = W @ mu + params.b[i]
        e = np.exp(-np.einsum("md,de,me->m", W, Sigma, W) / 2)
        wc, ws = params.w[i, :M], params.w[i, M:]
        cov[:, i] = Sigma @ W.T @ (e * (ws * np.cos(m) - wc * np.sin(m))) / np.sqrt(M)
    return mean, var, cov
