"""Choosing alpha: sweep ln alpha against baseline-1 on the same seeds and recommend one.

The paper (Sec. IV) advises starting conservative and reducing alpha "until the agent reaches
ideal results". :func:`tune_alpha` does that as a measurement: it runs (or collects) contact-safe
at each ln alpha (ln alpha_s = ln alpha_t, or a grid of both) and baseline-1 on the same seeds
through :mod:`csmbrl.studies.sweep`, and per setting computes over the seeds S paired with
baseline-1 (mean and Student-t 95 % interval, :func:`csmbrl.studies.study.mean_ci95`):

- ``peak``: the max of the peak signal over the steps of trials 2-4 (the young model),
- ``top5``: its top-5 % mean over those steps (:func:`csmbrl.loop.results.top_fraction_mean`),
  each also as the paired difference to baseline-1 seed by seed (``*_diff``, ``*_diff_ci95``);
- ``trials_to_target``: the first trial (1-based) whose mean tracking error is <= the target.

The peak signal is the contact force (N, ``metric="force"``) or the largest |joint torque| over
the joints per step (N m, ``metric="torque"``, net of gravity compensation; scooping).

Recommendation (:func:`recommend`)
----------------------------------
The least conservative setting (smallest ln alpha_s, then ln alpha_t; ``off`` lowest) such that

1. the upper end of the 95 % interval of the mean ``peak`` over seeds is <= the user's cap, and
2. every seed reaches the tracking target within its trials.

The upper bound, not the mean: a cap is a safety limit, and the seed-to-seed spread of a peak is
large (issue 34: +-27 N on 96 N at 20 seeds); a mean under the cap leaves about even odds that
the expected peak is above it. The bound needs >= 2 seeds (one seed gives no interval).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from csmbrl.loop.config import DEFAULT_MEASURE, MBRLConfig, format_ln_alpha
from csmbrl.loop.results import (
    completed_trials,
    find_runs,
    load_trials,
    read_json,
    top_fraction_mean,
    write_json,
)
from csmbrl.loop.tasks import PAPER_U_MAX
from csmbrl.studies.safety_plots import plot_ks_by_measure, plot_tradeoff
from csmbrl.studies.study import mean_ci95
from csmbrl.studies.sweep import RunSpec, run_sweep, sweep_specs

logger = logging.getLogger(__name__)

#: metric -> (unit, what it is) of the peak signal
METRICS: dict[str, tuple[str, str]] = {
    "force": ("N", "contact force"),
    "torque": ("N m", "largest |joint torque|"),
}
#: the signal a task's peak is measured in: mixing's stick force, scooping's joint torque
TASK_METRICS: dict[str, str] = {"mixing": "force", "scooping": "torque"}
WINDOW = (2, 4)  # trials (1-based, inclusive) of the young model where forces are compared
ERROR_TRIAL = 8  # the paper's learning-efficiency mark (Sec. V-A)
RESULT_FILE = "tune_alpha.json"


def _finite(x: Any) -> float | None:
    """float(x), or None for NaN / inf (so that JSON stays valid)."""
    v = float(x)
    return v if math.isfinite(v) else None


def _pair(ci: Any) -> list[float | None]:
    return [_finite(c) for c in np.asarray(ci, float).ravel()]


def peak_signal(log: Any, metric: str) -> np.ndarray:
    """Per-step peak signal (L,) of a trial log: contact force (N) or max_j |tau_j| (N m)."""
    if metric == "force":
        return np.asarray(log["contact_force"], float).ravel()
    if metric == "torque":
        tau = np.abs(np.asarray(log["joint_torque"], float))
        return tau.max(axis=1) if tau.ndim == 2 else tau
    raise ValueError(f"metric must be one of {tuple(METRICS)}, got {metric!r}")


def run_record(run_dir: str | os.PathLike[str], metric: str = "force",
               target_cm: float = 2.0, window: tuple[int, int] = WINDOW
               ) -> dict[str, Any] | None:
    """One finished run: ``seed``, ``peak`` / ``top5`` of :func:`peak_signal` pooled over the
    steps of trials ``window`` (1-based, inclusive), ``error_by_trial_cm`` (T,) (mean over the
    trial's steps), ``ks_by_trial`` (T,) (mean Ks), ``trials_to_target`` (1-based, None if never
    <= ``target_cm``). None while the run has fewer trials than its config's ``n_trials``."""
    run = Path(run_dir)
    cfg = read_json(run / "config.json")
    n = cfg.get("n_trials")
    if not isinstance(n, int) or len(completed_trials(run)) < n:
        return None
    if n < window[1]:
        raise ValueError(f"{run} has {n} trials; the force window needs trials {window[0]}-"
                         f"{window[1]}")
    logs = load_trials(run, range(n))
    every = [peak_signal(lg, metric) for lg in logs]
    what = METRICS[metric][1]
    if not all(np.all(np.isfinite(x)) for x in every):
        raise ValueError(f"{run} logs no {what} (NaN); use "
                         f"--metric {'torque' if metric == 'force' else 'force'} if it has that")
    if not any(np.any(x > 0) for x in every):
        raise ValueError(f"{run}: the {what} is 0 at every step of every trial: this task has "
                         "none to cap" + ("; its joint torque: --metric torque"
                                          if metric == "force" else ""))
    sig = np.concatenate(every[window[0] - 1:window[1]])
    err = [100.0 * float(np.mean(lg["tracking_error"])) for lg in logs]
    reached = [i + 1 for i, e in enumerate(err) if e <= target_cm]
    return {"seed": int(cfg.get("seed", -1)), "peak": float(sig.max()),
            "top5": top_fraction_mean(sig, 0.05), "error_by_trial_cm": err,
            "ks_by_trial": [float(np.mean(lg["Ks"])) for lg in logs],
            "trials_to_target": reached[0] if reached else None, "n_trials": n}


def setting_limits(config: Mapping[str, Any]) -> dict[str, Any]:
    """``setting``, ``ln_alpha_s``, ``ln_alpha_t``, ``measure`` of a stored config.json (files
    written before the measure existed read as "paper")."""
    lim = config.get("limits", {})
    return {"setting": lim.get("setting", config.get("setting")),
            "ln_alpha_s": lim.get("ln_alpha_s"), "ln_alpha_t": lim.get("ln_alpha_t"),
            "measure": lim.get("measure", "paper")}


def collect_records(root: str | os.PathLike[str], metric: str = "force", target_cm: float = 2.0,
                    window: tuple[int, int] = WINDOW) -> dict[str, dict[str, Any]]:
    """Finished runs below ``root`` by setting name: ``{"limits": setting_limits, "dirs":
    [setting folders], "config": one run's config.json, "runs": {seed: run_record}}``; each
    record adds its ``run_dir``."""
    out: dict[str, dict[str, Any]] = {}
    for run in find_runs(root):
        rec = run_record(run, metric, target_cm, window)
        if rec is None:
            continue
        rec["run_dir"] = str(run)
        cfg = read_json(run / "config.json")
        name = str(cfg.get("setting_name", run.parent.name))
        g = out.setdefault(name, {"limits": setting_limits(cfg), "dirs": [], "config": cfg,
                                  "runs": {}})
        if str(run.parent) not in g["dirs"]:
            g["dirs"].append(str(run.parent))
        if rec["seed"] in g["runs"]:
            raise ValueError(f"setting {name} has seed {rec['seed']} twice below {root}")
        g["runs"][rec["seed"]] = rec
    return dict(sorted(out.items()))


def paired_statistics(runs: Mapping[int, Mapping[str, Any]],
                      baseline: Mapping[int, Mapping[str, Any]] | None,
                      error_trial: int = ERROR_TRIAL) -> dict[str, Any]:
    """Statistics of ``runs`` (seed -> :func:`run_record`) on the seeds it shares with
    ``baseline`` (all its seeds when None): per quantity its mean over seeds and ``*_ci95``;
    ``peak_diff`` / ``top5_diff`` the paired mean of (run - baseline) per seed and its interval,
    ``peak_ratio`` mean(peak) / mean(baseline peak); ``trials_to_target`` counts a seed that
    never reached the target as n_trials + 1 (so the mean is then a lower bound; ``n_reached``
    says how many did); ``error_trial8_cm`` at ``error_trial`` (1-based, or the last trial)."""
    seeds = sorted(set(runs) & set(baseline) if baseline is not None else runs)
    if not seeds:
        raise ValueError("no seed in common with baseline-1")
    r = [runs[s] for s in seeds]
    out: dict[str, Any] = {"seeds": seeds, "n_seeds": len(seeds)}
    for key in ("peak", "top5"):
        m, ci = mean_ci95([x[key] for x in r])
        out[key], out[f"{key}_ci95"] = _finite(m), _pair(ci)
        if baseline is not None:
            b = [baseline[s][key] for s in seeds]
            m, ci = mean_ci95(np.subtract([x[key] for x in r], b))
            out[f"{key}_diff"], out[f"{key}_diff_ci95"] = _finite(m), _pair(ci)
            out[f"{key}_ratio"] = _finite(np.mean([x[key] for x in r]) / np.mean(b))
    ttt = [x["trials_to_target"] if x["trials_to_target"] is not None else x["n_trials"] + 1
           for x in r]
    m, ci = mean_ci95(ttt)
    out["trials_to_target"], out["trials_to_target_ci95"] = _finite(m), _pair(ci)
    out["n_reached"] = sum(x["trials_to_target"] is not None for x in r)
    t = min(min(x["n_trials"] for x in r), error_trial)
    m, ci = mean_ci95([x["error_by_trial_cm"][t - 1] for x in r])
    out["error_trial"], out["error_trial8_cm"], out["error_trial8_cm_ci95"] = t, _finite(m), \
        _pair(ci)
    n = min(x["n_trials"] for x in r)
    m, ci = mean_ci95([x["ks_by_trial"][:n] for x in r])
    out["ks_by_trial"], out["ks_by_trial_ci95"] = [float(v) for v in m], \
        [_pair(c) for c in ci]
    return out


def _order(row: Mapping[str, Any]) -> tuple[float, float]:
    """Conservativeness of a setting: ln alpha_s, then ln alpha_t (``off`` = alpha 0 lowest)."""
    return tuple(-math.inf if row[k] is None else float(row[k])  # type: ignore[return-value]
                 for k in ("ln_alpha_s", "ln_alpha_t"))


def recommend(stats: Mapping[str, Any], cap: float) -> dict[str, Any]:
    """The least conservative setting of :func:`tune_statistics`' ``settings`` whose upper 95 %
    bound of the mean peak (trials 2-4) is <= ``cap`` and whose seeds all reach the target
    (module doc). Returns ``cap``, ``statistic``, ``setting_name`` / ``ln_alpha_s`` /
    ``ln_alpha_t`` (None when no setting qualifies), ``baseline_1_meets_cap`` and ``reason``."""
    if not (isinstance(cap, (int, float)) and math.isfinite(cap) and cap > 0):
        raise ValueError(f"the force cap must be a positive number, got {cap!r}")
    unit = stats["unit"]
    rows = sorted(stats["settings"], key=_order)
    if not rows:
        raise ValueError("no contact-safe setting with finished runs to choose from")
    if min(r["n_seeds"] for r in rows) < 2:
        raise ValueError("a recommendation needs >= 2 seeds per setting (the cap is checked "
                         "on the upper 95 % bound of the mean over seeds)")
    b1 = stats["baseline_1"]
    out: dict[str, Any] = {
        "cap": float(cap), "unit": unit,
        "statistic": f"upper 95 % bound of the mean over seeds of the max {stats['what']} in "
                     f"trials {stats['window'][0]}-{stats['window'][1]}",
        "baseline_1_meets_cap": b1["peak_ci95"][1] is not None and b1["peak_ci95"][1] <= cap,
        "setting_name": None, "ln_alpha_s": None, "ln_alpha_t": None}
    for r in rows:
        r["meets_cap"] = r["peak_ci95"][1] is not None and r["peak_ci95"][1] <= cap
        r["reaches_target"] = r["n_reached"] == r["n_seeds"]
    ok = [r for r in rows if r["meets_cap"] and r["reaches_target"]]
    target = f"{stats['target_cm']:g} cm"
    if ok:
        best = ok[0]
        out.update({k: best[k] for k in ("setting_name", "ln_alpha_s", "ln_alpha_t")})
        out["reason"] = (f"{best['setting_name']}: the least conservative setting whose max "
                         f"{stats['what']} of trials 2-4 is <= {cap:g} {unit} (upper 95 % bound "
                         f"{best['peak_ci95'][1]:.3g} {unit}, {best['n_seeds']} seeds) and whose "
                         f"seeds all reach {target} (trial {best['trials_to_target']:.2g} on "
                         "average)")
        if out["baseline_1_meets_cap"]:
            out["reason"] += "; baseline-1 meets the cap as well (no limits needed for it)"
        return out
    capped = [r for r in rows if r["meets_cap"]]
    lowest = min(rows, key=lambda r: math.inf if r["peak_ci95"][1] is None
                 else r["peak_ci95"][1])
    if capped:
        out["reason"] = (f"no setting meets both: {', '.join(r['setting_name'] for r in capped)}"
                         f" meet(s) the cap of {cap:g} {unit} but not every seed reaches "
                         f"{target}; raise the cap or run more trials")
    else:
        out["reason"] = (f"no setting meets the cap of {cap:g} {unit}: the lowest upper 95 % "
                         f"bound is {lowest['peak_ci95'][1]:.4g} {unit} ({lowest['setting_name']});"
                         " sweep larger ln alpha, or more seeds for a narrower interval")
    return out


def tune_statistics(root: str | os.PathLike[str], measure: str = DEFAULT_MEASURE,
                    metric: str = "force", target_cm: float = 2.0,
                    baseline_root: str | os.PathLike[str] | None = None,
                    window: tuple[int, int] = WINDOW) -> dict[str, Any]:
    """:func:`paired_statistics` of every contact-safe setting of ``measure`` (default: the
    run default's, as the CLI) below ``root`` against the baseline-1 runs below
    ``baseline_root`` (default ``root``), and baseline-1's own (``baseline_1``); each setting
    row adds ``setting_name``, ``ln_alpha_s``, ``ln_alpha_t`` (:func:`statistics_from_records`
    on :func:`collect_records`)."""
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {tuple(METRICS)}, got {metric!r}")
    if not (math.isfinite(target_cm) and target_cm > 0):
        raise ValueError(f"target_cm must be a positive number, got {target_cm!r}")
    groups = collect_records(root, metric, target_cm, window)
    base = groups if baseline_root is None else collect_records(baseline_root, metric,
                                                                target_cm, window)
    return statistics_from_records(groups, base, measure, metric, target_cm, window)


def statistics_from_records(groups: Mapping[str, Mapping[str, Any]],
                            base: Mapping[str, Mapping[str, Any]], measure: str, metric: str,
                            target_cm: float, window: tuple[int, int] = WINDOW,
                            seeds: Sequence[int] | None = None) -> dict[str, Any]:
    """:func:`tune_statistics` from :func:`collect_records`' ``groups`` (the settings) and
    ``base`` (where baseline-1 is), on ``seeds`` only when given."""
    if "baseline-1" not in base:
        raise ValueError("no finished baseline-1 run to pair with")
    keep = None if seeds is None else set(seeds)
    b1 = {s: r for s, r in base["baseline-1"]["runs"].items() if keep is None or s in keep}
    if not b1:
        raise ValueError(f"no finished baseline-1 run on seeds {sorted(keep or [])}")
    rows = []
    for name, g in groups.items():
        lim = g["limits"]
        if lim["setting"] != "contact-safe" or lim["measure"] != measure:
            continue
        if not set(g["runs"]) & set(b1):
            logger.warning("%s shares no seed with baseline-1: left out", name)
            continue
        rows.append({"setting_name": name, "ln_alpha_s": lim["ln_alpha_s"],
                     "ln_alpha_t": lim["ln_alpha_t"], **paired_statistics(g["runs"], b1)})
    used = sorted(set().union(*[r["seeds"] for r in rows])) if rows else sorted(b1)
    unit, what = METRICS[metric]
    return {"metric": metric, "unit": unit, "what": what, "measure": measure,
            "target_cm": target_cm, "window": list(window),
            "baseline_1": paired_statistics({s: b1[s] for s in used}, None),
            "settings": sorted(rows, key=_order)}


def _grid(ln_alphas: Sequence[float | None], ln_alphas_t: Sequence[float | None] | None
          ) -> list[tuple[float | None, float | None]]:
    pairs = [(a, a) for a in ln_alphas] if ln_alphas_t is None else \
        [(a, b) for a in ln_alphas for b in ln_alphas_t]
    if not pairs:
        raise ValueError("tune-alpha needs at least one ln alpha")
    if any(a is None and b is None for a, b in pairs):
        raise ValueError("ln alpha_s = ln alpha_t = off is baseline-1, which is always run")
    if len(set(pairs)) != len(pairs):
        raise ValueError(f"ln alpha values must be distinct, got {pairs}")
    return pairs


def tune_specs(task: str, ln_alphas: Sequence[float | None], seeds: Sequence[int],
               base: MBRLConfig, out_dir: str | os.PathLike[str], measure: str | None = None,
               ln_alphas_t: Sequence[float | None] | None = None, n_particles: int | None = None,
               u_max: float = PAPER_U_MAX) -> list[RunSpec]:
    """baseline-1 and contact-safe at each (ln alpha_s, ln alpha_t) (the diagonal, or the grid
    ``ln_alphas`` x ``ln_alphas_t``) on ``seeds``, as resumable RunSpecs in
    ``out_dir/<setting>/seed_XXX``; contact-safe under ``measure`` (None: ``base``'s). baseline-1
    is stored under the paper's measure (it has no limits to measure), so one baseline-1
    folder serves both measures."""
    settings = [f"contact-safe:{format_ln_alpha(a)}:{format_ln_alpha(b)}"
                for a, b in _grid(ln_alphas, ln_alphas_t)]
    paper = base.override({"limits.measure": "paper"})
    return (sweep_specs(task, ["baseline-1"], seeds, paper, out_dir, n_particles, True, u_max)
            + sweep_specs(task, settings, seeds,
                          base.override({"limits.measure": measure or base.limits.measure}),
                          out_dir, n_particles, True, u_max))


def is_finished(spec: RunSpec) -> bool:
    """Whether ``spec``'s folder holds its finished run with the same config (then no process
    is started for it); anything else, including a config that differs, is left to
    run_mbrl's resume, which continues the run or refuses it."""
    path = Path(spec.out_dir) / "config.json"
    if not path.exists() or len(completed_trials(spec.out_dir)) < spec.config.n_trials:
        return False
    stored = read_json(path)
    cfg = MBRLConfig.from_dict(stored)
    same_env = (stored.get("n_particles") == spec.n_particles or spec.n_particles is None) \
        and stored.get("u_max") == spec.u_max and stored.get("task") == spec.task
    cfg = replace(cfg, task=None, pmpc=replace(cfg.pmpc, brake_dt=spec.config.pmpc.brake_dt))
    return same_env and cfg == spec.config


def tune_alpha(task: str, out_dir: str | os.PathLike[str], cap: float,
               ln_alphas: Sequence[float | None] | None = None,
               seeds: Sequence[int] | None = None,
               base: MBRLConfig | None = None, measure: str | None = None,
               ln_alphas_t: Sequence[float | None] | None = None, metric: str | None = None,
               target_cm: float = 2.0, collect: bool = False, n_particles: int | None = None,
               u_max: float = PAPER_U_MAX, workers: int | None = None, engine: str = "auto",
               address: str | None = None, progress: bool = True,
               formats: Sequence[str] = ("png",),
               report_dir: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Sweep ln alpha on ``task`` against baseline-1 and recommend one (module doc).

    Runs :func:`tune_specs` (finished runs in ``out_dir`` are reused, unfinished ones resumed),
    then :func:`statistics_from_records`, :func:`recommend` and the figures
    ``figures/tradeoff`` and ``figures/ks_by_trial``; writes and returns ``tune_alpha.json``
    ({``task``, ``statistics``, ``recommendation``, ``figures``, ``runs_started``}) in
    ``report_dir`` (default ``out_dir``). ``collect`` runs nothing and uses the finished runs
    below ``out_dir`` (those of ``ln_alphas`` and ``seeds`` when given; a sweep needs both).
    ``measure`` (r of the contact-safe settings) defaults to ``base``'s, i.e. the run default
    ``"prior"`` when no base is given, as ``csmbrl tune-alpha``; pass ``"paper"`` for runs under
    the paper's ||Sigma_p||_2. ``metric`` defaults to :data:`TASK_METRICS`."""
    base = base or MBRLConfig()
    measure = measure or base.limits.measure
    metric = metric or TASK_METRICS.get(task)
    if metric not in METRICS:
        raise ValueError(f"no peak signal known for task {task!r}; pass metric 'force' or "
                         "'torque'")
    if not (isinstance(cap, (int, float)) and math.isfinite(cap) and cap > 0):
        raise ValueError(f"the force cap must be a positive number, got {cap!r}")
    started = 0
    if not collect:
        if ln_alphas is None or not seeds:
            raise ValueError("tune-alpha needs ln alpha values and seeds to sweep (or collect)")
        specs = tune_specs(task, ln_alphas, seeds, base, out_dir, measure,
                           ln_alphas_t, n_particles, u_max)
        todo = [s for s in specs if not is_finished(s)]
        logger.info("tune-alpha: %d of %d runs to do", len(todo), len(specs))
        if todo:
            run_sweep(todo, engine=engine, address=address, workers=workers, progress=progress)
        started = len(todo)
    groups = collect_records(out_dir, metric, target_cm)
    stats = statistics_from_records(groups, groups, measure, metric, target_cm, seeds=seeds)
    if ln_alphas is not None:
        wanted = set(_grid(ln_alphas, ln_alphas_t))
        stats["settings"] = [r for r in stats["settings"]
                             if (r["ln_alpha_s"], r["ln_alpha_t"]) in wanted]
    rec = recommend(stats, cap)
    report = Path(report_dir) if report_dir is not None else Path(out_dir)
    fig_dir = report / "figures"
    paths = plot_tradeoff(stats, fig_dir / "tradeoff", cap=cap, formats=formats)
    shown = {"baseline-1", *(r["setting_name"] for r in stats["settings"])}
    runs = {name: [Path(g["runs"][s]["run_dir"]) for s in sorted(g["runs"])
                   if seeds is None or s in seeds]
            for name, g in groups.items() if name in shown}
    paths += plot_ks_by_measure({measure: runs}, fig_dir / "ks_by_trial", formats=formats)
    result = {"task": task, "statistics": stats, "recommendation": rec,
              "figures": [str(p) for p in paths], "runs_started": started}
    write_json(report / RESULT_FILE, result)
    return result
