"""Figures of the contact-safety studies (issue 34): Ks per trial per measure, and the trade-off
between peak force and learning.

- :func:`plot_ks_by_measure`: the paper's Fig. 8 (middle) with one panel per uncertainty measure
  ("paper", "prior"): per trial the mean Ks over seeds and its Student-t 95 % band, one line per
  setting;
- :func:`plot_tradeoff`: per setting of :func:`csmbrl.studies.tune.tune_statistics`, the max
  and the top-5 % peak signal of trials 2-4 (y) against the trials to reach the tracking target
  (x), each with its 95 % interval over seeds; baseline-1 marked, the user's cap drawn.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from csmbrl.studies.plots import FORMATS, mean_ci95, save_figure, trial_curves


def plot_ks_by_measure(panels: Mapping[str, Mapping[str, Sequence[str | os.PathLike[str]]]],
                       out_stem: Path, *, formats: Sequence[str] = FORMATS) -> list[Path]:
    """Fig. 8 (middle) per measure: ``panels`` maps a panel title (the measure) to {setting name:
    run folders}; per trial the mean of the runs' mean Ks (Eq. 13) and its 95 % band."""
    if not panels or not all(panels.values()):
        raise ValueError("plot_ks_by_measure needs at least one panel with one setting")
    fig = Figure(figsize=(5.2 * len(panels), 3.8))
    axes = np.atleast_1d(fig.subplots(1, len(panels), sharey=True, squeeze=False).ravel())
    for ax, (title, groups) in zip(axes, panels.items(), strict=True):
        for name, runs in sorted(groups.items()):
            if not runs:
                raise ValueError(f"setting {name!r} of panel {title!r} has no run")
            mean, lo, hi = mean_ci95(trial_curves([Path(r) for r in runs], "mean_Ks"))
            trials = np.arange(1, mean.size + 1)
            (line,) = ax.plot(trials, mean, marker="o", ms=3, label=f"{name} (n={len(runs)})")
            ax.fill_between(trials, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
        ax.set_title(f"measure: {title}", fontsize=9)
        ax.set_xlabel("trial")
        ax.set_ylim(0.0, 1.05)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    axes[0].set_ylabel("mean $K_s$ (mean, 95% interval over seeds)")
    return save_figure(fig, out_stem, formats)


def _xy_err(row: Mapping[str, Any], key: str) -> tuple[float, float, np.ndarray, np.ndarray]:
    """x = trials to target, y = ``key`` with their asymmetric error bars (2, 1) (0 for None)."""
    def err(m: float, ci: Sequence[float | None]) -> np.ndarray:
        lo, hi = (m if c is None else c for c in ci)
        return np.array([[m - lo], [hi - m]])

    x, y = row["trials_to_target"], row[key]
    return x, y, err(x, row["trials_to_target_ci95"]), err(y, row[f"{key}_ci95"])


def _label(row: Mapping[str, Any]) -> str:
    def f(v: float | None) -> str:
        return "off" if v is None else f"{v:g}"

    return f"({f(row['ln_alpha_s'])}, {f(row['ln_alpha_t'])})"


def plot_tradeoff(stats: Mapping[str, Any], out_stem: Path, cap: float | None = None, *,
                  formats: Sequence[str] = FORMATS) -> list[Path]:
    """Force against learning: for baseline-1 (black star) and each setting of ``stats``
    (:func:`csmbrl.studies.tune.tune_statistics`), the mean max (left) and top-5 % (right) peak
    signal of trials 2-4 against the mean trials to reach the target, with 95 % intervals over
    seeds; ``cap`` is drawn on the left panel."""
    rows = list(stats["settings"])
    if not rows:
        raise ValueError("plot_tradeoff needs at least one setting")
    unit, what = stats["unit"], stats["what"]
    w = stats["window"]
    fig = Figure(figsize=(10.5, 4.2))
    axes = fig.subplots(1, 2)
    for ax, key, title in ((axes[0], "peak", "max"), (axes[1], "top5", "top-5 %")):
        b = stats["baseline_1"]
        x, y, ex, ey = _xy_err(b, key)
        ax.errorbar([x], [y], xerr=ex, yerr=ey, fmt="*", ms=11, color="k", capsize=3,
                    label=f"baseline-1 (n={b['n_seeds']})")
        for i, r in enumerate(rows):
            x, y, ex, ey = _xy_err(r, key)
            ax.errorbar([x], [y], xerr=ex, yerr=ey, fmt="o", ms=5, color=f"C{i % 10}",
                        capsize=3, label=f"{_label(r)} (n={r['n_seeds']})")
            ax.annotate(_label(r), (x, y), textcoords="offset points", xytext=(4, 4),
                        fontsize=7)
        if cap is not None and key == "peak":
            ax.axhline(cap, color="r", ls="--", lw=1, label=f"cap {cap:g} {unit}")
        censored = any(r["n_reached"] < r["n_seeds"] for r in [stats["baseline_1"], *rows])
        ax.set_xlabel(f"trials to reach {stats['target_cm']:g} cm (mean, 95%)"
                      + ("; a seed not reaching it counts n_trials + 1" if censored else ""))
        ax.set_ylabel(f"{title} {what}, trials {w[0]}-{w[1]} [{unit}]")
        ax.set_ylim(bottom=0.0)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=6)
    fig.suptitle(f"force against learning, measure {stats['measure']} (mean, 95% interval "
                 "over seeds)", fontsize=9)
    return save_figure(fig, out_stem, formats)
