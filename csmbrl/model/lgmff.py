"""LGM-FF: one Bayesian linear regression on Fastfood features per output (paper Eqs. 2-4).

Model
-----
For output i with features Phi (N, F), F = 2M, prior w ~ N(0, sigma_f^2 I), noise sigma_n^2:

    Abar = Phi' Phi + (sigma_n^2 / sigma_f^2) I              (F, F), Cholesky L L' = Abar
    A    = Abar / sigma_n^2,   w_bar = A^-1 Phi' y / sigma_n^2 = Abar^-1 Phi' y     (Eqs. 3-4)
    f(z) ~ N(w_bar' phi(z), phi(z)' A^-1 phi(z))                                     (Eq. 2)

Units
-----
Computed on standardised inputs z = (x - x_mean) / x_std and targets (y - y_mean) / y_std;
the reported noise variance and predictions are in output units.

Hyperparameters
---------------
ARD length-scales l (D,), sigma_f^2 and sigma_n^2 per output maximise the log marginal
likelihood, by Woodbury and the determinant lemma in O(N F^2 + F^3):

    log p(y) = -(y'y - y'Phi w_bar) / (2 sigma_n^2) - ((N - F) log sigma_n^2 + F log sigma_f^2
               + log|Abar|) / 2 - N log(2 pi) / 2,

with its analytic gradient in the log hyperparameters (``log_marginal_likelihood``), by
L-BFGS-B with bounds (the lower bound of sigma_n^2 is the noise floor). Equation numbers: the
table of docs/design.md.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.linalg import LinAlgError, cho_solve, cholesky, solve_triangular
from scipy.optimize import minimize
from threadpoolctl import threadpool_limits

from csmbrl.model.features import FastfoodFeatures
from csmbrl.model.moments import MomentParams, build_moment_function
from csmbrl.model.moments_numpy import moment_match_numpy

__all__ = ["LGMFF", "LGMFFConfig", "log_marginal_likelihood"]

log = logging.getLogger(__name__)

_LOG_2PI = float(np.log(2.0 * np.pi))


@dataclass(frozen=True)
class LGMFFConfig:
    """Settings of an LGM-FF model (paper Sec. II-A, defaults of Sec. V)."""

    n_features: int = 65
    """M: Fastfood frequencies per output (paper: M = 65); F = 2M features (Eq. 2)."""
    n_restarts: int = 0
    """Extra L-BFGS-B runs from random length-scales (log-uniform in [init/3, 3 init])."""
    max_iter: int = 60
    """L-BFGS-B iterations per run and output (bounds the fit time)."""
    noise_floor: float = 1e-6
    """Lower bound of sigma_n^2 in standardised target units (keeps Abar well conditioned)."""
    jitter: float = 1e-10
    """First jitter added to diag(Abar) relative to its mean diagonal on Cholesky failure."""
    init_lengthscale: float | None = None
    """Initial l in standardised input units; None: sqrt(D), the typical distance between
    standardised inputs (fewer L-BFGS-B iterations than l = 1, docs/design.md)."""
    init_noise_var: float = 1e-2
    """Initial sigma_n^2 in standardised target units."""
    lengthscale_bounds: tuple[float, float] = (1e-2, 1e3)
    """Bounds of l in standardised input units."""
    signal_var_bounds: tuple[float, float] = (1e-4, 1e2)
    """Bounds of sigma_f^2 in standardised target units (prior weight variance, Eq. 4)."""
    noise_var_max: float = 10.0
    """Upper bound of sigma_n^2 in standardised target units."""
    standardize: bool = True
    """Standardise inputs and targets (mean 0, std 1 per column) before fitting."""
    warm_start: bool = True
    """A refit with the same shapes starts L-BFGS-B from the previous hyperparameters (the
    MBRL loop refits after every trial on a superset of the data); False: always from init."""

    def __post_init__(self) -> None:
        for name in ("n_features", "n_restarts", "max_iter"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)):
                raise TypeError(f"{name} must be an int, got {type(val).__name__}")
        if self.n_features < 1:
            raise ValueError(f"n_features (M) must be >= 1, got {self.n_features}")
        if self.n_restarts < 0:
            raise ValueError(f"n_restarts must be >= 0, got {self.n_restarts}")
        if self.max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {self.max_iter}")
        for name in ("noise_floor", "jitter", "init_lengthscale", "init_noise_var",
                     "noise_var_max"):
            if name == "init_lengthscale" and self.init_lengthscale is None:
                continue
            val = float(getattr(self, name))
            if not np.isfinite(val) or val <= 0:
                raise ValueError(f"{name} must be finite and > 0, got {val}")
        for name in ("lengthscale_bounds", "signal_var_bounds"):
            lo, hi = getattr(self, name)
            if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
                raise ValueError(f"{name} must be (lo, hi) with 0 < lo < hi, got {(lo, hi)}")
        if self.noise_floor >= self.noise_var_max:
            raise ValueError("noise_floor must be below noise_var_max")


def _cholesky(A: np.ndarray, jitter: float) -> np.ndarray:
    """Lower Cholesky factor of A; on failure add jitter * mean(diag A) * 10^k, k = 0..8."""
    try:
        return cholesky(A, lower=True, check_finite=False)
    except LinAlgError:
        pass
    scale = float(np.mean(np.diag(A)))
    eye = np.eye(A.shape[0])
    for k in range(9):
        jit = jitter * scale * 10.0**k
        try:
            L = cholesky(A + jit * eye, lower=True, check_finite=False)
        except LinAlgError:
            continue
        log.warning("Cholesky of Abar needed jitter %.3g", jit)
        return L
    raise ValueError("Abar = Phi'Phi + (sigma_n^2/sigma_f^2) I is not positive definite even "
                     "with jitter: the training data or hyperparameters are degenerate")


def log_marginal_likelihood(
    omega: np.ndarray,
    Z: np.ndarray,
    y: np.ndarray,
    log_hyp: np.ndarray,
    jitter: float = 1e-10,
) -> tuple[float, np.ndarray]:
    """log p(y | Z) and its gradient (D + 2,) for the finite-feature model (module docstring).

    Args:
        omega: (M, D) unit frequencies; W = omega diag(1/l).
        Z: (N, D) inputs, y: (N,) targets.
        log_hyp: (D + 2,) = [log l (D); log sigma_f^2; log sigma_n^2].

    Gradient: d/dtheta = tr((alpha alpha' - C^-1) dC/dtheta) / 2, C = sigma_f^2 Phi Phi' +
    sigma_n^2 I, alpha = C^-1 y, with C^-1 Phi = Phi Abar^-1 / sigma_f^2 (Woodbury)."""
    M, D = omega.shape
    N = Z.shape[0]
    F = 2 * M
    ell = np.exp(log_hyp[:D])
    sf2 = float(np.exp(log_hyp[D]))
    sn2 = float(np.exp(log_hyp[D + 1]))
    W = omega / ell[None, :]
    arg = Z @ W.T
    Phi = np.empty((N, F))
    cos_a, sin_a = Phi[:, :M], Phi[:, M:]
    np.cos(arg, out=cos_a)
    np.sin(arg, out=sin_a)
    Phi *= 1.0 / np.sqrt(M)
    r = sn2 / sf2
    Abar = Phi.T @ Phi
    Abar[np.diag_indices(F)] += r
    L = _cholesky(Abar, jitter)
    Pty = Phi.T @ y
    beta = cho_solve((L, True), Pty, check_finite=False)
    quad = (y @ y - Pty @ beta) / sn2
    logdet = 2.0 * np.sum(np.log(np.diag(L)))
    value = -0.5 * (quad + (N - F) * np.log(sn2) + F * np.log(sf2) + logdet + N * _LOG_2PI)

    alpha = (y - Phi @ beta) / sn2
    Ainv = cho_solve((L, True), np.eye(F), check_finite=False)
    tr_ainv = float(np.trace(Ainv))
    grad = np.empty(D + 2)
    grad[D + 1] = 0.5 * sn2 * (alpha @ alpha - (N - F + r * tr_ainv) / sn2)
    Pa = Phi.T @ alpha
    grad[D] = 0.5 * sf2 * (Pa @ Pa - (F - r * tr_ainv) / sf2)
    # R = (alpha alpha' - C^-1) Phi = alpha (Phi'alpha)' - Phi Abar^-1 / sf2; the length-scale
    # gradient is sf2 <dPhi/dlog l_d, R>, with dPhi from d(W z)/dlog l_d = -z_d W_:,d.
    PA = Phi @ Ainv
    PA *= -1.0 / sf2
    PA += alpha[:, None] * Pa[None, :]
    G = PA[:, :M] * sin_a
    G -= PA[:, M:] * cos_a
    grad[:D] = sf2 * np.sum((Z.T @ G) * W.T, axis=1)
    return float(value), grad


def _standardize(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column means and stds; a constant column keeps std 1 (nothing to rescale)."""
    mean = A.mean(axis=0)
    std = A.std(axis=0)
    const = std <= 1e-12 * np.maximum(1.0, np.abs(mean))
    std = np.where(const, 1.0, std)
    return mean, std


@dataclass
class _OutputFit:
    """Fitted numbers of one output (standardised units)."""

    log_hyp: np.ndarray
    L: np.ndarray
    w_bar: np.ndarray
    lml: float
    n_iter: int = 0


class LGMFF:
    """LGM-FF regression of Y (N, E) on X (N, D): E independent Bayesian linear regressions.

    ``predict`` and ``moment_match`` give the latent function's moments (no observation noise);
    the per-output noise variance is ``noise_var_`` (E,) in output units.
    ``LGMFF(config=LGMFFConfig(...), seed=0)``, or with the settings as keywords, not both.

    Args:
        n_features: M frequencies per output (F = 2M features; default LGMFFConfig's).
        seed: int seed or ``numpy.random.Generator`` for the Fastfood draws (fixed per output,
            reused by every refit with the same shapes) and the restarts.
        config: the settings (default ``LGMFFConfig()``).
        **kwargs: further ``LGMFFConfig`` fields."""

    def __init__(
        self, n_features: int | None = None, seed: int | np.random.Generator = 0, *,
        config: LGMFFConfig | None = None, **kwargs: object
    ) -> None:
        if n_features is not None:
            kwargs["n_features"] = n_features
        if config is None:
            config = LGMFFConfig(**kwargs)  # type: ignore[arg-type]
        elif not isinstance(config, LGMFFConfig):
            raise TypeError(f"config must be an LGMFFConfig, got {type(config).__name__}")
        elif kwargs:
            raise ValueError(f"pass the settings either as config or as keywords, got both "
                             f"(keywords {sorted(kwargs)})")
        self.config = config
        if isinstance(seed, np.random.Generator):
            self._rng = seed
            self._seed: int | None = None
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            self._seed = int(seed)
            self._rng = np.random.default_rng(self._seed)
        else:
            raise TypeError(f"seed must be an int or numpy.random.Generator, got "
                            f"{type(seed).__name__}")
        self._features: list[FastfoodFeatures] = []
        self._fits: list[_OutputFit] = []
        self._moment_params: MomentParams | None = None

    # ----------------------------------------------------------------- features
    def features(self, input_dim: int, output_dim: int) -> list[FastfoodFeatures]:
        """The E Fastfood maps for D inputs (drawn on first use, then fixed)."""
        if (self._features and self._features[0].input_dim == input_dim
                and len(self._features) == output_dim):
            return self._features
        if self._seed is not None:
            self._rng = np.random.default_rng(self._seed)
        self._features = [FastfoodFeatures(input_dim, self.config.n_features, self._rng)
                          for _ in range(output_dim)]
        return self._features

    @property
    def is_fitted(self) -> bool:
        """True after a successful ``fit``."""
        return bool(self._fits)

    def _require_fitted(self) -> None:
        if not self._fits:
            raise ValueError("LGMFF is not fitted: call fit(X, Y) first")

    # ----------------------------------------------------------------- fitting
    def fit(self, X: np.ndarray, Y: np.ndarray) -> LGMFF:
        """Fit E outputs on X (N, D), Y (N, E) with hyperparameter learning; returns self.

        BLAS runs on one thread meanwhile (docs/design.md): the matrices are (2M, 2M) and
        (N, 2M), too small for threads to pay, and OpenBLAS's threads spin-wait when busy."""
        with threadpool_limits(limits=1, user_api="blas"):
            return self._fit(X, Y)

    def _fit(self, X: np.ndarray, Y: np.ndarray) -> LGMFF:
        X = np.asarray(X, dtype=float)
        Y = np.asarray(Y, dtype=float)
        if X.ndim != 2:
            raise ValueError(f"X must be 2-D (N, D), got shape {X.shape}")
        if Y.ndim != 2:
            raise ValueError(f"Y must be 2-D (N, E), got shape {Y.shape}")
        if X.shape[0] == 0:
            raise ValueError("cannot fit on zero samples")
        if X.shape[0] != Y.shape[0]:
            raise ValueError(f"X and Y must have the same number of rows, got {X.shape[0]} "
                             f"and {Y.shape[0]}")
        if X.shape[1] < 1 or Y.shape[1] < 1:
            raise ValueError(f"X and Y need at least one column, got {X.shape}, {Y.shape}")
        if not np.all(np.isfinite(X)):
            raise ValueError("X contains NaN or inf")
        if not np.all(np.isfinite(Y)):
            raise ValueError("Y contains NaN or inf")
        cfg = self.config
        N, D = X.shape
        E = Y.shape[1]
        # computed into locals and stored at the end: a failed fit leaves the old model intact
        if cfg.standardize:
            x_mean, x_std = _standardize(X)
            y_mean, y_std = _standardize(Y)
        else:
            x_mean, x_std = np.zeros(D), np.ones(D)
            y_mean, y_std = np.zeros(E), np.ones(E)
        Z = (X - x_mean) / x_std
        T = (Y - y_mean) / y_std
        feats = self.features(D, E)
        restart_rng = (np.random.default_rng([self._seed, 1]) if self._seed is not None
                       else self._rng)
        bounds = ([tuple(np.log(cfg.lengthscale_bounds))] * D
                  + [tuple(np.log(cfg.signal_var_bounds))]
                  + [(np.log(cfg.noise_floor), np.log(cfg.noise_var_max))])
        lo = np.array([b[0] for b in bounds])
        hi = np.array([b[1] for b in bounds])
        ell0 = np.sqrt(D) if cfg.init_lengthscale is None else cfg.init_lengthscale
        x0 = np.concatenate([np.full(D, np.log(ell0)), [0.0],
                             [np.log(cfg.init_noise_var)]])
        warm = (cfg.warm_start and len(self._fits) == E
                and self._fits[0].log_hyp.shape == (D + 2,))
        fits = []
        for i in range(E):
            first = self._fits[i].log_hyp if warm else x0
            starts = [first] + [
                np.concatenate([x0[:D] + restart_rng.uniform(-np.log(3), np.log(3), D), x0[D:]])
                for _ in range(cfg.n_restarts)
            ]
            best = None
            for start in starts:
                res = self._optimise(feats[i].omega, Z, T[:, i], np.clip(start, lo, hi), bounds)
                if best is None or res.fun < best.fun:
                    best = res
            fits.append(self._final_fit(feats[i].omega, Z, T[:, i], best.x, int(best.nit)))
        self.x_mean_, self.x_std_, self.y_mean_, self.y_std_ = x_mean, x_std, y_mean, y_std
        self._fits = fits
        self._moment_params = None
        self.n_samples_ = N
        return self

    def _optimise(self, omega: np.ndarray, Z: np.ndarray, y: np.ndarray, x0: np.ndarray,
                  bounds: list) -> object:
        n = len(y)
        jitter = self.config.jitter

        def objective(x: np.ndarray) -> tuple[float, np.ndarray]:
            value, grad = log_marginal_likelihood(omega, Z, y, x, jitter)
            return -value / n, -grad / n

        return minimize(objective, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                        options={"maxiter": self.config.max_iter})

    def _final_fit(self, omega: np.ndarray, Z: np.ndarray, y: np.ndarray, log_hyp: np.ndarray,
                   n_iter: int) -> _OutputFit:
        D = Z.shape[1]
        ell = np.exp(log_hyp[:D])
        sf2, sn2 = np.exp(log_hyp[D]), np.exp(log_hyp[D + 1])
        arg = Z @ (omega / ell[None, :]).T
        Phi = np.hstack([np.cos(arg), np.sin(arg)]) / np.sqrt(omega.shape[0])
        Abar = Phi.T @ Phi
        Abar[np.diag_indices_from(Abar)] += sn2 / sf2
        L = _cholesky(Abar, self.config.jitter)
        w_bar = cho_solve((L, True), Phi.T @ y, check_finite=False)
        lml, _ = log_marginal_likelihood(omega, Z, y, log_hyp, self.config.jitter)
        return _OutputFit(log_hyp=np.array(log_hyp), L=L, w_bar=w_bar, lml=lml, n_iter=n_iter)

    # ----------------------------------------------------------------- fitted numbers
    @property
    def lengthscales_(self) -> np.ndarray:
        """(E, D) ARD length-scales in standardised input units."""
        self._require_fitted()
        D = len(self.x_mean_)
        return np.array([np.exp(f.log_hyp[:D]) for f in self._fits])

    @property
    def signal_var_(self) -> np.ndarray:
        """(E,) prior signal variance sigma_f^2 in output units."""
        self._require_fitted()
        D = len(self.x_mean_)
        return np.array([np.exp(f.log_hyp[D]) for f in self._fits]) * self.y_std_**2

    @property
    def noise_var_(self) -> np.ndarray:
        """(E,) observation-noise variance sigma_n^2 in output units."""
        self._require_fitted()
        D = len(self.x_mean_)
        return np.array([np.exp(f.log_hyp[D + 1]) for f in self._fits]) * self.y_std_**2

    @property
    def n_iter_(self) -> np.ndarray:
        """(E,) L-BFGS-B iterations of the best run per output."""
        self._require_fitted()
        return np.array([f.n_iter for f in self._fits], dtype=int)

    @property
    def log_marginal_likelihood_(self) -> np.ndarray:
        """(E,) log evidence of each output at the learned hyperparameters (standardised)."""
        self._require_fitted()
        return np.array([f.lml for f in self._fits])

    # ----------------------------------------------------------------- prediction
    def _check_X(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        D = len(self.x_mean_)
        if X.ndim != 2 or X.shape[1] != D:
            raise ValueError(f"X must have shape (N, {D}), got {X.shape}")
        if not np.all(np.isfinite(X)):
            raise ValueError("X contains NaN or inf")
        return X

    def predict(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Latent mean (N, E) = y_mean + y_std w_bar' phi and variance (N, E) =
        y_std^2 sigma_n^2 phi' Abar^-1 phi (Eq. 2, no observation noise)."""
        self._require_fitted()
        X = self._check_X(X)
        Z = (X - self.x_mean_) / self.x_std_
        D = Z.shape[1]
        E = len(self._fits)
        mean = np.empty((X.shape[0], E))
        var = np.empty((X.shape[0], E))
        for i, (feat, fit) in enumerate(zip(self._features, self._fits, strict=True)):
            Phi = feat.transform(Z, np.exp(fit.log_hyp[:D]))
            V = solve_triangular(fit.L, Phi.T, lower=True, check_finite=False)
            sn2 = np.exp(fit.log_hyp[D + 1])
            mean[:, i] = self.y_mean_[i] + self.y_std_[i] * (Phi @ fit.w_bar)
            var[:, i] = self.y_std_[i] ** 2 * sn2 * np.sum(V * V, axis=0)
        return mean, var

    def moment_params(self) -> MomentParams:
        """The trained model in raw input/output units as ``MomentParams`` (design.md)."""
        self._require_fitted()
        if self._moment_params is not None:
            return self._moment_params
        D = len(self.x_mean_)
        Ws, bs, ws, Gs = [], [], [], []
        for i, (feat, fit) in enumerate(zip(self._features, self._fits, strict=True)):
            # Fold standardisation into the frequencies: W z = W (x - x_mean) / x_std.
            W = feat.omega / (np.exp(fit.log_hyp[:D]) * self.x_std_)[None, :]
            sn2 = np.exp(fit.log_hyp[D + 1])
            Ainv = sn2 * cho_solve((fit.L, True), np.eye(fit.L.shape[0]), check_finite=False)
            G = self.y_std_[i] ** 2 * (np.outer(fit.w_bar, fit.w_bar) + Ainv)
            Ws.append(W)
            bs.append(-W @ self.x_mean_)
            ws.append(self.y_std_[i] * fit.w_bar)
            Gs.append((G + G.T) / 2)
        self._moment_params = MomentParams(W=np.stack(Ws), b=np.stack(bs), w=np.stack(ws),
                                           Gamma=np.stack(Gs), y_mean=np.array(self.y_mean_))
        return self._moment_params

    def weight_posterior(self) -> tuple[np.ndarray, np.ndarray]:
        """Posterior of each output's weights in output units (Eqs. 3-4): mean (E, 2M) =
        y_std w_bar and covariance (E, 2M, 2M) = y_std^2 sigma_n^2 Abar^-1, so that the latent
        f_i(x) = y_mean_i + w_i' phi_i(x), w_i ~ N(mean_i, cov_i), phi_i(x) = M^-1/2
        [cos(W_i x + b_i); sin(W_i x + b_i)] with W, b of ``moment_params()``; the outputs'
        weights are independent. For sampling functions (Monte Carlo rollouts)."""
        self._require_fitted()
        D = len(self.x_mean_)
        means, covs = [], []
        for i, fit in enumerate(self._fits):
            sn2 = np.exp(fit.log_hyp[D + 1])
            C = self.y_std_[i] ** 2 * sn2 * cho_solve((fit.L, True), np.eye(fit.L.shape[0]),
                                                      check_finite=False)
            means.append(self.y_std_[i] * fit.w_bar)
            covs.append((C + C.T) / 2)
        return np.stack(means), np.stack(covs)

    def prior_params(self, input_dim: int, output_dim: int,
                     signal_var: float = 1.0) -> MomentParams:
        """Untrained model: zero weights, Gamma = sigma_f^2 I, unit scales (mean 0, var
        sigma_f^2 under any input distribution, since tr Q = 1)."""
        if not np.isfinite(signal_var) or signal_var <= 0:
            raise ValueError(f"signal_var must be finite and > 0, got {signal_var}")
        feats = self.features(input_dim, output_dim)
        M = self.config.n_features
        return MomentParams(
            W=np.stack([f.omega for f in feats]),
            b=np.zeros((output_dim, M)),
            w=np.zeros((output_dim, 2 * M)),
            Gamma=np.broadcast_to(signal_var * np.eye(2 * M), (output_dim, 2 * M, 2 * M)),
            y_mean=np.zeros(output_dim),
        )

    def packed_parameters(self) -> np.ndarray:
        """theta (P,) = ``moment_params().pack()``."""
        return self.moment_params().pack()

    def moment_match(self, mu: np.ndarray, var: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Latent (mean (E,), var (E,)) for x ~ N(mu, diag(var)), mu and var (D,) (Eqs. 5-6)."""
        mean, out_var, _ = moment_match_numpy(self.moment_params(), mu, var)
        return mean, out_var

    def casadi_function(self, kind: str = "MX") -> ca.Function:
        """``lgmff_moment_match``: (mu (D,), var (D,)) -> (mean (E,), var (E,), cov (D, E)),
        the trained weights embedded as constants."""
        params = self.moment_params()
        E, M, D = params.shape
        f = build_moment_function(E, M, D, kind=kind)  # type: ignore[arg-type]
        sym = ca.MX if kind == "MX" else ca.SX
        mu, var = sym.sym("mu", D), sym.sym("var", D)
        mean, out_var, cov = f(mu, var, ca.DM(params.pack()))
        return ca.Function("lgmff_moment_match", [mu, var], [mean, out_var, cov],
                           ["mu", "var"], ["mean", "var", "cov"],
                           {"allow_duplicate_io_names": True})
