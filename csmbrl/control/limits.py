"""Uncertainty-aware control limits (paper Eqs. 11-14).

Limits
------
For a predicted state ``s_hat = [mu (D,); diag(Sigma) (D,)]`` (layout of
:class:`csmbrl.model.layout.StateLayout`), mu_v = mu[layout.vel] (U,) the driven velocities:

    Ks(s) = (1 - beta_s) exp(-alpha_s r) + beta_s                      (Eq. 13)
    Kt(s) = (1 - exp(-alpha_t r)) gamma_t mu_v                          (Eq. 14)
    u_max(s) = Ks(s) u_max - Kt(s),   u_min(s) = Ks(s) u_min - Kt(s)   (Eqs. 11-12)

intersected with the base box [u_min, u_max] (the actuator's range in control units):

    u_min*(s) = clip(Ks u_min - Kt, u_min, u_max),   u_max*(s) = clip(Ks u_max - Kt, u_min, u_max)

Uncertainty measure
-------------------
The mode chooses r:

- ``"unsafe"`` (baseline-1): r = 0, so Ks = 1, Kt = 0 and the limits are the base limits;
- ``"model"`` (the paper's contact-safe MBRL): r from the position variances Sigma_p of s_hat
  (``layout.pos``: the sin/cos entries of the angles and the plain positions; for a k-joint arm
  the 2k sin/cos entries), by ``LimitsConfig.measure``:
  ``"paper"`` r = ||Sigma_p||_2 (Eqs. 13-14 as published, the default);
  ``"prior"`` r = ||Sigma_p / Sigma_p^0||_2 / sqrt(n_pos), the RMS of the entry-wise ratios
  (beyond the paper, docs/model.md), Sigma_p^0 (n_pos,) > 0 the model's prior position
  variances (input ``var_ref``): unit-free (whatever unit each position output has), 1 one
  step from a measured state where the model has no data, 0 where it is sure;
- ``"global"`` (baseline-2): r = 1/N, N the number of samples collected so far.

Limits in force
---------------
Eqs. 11-12 scale the box [u_min, u_max] by Ks in (0, 1] and translate it by -Kt. Scaling alone
keeps it inside the box (for u_min <= 0 <= u_max); the translation does not: with
Kt = gamma_t mu_v, a fast joint (|mu_v| gamma_t > (1 - Ks) max|u|) pushes one bound past the
actuator's range, which the environment then clips silently, so the model would learn from
controls it never received. The paper sets gamma_t = (control bound) / (max velocity) "to
prevent over translation": then |Kt| <= u_bound whenever |mu_v| <= v_max, and the translated
interval always overlaps the box (for a symmetric box, Ks u_max - Kt >= (beta_s - 1) u_max >
u_min). The intersection is what that rule intends, made exact for every state and setting:

- partial overlap: the part of the translated interval inside the box (the translation still
  removes the controls that accelerate along mu_v, as the paper's safety-measure B asks);
- wholly outside (only when |mu_v| > u_bound / gamma_t: faster than the velocity the rule
  assumes): both bounds collapse to the box bound nearest the translated interval. The
  translation is -Kt, against mu_v, so that bound is the one that decelerates hardest: the
  controller brakes, the contact-safe reaction to a fast uncertain motion.

So u_min*(s) <= u_max*(s) at every state (clip is monotone and Ks u_min - Kt < Ks u_max - Kt):
the feasible set of one step is never empty (a single point when collapsed), and every control
in it lies inside [u_min, u_max]. Without translation (Kt = 0) and u_min <= 0 <= u_max the
intersection changes nothing.

Centred limits (beyond the paper, its future work 1; docs/pmpc.md)
--------------------------------------------------------------------
With a compensation u_c(mu) (U,) (a casadi.Function of the state mean, e.g. the gravity torque
by RNEA, csmbrl.control.compensation), Eqs. 11-12 scale about u_c* = clip(u_c, u_min, u_max)
instead of 0:

    u_max(s) = Ks u_max + (1 - Ks) u_c* - Kt,   u_min(s) = Ks u_min + (1 - Ks) u_c* - Kt,

intersected with the box as above. Ks in (0, 1] makes [Ks u_min + (1 - Ks) u_c*, Ks u_max +
(1 - Ks) u_c*] a convex combination of the box and the point u_c* inside it: it lies in the box,
has the width Ks (u_max - u_min) > 0 (A2), contains u_c* for Kt = 0 and is the box at Ks = 1
(A3, exactly, no u_c - u_c round-off); Ks and Kt are Eqs. 13-14 unchanged (A1, A4, B1-B4).
Without a compensation the expressions above are used as they are (u_c = 0 bit-identically).

Smoothing
---------
The norm is evaluated as ``sqrt(||Sigma_p||^2 + eps^2) - eps`` with ``eps = 1e-12``: exact at
Sigma_p = 0 (the measured state has zero variance), within eps of the norm elsewhere, and with
a finite gradient everywhere, which the NLP solvers need. ``"prior"`` divides by the same
smoothed norm of Sigma_p^0, so r = 1 exactly at Sigma_p = Sigma_p^0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import casadi as ca
import numpy as np

from csmbrl.checks import is_real

__all__ = ["LimitsConfig", "ControlLimits", "limits_function", "control_limits", "paper_gamma_t",
           "check_var_ref", "check_compensation", "n_positions", "NORM_EPS", "PAPER_U_MAX",
           "MEASURES"]

#: eps, smoothing of ||Sigma_p||_2 at zero: sqrt(||Sigma_p||^2 + eps^2) - eps (module docstring)
NORM_EPS = 1e-12

#: u_max, the paper's base limit |u| <= 0.2 rad/s (Sec. V, Eqs. 11-12): u is the velocity
#: change per control step, so u_max and gamma_t = u_max / v_max = 0.2 have consistent units;
#: the env's action is u / dt (docs/design.md says why). The one place this default lives.
PAPER_U_MAX = 0.2

_MODES = ("unsafe", "model", "global")
#: uncertainty measures r of mode "model": the paper's ||Sigma_p||_2, the prior-relative one
MEASURES = ("paper", "prior")
#: largest ln alpha whose exp is a finite float (ln of the largest double, 709.78)
_LN_FLOAT_MAX = math.log(np.finfo(float).max)


class _Layout(Protocol):
    """What the limits need from :class:`csmbrl.model.layout.StateLayout`."""

    D: int
    U: int
    pos: slice
    vel: slice


def _as_float_tuple(value: float | Sequence[float], name: str) -> tuple[float, ...]:
    items = np.atleast_1d(np.asarray(value, dtype=object)).ravel()
    if any(not is_real(v) for v in items):
        raise ValueError(f"{name} must be a real number or a sequence of them (no bools), "
                         f"got {value!r}")
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(
            f"{name} must be a scalar or a non-empty 1-D sequence, got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    return tuple(float(x) for x in arr)


@dataclass(frozen=True)
class LimitsConfig:
    """Settings of the uncertainty-aware control limits (paper Eqs. 11-14, Sec. V defaults).

    ``u_min``/``u_max`` are a scalar (same for every joint) or one value per joint; they are
    broadcast to (U,) by :meth:`base_limits`. The defaults are the paper's best setting
    (ln alpha_s = ln alpha_t = 6); :meth:`unsafe` gives baseline-1 and ``mode="global"`` baseline-2.
    """

    #: u_min, base lower control limit per joint (control units; rad/s per step for the arms),
    #: Eq. 12; scalar or (U,)
    u_min: float | tuple[float, ...] = -PAPER_U_MAX
    #: u_max, base upper control limit per joint (control units; rad/s per step for the arms),
    #: Eq. 11; scalar or (U,)
    u_max: float | tuple[float, ...] = PAPER_U_MAX
    #: alpha_s >= 0, uncertainty awareness of the scaling Ks (1/variance; dimensionless under
    #: measure "prior"), Eq. 13
    alpha_s: float = math.exp(6.0)
    #: alpha_t >= 0, uncertainty awareness of the translation Kt (1/variance; dimensionless
    #: under measure "prior"), Eq. 14
    alpha_t: float = math.exp(6.0)
    #: beta_s in (0, 1], minimum scaling of the limits (dimensionless), Eq. 13
    beta_s: float = 0.3
    #: gamma_t >= 0, velocity sensitivity of the translation (control units per velocity unit;
    #: dimensionless for the arms, whose control is a velocity change per step), Eq. 14; the
    #: paper's rule: gamma_t = control bound / max velocity (see :func:`paper_gamma_t`)
    gamma_t: float = 0.2
    #: uncertainty measure r: "unsafe" (r = 0), "model" (from Sigma_p, by ``measure``),
    #: "global" (1/N)
    mode: str = "model"
    #: r of mode "model" in Eqs. 13-14: "paper" ||Sigma_p||_2 (variance units, as published);
    #: "prior" RMS of Sigma_p / Sigma_p^0 (dimensionless; Sigma_p^0 the model's prior
    #: position variances, beyond the paper, docs/model.md); unused by the other modes
    measure: str = "paper"

    def __post_init__(self) -> None:
        lo = _as_float_tuple(self.u_min, "u_min")
        hi = _as_float_tuple(self.u_max, "u_max")
        object.__setattr__(self, "u_min", lo if len(lo) > 1 else lo[0])
        object.__setattr__(self, "u_max", hi if len(hi) > 1 else hi[0])
        if len(lo) > 1 and len(hi) > 1 and len(lo) != len(hi):
            raise ValueError(f"u_min has {len(lo)} entries but u_max has {len(hi)}")
        lo_b, hi_b = np.broadcast_arrays(np.asarray(lo), np.asarray(hi))
        if not np.all(lo_b < hi_b):
            raise ValueError(f"need u_min < u_max for every joint, got u_min={lo}, u_max={hi}")
        for name in ("alpha_s", "alpha_t", "gamma_t"):
            v = getattr(self, name)
            if not is_real(v) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, name, float(v))  # numpy scalars -> float
        b = self.beta_s
        if not is_real(b) or not (0.0 < b <= 1.0):
            raise ValueError(f"beta_s must be a number in (0, 1], got {b!r}")
        object.__setattr__(self, "beta_s", float(b))
        if self.mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {self.mode!r}")
        if self.measure not in MEASURES:
            raise ValueError(f"measure must be one of {MEASURES}, got {self.measure!r}")

    @classmethod
    def alpha_for(cls, Ks: float, r: float, beta_s: float | None = None) -> float:
        """alpha_s = ln((1 - beta_s) / (Ks - beta_s)) / r: Eq. 13 solved for the alpha_s that
        gives the scaling ``Ks`` in (beta_s, 1] at the uncertainty ``r`` > 0 (e.g. Ks = 0.5 at
        r = 0.5 under measure "prior": half the prior uncertainty). ``beta_s``: default
        the class default."""
        b = cls.beta_s if beta_s is None else beta_s
        for name, v in (("Ks", Ks), ("r", r), ("beta_s", b)):
            if not (is_real(v) and math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
        if not 0.0 < b <= 1.0:
            raise ValueError(f"beta_s must be a number in (0, 1], got {b!r}")
        if not (b < Ks <= 1.0) or r <= 0:
            raise ValueError(f"need beta_s < Ks <= 1 and r > 0, got Ks={Ks!r}, r={r!r}, "
                             f"beta_s={b!r}")
        return math.log((1.0 - b) / (Ks - b)) / r

    @classmethod
    def from_log(
        cls, ln_alpha_s: float | None, ln_alpha_t: float | None, **kwargs: object
    ) -> LimitsConfig:
        """Config from ln alpha_s, ln alpha_t as the paper quotes them; ``None`` means alpha = 0."""
        for name, v in (("ln_alpha_s", ln_alpha_s), ("ln_alpha_t", ln_alpha_t)):
            if v is not None and not (is_real(v) and v <= _LN_FLOAT_MAX):
                raise ValueError(f"{name} must be None (off) or a number <= {_LN_FLOAT_MAX:.1f} "
                                 f"(where e^{name} is still a finite float), got {v!r}")
        a_s = 0.0 if ln_alpha_s is None else math.exp(ln_alpha_s)
        a_t = 0.0 if ln_alpha_t is None else math.exp(ln_alpha_t)
        return cls(alpha_s=a_s, alpha_t=a_t, **kwargs)  # type: ignore[arg-type]

    @classmethod
    def unsafe(cls, **kwargs: object) -> LimitsConfig:
        """Baseline-1, the contact-unsafe MBRL: alpha_s = alpha_t = 0, base limits everywhere."""
        return cls(alpha_s=0.0, alpha_t=0.0, mode="unsafe", **kwargs)  # type: ignore[arg-type]

    @property
    def ln_alpha_s(self) -> float:
        """ln alpha_s (-inf when alpha_s = 0)."""
        return math.log(self.alpha_s) if self.alpha_s > 0 else -math.inf

    @property
    def ln_alpha_t(self) -> float:
        """ln alpha_t (-inf when alpha_t = 0)."""
        return math.log(self.alpha_t) if self.alpha_t > 0 else -math.inf

    @property
    def is_unsafe(self) -> bool:
        """True when the limits are the base limits at every state (baseline-1)."""
        return self.mode == "unsafe" or (self.alpha_s == 0.0 and self.alpha_t == 0.0)

    def base_limits(self, n_controls: int) -> tuple[np.ndarray, np.ndarray]:
        """(u_min (U,), u_max (U,)) broadcast to ``n_controls`` joints."""
        if not isinstance(n_controls, (int, np.integer)) or n_controls < 1:
            raise ValueError(f"n_controls must be a positive int, got {n_controls!r}")
        out = []
        for name in ("u_min", "u_max"):
            v = np.atleast_1d(np.asarray(getattr(self, name), dtype=float))
            if v.size not in (1, n_controls):
                raise ValueError(
                    f"{name} has {v.size} entries, the robot has {n_controls} controls"
                )
            out.append(np.broadcast_to(v, (n_controls,)).copy())
        return out[0], out[1]


@dataclass(frozen=True)
class ControlLimits:
    """Limits in force at one state (numpy): ``u_min``, ``u_max``, ``Kt`` (U,), ``Ks``,
    ``sigma_p_norm`` (||Sigma_p||_2 smoothed) and ``r`` (the measure Eqs. 13-14 used) floats.
    [u_min, u_max] lies inside the base box (Eqs. 11-12 intersected with it, module docstring),
    so :meth:`clip` never leaves the actuator's range."""

    u_min: np.ndarray
    u_max: np.ndarray
    Ks: float
    Kt: np.ndarray
    sigma_p_norm: float
    r: float = math.nan
    #: u_c* (U,), the clipped compensation the limits are centred on; None: centred on 0
    u_c: np.ndarray | None = None

    def contains(self, u: np.ndarray, tol: float = 0.0) -> bool:
        """True when ``u_min - tol <= u <= u_max + tol`` for every joint."""
        u = np.asarray(u, dtype=float)
        return bool(np.all(u >= self.u_min - tol) and np.all(u <= self.u_max + tol))

    def clip(self, u: np.ndarray) -> np.ndarray:
        """Projection of ``u`` (U,) onto [u_min, u_max] (inside the base box); NaN entries map to
        the bound nearest 0."""
        u = np.asarray(u, dtype=float)
        u = np.where(np.isfinite(u), u, 0.0)
        return np.minimum(np.maximum(u, self.u_min), self.u_max)


def paper_gamma_t(
    u_min: float | Sequence[float], u_max: float | Sequence[float], v_max: float | Sequence[float]
) -> float:
    """gamma_t = min_j u_bound_j / v_max_j, the paper's rule (Sec. IV-A.3: "the ratio of the
    control's feasible upper bound to the agent's max velocity to prevent over translation").

    u_bound_j = max(|u_min_j|, |u_max_j|) in control units, v_max_j > 0 the largest speed of the
    velocity control j drives (its unit). The minimum over the controls keeps every joint's
    translation within its bound up to its max velocity. Arms: 0.2 / 1 = 0.2 (paper Sec. V).
    """
    lo = np.atleast_1d(np.asarray(u_min, dtype=float))
    hi = np.atleast_1d(np.asarray(u_max, dtype=float))
    v = np.atleast_1d(np.asarray(v_max, dtype=float))
    try:
        lo, hi, v = np.broadcast_arrays(lo, hi, v)
    except ValueError as err:
        raise ValueError(f"u_min, u_max, v_max do not broadcast: {err}") from None
    if not (np.all(np.isfinite(v)) and np.all(v > 0)):
        raise ValueError(f"v_max must be finite and > 0, got {v}")
    bound = np.maximum(np.abs(lo), np.abs(hi))
    if not np.all(np.isfinite(bound)):
        raise ValueError(f"control bounds must be finite, got {lo}, {hi}")
    return float(np.min(bound / v))


def _check_layout(layout: _Layout) -> None:
    for attr in ("D", "U", "pos", "vel"):
        if not hasattr(layout, attr):
            raise TypeError(f"layout must provide .{attr} like csmbrl.model.layout.StateLayout")


def n_positions(layout: _Layout) -> int:
    """n_pos, the number of position entries ``layout.pos`` of mu (the length of Sigma_p)."""
    _check_layout(layout)
    return int(np.arange(int(layout.D))[layout.pos].size)


def _smoothed_norm(v: np.ndarray) -> float:
    """sqrt(||v||^2 + eps^2) - eps (module docstring)."""
    return float(np.sqrt(np.sum(v**2) + NORM_EPS**2) - NORM_EPS)


def _prior_ratio(var_p: np.ndarray, var_ref: np.ndarray) -> float:
    """r of measure "prior": smoothed ||Sigma_p / Sigma_p^0|| over that of ones (exactly 1 at
    Sigma_p = Sigma_p^0)."""
    return _smoothed_norm(var_p / var_ref) / _smoothed_norm(np.ones(var_ref.size))


def check_var_ref(var_ref: object, n_pos: int, finite: bool = True) -> np.ndarray:
    """Sigma_p^0 (n_pos,) of measure "prior" as a float array. ValueError on a wrong shape, a
    finite entry <= 0 or, with ``finite``, a NaN / inf entry (the pMPC brakes on those
    instead)."""
    arr = np.asarray(var_ref, dtype=float)
    if arr.shape != (n_pos,):
        raise ValueError(f"var_ref (Sigma_p^0) must have shape ({n_pos},), got {arr.shape}")
    ok = np.isfinite(arr)
    if finite and not np.all(ok):
        raise ValueError(f"var_ref (Sigma_p^0) contains NaN or inf: {arr}")
    if np.any(arr[ok] <= 0):
        raise ValueError(f"var_ref (Sigma_p^0, prior position variances) must be > 0, got {arr}")
    return arr


def check_compensation(compensation: ca.Function | None, layout: _Layout) -> None:
    """TypeError / ValueError unless ``compensation`` is None or a casadi.Function mu (D,) ->
    u_c (U,) (one input, one output)."""
    if compensation is None:
        return
    if not isinstance(compensation, ca.Function):
        raise TypeError(f"compensation must be a casadi.Function mu (D,) -> u_c (U,), got "
                        f"{type(compensation).__name__}")
    D, U = int(layout.D), int(layout.U)
    if compensation.n_in() != 1 or compensation.n_out() != 1 or \
            compensation.numel_in(0) != D or compensation.numel_out(0) != U:
        raise ValueError(f"compensation must map mu ({D},) to u_c ({U},), got "
                         f"{compensation.size_in(0)} -> {compensation.size_out(0)}")


def limits_function(layout: _Layout, config: LimitsConfig, name: str = "limits",
                    compensation: ca.Function | None = None) -> ca.Function:
    """casadi.Function of Eqs. 11-14, the limits in force intersected with the base box;
    ``compensation`` mu (D,) -> u_c (U,) centres them (module docstring; None: on 0).

    Inputs ``s`` (2D,), ``n_inv`` (1,) (= 1/N, used by mode "global" only) and ``var_ref``
    (n_pos,) (Sigma_p^0 > 0, used by measure "prior" only); outputs ``u_min`` (U,), ``u_max``
    (U,), ``Ks`` (1,), ``Kt`` (U,), ``sigma_p_norm`` (1,) (the smoothed ||Sigma_p||_2 of the
    position variances, whatever the mode) and ``r`` (1,), the measure Eqs. 13-14 use.
    """
    _check_layout(layout)
    check_compensation(compensation, layout)
    D, U = int(layout.D), int(layout.U)
    lo, hi = config.base_limits(U)
    s = ca.SX.sym("s", 2 * D)
    n_inv = ca.SX.sym("n_inv", 1)
    var_ref = ca.SX.sym("var_ref", n_positions(layout))
    var = s[D:]
    var_p = var[layout.pos]
    mu_v = s[: D][layout.vel]
    norm = ca.sqrt(ca.sumsqr(var_p) + NORM_EPS**2) - NORM_EPS
    if config.mode == "unsafe":
        r: ca.SX = ca.SX(0.0)
    elif config.mode == "model" and config.measure == "paper":
        r = norm
    elif config.mode == "model":  # the same smoothing: r = 1 exactly at Sigma_p = Sigma_p^0
        n_pos = var_ref.numel()
        r = (ca.sqrt(ca.sumsqr(var_p / var_ref) + NORM_EPS**2) - NORM_EPS) / \
            (math.sqrt(n_pos + NORM_EPS**2) - NORM_EPS)
    else:
        r = n_inv
    Ks = (1.0 - config.beta_s) * ca.exp(-config.alpha_s * r) + config.beta_s
    Kt = (1.0 - ca.exp(-config.alpha_t * r)) * config.gamma_t * mu_v
    lo_dm, hi_dm = ca.DM(lo), ca.DM(hi)
    # Eqs. 11-12 intersected with the box (module docstring)
    if compensation is None:
        u_max = ca.fmin(ca.fmax(Ks * hi_dm - Kt, lo_dm), hi_dm)
        u_min = ca.fmin(ca.fmax(Ks * lo_dm - Kt, lo_dm), hi_dm)
    else:  # centred on u_c* = clip(u_c, box) (module docstring)
        u_c = ca.fmin(ca.fmax(compensation(s[:D]), lo_dm), hi_dm)
        u_max = ca.fmin(ca.fmax(Ks * hi_dm + (1.0 - Ks) * u_c - Kt, lo_dm), hi_dm)
        u_min = ca.fmin(ca.fmax(Ks * lo_dm + (1.0 - Ks) * u_c - Kt, lo_dm), hi_dm)
    return ca.Function(
        name,
        [s, n_inv, var_ref],
        [u_min, u_max, Ks, Kt, norm, r],
        ["s", "n_inv", "var_ref"],
        ["u_min", "u_max", "Ks", "Kt", "sigma_p_norm", "r"],
    )


def control_limits(
    layout: _Layout, config: LimitsConfig, s: np.ndarray, n_inv: float = 0.0,
    var_ref: np.ndarray | None = None, compensation: ca.Function | None = None,
) -> ControlLimits:
    """Numpy twin of :func:`limits_function` at one state ``s`` (2D,); ``var_ref`` (n_pos,),
    Sigma_p^0 > 0, is needed by measure "prior" (mode "model") and checked wherever given;
    ``compensation`` mu (D,) -> u_c (U,) centres the limits (``ControlLimits.u_c``).

    Raises ValueError on a wrong shape or a non-finite state / n_inv / var_ref / u_c (the limits
    at a NaN state are undefined; the pMPC handles that case with its braking fallback).
    """
    _check_layout(layout)
    check_compensation(compensation, layout)
    D, U = int(layout.D), int(layout.U)
    s = np.asarray(s, dtype=float)
    if s.shape != (2 * D,):
        raise ValueError(f"state s must have shape ({2 * D},), got {s.shape}")
    if not np.all(np.isfinite(s)):
        raise ValueError("state s contains NaN or inf: the limits are undefined there")
    n_inv = float(n_inv)
    if not math.isfinite(n_inv) or n_inv < 0:
        raise ValueError(f"n_inv must be a finite number >= 0, got {n_inv}")
    prior = config.mode == "model" and config.measure == "prior"
    if var_ref is not None:
        var_ref = check_var_ref(var_ref, n_positions(layout))
    elif prior:
        raise ValueError("measure 'prior' needs var_ref, the model's prior position variances "
                         "Sigma_p^0 (DynamicsModel.prior_variance()[layout.pos])")
    lo, hi = config.base_limits(U)
    var_p = s[D:][layout.pos]
    mu_v = s[:D][layout.vel]
    norm = _smoothed_norm(var_p)
    if config.mode == "model":
        r = _prior_ratio(var_p, var_ref) if prior else norm  # type: ignore[arg-type]
    else:
        r = 0.0 if config.mode == "unsafe" else n_inv
    Ks = (1.0 - config.beta_s) * math.exp(-config.alpha_s * r) + config.beta_s
    Kt = (1.0 - math.exp(-config.alpha_t * r)) * config.gamma_t * mu_v
    if compensation is None:
        return ControlLimits(
            u_min=np.clip(Ks * lo - Kt, lo, hi), u_max=np.clip(Ks * hi - Kt, lo, hi),
            Ks=float(Ks), Kt=np.asarray(Kt), sigma_p_norm=norm, r=float(r),
        )
    u_c = np.asarray(compensation(s[:D]), dtype=float).reshape(U)
    if not np.all(np.isfinite(u_c)):
        raise ValueError(f"compensation u_c is not finite at this state: {u_c}")
    u_c = np.clip(u_c, lo, hi)
    return ControlLimits(
        u_min=np.clip(Ks * lo + (1.0 - Ks) * u_c - Kt, lo, hi),
        u_max=np.clip(Ks * hi + (1.0 - Ks) * u_c - Kt, lo, hi), Ks=float(Ks), Kt=np.asarray(Kt),
        sigma_p_norm=norm, r=float(r), u_c=u_c,
    )
