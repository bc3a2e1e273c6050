"""The paper's figures from a results folder (PNG and PDF by default, matplotlib's Agg canvas).

Figures
-------
- :func:`plot_learning_curves`: per-trial tracking error and top-3/5/10% contact force, mean over
  seeds with a 95% Student-t interval (paper Figs. 7-8);
- :func:`plot_ks_over_trials`: the mean scaling factor Ks (Eq. 13) per trial (Fig. 8, middle);
- :func:`plot_force_velocity_map`: top view of the maximum contact force and end-effector speed
  seen at each place over the bowl, across all trials of a run (Fig. 9);
- :func:`plot_control_limits`: u_min, u_max and u over one trial for runs with and without
  scaling / translating (Fig. 10);
- :func:`plot_ks_band`: per trial, the mean Ks over seeds with the band of the seeds' trial
  means and the 5-95% band of all steps;
- :func:`plot_force_factor`: the measured contact force against the threshold F_0 and the
  force factor kappa of the limits per step over one trial (csmbrl.control.force_safety,
  beyond the paper; drawn by make_figures for runs with the factor on);
- :func:`plot_reliability`: reliability diagram, predicted against observed coverage of the
  central intervals of Gaussian predictions (csmbrl.model.calibration);
- :func:`make_figures`: all of them that the folder's runs allow (``csmbrl plot DIR``).

Output
------
Figures are drawn on ``matplotlib.figure.Figure`` with an Agg canvas, so no global pyplot state
or display is touched. Each is written as PNG (150 dpi) and PDF unless ``formats`` (every plot
function, ``csmbrl plot --format``) names others (docs/mbrl.md, "Command line").
"""

from __future__ import annotations

import logging
import os
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from csmbrl.loop.results import TrialLog, find_runs, load_trials, read_json, summarize_run
from csmbrl.model.calibration import run_reliability
from csmbrl.studies.study import student_t_interval

logger = logging.getLogger(__name__)

CURVE_METRICS: dict[str, str] = {
    "tracking_error_cm": "tracking error [cm]",
    "top3_force_n": "top-3% force [N]",
    "top5_force_n": "top-5% force [N]",
    "top10_force_n": "top-10% force [N]",
}


#: the figures' interval over seeds: mean and Student-t 95% interval, (n_seeds, T) -> 3 x (T,)
#: (csmbrl.studies.study.student_t_interval)
mean_ci95 = student_t_interval


#: the file formats every figure is written in unless ``formats`` says otherwise
FORMATS: tuple[str, ...] = ("png", "pdf")


def check_formats(formats: Sequence[str]) -> tuple[str, ...]:
    """``formats`` as a tuple of distinct formats matplotlib writes (e.g. "png", "pdf", "svg")."""
    fmts = (formats,) if isinstance(formats, str) else tuple(formats)
    known = FigureCanvasAgg(Figure()).get_supported_filetypes()
    bad = [f for f in fmts if f not in known]
    if not fmts or bad or len(set(fmts)) != len(fmts):
        raise ValueError(f"formats must be distinct names of {sorted(known)}, got {formats!r}")
    return fmts


def save_figure(fig: Figure, stem: Path, formats: Sequence[str] = FORMATS) -> list[Path]:
    """Write ``fig`` as ``stem.<format>`` for each of ``formats`` (PNG at 150 dpi)."""
    FigureCanvasAgg(fig)
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = [stem.with_suffix(f".{f}") for f in check_formats(formats)]
    for p in paths:
        fig.savefig(p, dpi=150 if p.suffix == ".png" else None, bbox_inches="tight")
    return paths


def group_runs(root: str | os.PathLike[str]) -> dict[str, list[Path]]:
    """Run folders below ``root`` grouped by their setting name (config ``setting_name``)."""
    groups: dict[str, list[Path]] = defaultdict(list)
    for run in find_runs(root):
        cfg = read_json(run / "config.json")
        groups[str(cfg.get("setting_name", run.name))].append(run)
    return dict(groups)


def trial_curves(runs: Sequence[Path], metric: str) -> np.ndarray:
    """Per-trial ``metric`` of each run: (n_runs, T) with NaN where a run has fewer trials."""
    records = [summarize_run(r)["trials"] for r in runs]
    t_max = max((len(r) for r in records), default=0)
    if t_max == 0:
        raise ValueError(f"no finished trial in {[str(r) for r in runs]}")
    out = np.full((len(runs), t_max), np.nan)
    for i, rec in enumerate(records):
        for j, trial in enumerate(rec):
            out[i, j] = trial[metric]
    return out


def plot_learning_curves(groups: Mapping[str, Sequence[Path]], out_stem: Path, *,
                         formats: Sequence[str] = FORMATS) -> list[Path]:
    """Figs. 7-8: per trial, tracking error and top-3/5/10% force, mean and 95% CI per setting."""
    fig = Figure(figsize=(11, 7.5))
    axes = fig.subplots(2, 2, sharex=True).ravel()
    for ax, (metric, label) in zip(axes, CURVE_METRICS.items(), strict=True):
        for name, runs in sorted(groups.items()):
            mean, lo, hi = mean_ci95(trial_curves(runs, metric))
            trials = np.arange(1, mean.size + 1)
            (line,) = ax.plot(trials, mean, marker="o", ms=3, label=f"{name} (n={len(runs)})")
            ax.fill_between(trials, lo, hi, color=line.get_color(), alpha=0.2)
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0.0)  # errors and forces are >= 0; few seeds give wide t-intervals
        ax.grid(alpha=0.3)
    axes[0].axhline(2.0, color="r", ls="--", lw=1)  # the paper's 2 cm acquisition line
    for ax in axes:
        ax.axvline(8, color="b", ls="--", lw=0.8)  # trial 8: the paper's learning-efficiency mark
    for ax in axes[2:]:
        ax.set_xlabel("trial")
    axes[0].legend(fontsize=7)
    fig.suptitle("tracking error and top contact force per trial (mean, 95% interval over seeds)")
    return save_figure(fig, out_stem, formats)


def plot_ks_over_trials(groups: Mapping[str, Sequence[Path]], out_stem: Path, *,
                        formats: Sequence[str] = FORMATS) -> list[Path]:
    """Fig. 8 (middle): mean Ks per trial (Eq. 13), mean and 95% CI over seeds per setting."""
    fig = Figure(figsize=(6.5, 3.8))
    ax = fig.subplots()
    for name, runs in sorted(groups.items()):
        mean, lo, hi = mean_ci95(trial_curves(runs, "mean_Ks"))
        trials = np.arange(1, mean.size + 1)
        (line,) = ax.plot(trials, mean, marker="o", ms=3, label=name)
        ax.fill_between(trials, lo, hi, color=line.get_color(), alpha=0.2)
    ax.set_xlabel("trial")
    ax.set_ylabel("mean $K_s$")
    ax.set_ylim(0.0, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return save_figure(fig, out_stem, formats)


def _ks_matrix(runs: Sequence[Path | Sequence[TrialLog]]) -> tuple[np.ndarray, list[list]]:
    """(n_runs, T) per-trial mean Ks (NaN where a run is shorter) and the per-step Ks arrays
    [trial][run] of the runs (folders or lists of trial logs)."""
    per_run = [[np.asarray(lg["Ks"], float) for lg in (load_trials(r) if isinstance(r, (str, Path))
                                                        else r)] for r in runs]
    t_max = max((len(r) for r in per_run), default=0)
    if t_max == 0:
        raise ValueError("plot_ks_band: no finished trial")
    means = np.full((len(per_run), t_max), np.nan)
    steps: list[list] = [[] for _ in range(t_max)]
    for i, run in enumerate(per_run):
        for j, ks in enumerate(run):
            means[i, j] = float(np.mean(ks))
            steps[j].append(ks)
    return means, steps


def plot_ks_band(groups: Mapping[str, Sequence[Path | Sequence[TrialLog]]],
                 out_stem: Path, *, formats: Sequence[str] = FORMATS) -> list[Path]:
    """Per-trial Ks (Eq. 13) per setting: the mean over seeds of each trial's mean Ks (line),
    the range of the seeds' trial means (dark band) and the 5-95% range of Ks over all steps of
    all seeds (light band). ``groups``: setting name -> run folders or lists of trial logs."""
    if not groups:
        raise ValueError("plot_ks_band needs at least one setting")
    fig = Figure(figsize=(6.5, 3.8))
    ax = fig.subplots()
    for name, runs in sorted(groups.items()):
        means, steps = _ks_matrix(runs)
        trials = np.arange(1, means.shape[1] + 1)
        (line,) = ax.plot(trials, np.nanmean(means, axis=0), marker="o", ms=3,
                          label=f"{name} (n={len(runs)})")
        ax.fill_between(trials, np.nanmin(means, axis=0), np.nanmax(means, axis=0),
                        color=line.get_color(), alpha=0.3, lw=0)
        pooled = [np.concatenate(s) for s in steps]
        ax.fill_between(trials, [np.percentile(p, 5) for p in pooled],
                        [np.percentile(p, 95) for p in pooled], color=line.get_color(),
                        alpha=0.12, lw=0)
    ax.set_xlabel("trial")
    ax.set_ylabel("$K_s$ (mean; seeds' range; 5-95% of steps)")
    ax.set_ylim(0.0, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return save_figure(fig, out_stem, formats)


def plot_reliability(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], out_stem: Path,
                     title: str = "", *, formats: Sequence[str] = FORMATS) -> list[Path]:
    """Reliability diagram: nominal level p of the central interval (x) against the observed
    fraction of realised values inside it (y), one line per entry of ``curves`` (name ->
    (levels (L,), coverage (L,))); calibrated predictions lie on the diagonal, over-confident
    ones below it."""
    if not curves:
        raise ValueError("plot_reliability needs at least one curve")
    fig = Figure(figsize=(4.8, 4.6))
    ax = fig.subplots()
    ax.plot([0, 1], [0, 1], color="0.5", ls="--", lw=1, label="calibrated")
    for name, (levels, cov) in curves.items():
        levels, cov = np.asarray(levels, float), np.asarray(cov, float)
        if levels.shape != cov.shape or levels.ndim != 1:
            raise ValueError(f"curve {name!r}: levels and coverage need one 1-D shape")
        ax.plot(levels, cov, marker="o", ms=2.5, label=name)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_aspect("equal")
    ax.set_xlabel("nominal coverage of the central interval")
    ax.set_ylabel("observed coverage")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, loc="upper left")
    if title:
        ax.set_title(title, fontsize=8)
    return save_figure(fig, out_stem, formats)


def _binned_max(
    xy: np.ndarray, values: np.ndarray, edges_x: np.ndarray, edges_y: np.ndarray
) -> np.ndarray:
    """Maximum of ``values`` (n,) per grid cell of the points ``xy`` (n, 2); NaN where empty."""
    grid = np.full((edges_y.size - 1, edges_x.size - 1), np.nan)
    ix = np.clip(np.searchsorted(edges_x, xy[:, 0], side="right") - 1, 0, edges_x.size - 2)
    iy = np.clip(np.searchsorted(edges_y, xy[:, 1], side="right") - 1, 0, edges_y.size - 2)
    for i, j, v in zip(iy, ix, values, strict=True):
        if not np.isfinite(grid[i, j]) or v > grid[i, j]:
            grid[i, j] = v
    return grid


def plot_force_velocity_map(
    runs: Mapping[str, Path], out_stem: Path, cell_m: float = 0.01, *,
    formats: Sequence[str] = FORMATS
) -> list[Path]:
    """Fig. 9: top view (x, y) of the max contact force (upper row) and max end-effector speed
    (lower row) seen in each ``cell_m`` x ``cell_m`` cell over all trials, one column per run.

    Speed is ||Delta p_ee|| / dt between consecutive steps. The bowl rim (config ``bowl_center``,
    ``bowl_radius`` when the task gives them) is drawn solid and the reference dashed.
    """
    if cell_m <= 0:
        raise ValueError(f"cell_m must be > 0, got {cell_m}")
    if not runs:
        raise ValueError("plot_force_velocity_map needs at least one run")
    data = {}
    for label, run in runs.items():
        logs = load_trials(run)
        if not logs:
            raise ValueError(f"run {run} has no finished trial")
        cfg = read_json(Path(run) / "config.json")
        xy, force, speed, ref = [], [], [], []
        for log in logs:
            p = log["ee_position"]
            dt = np.diff(log["time"], append=log["time"][-1] + cfg.get("dt", 1.0))
            step = np.vstack([np.diff(p, axis=0), np.zeros((1, 3))])
            xy.append(p[:, :2])
            force.append(log["contact_force"])
            speed.append(np.linalg.norm(step, axis=1) / dt)
            ref.append(log["ref_position"][:, :2])
        data[label] = (np.vstack(xy), np.concatenate(force), np.concatenate(speed),
                       np.vstack(ref), cfg)
    all_xy = np.vstack([d[0] for d in data.values()] + [d[3] for d in data.values()])
    lo, hi = all_xy.min(axis=0) - cell_m, all_xy.max(axis=0) + cell_m
    edges_x = np.arange(lo[0], hi[0] + cell_m, cell_m)
    edges_y = np.arange(lo[1], hi[1] + cell_m, cell_m)
    fig = Figure(figsize=(3.2 * len(runs) + 1.0, 6.2))
    axes = np.asarray(fig.subplots(2, len(runs), squeeze=False))
    f_max = max(float(np.max(d[1])) for d in data.values()) or 1.0
    v_max = max(float(np.max(d[2])) for d in data.values()) or 1.0
    for col, (label, (xy, force, speed, ref, cfg)) in enumerate(data.items()):
        for row, (vals, vmax, name) in enumerate(((force, f_max, "max force [N]"),
                                                  (speed, v_max, "max speed [m/s]"))):
            ax = axes[row, col]
            grid = _binned_max(xy, vals, edges_x, edges_y)
            im = ax.pcolormesh(edges_x, edges_y, grid, vmin=0.0, vmax=vmax, cmap="viridis")
            ax.plot(ref[:, 0], ref[:, 1], "k--", lw=0.8)
            if "bowl_center" in cfg and "bowl_radius" in cfg:
                c, r = cfg["bowl_center"], cfg["bowl_radius"]
                a = np.linspace(0.0, 2.0 * np.pi, 200)
                ax.plot(c[0] + r * np.cos(a), c[1] + r * np.sin(a), "k-", lw=1.2)
            ax.set_aspect("equal")
            ax.set_title(label if row == 0 else "", fontsize=8)
            if col == len(runs) - 1:
                fig.colorbar(im, ax=ax, label=name)
    fig.suptitle("max stick force (upper) and speed (lower) over the bowl, all trials")
    return save_figure(fig, out_stem, formats)


def plot_control_limits(
    runs: Mapping[str, Path], out_stem: Path, trial: int = 0, joint: int = 0, *,
    formats: Sequence[str] = FORMATS
) -> list[Path]:
    """Fig. 10: u_min(s), u_max(s) (Eqs. 11-12) and the applied u of one joint over one trial,
    one panel per run (e.g. with and without scaling, with and without translating); the
    limits' centre u_c* (csmbrl.control.limits) as a dashed line where it is not 0."""
    if not runs:
        raise ValueError("plot_control_limits needs at least one run")
    fig = Figure(figsize=(7.0, 2.4 * len(runs)))
    axes = np.atleast_1d(fig.subplots(len(runs), 1, sharex=True, squeeze=False).ravel())
    for ax, (label, run) in zip(axes, runs.items(), strict=True):
        (log,) = load_trials(run, [trial])
        if not 0 <= joint < log["control"].shape[1]:
            raise ValueError(f"joint {joint} out of range for {run}")
        t = log["time"]
        ax.fill_between(t, log["u_min"][:, joint], log["u_max"][:, joint], step="post",
                        color="C0", alpha=0.25, label="[u_min, u_max]")
        ax.step(t, log["control"][:, joint], where="post", color="k", lw=1.0, label="u")
        if np.any(log["u_c"][:, joint] != 0):  # a run with a compensation
            ax.step(t, log["u_c"][:, joint], where="post", color="C1", lw=1.0, ls="--",
                    label="centre u_c")
        ax.set_ylabel(f"u{joint + 1} [rad/s per step]")
        ax.set_title(f"{label}, trial {trial + 1}", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time [s]")
    return save_figure(fig, out_stem, formats)


def plot_force_factor(
    runs: Mapping[str, Path], out_stem: Path, trial: int = 0, *,
    formats: Sequence[str] = FORMATS
) -> list[Path]:
    """Measured contact force F (N, with the run's threshold F_0 where it has one) and the
    force factor kappa (Eq. F1) of the limits of each step's control over one trial, one
    panel per run."""
    if not runs:
        raise ValueError("plot_force_factor needs at least one run")
    fig = Figure(figsize=(7.0, 2.4 * len(runs)))
    axes = np.atleast_1d(fig.subplots(len(runs), 1, sharex=True, squeeze=False).ravel())
    for ax, (label, run) in zip(axes, runs.items(), strict=True):
        (log,) = load_trials(run, [trial])
        t = log["time"]
        ax.plot(t, log["contact_force"], color="C3", lw=1.0, label="F")
        f0 = (read_json(run / "config.json").get("force") or {}).get("threshold_n")
        if f0 is not None:
            ax.axhline(f0, color="C3", ls="--", lw=0.8, label="F_0")
        ax.set_ylabel("force [N]")
        ax.set_title(f"{label}, trial {trial + 1}", fontsize=8)
        ax.grid(alpha=0.3)
        k_ax = ax.twinx()
        k_ax.step(t, log["force_factor"], where="post", color="C0", lw=1.0, label="kappa")
        k_ax.set_ylim(-0.05, 1.05)
        k_ax.set_ylabel("force factor kappa", color="C0")
    axes[0].legend(fontsize=7, loc="upper left")
    axes[-1].set_xlabel("time [s]")
    return save_figure(fig, out_stem, formats)


def make_figures(root: str | os.PathLike[str], out_dir: str | os.PathLike[str] | None = None,
                 trial: int = 0, formats: Sequence[str] = FORMATS) -> list[Path]:
    """Draw every figure the runs below ``root`` allow into ``out_dir`` (default root/figures),
    each in every one of ``formats``."""
    formats = check_formats(formats)  # before any work: a typo fails at once
    groups = group_runs(root)
    if not groups:
        raise ValueError(f"no run folder (with config.json) below {root}")
    out = Path(out_dir) if out_dir is not None else Path(root) / "figures"
    groups = {k: [r for r in v if summarize_run(r)["n_trials_done"] > 0] for k, v in groups.items()}
    groups = {k: v for k, v in groups.items() if v}
    if not groups:
        raise ValueError(f"no finished trial below {root}")
    paths = plot_learning_curves(groups, out / "learning_curves", formats=formats)
    paths += plot_ks_over_trials(groups, out / "ks_over_trials", formats=formats)
    paths += plot_ks_band(groups, out / "ks_band", formats=formats)
    curves = {}
    for name, runs in sorted(groups.items()):
        k = read_json(runs[0] / "config.json").get("n_joints")
        try:  # the loop's one-step predictions of the position entries (what sets Ks)
            levels, cov, _ = run_reliability(
                [lg for r in runs for lg in load_trials(r)],
                slice(0, 2 * int(k)) if isinstance(k, int) else None)
        except ValueError:  # no trained-model step with a positive variance
            continue
        curves[name] = (levels, cov)
    if curves:
        paths += plot_reliability(curves, out / "reliability",
                                  title="one-step predictions of the runs (trained models)",
                                  formats=formats)
    first = {name: runs[0] for name, runs in sorted(groups.items())}
    paths += plot_force_velocity_map(first, out / "force_velocity_map", formats=formats)
    paths += plot_control_limits(first, out / "control_limits", trial=trial,
                                 formats=formats)
    forced = {name: run for name, run in first.items()
              if (read_json(run / "config.json").get("force") or {}).get("threshold_n")
              is not None}
    if forced:
        paths += plot_force_factor(forced, out / "force_factor", trial=trial, formats=formats)
    logger.info("wrote %d figure files to %s", len(paths), out)
    return paths
