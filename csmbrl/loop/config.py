"""The settings of a run, composed from the component configs (as mbrl-lib composes groups).

Composition
-----------
    MBRLConfig
      n_trials, n_steps, seed          Algorithm 1 (N_trial, L_step) and the run's seed
      model:  DynamicsConfig           f_d (Eq. 9) and its LGM-FF fit (model.lgmff: LGMFFConfig)
      pmpc:   PMPCConfig               the pMPC of Eq. 10 (horizon, solver, tolerances, ...)
      limits: LimitsSettings           which limits of Eqs. 11-14 (setting, ln alpha, beta_s, ...)
      force:  ForceSafetyConfig        the measured-force factor (beyond the paper; off)
      task:   TaskSettings | None      the paper task to build (None: a Task object is passed)

Every default lives in its component's config; this module only composes them.

Dotted paths
------------
A field is reached by its dotted path (``pmpc.max_iter``, ``model.lgmff.n_features``,
``limits.setting``) in :meth:`MBRLConfig.override` and in ``csmbrl run ... --set
pmpc.max_iter=50``. :meth:`MBRLConfig.to_dict` is the nested form ``config.json`` stores;
:meth:`MBRLConfig.from_dict` reads it back.

Flat names
----------
The names of the flat MBRLConfig (:data:`FLAT_KEYS`: ``horizon``, ``n_features``, ``setting``,
``ln_alpha_s``, ``variance``, ...) still work as constructor keywords, in
``dataclasses.replace`` and as read-only attributes; they set and read their field.
:meth:`MBRLConfig.from_dict` also reads the flat form of older config.json files (those keys at
the top level).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from csmbrl.checks import is_int, is_real
from csmbrl.control.force_safety import ForceSafetyConfig
from csmbrl.control.limits import PAPER_U_MAX, LimitsConfig
from csmbrl.control.pmpc import PMPCConfig
from csmbrl.loop.tasks import TASKS, Task, make_task
from csmbrl.model.dynamics import DynamicsConfig

__all__ = ["FLAT_KEYS", "SETTINGS", "DEFAULT_LN_ALPHA", "DEFAULT_MEASURE", "LimitsSettings",
           "MBRLConfig", "TaskSettings", "format_ln_alpha"]

#: the paper's three settings (Sec. V-B.2)
SETTINGS = ("baseline-1", "baseline-2", "contact-safe")
#: uncertainty measure r of each setting (csmbrl.control.limits modes)
_MODES = {"baseline-1": "unsafe", "baseline-2": "global", "contact-safe": "model"}
#: ln alpha of both mechanisms in a run by default, under the measure "prior" (dimensionless):
#: chosen from the 20-seed mixing, 5-seed scooping and gymnasium studies of issue 34
#: (docs/mbrl.md). The paper's best, ln alpha 6 under "paper", is LimitsSettings.paper().
DEFAULT_LN_ALPHA = 1.75
#: r of contact-safe in a run by default (LimitsConfig.measure; LimitsConfig itself keeps the
#: paper's Eqs. 13-14 as published)
DEFAULT_MEASURE = "prior"

#: top-level key of the flat config (and old config.json files) -> dotted path of the field
FLAT_KEYS: dict[str, str] = {
    "horizon": "pmpc.horizon",
    "solver": "pmpc.solver",
    "pmpc_variant": "pmpc.variant",
    "solver_tol": "pmpc.tol",
    "cost_scale": "pmpc.cost_scale",
    "time_budget_s": "pmpc.time_budget_s",
    "n_features": "model.lgmff.n_features",
    "targets": "model.targets",
    "variance": "model.include_noise",
    "setting": "limits.setting",
    "ln_alpha_s": "limits.ln_alpha_s",
    "ln_alpha_t": "limits.ln_alpha_t",
    "beta_s": "limits.beta_s",
    "gamma_t": "limits.gamma_t",
    "measure": "limits.measure",
    "compensation": "limits.compensation",
    "force_threshold_n": "force.threshold_n",
    "force_gain": "force.gain",
}


#: flat keys whose values are named differently from their field's: name -> field value
_FLAT_VALUES: dict[str, dict[Any, Any]] = {
    # what the predicted variances (hence ||Sigma_p|| of Eqs. 13-14) hold: "latent" (var f,
    # Eqs. 2 and 6, the paper's) or "latent+noise" (var f + sigma_n^2, Eq. 1); docs/model.md
    "variance": {"latent": False, "latent+noise": True},
}


def _normalise_numbers(config: Any) -> None:
    """numpy scalars -> int / float in place (config.json is JSON; bools are refused before)."""
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if is_int(v):
            object.__setattr__(config, f.name, int(v))
        elif is_real(v):
            object.__setattr__(config, f.name, float(v))


def format_ln_alpha(v: float | None) -> str:
    """ln alpha as text: ``off`` for None (alpha = 0), else the number (``6``, ``6.5``)."""
    return "off" if v is None else f"{v:g}"


@dataclass(frozen=True)
class LimitsSettings:
    """Which limits (Eqs. 11-14) a run uses; :meth:`build` adds the task's base limits.

    The default is contact-safe under the unit-free measure "prior" with ln alpha_s =
    ln alpha_t = 1.75 (Eq. 13: Ks = 0.30 where the model keeps all its prior uncertainty, r = 1;
    0.34 at r = 1/2, 0.47 at r = 1/4, 0.69 at r = 1/10), chosen from measurements (docs/mbrl.md,
    issue 34);
    :meth:`paper` is the paper's best setting."""

    #: the paper's setting (Sec. V-B.2): "baseline-1" (alpha = 0) | "baseline-2" (r = 1/N) |
    #: "contact-safe" (r from Sigma_p, by ``measure``)
    setting: str = "contact-safe"
    #: ln alpha_s of Eq. 13 (alpha dimensionless under measure "prior", in 1/variance under
    #: "paper", in samples for baseline-2, whose paper value is 6); None: alpha_s = 0
    ln_alpha_s: float | None = DEFAULT_LN_ALPHA
    #: ln alpha_t of Eq. 14 (units as ln_alpha_s); None: alpha_t = 0, translating off
    ln_alpha_t: float | None = DEFAULT_LN_ALPHA
    #: beta_s, minimum scaling (dimensionless), Eq. 13
    beta_s: float = LimitsConfig.beta_s
    #: gamma_t, velocity sensitivity (control units per velocity unit; dimensionless for the
    #: arms, whose control is the velocity change per step), Eq. 14; None: the task's
    #: (``Task.gamma_t``: 0.2 for the arms, derived from the env by gym_task)
    gamma_t: float | None = None
    #: r of "contact-safe" in Eqs. 13-14 (LimitsConfig.measure): "prior" RMS of
    #: Sigma_p / Sigma_p^0 (unit-free, beyond the paper; the default) | "paper" ||Sigma_p||_2
    #: (as published)
    measure: str = DEFAULT_MEASURE
    #: centre Eqs. 11-12 on the task's compensation u_c(mu) (``Task.compensation``: gravity by
    #: RNEA for the torque arms, m g l / 2 sin theta for Pendulum-v1; csmbrl.control.limits,
    #: beyond the paper); False: on 0, as published
    compensation: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.compensation, bool):
            raise TypeError(f"compensation must be a bool, got {self.compensation!r}")
        if self.setting not in SETTINGS:
            raise ValueError(f"setting must be one of {SETTINGS}, got {self.setting!r}")
        for name in ("ln_alpha_s", "ln_alpha_t"):
            v = getattr(self, name)
            if v is None:
                continue
            if not (is_real(v) and math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number or None (off), got {v!r}")
        _normalise_numbers(self)
        self.build(-1.0, 1.0)  # beta_s, gamma_t (and ln alpha's range) are checked by LimitsConfig

    @classmethod
    def paper(cls, **kwargs: Any) -> LimitsSettings:
        """The paper's best setting (Sec. V): contact-safe, r = ||Sigma_p||_2 (measure "paper"),
        ln alpha_s = ln alpha_t = 6 (LimitsConfig's defaults); ``kwargs`` set other fields."""
        lim = LimitsConfig()
        return cls(**{"setting": "contact-safe", "ln_alpha_s": lim.ln_alpha_s,
                      "ln_alpha_t": lim.ln_alpha_t, "measure": lim.measure, **kwargs})

    @property
    def setting_name(self) -> str:
        """Readable name of the setting, e.g. ``contact-safe(ln_as=6,ln_at=6)``; a measure other
        than the paper's is named where it applies (``...,measure=prior)``)."""
        comp = "+compensation" if self.compensation else ""
        if self.setting == "baseline-1":
            return "baseline-1" + comp
        measure = "" if self.setting != "contact-safe" or self.measure == "paper" else \
            f",measure={self.measure}"
        return (f"{self.setting}(ln_as={format_ln_alpha(self.ln_alpha_s)},"
                f"ln_at={format_ln_alpha(self.ln_alpha_t)}{measure}){comp}")

    def build(
        self, u_min: float | Sequence[float], u_max: float | Sequence[float],
        gamma_t: float = LimitsConfig.gamma_t,
    ) -> LimitsConfig:
        """LimitsConfig of this setting with the task's base limits (Eqs. 11-14) and, unless
        these settings fix their own, the task's ``gamma_t``."""
        lo = u_min if np.isscalar(u_min) else tuple(u_min)  # type: ignore[arg-type]
        hi = u_max if np.isscalar(u_max) else tuple(u_max)  # type: ignore[arg-type]
        g = gamma_t if self.gamma_t is None else self.gamma_t
        common = {"u_min": lo, "u_max": hi, "beta_s": self.beta_s, "gamma_t": g,
                  "measure": self.measure}
        if self.setting == "baseline-1":
            return LimitsConfig.unsafe(**common)
        return LimitsConfig.from_log(
            self.ln_alpha_s, self.ln_alpha_t, mode=_MODES[self.setting], **common
        )


@dataclass(frozen=True)
class TaskSettings:
    """One of the paper's tasks (:func:`csmbrl.loop.tasks.make_task`)."""

    #: "mixing" (Sec. V-A) | "scooping" (Sec. V-C) | a torque task of csmbrl.loop.torque_tasks
    name: str = "mixing"
    #: particles in the bowl; None: the scene's default
    n_particles: int | None = None
    #: base limit |u| <= u_max (control units: rad/s per step for the arms), Eqs. 11-12
    u_max: float = PAPER_U_MAX

    def __post_init__(self) -> None:
        if self.name not in TASKS:
            raise ValueError(f"unknown task {self.name!r}; known: {sorted(TASKS)}")
        n = self.n_particles
        if n is not None and not (is_int(n) and n >= 1):
            raise ValueError(f"n_particles must be a positive int or None, got {n!r}")
        u = self.u_max
        if not (is_real(u) and math.isfinite(u) and u > 0):
            raise ValueError(f"u_max must be a positive number (rad/s per step), got {u!r}")
        _normalise_numbers(self)

    def make(self) -> Task:
        """The task these settings name."""
        return make_task(self.name, n_particles=self.n_particles, u_max=float(self.u_max))


@dataclass(frozen=True)
class MBRLConfig:
    """Settings of Algorithm 1 (paper Sec. V defaults for the simulated mixing task)."""

    #: N_trial, number of trials (Algorithm 1)
    n_trials: int = 12
    #: L_step, steps per trial (Algorithm 1); one step lasts the task's dt
    n_steps: int = 100
    #: seed of the run: model features, environment resets, random first-trial controls
    seed: int = 0
    #: the dynamics model f_d (Eq. 9) and its LGM-FF fit (Eqs. 2-4), DynamicsConfig's defaults
    model: DynamicsConfig = field(default_factory=DynamicsConfig)
    #: the pMPC (Eq. 10); ``brake_dt`` is replaced by the task's dt x action_scale (the braking
    #: control in control units), and config.json records the value used
    pmpc: PMPCConfig = field(default_factory=PMPCConfig)
    #: which uncertainty-aware limits (Eqs. 11-14)
    limits: LimitsSettings = field(default_factory=LimitsSettings)
    #: the measured-force factor of the limits (csmbrl.control.force_safety, Eqs. F1-F2; beyond
    #: the paper), off unless ``force.threshold_n`` is set
    force: ForceSafetyConfig = field(default_factory=ForceSafetyConfig)
    #: the paper task to run (None: ``run_mbrl`` is given a Task object)
    task: TaskSettings | None = None

    def __getattr__(self, name: str) -> Any:
        # the flat names of the earlier MBRLConfig (FLAT_KEYS) read their field
        path = FLAT_KEYS.get(name)
        if path is None:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        value: Any = self
        for part in path.split("."):
            value = getattr(value, part)
        if name in _FLAT_VALUES:
            value = {v: k for k, v in _FLAT_VALUES[name].items()}[value]
        return value

    def __post_init__(self) -> None:
        for name in ("n_trials", "n_steps"):
            v = getattr(self, name)
            if not is_int(v) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if not is_int(self.seed) or self.seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {self.seed!r}")
        _normalise_numbers(self)
        for name, cls in (("model", DynamicsConfig), ("pmpc", PMPCConfig),
                          ("limits", LimitsSettings), ("force", ForceSafetyConfig)):
            if not isinstance(getattr(self, name), cls):
                raise TypeError(f"{name} must be a {cls.__name__}, got "
                                f"{type(getattr(self, name)).__name__}")
        if self.task is not None and not isinstance(self.task, TaskSettings):
            raise TypeError(f"task must be a TaskSettings or None, got "
                            f"{type(self.task).__name__}")

    @property
    def setting_name(self) -> str:
        """Readable name of the limits setting, e.g. ``contact-safe(ln_as=6,ln_at=6)``; with
        the force factor on, ``+force(F0=60,gain=0.05)`` is appended."""
        if not self.force.enabled:
            return self.limits.setting_name
        return f"{self.limits.setting_name}+force({self.force.label})"

    def limits_config(
        self, u_min: float | Sequence[float], u_max: float | Sequence[float],
        gamma_t: float = LimitsConfig.gamma_t,
    ) -> LimitsConfig:
        """LimitsConfig of this run's setting with the task's base limits (Eqs. 11-14) and,
        unless ``limits.gamma_t`` is set, the task's ``gamma_t``."""
        return self.limits.build(u_min, u_max, gamma_t)

    # ------------------------------------------------------------------ dotted paths
    def override(self, changes: Mapping[str, Any]) -> MBRLConfig:
        """A copy with ``changes`` applied: keys are dotted paths (``"pmpc.max_iter"``) or the
        flat names of :data:`FLAT_KEYS`; a value for a group may be a mapping of its fields.
        Unknown paths and invalid values raise ValueError / TypeError naming the field."""
        nested: dict[str, Any] = {}
        for key, value in changes.items():
            if key in _FLAT_VALUES:
                named = _FLAT_VALUES[key]
                if not isinstance(value, str) or value not in named:
                    raise ValueError(f"{key} must be one of {tuple(named)}, got {value!r}")
                value = named[value]
            _insert(nested, FLAT_KEYS.get(key, key), value)
        return _apply(self, nested, "")

    def to_dict(self) -> dict[str, Any]:
        """The nested form (plain JSON types but tuples), as ``config.json`` stores it."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MBRLConfig:
        """Read :meth:`to_dict`'s form, or the flat form of old config.json files; keys that
        are no field (the task facts stored next to the config) are ignored, missing fields
        take their defaults, except ``limits.measure``: a file without it is older than the
        option and used the paper's measure, whatever today's default."""
        known = {f.name for f in dataclasses.fields(cls)} | set(FLAT_KEYS)
        changes = {k: v for k, v in data.items() if k in known}
        lim = data.get("limits")
        if "measure" not in data and not (isinstance(lim, Mapping) and "measure" in lim):
            changes["limits.measure"] = "paper"
        if "model" not in data and "n_features" in data and "variance" not in data:
            changes["variance"] = "latent"  # flat files from before the option: var f only
        if isinstance(changes.get("task"), str):  # config.json: the task's name among its facts
            name = changes.pop("task")
            if name in TASKS and np.isscalar(data.get("u_max", PAPER_U_MAX)):
                changes["task"] = {"name": name, "n_particles": data.get("n_particles"),
                                   "u_max": data.get("u_max", PAPER_U_MAX)}
        return cls().override(changes)

    @staticmethod
    def paths() -> list[str]:
        """Every dotted path :meth:`override` accepts (leaves only)."""
        return _leaf_paths(MBRLConfig(task=TaskSettings()), "")


_dataclass_init = MBRLConfig.__init__


@functools.wraps(_dataclass_init)
def _init_with_flat_names(self: MBRLConfig, *args: Any, **kwargs: Any) -> None:
    """The dataclass __init__, also taking the flat names of :data:`FLAT_KEYS` as keywords
    (``MBRLConfig(n_trials=3, n_features=20, setting="baseline-2")``, ``dataclasses.replace``)."""
    flat = {k: kwargs.pop(k) for k in list(kwargs) if k in FLAT_KEYS}
    _dataclass_init(self, *args, **kwargs)
    if flat:
        done = self.override(flat)
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, getattr(done, f.name))


MBRLConfig.__init__ = _init_with_flat_names  # type: ignore[method-assign]


def _insert(tree: dict[str, Any], path: str, value: Any) -> None:
    head, _, rest = path.partition(".")
    if not rest:
        if isinstance(tree.get(head), dict) and isinstance(value, Mapping):
            for k, v in value.items():
                _insert(tree[head], k, v)
        else:
            tree[head] = value
        return
    sub = tree.setdefault(head, {})
    if not isinstance(sub, dict):
        raise ValueError(f"{head} is set to a value and also has its field {rest} set")
    _insert(sub, rest, value)


def _apply(obj: Any, changes: Mapping[str, Any], prefix: str) -> Any:
    """``dataclasses.replace`` of ``obj`` with nested ``changes`` (mappings for sub-configs)."""
    names = {f.name for f in dataclasses.fields(obj)}
    kwargs: dict[str, Any] = {}
    for key, value in changes.items():
        path = f"{prefix}{key}"
        if key not in names:
            raise ValueError(f"unknown config field {path!r}; known: "
                             f"{', '.join(sorted(f'{prefix}{n}' for n in names))}")
        current = getattr(obj, key)
        if current is None and isinstance(value, Mapping) and key == "task":
            current = TaskSettings()
        if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
            kwargs[key] = _apply(current, value, f"{path}.")
        elif isinstance(current, tuple) and isinstance(value, list):
            kwargs[key] = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        else:
            kwargs[key] = value
    try:
        return dataclasses.replace(obj, **kwargs)
    except (ValueError, TypeError) as err:
        where = prefix.rstrip(".") or type(obj).__name__
        raise type(err)(f"{where}: {err}") from err


def _leaf_paths(obj: Any, prefix: str) -> list[str]:
    out = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            out += _leaf_paths(value, f"{prefix}{f.name}.")
        else:
            out.append(f"{prefix}{f.name}")
    return out
