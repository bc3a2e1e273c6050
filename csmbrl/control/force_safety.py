"""Contact safety during execution: the measured force enters the limits (beyond the paper).

The paper's Sec. VI names "integrating measures for contact safety during executing" as open;
Eqs. 11-14 see only the model's predicted variance. This module adds a factor of the measured
tool force F (N) to the limits in force before the next control is applied (docs/pmpc.md,
"Contact safety during execution", derives it).

Force factor
------------
    kappa(F) = exp(-alpha_F max(0, F - F_0))   in (0, 1]                         (F1)

kappa = 1 at or below the threshold F_0 (the limits of Eqs. 11-14 unchanged), falling with the
excess force at the rate alpha_F (1/N). A force that is not a finite number >= 0 (NaN, inf, a
negative reading: a failed sensor) gives kappa = 0, the strongest braking: nothing measured
can be trusted, so the arm stops as fast as the limits allow.

Recovery (Eq. F3): after a spike kappa rises by at most rho per control step,

    kappa_t = min(kappa(F_t), kappa_{t-1} + rho),

so the limits reopen over 1 / rho steps instead of at once (a young model's plan would
otherwise jump to the full range the moment the force falls under F_0).

Limits with the force factor
----------------------------
For the limits of Eqs. 11-14 at the planning state (Ks, Kt (U,), the base box [u_min, u_max]
containing 0) and the actuated velocities v (U,) of that state, Eqs. 11-12 with

    Ks^F = Ks a,   a = beta_F + (1 - beta_F) kappa               scaling, a in [beta_F, 1]
    Kt^F = kappa Kt + (1 - kappa) gamma_F v                      braking translation  (F2)
    u_max^F = clip(Ks^F u_max - Kt^F, u_min, u_max),   u_min^F = clip(Ks^F u_min - Kt^F, ...)

The control is a velocity change per step (u = 0 keeps the velocity), so shrinking the box alone
does not stop a motion into contact; the translation against v does: with gamma_F = 1 / brake_dt
(1 for the arms) and kappa = 0 the interval is centred on -v, the control that stops the joint
in one step (the pMPC's braking fallback), and a few percent wide (beta_F).

Properties (docs/pmpc.md): kappa = 1 gives exactly the limits of Eqs. 11-14 (A3, B2 return
to the model's); for gamma_t <= gamma_F <= 1 / brake_dt the next velocity v + brake_dt u the
limits allow shrinks towards 0 as kappa falls (its centre and its width), so projecting a
control of the limits at kappa_1 onto those at kappa_2 < kappa_1 never raises the next speed;
u_min^F <= u_max^F (a non-empty interval inside the box; width Ks^F (u_max - u_min) > 0 before
the clip, A2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from csmbrl.checks import is_real
from csmbrl.control.limits import ControlLimits

__all__ = ["ForceSafetyConfig", "force_factor", "force_factor_checked", "force_limits",
           "check_force_safety", "RECOMMENDED_MIXING"]


@dataclass(frozen=True)
class ForceSafetyConfig:
    """Settings of the measured-force factor (F1-F2 of the module docstring; beyond the paper).

    Off by default (``threshold_n`` None): the limits are those of Eqs. 11-14, bit for bit.
    """

    #: F_0 (N), force threshold of Eq. F1 above which the limits shrink and brake; None: off
    threshold_n: float | None = None
    #: alpha_F (1/N), rate of kappa's fall with the excess force F - F_0, Eq. F1
    gain: float = 0.05
    #: beta_F in (0, 1], least scaling a of Ks at kappa = 0, Eq. F2 (keeps a range around -v)
    beta_f: float = 0.1
    #: gamma_F (control units per velocity unit), braking translation at kappa = 0, Eq. F2;
    #: None: 1 / brake_dt, the control that stops the joints in one step (1 for the arms)
    gamma_f: float | None = None
    #: rho in (0, 1], most that kappa may rise per control step (Eq. F3): kappa_t =
    #: min(kappa(F), kappa_{t-1} + rho); 1: no memory
    recovery: float = 0.25

    def __post_init__(self) -> None:
        t = self.threshold_n
        if t is not None:
            if not (is_real(t) and math.isfinite(t) and t >= 0):
                raise ValueError(f"threshold_n (F_0, N) must be a finite number >= 0 or None "
                                 f"(off), got {t!r}")
            object.__setattr__(self, "threshold_n", float(t))
        g = self.gain
        if not (is_real(g) and math.isfinite(g) and g > 0):
            raise ValueError(f"gain (alpha_F, 1/N) must be a finite number > 0, got {g!r}")
        object.__setattr__(self, "gain", float(g))
        b = self.beta_f
        if not (is_real(b) and 0.0 < b <= 1.0):
            raise ValueError(f"beta_f (beta_F) must be a number in (0, 1], got {b!r}")
        object.__setattr__(self, "beta_f", float(b))
        rho = self.recovery
        if not (is_real(rho) and 0.0 < rho <= 1.0):
            raise ValueError(f"recovery (rho) must be a number in (0, 1], got {rho!r}")
        object.__setattr__(self, "recovery", float(rho))
        gf = self.gamma_f
        if gf is not None:
            if not (is_real(gf) and math.isfinite(gf) and gf >= 0):
                raise ValueError(f"gamma_f (gamma_F) must be a finite number >= 0 or None "
                                 f"(1 / brake_dt), got {gf!r}")
            object.__setattr__(self, "gamma_f", float(gf))

    @property
    def enabled(self) -> bool:
        """True when a threshold is set (the factor acts)."""
        return self.threshold_n is not None

    @property
    def label(self) -> str:
        """Short text of the settings, e.g. ``F0=60,gain=0.05`` (beta_f, gamma_f where not the
        defaults); empty when off."""
        if not self.enabled:
            return ""
        text = f"F0={self.threshold_n:g},gain={self.gain:g}"
        if self.beta_f != ForceSafetyConfig.beta_f:
            text += f",beta_f={self.beta_f:g}"
        if self.recovery != ForceSafetyConfig.recovery:
            text += f",recovery={self.recovery:g}"
        return text if self.gamma_f is None else text + f",gamma_f={self.gamma_f:g}"

    def gamma_for(self, brake_dt: float) -> float:
        """gamma_F in use: ``gamma_f``, or 1 / ``brake_dt`` (the control that stops in one step)."""
        if self.gamma_f is not None:
            return self.gamma_f
        if not (is_real(brake_dt) and math.isfinite(brake_dt) and brake_dt > 0):
            raise ValueError(f"brake_dt must be a finite number > 0, got {brake_dt!r}")
        return 1.0 / float(brake_dt)


#: F_0 = 60 N, alpha_F = 0.05 / N for the 900-particle mixing scene: F_0 is the 99.9th
#: percentile of the stick force of the learned task (trials 8-12 of contact-safe (6, 6), 20
#: seeds: 61.1 N; docs/pmpc.md); kappa = e^-1 at 80 N, 0.14 at 100 N
RECOMMENDED_MIXING = ForceSafetyConfig(threshold_n=60.0, gain=0.05)


def force_factor(config: ForceSafetyConfig, force: object) -> float:
    """kappa(F) of Eq. F1 for the measured force ``force`` (N, a scalar magnitude).

    1 when the factor is off or ``force`` is None (nothing measured yet); 0 for a force that is
    not a finite number >= 0 (NaN, inf, negative: a failed sensor brakes)."""
    if not config.enabled or force is None:
        return 1.0
    f = np.asarray(force, dtype=float)
    if f.size != 1:
        raise ValueError(f"force must be a scalar magnitude (N), got shape {f.shape}")
    value = float(f.ravel()[0])
    if not (math.isfinite(value) and value >= 0.0):
        return 0.0
    assert config.threshold_n is not None
    return math.exp(-config.gain * max(0.0, value - config.threshold_n))


def check_force_safety(config: ForceSafetyConfig, u_min: np.ndarray, u_max: np.ndarray,
                       gamma_t: float, brake_dt: float) -> None:
    """ValueError unless the base box contains 0 and gamma_t <= gamma_F <= 1 / brake_dt (the
    conditions under which F2's next velocity shrinks towards 0 as kappa falls)."""
    if np.any(np.asarray(u_min) > 0) or np.any(np.asarray(u_max) < 0):
        raise ValueError(f"the force factor needs base limits containing 0, got u_min={u_min}, "
                         f"u_max={u_max}")
    g = config.gamma_for(brake_dt)
    if not gamma_t <= g <= 1.0 / brake_dt * (1.0 + 1e-12):
        raise ValueError(f"gamma_F = {g} must lie in [gamma_t, 1 / brake_dt] = [{gamma_t}, "
                         f"{1.0 / brake_dt}]: braking no weaker than the model's translation, "
                         "and never reversing the velocity (docs/pmpc.md)")


def force_factor_checked(kappa: object) -> float:
    """kappa as a float: NaN gives 0 (brake, as a failed sensor); ValueError outside [0, 1]."""
    if not is_real(kappa):
        raise ValueError(f"force_factor (kappa) must be a number in [0, 1], got {kappa!r}")
    k = float(kappa)  # type: ignore[arg-type]
    if math.isnan(k):
        return 0.0
    if not 0.0 <= k <= 1.0:
        raise ValueError(f"force_factor (kappa) must be in [0, 1], got {k}")
    return k


def force_limits(lim: ControlLimits, kappa: float, v: np.ndarray, u_min: np.ndarray,
                 u_max: np.ndarray, config: ForceSafetyConfig, gamma_f: float) -> ControlLimits:
    """The limits in force with the force factor ``kappa`` (Eq. F2): ``lim`` those of Eqs.
    11-14 at the planning state, ``v`` (U,) its actuated velocities, ``u_min``, ``u_max`` (U,)
    the base box, ``gamma_f`` gamma_F in use. Returns ``lim`` itself at kappa = 1; else
    ControlLimits with Ks^F and Kt^F (``sigma_p_norm``, ``r``, ``u_c`` kept). Non-finite v is
    taken as 0 (no translation). Limits centred on a compensation u_c* (``lim.u_c``) keep that
    centre: Ks^F u + (1 - Ks^F) u_c* - Kt^F, the centred form of docs/pmpc.md."""
    kappa = force_factor_checked(kappa)
    if kappa == 1.0:
        return lim
    v = np.asarray(v, dtype=float)
    v = np.where(np.isfinite(v), v, 0.0)
    ks = lim.Ks * (config.beta_f + (1.0 - config.beta_f) * kappa)
    kt = kappa * np.asarray(lim.Kt, dtype=float) + (1.0 - kappa) * gamma_f * v
    lo, hi = ks * u_min - kt, ks * u_max - kt
    if lim.u_c is not None:
        lo, hi = lo + (1.0 - ks) * lim.u_c, hi + (1.0 - ks) * lim.u_c
    return ControlLimits(u_min=np.clip(lo, u_min, u_max), u_max=np.clip(hi, u_min, u_max),
                         Ks=float(ks), Kt=kt, sigma_p_norm=lim.sigma_p_norm, r=lim.r,
                         u_c=lim.u_c)


def force_step_limits(lim: ControlLimits, kappa: float, s0: np.ndarray, layout: Any,
                      u_min: np.ndarray, u_max: np.ndarray, config: ForceSafetyConfig,
                      gamma_t: float, brake_dt: float) -> ControlLimits:
    """Step 1's limits in force: ``lim`` (Eqs. 11-14 at ``s0`` (2D,)) with the force factor
    ``kappa`` (Eq. F2, :func:`force_limits`, v = mu[layout.vel] of s0); ``lim`` itself at 1."""
    kappa = force_factor_checked(kappa)
    if kappa == 1.0:
        return lim
    check_force_safety(config, u_min, u_max, gamma_t, brake_dt)
    v = np.asarray(s0, dtype=float)[: layout.D][layout.vel]
    return force_limits(lim, kappa, v, u_min, u_max, config, config.gamma_for(brake_dt))
