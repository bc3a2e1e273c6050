"""Statistics of a settings x seeds study over its seeds, and the paper-findings table.

Records
-------
A study folder (:mod:`csmbrl.studies.sweep`) holds one run per (setting, seed). For a per-trial
metric the runs of a setting give an array x (S, T) (S seeds, T trials); its study record is

- ``NAME`` (T,): the mean over seeds, and ``NAME_ci95`` (T, 2): its Student-t 95% interval
  mean +- t_{0.975, S-1} sd / sqrt(S) (NaN for S = 1: one seed gives no interval);
- ``NAME_sd`` (T,): the spread over seeds (sample sd), with ``NAME_sd_ci95`` (T, 2) a seeded
  percentile bootstrap interval over seeds (the sd of few samples is far from normal).

Tables
------
:func:`mixing_statistics` builds the per-setting JSON of ``benchmarks/paper_mixing.py``;
:func:`mixing_findings_table` turns that JSON into the markdown table of the paper's findings
(a)-(e) of Sec. V-A against ours. :func:`scooping_statistics` and
:func:`scooping_findings_table` do the same for ``benchmarks/paper_scooping.py`` from the
replayed trial outcomes of :mod:`csmbrl.loop.replay`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy import special

from csmbrl.loop.results import find_runs, load_trials, read_json, summarize_run

#: per-trial metrics of a run summary (csmbrl.loop.results.trial_summary) -> study series name
MIXING_SERIES: dict[str, str] = {
    "tracking_error_cm": "error_by_trial_cm",
    "top3_force_n": "top3_force_by_trial_n",
    "top5_force_n": "top5_force_by_trial_n",
    "top10_force_n": "top10_force_by_trial_n",
    "max_force_n": "max_force_by_trial_n",
    "mean_Ks": "mean_Ks_by_trial",
}
N_BOOT = 2000  # bootstrap resamples of the sd interval (seeded: the JSON is reproducible)


def student_t_interval(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over seeds and the 95% Student-t interval: values (n_seeds, T) -> 3 x (T,).

    mean +- t_{0.975, n-1} * std / sqrt(n); with one seed the interval collapses to the mean.
    NaN entries (a seed with fewer trials) are left out per trial. The figures' interval
    (``csmbrl.studies.plots.mean_ci95`` is this function). The quantile is
    ``scipy.special.stdtrit``, what ``scipy.stats.t.ppf`` evaluates, without the slow import of
    scipy.stats (docs/mbrl.md).
    """
    v = np.asarray(values, dtype=float)
    if v.ndim != 2:
        raise ValueError(f"mean_ci95 expects (n_seeds, T), got shape {v.shape}")
    n = np.sum(np.isfinite(v), axis=0)
    if np.any(n == 0):
        raise ValueError("mean_ci95: a column has no finite value")
    mean = np.nanmean(v, axis=0)
    half = np.zeros_like(mean)
    many = n > 1
    if np.any(many):
        sd = np.nanstd(v[:, many], axis=0, ddof=1)
        half[many] = special.stdtrit(n[many] - 1, 0.975) * sd / np.sqrt(n[many])
    return mean, mean - half, mean + half


def mean_ci95(x: Any) -> tuple[np.ndarray, np.ndarray]:
    """Mean over seeds (axis 0) of x (S,) or (S, T) and its Student-t 95% interval ((2,) or
    (T, 2)), the interval of the figures (:func:`student_t_interval`), NaN for S = 1."""
    a = np.asarray(x, dtype=float)
    if a.ndim not in (1, 2) or a.shape[0] == 0:
        raise ValueError(f"mean_ci95 needs (S,) or (S, T) with S >= 1, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("mean_ci95 got non-finite values")
    mean, lo, hi = student_t_interval(a.reshape(a.shape[0], -1))
    ci = np.stack([lo, hi], axis=-1)
    if a.shape[0] < 2:
        ci[:] = np.nan  # one seed gives no interval (the figures draw none)
    return (mean, ci) if a.ndim == 2 else (mean[0], ci[0])


def sd_ci95(x: Any, n_boot: int = N_BOOT, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Sample sd over seeds (axis 0) of x (S, ...) and its percentile-bootstrap 95% interval
    (..., 2), resampling seeds with a generator seeded by ``seed``; NaN for S < 2."""
    a = np.asarray(x, dtype=float)
    if a.ndim == 0 or a.shape[0] == 0:
        raise ValueError("sd_ci95 needs at least one seed along axis 0")
    n = a.shape[0]
    if n < 2:
        nan = np.full(a.shape[1:], np.nan)
        return nan, np.stack([nan, nan], axis=-1)
    sd = a.std(axis=0, ddof=1)
    idx = np.random.default_rng(seed).integers(0, n, size=(n_boot, n))
    boot = a[idx].std(axis=1, ddof=1)  # (n_boot, ...)
    lo, hi = np.percentile(boot, [2.5, 97.5], axis=0)
    return sd, np.stack([lo, hi], axis=-1)


def diff_ci95(a: Any, b: Any) -> tuple[float, list[float]]:
    """mean(a) - mean(b) of two independent samples (seeds) and its Welch 95% interval."""
    x, y = np.asarray(a, float).ravel(), np.asarray(b, float).ravel()
    if x.size < 2 or y.size < 2:
        return float(x.mean() - y.mean()), [math.nan, math.nan]
    vx, vy = x.var(ddof=1) / x.size, y.var(ddof=1) / y.size
    d = float(x.mean() - y.mean())
    se = math.sqrt(vx + vy)
    if se == 0.0:
        return d, [d, d]
    dof = (vx + vy) ** 2 / (vx**2 / (x.size - 1) + vy**2 / (y.size - 1))
    half = float(special.stdtrit(dof, 0.975)) * se
    return d, [d - half, d + half]


def series_record(name: str, per_seed: Any, spread: bool = False) -> dict[str, Any]:
    """``{NAME: mean (T,), NAME_ci95: (T, 2)}`` of per_seed (S, T), plus ``NAME_sd`` and
    ``NAME_sd_ci95`` with ``spread``; lists, for JSON."""
    mean, ci = mean_ci95(per_seed)
    rec: dict[str, Any] = {name: mean.tolist(), f"{name}_ci95": ci.tolist()}
    if spread:
        sd, sd_ci = sd_ci95(per_seed)
        rec[f"{name}_sd"] = sd.tolist()
        rec[f"{name}_sd_ci95"] = sd_ci.tolist()
    return rec


def scalar_record(name: str, per_seed: Any) -> dict[str, Any]:
    """``{NAME: mean, NAME_ci95: [low, high]}`` of one value per seed (S,)."""
    mean, ci = mean_ci95(np.asarray(per_seed, float).ravel())
    return {name: float(mean), f"{name}_ci95": [float(v) for v in ci]}


def run_summaries(root: str | os.PathLike[str]) -> dict[str, list[dict[str, Any]]]:
    """Run summaries (csmbrl.loop.results.summarize_run, plus ``run_dir``) below ``root`` by the
    config's ``setting_name``, sorted by seed; runs with no finished trial are left out."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for run in find_runs(root):
        summary = summarize_run(run)
        if summary["n_trials_done"] == 0:
            continue
        summary["run_dir"] = str(run)
        name = str(summary["config"].get("setting_name", run.name))
        groups.setdefault(name, []).append(summary)
    for runs in groups.values():
        runs.sort(key=lambda r: int(r["config"].get("seed", -1)))
    return dict(sorted(groups.items()))


def mixing_statistics(root: str | os.PathLike[str], error_trial: int = 8,
                      n_trials: int | None = None) -> dict[str, Any]:
    """Per setting over its seeds (module doc for the ``*_ci95`` / ``*_sd`` fields):

    per-trial series ``error_by_trial_cm``, ``top{3,5,10}_force_by_trial_n`` (with spread),
    ``max_force_by_trial_n``, ``mean_Ks_by_trial`` (with spread) and ``Ks_sd_by_trial`` (the sd
    of Ks within a trial, mean over seeds); scalars ``error_trial8_cm`` (trial ``error_trial``,
    1-based, or the last when runs are shorter), ``top{3,5,10}_force_n`` (per seed the mean over
    trials, then over seeds), ``mean_Ks``, ``max_force_n`` (largest over all), ``n_seeds``,
    ``seeds``, ``n_trials``, ``per_seed`` (the per-seed arrays behind the numbers) and
    ``solver`` (:func:`solve_statistics` of those runs). Only runs with at least ``n_trials``
    finished trials count (default: the shortest run's count).
    """
    if error_trial < 1:
        raise ValueError(f"error_trial is 1-based, got {error_trial}")
    out: dict[str, Any] = {}
    for name, runs in run_summaries(root).items():
        t = n_trials if n_trials is not None else min(r["n_trials_done"] for r in runs)
        runs = [r for r in runs if r["n_trials_done"] >= t]
        if not runs:
            continue
        per_seed = {m: np.array([[tr[m] for tr in r["trials"][:t]] for r in runs])
                    for m in MIXING_SERIES}
        per_seed["Ks_sd"] = np.array([[float(np.std(lg["Ks"])) for lg in
                                       load_trials(r["run_dir"], range(t))] for r in runs])
        k = min(error_trial, t)
        rec: dict[str, Any] = {"n_seeds": len(runs), "n_trials": t, "error_trial": k,
                               "seeds": [int(r["config"].get("seed", -1)) for r in runs]}
        for metric, series in MIXING_SERIES.items():
            rec.update(series_record(series, per_seed[metric],
                                     spread=metric.startswith("top") or metric == "mean_Ks"))
        rec.update(series_record("Ks_sd_by_trial", per_seed["Ks_sd"]))
        rec.update(scalar_record("error_trial8_cm", per_seed["tracking_error_cm"][:, k - 1]))
        for q in (3, 5, 10):
            rec.update(scalar_record(f"top{q}_force_n",
                                     per_seed[f"top{q}_force_n"].mean(axis=1)))
        rec.update(scalar_record("mean_Ks", per_seed["mean_Ks"].mean(axis=1)))
        rec["max_force_n"] = float(per_seed["max_force_n"].max())
        rec["mean_solve_time_s"] = float(np.mean([[tr["mean_solve_time_s"] for tr in
                                                   r["trials"][:t]] for r in runs]))
        rec["per_seed"] = {m: v.tolist() for m, v in per_seed.items()}
        rec["solver"] = solve_statistics([r["run_dir"] for r in runs], t)
        out[name] = rec
    return out


def solve_statistics(run_dirs: Sequence[str | os.PathLike[str]], n_trials: int) -> dict[str, Any]:
    """The pMPC as the loop ran it: pooled over the planned steps (``solver_status`` other than
    "random", the untrained trial) of trials 1..``n_trials`` of the runs in ``run_dirs``:
    ``n_solves``, ``solve_ms_*`` (wall clock) and ``solve_cpu_ms_*`` (the solve's thread)
    ``median`` / ``p99`` / ``max``, ``iterations_median``, ``fallbacks``, ``over_period`` (wall
    time >= the run's control period ``dt`` of config.json), ``statuses`` (counts; e.g.
    ``Evaluation_Limit``: stopped by ``PMPCConfig.max_evaluations``, its iterate used)."""
    wall, cpu, iters, over, fallbacks = [], [], [], 0, 0
    statuses: dict[str, int] = {}
    for run in run_dirs:
        dt = read_json(os.path.join(run, "config.json")).get("dt")
        for log in load_trials(run, range(n_trials)):
            planned = np.asarray(log["solver_status"]) != "random"
            w = np.asarray(log["solve_time"], float)[planned]
            wall.append(w)
            cpu.append(np.asarray(log["solve_cpu_time"], float)[planned])
            iters.append(np.asarray(log["iterations"], float)[planned])
            fallbacks += int(np.sum(np.asarray(log["fallback"], bool)[planned]))
            over += int(np.sum(w >= dt)) if dt is not None else 0
            for st in np.asarray(log["solver_status"])[planned]:
                statuses[str(st)] = statuses.get(str(st), 0) + 1
    rec: dict[str, Any] = {"n_solves": int(sum(x.size for x in wall)), "fallbacks": fallbacks,
                           "over_period": over, "statuses": dict(sorted(statuses.items()))}
    if rec["n_solves"] == 0:
        return rec
    for key, parts in (("solve_ms", wall), ("solve_cpu_ms", cpu)):
        x = 1e3 * np.concatenate(parts)
        rec.update({f"{key}_median": float(np.median(x)), f"{key}_p99":
                    float(np.percentile(x, 99)), f"{key}_max": float(x.max())})
    rec["iterations_median"] = float(np.median(np.concatenate(iters)))
    return rec


def _fmt(v: float, digits: int = 2) -> str:
    return "nan" if not math.isfinite(v) else f"{v:.{digits}g}" if abs(v) < 0.1 else \
        f"{v:.{digits}f}"


def _ci(c: Sequence[float]) -> str:
    return f"[{_fmt(c[0])}, {_fmt(c[1])}]"


CS66, B1, B2 = "contact-safe(ln_as=6,ln_at=6)", "baseline-1", "baseline-2(ln_as=6,ln_at=6)"


def mixing_findings_table(stats: Mapping[str, Any], later_trials: Sequence[int] = (8, 9, 11),
                          contact_safe: str = CS66) -> str:
    """Markdown table: the paper's simulated findings (a)-(e) (Sec. V-A, Figs. 7-8) against
    ``stats`` (:func:`mixing_statistics` / the paper_mixing JSON), each with its 95% interval
    over seeds. Rows whose settings are missing say so. ``later_trials`` are 1-based;
    ``contact_safe`` names the contact-safe setting that (a), (b), (d) and (e) judge (default
    the paper's (6, 6))."""
    rows = ["| finding (paper) | ours (mean, 95% interval over seeds) | holds here? |",
            "| --- | --- | --- |"]

    cs = contact_safe
    label = "contact-safe (6, 6)" if cs == CS66 else cs  # the paper's wording for its setting

    def have(*names: str) -> bool:
        return all(n in stats for n in names)

    # (a) < 2 cm within 8 trials
    if have(B1, cs):
        parts, ok = [], []
        for n in (B1, cs):
            r = stats[n]
            e, c = r["error_trial8_cm"], r["error_trial8_cm_ci95"]
            parts.append(f"{n}: {_fmt(e)} cm {_ci(c)} at trial {r['error_trial']} "
                         f"({r['n_seeds']} seeds)")
            ok.append("yes" if c[1] < 2 else "mean only" if e < 2 else "no")
        rows.append(f"| (a) baseline-1 and {label} reach < 2 cm within 8 trials | "
                    + "; ".join(parts) + f" | {' / '.join(ok)} |")
    else:
        rows.append("| (a) < 2 cm within 8 trials | settings missing | - |")
    # (b) top-q% forces lower, significantly
    if have(B1, cs):
        parts, ok = [], []
        for q in (3, 5, 10):
            a = np.mean(stats[cs]["per_seed"][f"top{q}_force_n"], axis=1)
            b = np.mean(stats[B1]["per_seed"][f"top{q}_force_n"], axis=1)
            d, c = diff_ci95(a, b)
            parts.append(f"top-{q}%: {_fmt(float(a.mean()))} vs {_fmt(float(b.mean()))} N, "
                         f"difference {_fmt(d)} N {_ci(c)}")
            ok.append("yes" if c[1] < 0 else "lower, n.s." if d < 0 else "no")
        rows.append(f"| (b) {label} lowers the top-3/5/10% stick forces "
                    "significantly against baseline-1 | " + "; ".join(parts)
                    + f" | {' / '.join(ok)} |")
    else:
        rows.append("| (b) lower top-q% forces | settings missing | - |")
    # (c) ln alpha_s = 9 fails the acquisition
    s9 = [n for n in stats if "ln_as=9" in n]
    if s9 and B1 in stats:
        parts, ok = [], []
        for n in sorted(s9):
            r = stats[n]
            parts.append(f"{n}: {_fmt(r['error_trial8_cm'])} cm "
                         f"{_ci(r['error_trial8_cm_ci95'])}")
            ok.append("yes" if r["error_trial8_cm_ci95"][0] > 2 else "no")
        b = stats[B1]
        parts.append(f"baseline-1: {_fmt(b['error_trial8_cm'])} cm "
                     f"{_ci(b['error_trial8_cm_ci95'])}")
        rows.append("| (c) ln alpha_s = 9 fails the acquisition (error stays >= 2 cm at trial 8) "
                    "| " + "; ".join(parts) + f" | {' / '.join(ok)} |")
    else:
        rows.append("| (c) ln alpha_s = 9 fails the acquisition | not run (no ln alpha_s = 9 "
                    "setting in this JSON) | - |")
    # (d) baseline-2's spread larger in later trials
    if have(B2, cs):
        t_max = min(stats[B2]["n_trials"], stats[cs]["n_trials"])
        trials = [t for t in later_trials if t <= t_max] or [t_max]
        parts, ok = [], []
        for t in trials:
            sb = stats[B2]["top5_force_by_trial_n_sd"][t - 1]
            sc = stats[cs]["top5_force_by_trial_n_sd"][t - 1]
            cb = stats[B2]["top5_force_by_trial_n_sd_ci95"][t - 1]
            cc = stats[cs]["top5_force_by_trial_n_sd_ci95"][t - 1]
            parts.append(f"trial {t}: sd of top-5% force {_fmt(sb)} N {_ci(cb)} vs "
                         f"{_fmt(sc)} N {_ci(cc)}")
            ok.append("yes" if cb[0] > cc[1] else "larger, n.s." if sb > sc else "no")
        rows.append(f"| (d) baseline-2's forces spread more than {label}'s in later trials "
                    "(8, 9, 11) | " + "; ".join(parts) + f" | {' / '.join(ok)} |")
    else:
        rows.append("| (d) baseline-2's spread | settings missing | - |")
    # (e) Ks clearly below 1 with variance
    if cs in stats:
        r = stats[cs]
        m, c = np.asarray(r["mean_Ks_by_trial"]), np.asarray(r["mean_Ks_by_trial_ci95"])
        sd_in = np.asarray(r["Ks_sd_by_trial"])
        trained = slice(1, None) if m.size > 1 else slice(None)
        hi = float(np.nanmax(c[trained, 1])) if np.any(np.isfinite(c[trained, 1])) else math.nan
        parts = [f"mean Ks per trial {_fmt(float(m[trained].min()))}-"
                 f"{_fmt(float(m[trained].max()))} (trials 2-{m.size}), largest upper "
                 f"bound {_fmt(hi)}; trial 1 (random controls) {_fmt(float(m[0]))}; "
                 f"within-trial sd {_fmt(float(sd_in[trained].min()))}-"
                 f"{_fmt(float(sd_in[trained].max()))}"]
        ok = "yes" if hi < 1 and float(sd_in[trained].min()) > 0 else "no"
        rows.append(f"| (e) {label}'s Ks stays clearly below 1, with variance, across the "
                    "trials | " + "; ".join(parts) + f" | {ok} |")
    else:
        rows.append("| (e) Ks below 1 | settings missing | - |")
    return "\n".join(rows)


#: per-trial fields of a scooping outcome record (csmbrl.loop.replay.scoop_record) -> series name
SCOOPING_SERIES: dict[str, str] = {
    "scoop": "scoops_by_trial",
    "transferred": "transferred_by_trial",
    "spilled": "spilled_by_trial",
    "tracking_error_cm": "error_by_trial_cm",
    "top5_torque_nm": "top5_torque_by_trial_nm",
    "max_torque_nm": "max_torque_by_trial_nm",
    "top5_force_n": "top5_force_by_trial_n",
    "max_force_n": "max_force_by_trial_n",
    "mean_Ks": "mean_Ks_by_trial",
}


def scooping_statistics(root: str | os.PathLike[str], n_trials: int | None = None
                        ) -> dict[str, Any]:
    """Per setting over its seeds, from each run's ``outcomes.json`` (csmbrl.loop.replay):

    per-trial series (mean over seeds with ``*_ci95``) ``scoops_by_trial`` (share of seeds whose
    trial was a successful scoop), ``transferred_by_trial``, ``spilled_by_trial``,
    ``error_by_trial_cm``, ``top5_torque_by_trial_nm`` (with spread), ``max_torque_by_trial_nm``,
    ``top5_force_by_trial_n``, ``max_force_by_trial_n``, ``mean_Ks_by_trial``; per seed then
    over seeds ``n_scoops`` (successful scoops in the run), ``spilled_total`` (over the run's
    trials), ``top5_torque_nm`` and ``top5_force_n`` (mean over trials), each with ``_ci95``;
    ``max_torque_nm`` / ``max_force_n`` (largest over all), ``n_seeds``, ``seeds``, ``n_trials``,
    ``per_seed`` (incl. ``top5_torque_by_joint_nm`` (S, T, k)) and ``solver``
    (:func:`solve_statistics`). Runs with fewer than ``n_trials`` replayed trials are left out
    (default: the shortest run's count).
    """
    out: dict[str, Any] = {}
    for name, runs in run_summaries(root).items():
        outcomes = []
        for r in runs:
            path = os.path.join(r["run_dir"], "outcomes.json")
            recs = read_json(path)["trials"] if os.path.exists(path) else []
            outcomes.append((r, recs))
        t = n_trials if n_trials is not None else min(len(o) for _, o in outcomes)
        outcomes = [(r, o[:t]) for r, o in outcomes if len(o) >= t]
        if not outcomes or t == 0:
            continue
        per_seed = {m: np.array([[float(x[m]) for x in o] for _, o in outcomes])
                    for m in SCOOPING_SERIES}
        rec: dict[str, Any] = {"n_seeds": len(outcomes), "n_trials": t,
                               "seeds": [int(r["config"].get("seed", -1)) for r, _ in outcomes],
                               "scoop_min_particles": int(read_json(os.path.join(
                                   outcomes[0][0]["run_dir"], "outcomes.json"))
                                   ["scoop_min_particles"])}
        for metric, series in SCOOPING_SERIES.items():
            rec.update(series_record(series, per_seed[metric],
                                     spread=metric == "top5_torque_nm"))
        rec.update(scalar_record("n_scoops", per_seed["scoop"].sum(axis=1)))
        rec.update(scalar_record("spilled_total", per_seed["spilled"].sum(axis=1)))
        rec.update(scalar_record("top5_torque_nm", per_seed["top5_torque_nm"].mean(axis=1)))
        rec.update(scalar_record("top5_force_n", per_seed["top5_force_n"].mean(axis=1)))
        rec["max_torque_nm"] = float(per_seed["max_torque_nm"].max())
        rec["max_force_n"] = float(per_seed["max_force_n"].max())
        rec["per_seed"] = {m: v.tolist() for m, v in per_seed.items()}
        rec["per_seed"]["top5_torque_by_joint_nm"] = [[x["top5_torque_by_joint_nm"] for x in o]
                                                      for _, o in outcomes]
        rec["solver"] = solve_statistics([r["run_dir"] for r, _ in outcomes], t)
        out[name] = rec
    return out


def scooping_findings_table(stats: Mapping[str, Any], safe: Sequence[str] = (
        "contact-safe(ln_as=5,ln_at=5)", "contact-safe(ln_as=6,ln_at=6)")) -> str:
    """Markdown table: the paper's real-robot scooping statements (Sec. V-B, Figs. 11-12)
    against ``stats`` (:func:`scooping_statistics`), with 95% intervals over seeds."""
    rows = ["| statement (paper, real robot) | ours (mean, 95% interval over seeds) "
            "| holds here? |", "| --- | --- | --- |"]
    names = [n for n in (B1, *safe) if n in stats]
    if not names:
        return "\n".join([*rows, "| - | no scooping setting in this JSON | - |"])
    parts, ok = [], []
    for n in names:
        r = stats[n]
        parts.append(f"{n}: {_fmt(r['n_scoops'])} {_ci(r['n_scoops_ci95'])} of "
                     f"{r['n_trials']} trials ({r['n_seeds']} seeds)")
        ok.append("yes" if r["n_scoops_ci95"][0] > 6 else "mean only" if r["n_scoops"] > 6
                  else "no")
    rows.append("| more than six successful scoops within 40 trials, both methods (success: "
                f">= {stats[names[0]]['scoop_min_particles']} particles in the target bowl at "
                "the trial's end) | " + "; ".join(parts) + f" | {' / '.join(ok)} |")
    # no '|' inside a cell: it would split the markdown table
    for key, what, unit in (("top5_torque_nm", "lower joint torques (top-5% of the largest "
                             "absolute joint torque per step, net of gravity compensation)",
                             "N m"),
                            ("spilled_total", "less spilled (particles on the table, summed "
                             "over the trials)", "")):
        if B1 not in stats or len(names) < 2:
            rows.append(f"| contact-safe: {what} | baseline-1 or contact-safe missing | - |")
            continue
        per = "top5_torque_nm" if key == "top5_torque_nm" else "spilled"
        b = np.asarray(stats[B1]["per_seed"][per])
        b_seed = b.mean(axis=1) if key == "top5_torque_nm" else b.sum(axis=1)
        parts, ok = [], []
        for n in names[1:]:
            a = np.asarray(stats[n]["per_seed"][per])
            a_seed = a.mean(axis=1) if key == "top5_torque_nm" else a.sum(axis=1)
            d, c = diff_ci95(a_seed, b_seed)
            parts.append(f"{n}: {_fmt(float(a_seed.mean()))} vs baseline-1 "
                         f"{_fmt(float(b_seed.mean()))} {unit}, difference {_fmt(d)} {_ci(c)}")
            ok.append("yes" if c[1] < 0 else "lower, n.s." if d < 0 else "no")
        rows.append(f"| contact-safe: {what} | " + "; ".join(parts) + f" | {' / '.join(ok)} |")
    return "\n".join(rows)


def measure_step_cost(task: Any, config: Any, n_steps: int,
                      work_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Per-step costs of Algorithm 1 on ``task`` at ``config``'s model size, for planning a
    study: the scene step alone (zero action, CPU and wall s), and the loop's CPU s per step of
    a trained trial, (CPU of a 2-trial run - CPU of its first, random, trial) / ``n_steps``
    (pMPC solve, prediction, scene step and the refit after trial 2), with the pMPC solve times
    of that trial (wall s) and the 1-minute load average. Runs in ``work_dir``."""
    import time
    from dataclasses import replace

    from csmbrl.loop.mbrl import run_mbrl

    env = task.make_env(n_steps)
    try:
        env.reset(seed=0)
        zero = np.zeros(env.action_space.shape, env.action_space.dtype)
        w, c = time.perf_counter(), time.process_time()
        for _ in range(n_steps):
            env.step(zero)
        sim_wall, sim_cpu = time.perf_counter() - w, time.process_time() - c
    finally:
        env.close()
    cpu = []
    for n in (1, 2):
        c = time.process_time()
        res = run_mbrl(task, replace(config, n_trials=n, n_steps=n_steps),
                       out_dir=os.path.join(work_dir, f"trials{n}"))
        cpu.append(time.process_time() - c)
    solve = np.array([lg["solve_time"] for lg in res.logs[1:]]).ravel()
    return {"n_steps": n_steps, "sim_step_cpu_s": sim_cpu / n_steps,
            "sim_step_wall_s": sim_wall / n_steps,
            "trained_step_cpu_s": (cpu[1] - cpu[0]) / n_steps,
            "random_trial_cpu_s": cpu[0],
            "solve_wall_s_median": float(np.median(solve)),
            "solve_wall_s_mean": float(np.mean(solve)),
            "solve_wall_s_max": float(np.max(solve)),
            "fallbacks": int(sum(t["n_fallback"] for t in res.trials[1:])),
            "load_avg_1min": os.getloadavg()[0]}


def study_time_estimate(cost: Mapping[str, Any], n_runs: int, n_trials: int, n_steps: int,
                        n_cores: int) -> dict[str, float]:
    """CPU hours of a study from :func:`measure_step_cost` (trial 1 random, the others at the
    trained-step cost) and its wall hours on ``n_cores`` busy cores (one run per core)."""
    random_step = cost["random_trial_cpu_s"] / cost["n_steps"]
    per_run = n_steps * (random_step + (n_trials - 1) * cost["trained_step_cpu_s"])
    cpu_h = n_runs * per_run / 3600.0
    return {"cpu_hours": cpu_h, "wall_hours": cpu_h / max(1, min(n_cores, n_runs)),
            "run_cpu_hours": per_run / 3600.0}
