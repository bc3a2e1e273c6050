"""Deterministic reformulated dynamics f_d (paper Eq. 9) on the sin/cos/velocity state.

State of a k-joint arm: mu = [sin(theta) (k); cos(theta) (k); theta_dot (k)], D = 3k, and
s = [mu; diag(Sigma)] (2D,); control u = delta(theta_dot)/dt (U = k, deterministic). Other
robots (cart-poles, prismatic joints, unactuated angles) declare their coordinates with a general
:class:`StateLayout`; f_d depends on its D and U only. One LGM-FF
output per state entry is moment matched on z = [x; u] ~ N([mu; u], blkdiag(diag(var), 0)):

    "absolute" targets y = x_{t+1}:  mu' = E[f],       var' = var(f)
    "delta"    targets y = x_{t+1} - x_t:
                                     mu' = mu + E[f],  var'_i = var_i + var(f_i) + 2 Cov(x_i, f_i)

with Cov(x, f) from Stein's lemma (csmbrl.model.moments). The covariance stays diagonal, as in the
paper. The sin/cos means are not projected onto the unit circle: a moment-matched mean of
sin(theta) has |.| < 1 under uncertainty, and kinematics reads the angle with atan2.

Default targets = "delta": a velocity-controlled arm moves little per step, so x_{t+1} - x_t is
small and smooth in (x, u). Measured on csmbrl/Mixing-v0 (8 episodes of seeded random
accelerations within +-0.2 rad/s^2, 100 particles, 600 training / 200 held-out transitions,
M = 65), held-out one-step RMSE of the sin/cos entries: 0.00048 (delta) vs 0.0102 (absolute);
velocity: 0.025 vs 0.091 rad/s (earlier versions of the scene gave 0.0011 vs 0.0023 and
0.021 vs 0.020, 0.0012 vs 0.0019 and 0.026 vs 0.033). On a contact-free synthetic arm the two
were within 5% of each other.
``benchmarks/model.py`` reruns both comparisons.

The model's numbers enter f_d only through the input ``theta`` (P,), so one ``casadi.Function``
serves every retrained model.

Equation numbers: the table of docs/design.md.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np

from csmbrl.model.fingerprint import ModelFingerprint, ModelParameters
from csmbrl.model.first_step import FirstStep, build_fd_first_step
from csmbrl.model.lgmff import LGMFF, LGMFFConfig
from csmbrl.model.moments import (
    MomentParams,
    mean_jacobian_expressions,
    moment_expressions,
    moment_jacobian_expressions,
    n_params_per_output,
    ramp_slope,
)

__all__ = ["DynamicsConfig", "DynamicsModel", "StateLayout", "build_fd_function",
           "build_fd_linearization"]

Targets = Literal["delta", "absolute"]


#: kinds of the observed coordinates x (StateLayout): an angle is embedded as (sin, cos)
KINDS = ("angle", "position", "velocity")


def _int_tuple(values: Sequence[int], name: str) -> tuple[int, ...]:
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise TypeError(f"{name} entries must be ints, got {v!r}")
        out.append(int(v))
    return tuple(out)


def _index(idx: Sequence[int]) -> slice | list[int]:
    """A slice when ``idx`` is a contiguous increasing run (as the arms' index sets are), else
    the list; both index numpy arrays and CasADi vectors alike."""
    idx = list(idx)
    if idx and idx == list(range(idx[0], idx[0] + len(idx))):
        return slice(idx[0], idx[0] + len(idx))
    return idx


class StateLayout:
    """Index sets of the state mean mu (D,) built from observed coordinates x (n_x,) (Eq. 8).

    Each coordinate of x is declared an ``"angle"`` (rad, embedded as sin and cos),
    a ``"position"`` (any plain coordinate: prismatic joint, cart position, in its own unit) or a
    ``"velocity"`` (its unit per s); ``actuated`` names, for each control entry in control order,
    the x index of the velocity that control drives. The mean is ordered

        mu = [sin(angles) (a); cos(angles) (a); positions (p); velocities (n_v)],  D = 2a + p + n_v

    (angles, positions and velocities each in their order in x), s = [mu; diag(Sigma)] (2D,).
    Index sets (slices or index lists into mu): ``sin``, ``cos`` (a,), ``position`` (p,),
    ``pos`` (2a + p,): every position-like entry, whose variances give ||Sigma_p|| (Eq. 13),
    ``velocities`` (n_v,), ``vel`` (U,): the actuated velocities, mu_v of Kt (Eq. 14) and of the
    braking fallback; U = len(actuated).

    ``StateLayout(k)`` is the k-joint arm of the paper: x = [theta (k); theta_dot (k)], every
    joint an actuated angle, so mu = [sin theta; cos theta; theta_dot], D = 3k, U = k, and it
    equals ``StateLayout(kinds=("angle",) * k + ("velocity",) * k, actuated=range(k, 2k))``.
    """

    def __init__(
        self,
        n_joints: int | StateLayout | None = None,
        *,
        kinds: Sequence[str] | None = None,
        actuated: Sequence[int] | None = None,
    ) -> None:
        if isinstance(n_joints, StateLayout):  # copy (f_d builders take a layout or a k)
            if kinds is not None or actuated is not None:
                raise TypeError("give a StateLayout or kinds/actuated, not both")
            kinds, actuated = n_joints.kinds, n_joints.actuated
        elif n_joints is not None:
            if kinds is not None or actuated is not None:
                raise TypeError("give n_joints or kinds/actuated, not both")
            if isinstance(n_joints, bool) or not isinstance(n_joints, (int, np.integer)):
                raise TypeError(f"n_joints must be an int, got {type(n_joints).__name__}")
            if n_joints < 1:
                raise ValueError(f"n_joints must be >= 1, got {n_joints}")
            k = int(n_joints)
            kinds, actuated = ("angle",) * k + ("velocity",) * k, range(k, 2 * k)
        elif kinds is None or actuated is None:
            raise TypeError("StateLayout needs n_joints, or both kinds and actuated")
        kinds = tuple(kinds)
        if not kinds or any(kd not in KINDS for kd in kinds):
            raise ValueError(f"kinds must be a non-empty sequence of {KINDS}, got {kinds}")
        actuated = _int_tuple(actuated, "actuated")
        if not actuated:
            raise ValueError("actuated must name at least one velocity entry")
        if len(set(actuated)) != len(actuated):
            raise ValueError(f"actuated entries must be distinct, got {actuated}")
        for i in actuated:
            if not 0 <= i < len(kinds) or kinds[i] != "velocity":
                raise ValueError(f"actuated entry {i} is not a velocity of kinds {kinds}")
        self.kinds: tuple[str, ...] = kinds
        self.actuated: tuple[int, ...] = actuated
        ang = [i for i, kd in enumerate(kinds) if kd == "angle"]
        plain = [i for i, kd in enumerate(kinds) if kd == "position"]
        vels = [i for i, kd in enumerate(kinds) if kd == "velocity"]
        a, p, nv = len(ang), len(plain), len(vels)
        self._x_angle, self._x_position, self._x_velocity = ang, plain, vels
        #: number of observed coordinates x
        self.n_x = len(kinds)
        self.n_angles, self.n_positions, self.n_velocities = a, p, nv
        self.D = 2 * a + p + nv
        self.U = len(actuated)
        self.sin = slice(0, a)
        self.cos = slice(a, 2 * a)
        self.position = slice(2 * a, 2 * a + p)
        self.pos = slice(0, 2 * a + p)
        self.velocities = slice(2 * a + p, self.D)
        self.vel = _index([2 * a + p + vels.index(i) for i in actuated])
        self._arm = (a == nv == self.U and p == 0 and kinds == ("angle",) * a + ("velocity",) * a
                     and actuated == tuple(range(a, 2 * a)))

    @property
    def is_arm(self) -> bool:
        """True for the paper's layout of a fully actuated revolute arm (``StateLayout(k)``)."""
        return self._arm

    @property
    def n_joints(self) -> int:
        """k of an arm layout; a general layout has none (use D, U or the layout itself)."""
        if not self._arm:
            raise AttributeError("a general StateLayout has no n_joints: use .D, .U, .kinds")
        return self.U

    def __repr__(self) -> str:
        if self._arm:
            return f"StateLayout(n_joints={self.U})"
        return f"StateLayout(kinds={self.kinds!r}, actuated={self.actuated!r})"

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, StateLayout) and other.kinds == self.kinds
                and other.actuated == self.actuated)

    def __hash__(self) -> int:
        return hash(("StateLayout", self.kinds, self.actuated))

    def embed(self, x: np.ndarray) -> np.ndarray:
        """mu (..., D) of observed coordinates x (..., n_x) (angles in rad)."""
        x = np.asarray(x, dtype=float)
        if x.shape[-1:] != (self.n_x,):
            raise ValueError(f"x must have shape (..., {self.n_x}) for kinds {self.kinds}, "
                             f"got {x.shape}")
        th = x[..., self._x_angle]
        return np.concatenate([np.sin(th), np.cos(th), x[..., self._x_position],
                               x[..., self._x_velocity]], axis=-1)

    def coordinates(self, mu: np.ndarray) -> np.ndarray:
        """x (..., n_x) of a mean mu (..., D): the inverse of :meth:`embed` (angles by atan2)."""
        mu = np.asarray(mu, dtype=float)
        if mu.shape[-1:] != (self.D,):
            raise ValueError(f"mu must have shape (..., {self.D}), got {mu.shape}")
        x = np.empty(mu.shape[:-1] + (self.n_x,))
        x[..., self._x_angle] = np.arctan2(mu[..., self.sin], mu[..., self.cos])
        x[..., self._x_position] = mu[..., self.position]
        x[..., self._x_velocity] = mu[..., self.velocities]
        return x

    def from_angles(self, theta: np.ndarray, theta_dot: np.ndarray) -> np.ndarray:
        """mu (..., D) = embed([theta, theta_dot]): for an arm [sin theta, cos theta, theta_dot]
        from theta, theta_dot (..., k); in general x split into its first and last entries."""
        theta = np.asarray(theta, dtype=float)
        theta_dot = np.asarray(theta_dot, dtype=float)
        if self._arm and (theta.shape[-1:] != (self.U,) or theta_dot.shape != theta.shape):
            raise ValueError(f"theta and theta_dot must have the same shape (..., "
                             f"{self.U}), got {theta.shape} and {theta_dot.shape}")
        return self.embed(np.concatenate([theta, theta_dot], axis=-1))

    def angles(self, mu: Any) -> Any:
        """theta (a,) = atan2(mu_sin, mu_cos) from mu (..., D) numpy, or (D,) CasADi."""
        if isinstance(mu, (ca.SX, ca.MX, ca.DM)):
            if mu.shape != (self.D, 1):
                raise ValueError(f"mu must have shape ({self.D}, 1), got {mu.shape}")
            return ca.atan2(mu[self.sin], mu[self.cos])
        mu = np.asarray(mu, dtype=float)
        if mu.shape[-1:] != (self.D,):
            raise ValueError(f"mu must have shape (..., {self.D}), got {mu.shape}")
        return np.arctan2(mu[..., self.sin], mu[..., self.cos])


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


def _output_step_function(layout: StateLayout, n_features: int, targets: Targets,
                          include_noise: bool, kind: str) -> ca.Function:
    """Output i of f_d: (z = [mu; u], var (D,), theta_i (P_1,), sel = e_i (D,), noise_i) ->
    (mu_next_i, var_next_i); mapped over the D outputs with theta reshaped to (P_1, D)."""
    sym = ca.MX if kind == "MX" else ca.SX
    D, U = layout.D, layout.U
    z = sym.sym("z", D + U)
    var = sym.sym("var", D)
    p = sym.sym("theta", n_params_per_output(n_features, D + U))
    sel = sym.sym("sel", D)
    noise = sym.sym("noise")
    mean, out_var, cov = moment_expressions(z, var, p, n_features)
    if targets == "delta":
        mu_next = ca.dot(sel, z[:D]) + mean
        var_next = ca.dot(sel, var) + out_var + 2 * ca.dot(sel, cov)
    else:
        mu_next = mean
        var_next = out_var
    if include_noise:
        var_next = var_next + noise
    # var(x_i + f_i) = E_x[var_w f_i] + var_x(x_i + E_w f_i) >= 0 exactly; only round-off of the
    # sum of signed terms can go below 0.
    var_next = ca.fmax(var_next, 0)
    return ca.Function("f_d_output", [z, var, p, sel, noise], [mu_next, var_next],
                       ["z", "var", "theta", "sel", "noise"], ["mu_next", "var_next"])


def _output_su_linearization(z: ca.MX, var: ca.MX, p: ca.MX, sel: ca.MX, noise: ca.MX,
                             targets: Targets, include_noise: bool,
                             n_features: int) -> tuple[ca.MX, ca.MX, ca.MX]:
    """(mu_next_i, var_next_i, J) with J (2, 2D + U) their Jacobian in (z, var), from the
    hand-written moment Jacobians (``moment_jacobian_expressions``): values and derivatives
    share one pass."""
    D = var.shape[0]
    mean, out_var, cov, d_mean, d_var, d_cov = moment_jacobian_expressions(z, var, p, n_features)
    if targets == "delta":
        eye = ca.horzcat(sel.T, ca.MX(1, z.shape[0] - D))  # d(sel' x)/dz
        mu_next = ca.dot(sel, z[:D]) + mean
        d_mu = ca.horzcat(eye, ca.MX(1, D)) + d_mean
        pre = ca.dot(sel, var) + out_var + 2 * ca.dot(sel, cov)
        d_pre = ca.horzcat(ca.MX(1, z.shape[0]), sel.T) + d_var + 2 * ca.mtimes(sel.T, d_cov)
    else:
        mu_next, d_mu, pre, d_pre = mean, d_mean, out_var, d_var
    if include_noise:
        pre = pre + noise
    jac = ca.densify(ca.vertcat(d_mu, ramp_slope(pre) * d_pre))
    return mu_next, ca.fmax(pre, 0), jac


def _output_su_jacobian(z: ca.MX, var: ca.MX, p: ca.MX, sel: ca.MX, noise: ca.MX,
                        targets: Targets, include_noise: bool, n_features: int) -> ca.MX:
    """(2, 2D + U) Jacobian of (mu_next_i, var_next_i) in (z, var) (see
    ``_output_su_linearization``)."""
    return _output_su_linearization(z, var, p, sel, noise, targets, include_noise, n_features)[2]


def _output_step_jacobian(step: ca.Function, theta_derivatives: bool, targets: Targets,
                          include_noise: bool, n_features: int) -> ca.Function:
    """Jacobian (2, L) of (mu_next_i, var_next_i) with respect to (z, var[, theta_i, noise_i]),
    L = 2D + U [+ P_1 + 1]. With theta derivatives: two reverse sweeps, so f_d's Jacobian costs
    a few evaluations, not one per input. Without: the hand-written Jacobian in (z, var)
    (``_output_su_jacobian``; measured 20% faster than the two sweeps restricted to z and var).
    Dense, so that its column-major data is already interleaved row by row."""
    z, var, p, sel, noise = step.mx_in()
    if theta_derivatives:
        mu_next, var_next = step(z, var, p, sel, noise)
        jac = ca.densify(ca.jacobian(ca.vertcat(mu_next, var_next),
                                     ca.vertcat(z, var, p, noise)))
    else:
        jac = _output_su_jacobian(z, var, p, sel, noise, targets, include_noise, n_features)
    return ca.Function("f_d_output_jac", [z, var, p, sel, noise], [jac],
                       ["z", "var", "theta", "sel", "noise"], ["jac"])


def _theta_jacobian_sparsity(D: int, P1: int) -> ca.Sparsity:
    """Pattern of d s_next / d theta (2D, D P_1 + D): theta block i feeds only rows i (mean) and
    D + i (variance); noise entry i only row D + i."""
    rows, colind = [], [0]
    for i in range(D):
        for _ in range(P1):
            rows += [i, D + i]
            colind.append(colind[-1] + 2)
    for i in range(D):
        rows.append(D + i)
        colind.append(colind[-1] + 1)
    return ca.Sparsity(2 * D, D * P1 + D, colind, rows)


def build_fd_function(
    n_joints: int | StateLayout, n_features: int, targets: Targets, include_noise: bool,
    kind: str = "MX", theta_derivatives: bool = True,
) -> ca.Function:
    """f_d: (s (2D,), u (U,), theta (P,)) -> s_next (2D,)  (Eq. 9), cached per settings; the
    input ``theta`` is the model parameters (not joint angles).

    ``n_joints``: k of a k-joint arm (``StateLayout(k)``), or any :class:`StateLayout` (f_d
    depends on its D and U only).

    theta = [MomentParams.pack() of the D outputs; sigma_n^2 (D,)]. The MX version carries a
    custom Jacobian (blocks (2D, 2D), (2D, U), (2D, P)) assembled per output and map instance
    (reverse sweeps; hand-written in (s, u) without theta derivatives); CasADi uses it for
    every derivative of f_d.

    ``theta_derivatives=True`` (default): the Jacobian is exact in s, u and theta.
    ``theta_derivatives=False``: the blocks in s and u are the same exact numbers, but the theta
    block is STRUCTURALLY ZERO (the custom Jacobian returns an empty (2D, P) pattern; CasADi
    turns it into a constant-zero block), so every derivative of f_d with respect to theta is
    silently 0, which is WRONG for any use that differentiates in theta. Only for NLPs in which
    theta is a parameter (nlpsol with ``calc_lam_p=False``, no parametric sensitivities): there
    the solver needs d s_next / d(s, u) only, and the Jacobian skips the P = D P_1 + D theta
    columns (P = 55,782 at k = 2, M = 65). Second derivatives in (s, u) (exact Hessians) stay
    exact. For ``kind="SX"`` the flag has no effect (no custom Jacobian; CasADi's own
    derivatives, always exact).
    """
    if kind not in ("MX", "SX"):
        raise ValueError(f"kind must be 'MX' or 'SX', got {kind!r}")
    if not isinstance(theta_derivatives, bool):
        raise TypeError(f"theta_derivatives must be a bool, got "
                        f"{type(theta_derivatives).__name__}")
    # validated before the cache: lru_cache would take 0 for False; SX: one object either way
    return _cached_fd_function(n_joints, n_features, targets, include_noise, kind,
                               theta_derivatives or kind == "SX")


def _su_blocks(G: ca.MX, D: int, U: int, L: int, rows: int) -> tuple[ca.MX, ca.MX]:
    """(jac_s (rows D, 2D), jac_u (rows D, U)) from the mapped per-output Jacobians G
    (rows, D L), each block ordered [d/dmu (D), d/du (U), d/dvar (D), ...]; rows = 2 stacks
    the mean rows of all outputs over their variance rows."""
    blocks = [G[:, i * L : (i + 1) * L] for i in range(D)]
    A = [ca.vertcat(*[g[r, : 2 * D + U] for g in blocks]) for r in range(rows)]
    jac_s = ca.vertcat(*[ca.horzcat(a[:, :D], a[:, D + U :]) for a in A])
    jac_u = ca.vertcat(*[a[:, D : D + U] for a in A])
    return jac_s, jac_u


def build_fd_linearization(
    n_joints: int | StateLayout, n_features: int, targets: Targets, include_noise: bool,
    mean_only: bool = False,
) -> ca.Function:
    """f_d (Eq. 9) and its Jacobian in (s, u), in one pass, for Gauss-Newton solvers.

    ``mean_only=False``: ``f_d_lin``: (s (2D,), u (U,), theta (P,)) -> s_next (2D,),
    jac_s (2D, 2D) = d s_next / d s, jac_u (2D, U) = d s_next / d u; the same numbers as
    ``build_fd_function`` and its Jacobian, without evaluating the moments twice.
    ``mean_only=True``: ``f_d_mean_lin``: -> mu_next (D,), jac_s (D, 2D), jac_u (D, U) from
    ``mean_jacobian_expressions`` (O(M D) per output, no pair terms): for the last step of a
    horizon, whose variance no loss reads. theta as in ``build_fd_function``; no derivative in
    theta is formed (theta is a parameter of the NLP).
    """
    for name, v in (("mean_only", mean_only), ("include_noise", include_noise)):
        if not isinstance(v, bool):
            raise TypeError(f"{name} must be a bool, got {type(v).__name__}")
    lay = n_joints if isinstance(n_joints, StateLayout) else int(n_joints)  # a general layout
    return _cached_fd_linearization(lay, int(n_features), targets, include_noise, mean_only)


@functools.lru_cache(maxsize=32)
def _cached_fd_linearization(n_joints: int | StateLayout, n_features: int, targets: Targets,
                             include_noise: bool, mean_only: bool) -> ca.Function:
    layout = StateLayout(n_joints)
    D, U = layout.D, layout.U
    P1 = n_params_per_output(n_features, D + U)
    z, var, p = ca.MX.sym("z", D + U), ca.MX.sym("var", D), ca.MX.sym("theta", P1)
    sel, noise = ca.MX.sym("sel", D), ca.MX.sym("noise")
    if mean_only:
        mean, d_mean = mean_jacobian_expressions(z, var, p, n_features)
        if targets == "delta":
            mean = ca.dot(sel, z[:D]) + mean
            d_mean = ca.horzcat(sel.T, ca.MX(1, U + D)) + d_mean
        outs = [mean, ca.densify(d_mean)]
    else:
        outs = list(_output_su_linearization(z, var, p, sel, noise, targets, include_noise,
                                             n_features))
    step = ca.Function("f_d_output_lin", [z, var, p, sel, noise], outs)
    s, u = ca.MX.sym("s", 2 * D), ca.MX.sym("u", U)
    theta = ca.MX.sym("theta", D * P1 + D)
    res = step.map(D, "serial")(ca.vertcat(s[:D], u), s[D:], ca.reshape(theta[: D * P1], P1, D),
                                ca.DM.eye(D), theta[D * P1 :].T)
    rows = 1 if mean_only else 2
    jac_s, jac_u = _su_blocks(res[-1], D, U, 2 * D + U, rows)
    value = res[0].T if mean_only else ca.vertcat(res[0].T, res[1].T)
    name = "f_d_mean_lin" if mean_only else "f_d_lin"
    out_name = "mu_next" if mean_only else "s_next"
    return ca.Function(name, [s, u, theta], [value, jac_s, jac_u],
                       ["s", "u", "theta"], [out_name, "jac_s", "jac_u"])


@functools.lru_cache(maxsize=32)
def _cached_fd_function(n_joints: int | StateLayout, n_features: int, targets: Targets,
                        include_noise: bool, kind: str, theta_derivatives: bool) -> ca.Function:
    """``build_fd_function`` after validation of kind and theta_derivatives."""
    layout = StateLayout(n_joints)
    D, U = layout.D, layout.U
    P1 = n_params_per_output(n_features, D + U)
    sym = ca.MX if kind == "MX" else ca.SX
    step = _output_step_function(layout, n_features, targets, include_noise, kind)
    mapped = step.map(D, "serial")
    s = sym.sym("s", 2 * D)
    u = sym.sym("u", U)
    theta = sym.sym("theta", D * P1 + D)
    args = (ca.vertcat(s[:D], u), s[D:], ca.reshape(theta[: D * P1], P1, D), ca.DM.eye(D),
            theta[D * P1 :].T)
    mu_next, var_next = mapped(*args)
    s_next = ca.vertcat(mu_next.T, var_next.T)
    names = (["s", "u", "theta"], ["s_next"])
    if kind == "SX":
        return ca.Function("f_d", [s, u, theta], [s_next], *names)
    # (2, D L), L per output: [d/dz (D + U), d/dvar (D), (d/dtheta_i (P_1), d/dnoise_i (1))]
    G = _output_step_jacobian(step, theta_derivatives, targets, include_noise,
                              n_features).map(D, "serial")(*args)
    L = 2 * D + U + (P1 + 1 if theta_derivatives else 0)
    blocks = [G[:, i * L : (i + 1) * L] for i in range(D)]
    jac_s, jac_u = _su_blocks(G, D, U, L, 2)
    if theta_derivatives:
        # the theta blocks' column-major data is already in the order of the sparse Jacobian's
        # nonzeros (column j of block i: rows i, D + i), so a sparsity cast assembles it for free
        data = ca.vertcat(*[ca.vec(g[:, 2 * D + U : 2 * D + U + P1]) for g in blocks],
                          *[g[1, L - 1] for g in blocks])
        jac_theta = ca.sparsity_cast(data, _theta_jacobian_sparsity(D, P1))
    else:
        jac_theta = ca.MX(2 * D, D * P1 + D)  # structural zeros: theta is an NLP parameter
    out = sym.sym("out_s_next", 2 * D)
    jac = ca.Function("jac_f_d", [s, u, theta, out], [jac_s, jac_u, jac_theta],
                      ["s", "u", "theta", "out_s_next"],
                      ["jac_s_next_s", "jac_s_next_u", "jac_s_next_theta"])
    return ca.Function("f_d", [s, u, theta], [s_next], *names,
                       {"custom_jacobian": jac, "jac_penalty": 0, "enable_forward": False,
                        "enable_reverse": False})


class DynamicsModel:
    """LGM-FF dynamics of a k-joint arm and its reformulated f_d (Eq. 9).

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
        # an arm is fingerprinted by k as before; a general layout by itself (hashable, ==)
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
