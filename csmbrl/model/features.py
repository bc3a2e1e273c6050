"""Fastfood random Fourier features (Le, Sarlos, Smola 2013; SPEC section 3).

Feature map
-----------
    phi(z) = M^-1/2 [cos(W z); sin(W z)]  (2M,),   W = Omega diag(1/l)  (M, D),

so that ``sigma_f^2 phi(z)' phi(z')`` approximates the ARD squared-exponential kernel
``sigma_f^2 exp(-||(z - z') / l||^2 / 2)``. ``M`` counts *frequencies* (rows of W); the feature
vector has ``F = 2M`` entries (docs/design.md).

Fixed frequencies
-----------------
Omega is drawn once with the Fastfood construction and then kept fixed: the length-scales only
rescale its columns, so the marginal-likelihood search moves smoothly and a refit with the same
seed reproduces the same model.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import hadamard

__all__ = ["FastfoodFeatures"]


def _fastfood_block(h: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One block V = d^-1/2 S H G Pi H B  (d, d), each row marginally ~ N(0, I_d), from the
    unnormalised Walsh-Hadamard matrix h = H (d, d) (H H' = d I; built once per map).

    d^-1/2 H G Pi H B has rows of norm ||g||_2; S = diag(s)/||g||_2 with s_i ~ chi_d then gives
    rows of chi_d-distributed length, as the rows of a Gaussian matrix have.
    """
    d = h.shape[0]
    b = rng.choice([-1.0, 1.0], size=d)
    perm = rng.permutation(d)
    g = rng.standard_normal(d)
    s = np.sqrt(rng.chisquare(d, size=d))
    # (H B) then Pi (row permutation), then G, then H, then S: all as cheap row/column scalings.
    hb = h * b[None, :]
    core = h @ (g[:, None] * hb[perm, :])
    return (s / np.linalg.norm(g))[:, None] * core / np.sqrt(d)


class FastfoodFeatures:
    """Fixed Fastfood frequencies Omega (M, D) and the map X (N, D) -> Phi (N, 2M).

    Construction: pad D to d = 2^ceil(log2 D), stack K = ceil(M/d) blocks
    V_b = d^-1/2 S_b H G_b Pi_b H B_b, keep the first M rows and the first D columns.

    Args:
        input_dim: D, number of inputs (>= 1).
        n_features: M, number of frequencies (>= 1); F = 2M features.
        seed: an int seed or a ``numpy.random.Generator`` (drawn from once, here).
    """

    def __init__(
        self, input_dim: int, n_features: int, seed: int | np.random.Generator = 0
    ) -> None:
        if isinstance(input_dim, bool) or not isinstance(input_dim, (int, np.integer)):
            raise TypeError(f"input_dim must be an int, got {type(input_dim).__name__}")
        if isinstance(n_features, bool) or not isinstance(n_features, (int, np.integer)):
            raise TypeError(f"n_features must be an int, got {type(n_features).__name__}")
        if input_dim < 1:
            raise ValueError(f"input_dim must be >= 1, got {input_dim}")
        if n_features < 1:
            raise ValueError(f"n_features (M, frequencies) must be >= 1, got {n_features}")
        if isinstance(seed, np.random.Generator):
            rng = seed
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            rng = np.random.default_rng(int(seed))
        else:
            raise TypeError(
                f"seed must be an int or numpy.random.Generator, got {type(seed).__name__}"
            )
        self.input_dim = int(input_dim)
        self.n_features = int(n_features)
        d = 1 << max(0, (self.input_dim - 1).bit_length())
        n_blocks = -(-self.n_features // d)
        h = hadamard(d).astype(float)
        blocks = [_fastfood_block(h, rng) for _ in range(n_blocks)]
        omega = np.vstack(blocks)[: self.n_features, : self.input_dim]
        omega.setflags(write=False)
        self._omega = omega
        self.padded_dim = d

    @property
    def omega(self) -> np.ndarray:
        """Unit-length-scale frequencies Omega (M, D), read-only."""
        return self._omega

    def _check_lengthscales(self, lengthscales: np.ndarray | float) -> np.ndarray:
        ell = np.broadcast_to(np.asarray(lengthscales, dtype=float), (self.input_dim,))
        if not np.all(np.isfinite(ell)) or np.any(ell <= 0.0):
            raise ValueError(f"lengthscales must be finite and > 0, got {ell}")
        return ell

    def frequencies(self, lengthscales: np.ndarray | float) -> np.ndarray:
        """W = Omega diag(1/l)  (M, D) for ARD length-scales l (D,) or a scalar."""
        return self._omega / self._check_lengthscales(lengthscales)[None, :]

    def transform(self, X: np.ndarray, lengthscales: np.ndarray | float = 1.0) -> np.ndarray:
        """Phi = M^-1/2 [cos(X W'), sin(X W')]  (N, 2M) for X (N, D)."""
        X = np.asarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != self.input_dim:
            raise ValueError(f"X must have shape (N, {self.input_dim}), got {X.shape}")
        if not np.all(np.isfinite(X)):
            raise ValueError("X contains NaN or inf")
        arg = X @ self.frequencies(lengthscales).T
        M = self.n_features
        # written in place: no (N, 2M) temporaries beside the result (the same numbers as
        # hstack([cos, sin]) / sqrt(M))
        phi = np.empty((X.shape[0], 2 * M))
        np.cos(arg, out=phi[:, :M])
        np.sin(arg, out=phi[:, M:])
        phi /= np.sqrt(M)
        return phi

    def kernel(
        self, X1: np.ndarray, X2: np.ndarray, lengthscales: np.ndarray | float = 1.0
    ) -> np.ndarray:
        """Approximate kernel phi(X1) phi(X2)'  (N1, N2) (unit signal variance)."""
        return self.transform(X1, lengthscales) @ self.transform(X2, lengthscales).T
