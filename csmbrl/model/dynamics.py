"""The learnt dynamics of a robot: LGM-FF on transitions and its f_d (paper Eqs. 1-9).

Model:
    one LGM-FF per state entry (csmbrl.model.lgmff, Eqs. 1-4) regresses y = x_{t+1} - x_t
    ("delta", default) or y = x_{t+1} ("absolute", the paper's) on [x_t; u_t];
    theta (P,) = [MomentParams.pack() of the D outputs; sigma_n^2 (D,)],  P = D P_1 + D.

Contract:
    ``DynamicsModel(layout, config=DynamicsConfig(...))`` fits S (N, D), U (N, U),
    S_next (N, D); ``parameters()`` is theta with the model's fingerprint (the prior when
    untrained); ``fd_function()``, ``fd_linearization()`` and ``fd_first_step()`` are f_d and
    its Gauss-Newton pieces (csmbrl.model.fd, csmbrl.model.first_step), the same Functions
    after every refit.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from csmbrl.model.fd import Targets, build_fd_function, build_fd_linearization
from csmbrl.model.fingerprint import ModelFingerprint, ModelParameters
from csmbrl.model.first_step import FirstStep, build_fd_first_step
from csmbrl.model.layout import StateLayout
from csmbrl.model.lgmff import LGMFF, LGMFFConfig
from csmbrl.model.moments import MomentParams, n_params_per_output

__all__ = ["DynamicsConfig", "DynamicsModel"]


@dataclass(frozen=True)
class DynamicsConfig:
    """Settings of the reformulated dynamics f_d (Eq. 9) and of its LGM-FF fit (Eqs. 2-4)."""

    targets: Targets = "delta"
    """Regression targets: "delta" (x_{t+1} - x_t, default) or "absolute" (x_{t+1}, paper)."""
    include_noise: bool = True
    """Predicted variance var f + sigma_n^2 (Eq. 1: an observed next state's, True, default) or
    the latent var f alone (Eqs. 2 and 6, the paper's, False); calibration: docs/model.md."""
    prior_signal_var: float = 1.0
    """sigma_f^2 of the untrained model (output units): its predicted variance per step."""
    lgmff: LGMFFConfig = field(default_factory=LGMFFConfig)
    """The LGM-FF fit: M = ``lgmff.n_features`` frequencies per state output (paper Sec. V:
    M = 65), hyperparameter search and numerics."""

    @classmethod
    def paper(cls, **kwargs: Any) -> DynamicsConfig:
        """The paper-literal model: absolute targets x_{t+1} and the latent variance (Eqs. 6-7);
        ``kwargs`` as :meth:`from_kwargs`."""
        return cls.from_kwargs(**{"targets": "absolute", "include_noise": False, **kwargs})

    def __post_init__(self) -> None:
        if self.targets not in ("delta", "absolute"):
            raise ValueError(f"targets must be 'delta' or 'absolute', got {self.targets!r}")
        if not isinstance(self.include_noise, bool):
            raise TypeError("include_noise must be a bool")
        if not np.isfinite(self.prior_signal_var) or self.prior_signal_var <= 0:
            raise ValueError(f"prior_signal_var must be finite and > 0, got "
                             f"{self.prior_signal_var}")
        if not isinstance(self.lgmff, LGMFFConfig):
            raise TypeError(f"lgmff must be an LGMFFConfig, got {type(self.lgmff).__name__}")

    @property
    def n_features(self) -> int:
        """M, Fastfood frequencies per state output (``lgmff.n_features``)."""
        return self.lgmff.n_features

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> DynamicsConfig:
        """Config from flat keywords: DynamicsConfig fields and ``LGMFFConfig`` fields (among
        them ``n_features``)."""
        own = {f.name for f in dataclasses.fields(cls)} - {"lgmff"}
        fit = {k: kwargs.pop(k) for k in list(kwargs) if k not in own}
        return cls(lgmff=LGMFFConfig(**fit), **kwargs)


def _n_params(layout: StateLayout, n_features: int) -> int:
    """P = D P_1 (moment parameters of D outputs on D + U inputs) + D (noise variances)."""
    return layout.D * n_params_per_output(n_features, layout.D + layout.U) + layout.D


class DynamicsModel:
    """LGM-FF dynamics on a state layout (D, U) and its reformulated f_d (Eq. 9).

    ``DynamicsModel(layout, config=DynamicsConfig(...), seed=0)``, or with the settings as
    keywords (``n_features``, ``targets``, ``include_noise``, ``prior_signal_var`` and any
    ``LGMFFConfig`` field), not both.

    Args:
        layout: the state layout (``StateLayout(k)``).
        seed: Fastfood seed (int or ``numpy.random.Generator``).
        config: the model's settings (default ``DynamicsConfig()``).
    """

    def __init__(
        self,
        layout: StateLayout,
        n_features: int | None = None,
        seed: int | np.random.Generator = 0,
        targets: Targets | None = None,
        include_noise: bool | None = None,
        *,
        config: DynamicsConfig | None = None,
        **lgmff_kwargs: Any,
    ) -> None:
        if not isinstance(layout, StateLayout):
            raise TypeError(f"layout must be a StateLayout, got {type(layout).__name__}")
        given = {k: v for k, v in (("n_features", n_features), ("targets", targets),
                                   ("include_noise", include_noise)) if v is not None}
        given.update(lgmff_kwargs)
        if config is None:
            config = DynamicsConfig.from_kwargs(**given)
        elif not isinstance(config, DynamicsConfig):
            raise TypeError(f"config must be a DynamicsConfig, got {type(config).__name__}")
        elif given:
            raise ValueError(f"pass the settings either as config or as keywords, got both "
                             f"(keywords {sorted(given)})")
        self.layout = layout
        self.config = config
        self.model = LGMFF(seed=seed, config=config.lgmff)
        self.n_samples = 0
        seed_id = int(seed) if isinstance(seed, (int, np.integer)) else f"generator {id(seed)}"
        #: what makes thetas of two models interchangeable (checked by PMPC.solve)
        # an arm by its k, a general layout by itself (hashable, ==)
        lay_id: Any = layout.n_joints if layout.is_arm else layout
        self.fingerprint = ModelFingerprint(lay_id, config.n_features, config.targets,
                                            seed_id, config.include_noise)

    @property
    def is_trained(self) -> bool:
        """True once ``fit`` has run on at least one sample."""
        return self.model.is_fitted

    @property
    def n_params(self) -> int:
        """P, the length of ``parameters()``."""
        return _n_params(self.layout, self.config.n_features)

    def _check_states(self, S: np.ndarray, name: str, width: int) -> np.ndarray:
        S = np.asarray(S, dtype=float)
        if S.ndim != 2 or S.shape[1] != width:
            raise ValueError(f"{name} must have shape (N, {width}), got {S.shape}")
        if not np.all(np.isfinite(S)):
            raise ValueError(f"{name} contains NaN or inf")
        return S

    def fit(self, S: np.ndarray, U: np.ndarray, S_next: np.ndarray) -> DynamicsModel:
        """Fit on transitions: states S (N, D), controls U (N, U), next states S_next (N, D)."""
        D, Ud = self.layout.D, self.layout.U
        S = self._check_states(S, "S", D)
        U = self._check_states(U, "U", Ud)
        S_next = self._check_states(S_next, "S_next", D)
        if not S.shape[0] == U.shape[0] == S_next.shape[0]:
            raise ValueError(f"S, U, S_next need the same number of rows, got {S.shape[0]}, "
                             f"{U.shape[0]}, {S_next.shape[0]}")
        if S.shape[0] == 0:
            raise ValueError("cannot fit on zero samples")
        Y = S_next - S if self.config.targets == "delta" else S_next
        self.model.fit(np.hstack([S, U]), Y)
        self.n_samples = S.shape[0]
        return self

    def moment_params(self) -> MomentParams:
        """Trained (or prior, when untrained) moment parameters of the D outputs."""
        if self.is_trained:
            return self.model.moment_params()
        return self.model.prior_params(self.layout.D + self.layout.U, self.layout.D,
                                       self.config.prior_signal_var)

    def prior_variance(self) -> np.ndarray:
        """Sigma^0 (D,) = sigma_f^2 (+ sigma_n^2 with ``include_noise``) per output in output
        units: the variance f_d predicts one step from a measured state where the model has no
        data (its prior). Untrained: ``prior_signal_var`` (its theta's noise is 0); trained: the
        fitted sigma_f^2 and sigma_n^2 (standardised values times y_std^2). The limits' measure
        "prior" reads its position entries, Sigma_p^0 = ``prior_variance()[layout.pos]``."""
        D = self.layout.D
        if not self.is_trained:
            return np.full(D, float(self.config.prior_signal_var))
        var = np.asarray(self.model.signal_var_, dtype=float)
        if self.config.include_noise:
            var = var + self.model.noise_var_
        return var

    def parameters(self) -> ModelParameters:
        """theta (P,) for ``fd_function``; the prior (no change, variance sigma_f^2) untrained.
        It carries this model's ``fingerprint`` (csmbrl.model.fingerprint)."""
        noise = self.model.noise_var_ if self.is_trained else np.zeros(self.layout.D)
        return ModelParameters(np.concatenate([self.moment_params().pack(), noise]),
                               self.fingerprint)

    def fd_function(self, kind: str = "MX", theta_derivatives: bool = True) -> ca.Function:
        """``f_d``: (s (2D,), u (U,), theta (P,)) -> s_next (2D,); the same object after refits.

        ``theta_derivatives=False``: derivatives in s and u only, d s_next / d theta is
        structurally zero; for NLPs with theta as a parameter (``build_fd_function``).
        """
        lay = self.layout
        return build_fd_function(lay.n_joints if lay.is_arm else lay, self.config.n_features,
                                 self.config.targets, self.config.include_noise, kind,
                                 theta_derivatives)

    def fd_linearization(self, mean_only: bool = False) -> ca.Function:
        """f_d and its (s, u) Jacobian in one pass (``build_fd_linearization``)."""
        lay = self.layout
        return build_fd_linearization(lay.n_joints if lay.is_arm else lay, self.config.n_features,
                                      self.config.targets, self.config.include_noise, mean_only)

    def fd_first_step(self) -> FirstStep:
        """f_d's first pMPC step from per-solve constants (``csmbrl.model.first_step``)."""
        return build_fd_first_step(self.layout.D, self.layout.U, self.config.n_features,
                                   self.config.targets, self.config.include_noise)

    def predict(self, s: np.ndarray, u: np.ndarray) -> np.ndarray:
        """s_next (2D,) = f_d(s, u, parameters()) for s (2D,), u (U,); or (N, 2D) for (N, .)."""
        D, Ud = self.layout.D, self.layout.U
        s = np.asarray(s, dtype=float)
        u = np.asarray(u, dtype=float)
        single = s.ndim == 1
        s2, u2 = np.atleast_2d(s), np.atleast_2d(u)
        if s2.ndim != 2 or s2.shape[1] != 2 * D:
            raise ValueError(f"s must have shape ({2 * D},) or (N, {2 * D}), got {s.shape}")
        if u2.ndim != 2 or u2.shape != (s2.shape[0], Ud) or u.ndim != s.ndim:
            raise ValueError(f"u must have shape ({Ud},) or (N, {Ud}) matching s, got {u.shape}")
        if not (np.all(np.isfinite(s2)) and np.all(np.isfinite(u2))):
            raise ValueError("s or u contains NaN or inf")
        if np.any(s2[:, D:] < 0):
            raise ValueError("the variance entries of s (last D) must be >= 0")
        f = self.fd_function()
        out = np.array(f.map(s2.shape[0])(s2.T, u2.T, self.parameters())).T
        return out[0] if single else out
