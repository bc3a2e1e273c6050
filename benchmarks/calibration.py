"""Calibration of the predicted variances on real closed-loop data (issue 14).

Data: runs of Algorithm 1 (``csmbrl.run_mbrl``, contact-safe ln alpha_s = ln alpha_t = 6, M = 30,
the default pMPC solver, ||Sigma_p|| from latent + noise as the loop's default; 50 steps per
trial, 100 at 900 particles; ``benchmarks/calib_data.py``), cached under ``--runs-dir`` and
resumed when interrupted. For n = 1..8: fit each model on the transitions of trials 1..n and
predict the transitions of trial n + 1:

- one step: x_{t+1} from the observed x_t and u_t, against the observed x_{t+1};
- H = 3 (the pMPC's horizon): s_{t+3} by moment matching through csmbrl's f_d from the observed
  s_t (variance 0) and the applied u_t, u_{t+1}, u_{t+2}, against the observed x_{t+3}; and the
  same prediction of the same fitted model by Monte Carlo (``{model}-mc-diag``: f_d's
  approximations, a check; ``-mc-full``: the joint sample cloud, no diagonal covariance;
  ``-mc-function``: also one function per path; ``csmbrl.model.calibration.sample_rollout``).

Models (``model`` field): ``lgmff-delta-noise-M{30,65,130}`` (LGM-FF as the loop uses it:
delta targets, var f + sigma_n^2), ``lgmff-delta-latent-M*`` (var f only, the paper's Eq. 6),
``lgmff-absolute-{latent,noise}-M*`` (the paper's targets x_{t+1}), ``gp-delta-{latent,noise}``
(exact GP, scikit-learn, ARD RBF + WhiteKernel per output, the same standardised inputs
[x; u] and delta targets). Scores (``csmbrl.model.calibration``): NLPD (nats per entry), coverage
of the central 50 / 68 / 95% intervals, mean predicted std, RMSE, z_rms, the lag-1
autocorrelation of the standardised errors along the trial (``z_lag1``), per output entry
(``sin1``, ``cos1``, ``vel1``, ...), over the position entries (``pos``: sin/cos, what
||Sigma_p|| is built from) and over all entries (``pooled``; mixed units for mean_std/rmse).
Each row also holds the reliability curve (``LEVELS`` -> observed coverage) for ``pos`` and
``pooled``. Rows are cached in ``--out``.jsonl as they are computed (resumable); the JSON keeps
every model's ``pos`` / ``pooled`` rows and the per-entry rows of PER_OUTPUT_MODELS.

    nice -n 10 python benchmarks/calibration.py --quick --out /tmp/calib.json
    nice -n 10 python benchmarks/calibration.py            # benchmarks/results/calibration.json
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from calib_data import RunSpec, ensure_run
from scipy import stats
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

from csmbrl.loop.results import (
    TrialLog,
    completed_trials,
    load_trials,
    summarize_run,
    write_json,
)
from csmbrl.model.calibration import (
    LEVELS,
    calibration_metrics,
    lag_correlation,
    reliability,
    sample_rollout,
)
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.fd import build_fd_function
from csmbrl.model.layout import StateLayout
from csmbrl.provenance import environment
from csmbrl.studies.plots import plot_ks_band, plot_reliability

#: runs (task, seed, trials, steps per trial), then passes over them, cheapest and most telling
#: first (each rewrites the JSON when done): M values with delta / absolute targets, whether
#: the exact GP is fitted, whether H-step Monte Carlo references are drawn, trials n scored
QUICK: dict[str, Any] = {
    "runs": [("mixing100", 0, 4, 50)], "horizons": [1, 3],
    "passes": [{"features": [30], "absolute_features": [30], "gp": True, "mc": True,
                "n": [1, 2, 3]}],
}
FULL: dict[str, Any] = {
    "runs": [("mixing100", 0, 9, 50), ("mixing100", 1, 9, 50), ("mixing100", 2, 9, 50),
             ("mixing900", 0, 9, 100), ("pendulum", 0, 9, 50), ("pendulum", 1, 9, 50),
             ("scooping", 0, 9, 50)],
    "horizons": [1, 3],
    "passes": [{"features": [30], "absolute_features": [30], "gp": True, "mc": True,
                "n": list(range(1, 9))},
               {"features": [65], "absolute_features": [65], "gp": False, "mc": True,
                "n": list(range(1, 9))},
               {"features": [130], "absolute_features": [130], "gp": False, "mc": False,
                "n": list(range(1, 9))}],
}
#: Monte Carlo references of the H-step predictions (csmbrl.model.calibration.sample_rollout):
#: (weights, covariance) -> model-name suffix; samples per window
MC_MODES = {("per-step", "diagonal"): "mc-diag", ("per-step", "full"): "mc-full",
            ("per-rollout", "full"): "mc-function"}
MC_SAMPLES = 2000
#: the exact GP costs O(N^3) per evidence evaluation: above GP_MAX_TRAIN training transitions
#: (the 100-step runs) it is fitted for the n in GP_SPARSE_N only
GP_MAX_TRAIN, GP_SPARSE_N = 450, (1, 2, 4, 8)
#: ln alpha_s at which the logged ||Sigma_p|| is turned into Ks after the fact
KS_LN_ALPHAS = (6.0, 9.0, 12.0, 15.0, 18.0)
#: (task, ln alpha_s = ln alpha_t) of the closed-loop runs comparing the two definitions:
#: the paper's 6, and where latent + noise puts alpha r near 1 from trial 3 on (r ~ 1.5e-8 at
#: 100 particles, ~2e-6 at 900)
DEFINITION_RUNS = (("mixing100", 6.0), ("mixing100", 18.0), ("mixing900", 13.0))
#: models whose per-output-entry rows go into the JSON besides every model's ``pos`` and
#: ``pooled`` rows (the .jsonl cache next to it keeps every row)
PER_OUTPUT_MODELS = ("lgmff-delta-latent-M30", "lgmff-delta-noise-M30", "gp-delta-latent",
                     "gp-delta-noise")
#: the loop's M in the data runs
LOOP_M = 30


def output_names(layout: StateLayout) -> list[str]:
    k = layout.n_joints
    return ([f"sin{j + 1}" for j in range(k)] + [f"cos{j + 1}" for j in range(k)]
            + [f"vel{j + 1}" for j in range(k)])


def transitions(logs: list[TrialLog], D: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(S (N, D), U (N, U), S_next (N, D)) of the logs, as the loop stores its samples."""
    return (np.vstack([lg["state"][:, :D] for lg in logs]),
            np.vstack([lg["control"] for lg in logs]),
            np.vstack([lg["observed_next"][:, :D] for lg in logs]))


def windows(log: TrialLog, D: int, H: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Windows of H consecutive steps of one trial: s_t (N, 2D), u_t..u_{t+H-1} (N, H, U) and
    the observed x_{t+H} (N, D)."""
    L = log["state"].shape[0] - H + 1
    s0 = log["state"][:L]
    u = np.stack([log["control"][h : h + L] for h in range(H)], axis=1)
    return s0, u, log["observed_next"][H - 1 : H - 1 + L, :D]


def rollout(layout: StateLayout, M: int, targets: str, include_noise: bool, theta: np.ndarray,
            s0: np.ndarray, u: np.ndarray) -> np.ndarray:
    """s_{t+H} (N, 2D) by H moment-matched steps of f_d (Eq. 7) from s0 (N, 2D)."""
    f = build_fd_function(layout.n_joints, M, targets, include_noise).map(s0.shape[0])
    s = s0.T
    for h in range(u.shape[1]):
        s = np.array(f(s, u[:, h].T, theta))
    return s.T


def score_rows(base: dict[str, Any], names: list[str], layout: StateLayout, mean: np.ndarray,
               var: np.ndarray, y: np.ndarray) -> list[dict[str, Any]]:
    """One row per output entry, ``pos`` and ``pooled``; variances floored at 1e-300. Rows
    also hold ``z_lag1``, the lag-1 autocorrelation of the standardised errors along the
    trial (one-step rows: whether the model's errors persist from step to step)."""
    var = np.maximum(var, 1e-300)
    z = (y - mean) / np.sqrt(var)
    rows = []
    groups = [(n, [i]) for i, n in enumerate(names)]
    groups += [("pos", list(range(layout.pos.start, layout.pos.stop))),
               ("pooled", list(range(layout.D)))]
    for name, idx in groups:
        row = {**base, "output": name, **calibration_metrics(mean[:, idx], var[:, idx],
                                                                y[:, idx]),
               "z_lag1": lag_correlation(z[:, idx])}
        if name in ("pos", "pooled"):
            row["reliability"] = reliability(mean[:, idx], var[:, idx], y[:, idx])[1].tolist()
        rows.append(row)
    return rows


def fit_gp(X: np.ndarray, Y: np.ndarray, Xs: np.ndarray, seed: int) -> dict[str, Any]:
    """Exact GP per output (ARD RBF + white noise, evidence-maximised): latent and noisy
    predictive (mean, var) at Xs and the noise variances, in output units."""
    mu, sd = X.mean(axis=0), X.std(axis=0) + 1e-12
    Z, Zs = (X - mu) / sd, (Xs - mu) / sd
    means, lat, noise = [], [], []
    for i in range(Y.shape[1]):
        kernel = (ConstantKernel(1.0, (1e-4, 1e3)) * RBF(np.ones(X.shape[1]), (1e-2, 1e3))
                  + WhiteKernel(1e-2, (1e-10, 1e1)))
        gp = GaussianProcessRegressor(kernel, normalize_y=True, random_state=seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            gp.fit(Z, Y[:, i])
        nv = float(gp.kernel_.k2.noise_level)
        # latent variance: the same posterior without the white part at the test points
        latent = GaussianProcessRegressor(gp.kernel_.k1, alpha=nv, optimizer=None,
                                          normalize_y=True).fit(Z, Y[:, i])
        m, s = latent.predict(Zs, return_std=True)
        means.append(m)
        lat.append(s**2)
        noise.append(nv * float(np.var(Y[:, i])))
    return {"mean": np.stack(means, 1), "latent": np.stack(lat, 1), "noise": np.array(noise)}


def mc_rows(base: dict[str, Any], name: str, dyn: DynamicsModel, names: list[str],
            layout: StateLayout, x0: np.ndarray, u: np.ndarray, y: np.ndarray, noise: bool,
            seed: int, done: set[tuple[Any, ...]]) -> list[dict[str, Any]]:
    """Rows ``{name}-{mc-diag, mc-full, mc-function}``: the H-step prediction of the same
    fitted model by Monte Carlo (``sample_rollout``, MC_SAMPLES paths per window), scored with
    the samples' mean and variance: mc-diag makes f_d's approximations (diagonal Gaussian at
    each step, fresh weights per step; reproduces f_d), mc-full keeps the joint cloud,
    mc-function also keeps one sampled function per path over the horizon."""
    params = dyn.moment_params()
    wm, wc = dyn.model.weight_posterior()
    nv = dyn.model.noise_var_ if noise else None
    rows: list[dict[str, Any]] = []
    for (weights, cov), tag in MC_MODES.items():
        model = f"{name}-{tag}"
        if (model, base["task"], seed, base["trial"], base["horizon"]) in done:
            continue
        x = sample_rollout(params, wm, wc, x0, u, targets=base["targets"], noise_var=nv,
                           n_samples=MC_SAMPLES, weights=weights, covariance=cov,
                           rng=np.random.default_rng([seed, base["trial"], len(rows)]))
        rows += score_rows({**base, "model": model, "mc_weights": weights,
                            "mc_covariance": cov, "mc_samples": MC_SAMPLES}, names, layout,
                           x.mean(axis=0), x.var(axis=0), y)
    return rows


def evaluate(task: str, seed: int, logs: list[TrialLog], n: int, proto: dict[str, Any],
             done: set[tuple[Any, ...]]) -> list[dict[str, Any]]:
    """Rows of every model fitted on trials 1..n and scored on trial n + 1 (not in ``done``)."""
    k = logs[0]["control"].shape[1]
    layout = StateLayout(k)
    D, names = layout.D, output_names(layout)
    train, test = logs[:n], logs[n]
    S, U, S1 = transitions(train, D)
    St, Ut, S1t = transitions([test], D)
    base = {"task": task, "seed": seed, "trial": n + 1, "n_train_trials": n,
            "n_train": int(S.shape[0]), "loadavg_1min": os.getloadavg()[0]}
    rows: list[dict[str, Any]] = []
    specs = [("delta", M) for M in proto["features"]]
    specs += [("absolute", M) for M in proto["absolute_features"]]
    for targets, M in specs:
        names_m = [f"lgmff-{targets}-{v}-M{M}" for v in ("latent", "noise")]
        if all((names_m[0], task, seed, n + 1, h) in done for h in proto["horizons"]) and \
                all((names_m[1], task, seed, n + 1, h) in done for h in proto["horizons"]):
            continue
        t0 = time.perf_counter()
        dyn = DynamicsModel(layout, n_features=M, seed=seed, targets=targets).fit(S, U, S1)
        fit_s = time.perf_counter() - t0
        theta = dyn.parameters()
        nv = dyn.model.noise_var_
        for H in proto["horizons"]:
            if H == 1:
                s0 = np.hstack([St, np.zeros_like(St)])
                pred = rollout(layout, M, targets, False, theta, s0, Ut[:, None, :])
                y = S1t
            else:
                s0, u, y = windows(test, D, H)
                pred = rollout(layout, M, targets, False, theta, s0, u)
            for variant, name in zip(("latent", "noise"), names_m, strict=True):
                if (name, task, seed, n + 1, H) in done:
                    continue
                if variant == "noise":
                    if H == 1:
                        var = pred[:, D:] + nv
                    else:
                        var = rollout(layout, M, targets, True, theta, s0, u)[:, D:]
                else:
                    var = pred[:, D:]
                rows += score_rows({**base, "model": name, "horizon": H, "M": M,
                                    "targets": targets, "variance": variant,
                                    "fit_s": fit_s}, names, layout, pred[:, :D], var, y)
                if H > 1 and proto.get("mc") and targets == "delta":
                    rows += mc_rows({**base, "horizon": H, "M": M, "targets": targets,
                                     "variance": variant, "fit_s": fit_s}, name, dyn, names,
                                    layout, s0[:, :D], u, y, variant == "noise", seed, done)
    if proto["gp"] and (S.shape[0] <= GP_MAX_TRAIN or n in GP_SPARSE_N) and not all(
            (f"gp-delta-{v}", task, seed, n + 1, 1) in done for v in ("latent", "noise")):
        t0 = time.perf_counter()
        gp = fit_gp(np.hstack([S, U]), S1 - S, np.hstack([St, Ut]), seed)
        fit_s = time.perf_counter() - t0
        mean = St + gp["mean"]
        for variant, var in (("latent", gp["latent"]), ("noise", gp["latent"] + gp["noise"])):
            rows += score_rows({**base, "model": f"gp-delta-{variant}", "horizon": 1,
                                "targets": "delta", "variance": variant, "fit_s": fit_s},
                               names, layout, mean, var, S1t)
    return rows


def ks_summary(task: str, seed: int, logs: list[TrialLog]) -> list[dict[str, Any]]:
    """Per trial of a data run: mean / 5% / 95% of the logged Ks, mean |Kt|, ||Sigma_p||."""
    out = []
    for i, lg in enumerate(logs):
        ks, kt, sp = lg["Ks"], np.abs(lg["Kt"]), lg["sigma_p_norm"]
        out.append({"task": task, "seed": seed, "trial": i + 1, "mean_Ks": float(ks.mean()),
                    "Ks_p05": float(np.percentile(ks, 5)), "Ks_p95": float(np.percentile(ks, 95)),
                    "mean_abs_Kt": float(kt.mean()), "median_sigma_p": float(np.median(sp))})
    return out


def compact(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows the JSON keeps (PER_OUTPUT_MODELS), floats to 5 significant digits."""
    def rnd(v: Any) -> Any:
        if isinstance(v, float) and math.isfinite(v):
            return float(f"{v:.5g}")
        return [rnd(x) for x in v] if isinstance(v, list) else v
    return [{k: rnd(v) for k, v in r.items()} for r in rows
            if r["output"] in ("pos", "pooled") or r["model"] in PER_OUTPUT_MODELS]


def summary(rows: list[dict[str, Any]], output: str = "pos") -> list[dict[str, Any]]:
    """Per (task, model, horizon): means over seeds and trials of the ``output`` rows."""
    keys = sorted({(r["task"], r["model"], r["horizon"]) for r in rows if r["output"] == output})
    out = []
    for task, model, H in keys:
        sel = [r for r in rows if (r["task"], r["model"], r["horizon"], r["output"])
               == (task, model, H, output)]
        rec: dict[str, Any] = {"task": task, "model": model, "horizon": H, "output": output,
                               "n_rows": len(sel),
                               "trials": sorted({r["trial"] for r in sel})}
        for key in ("nlpd", "coverage_50", "coverage_68", "coverage_95", "mean_std", "rmse",
                    "z_rms"):
            rec[key] = float(np.mean([r[key] for r in sel]))
        out.append(rec)
    return out


def markdown_table(recs: list[dict[str, Any]]) -> str:
    """The summary as a markdown table."""
    lines = ["| task | model | H | cov 50 / 68 / 95 | z_rms | NLPD | mean std | RMSE |",
             "| --- | --- | --: | --- | --: | --: | --: | --: |"]
    for r in recs:
        lines.append(f"| {r['task']} | {r['model']} | {r['horizon']} | "
                     f"{r['coverage_50']:.2f} / {r['coverage_68']:.2f} / "
                     f"{r['coverage_95']:.2f} | {r['z_rms']:.2f} | {r['nlpd']:.2f} | "
                     f"{r['mean_std']:.2g} | {r['rmse']:.2g} |")
    return "\n".join(lines)


def compare_definitions(root: Path, task: str = "mixing100", n_trials: int = 9,
                        ln_alpha: float = 6.0) -> dict[str, Any]:
    """Ks, |Kt|, tracking error and top-5% force per trial under the two variance definitions
    of ||Sigma_p|| ("latent+noise": the loop's default, "latent": the paper's literal Eq. 6),
    on the seeds both have n_trials for: per trial the mean and std over seeds of each trial's
    mean, and the per-seed differences (latent+noise - latent) of the trial means."""
    tag = "" if ln_alpha == 6.0 else f"_ln{ln_alpha:g}"  # calib_data.RunSpec.folder
    folders = {"latent": root / f"{task}_latent{tag}", "latent+noise": root / f"{task}{tag}"}
    seeds = [sorted(p.name for p in f.glob("seed_*") if len(completed_trials(p)) >= n_trials)
             for f in folders.values()]
    common = sorted(set(seeds[0]) & set(seeds[1]))
    out: dict[str, Any] = {"task": task, "seeds": common, "n_trials": n_trials,
                           "ln_alpha_s": ln_alpha, "ln_alpha_t": ln_alpha}
    per_def: dict[str, dict[str, np.ndarray]] = {}
    for variance, folder in folders.items():
        per: dict[str, list[list[float]]] = {}
        for seed in common:
            recs = summarize_run(folder / seed)["trials"][:n_trials]
            logs = load_trials(folder / seed, range(n_trials))
            vals = {"mean_Ks": [r["mean_Ks"] for r in recs],
                    "min_Ks": [float(np.min(lg["Ks"])) for lg in logs],
                    "mean_abs_Kt": [float(np.mean(np.abs(lg["Kt"]))) for lg in logs],
                    "median_sigma_p": [float(np.median(lg["sigma_p_norm"])) for lg in logs],
                    "tracking_error_cm": [r["tracking_error_cm"] for r in recs],
                    "top5_force_n": [r["top5_force_n"] for r in recs],
                    "max_force_n": [r["max_force_n"] for r in recs]}
            # what Ks (Eq. 13, beta_s = 0.3) the logged ||Sigma_p|| would give at other alphas
            # (open loop: the states are those visited with ln alpha = 6)
            for ln_a in KS_LN_ALPHAS:
                vals[f"mean_Ks_if_ln_alpha_{ln_a:g}"] = [
                    float(np.mean(0.7 * np.exp(-np.exp(ln_a) * lg["sigma_p_norm"]) + 0.3))
                    for lg in logs]
            for key, v in vals.items():
                per.setdefault(key, []).append(v)
        out[variance] = {key: {"mean": np.mean(v, axis=0).tolist(),
                               "std": np.std(v, axis=0, ddof=1).tolist() if len(v) > 1 else None}
                         for key, v in per.items()}
        per_def[variance] = {key: np.asarray(v) for key, v in per.items()}
    if len(common) > 1:
        # paired by seed: per trial, and over the trained trials 2..n (each seed's mean over
        # them) with a t interval over the seeds
        diff: dict[str, Any] = {}
        for key in ("mean_Ks", "min_Ks", "mean_abs_Kt", "tracking_error_cm", "top5_force_n",
                    "max_force_n"):
            d = per_def["latent+noise"][key] - per_def["latent"][key]  # (seeds, trials)
            pooled = d[:, 1:].mean(axis=1)
            half = float(stats.t.ppf(0.975, len(pooled) - 1) * pooled.std(ddof=1)
                         / np.sqrt(len(pooled)))
            diff[key] = {"per_trial_mean": d.mean(axis=0).tolist(),
                         "per_trial_std": d.std(axis=0, ddof=1).tolist(),
                         "trials_2_on_mean": float(pooled.mean()),
                         "trials_2_on_ci95": [float(pooled.mean()) - half,
                                              float(pooled.mean()) + half]}
        out["latent+noise minus latent"] = diff
    return out


#: curves of the reliability figure: (model, horizon, label)
FIGURE_CURVES = (("lgmff-delta-noise-M30", 1, "LGM-FF latent + noise (loop), H = 1"),
                 ("lgmff-delta-latent-M30", 1, "LGM-FF latent, H = 1"),
                 ("lgmff-absolute-noise-M30", 1, "LGM-FF absolute, latent + noise, H = 1"),
                 ("gp-delta-noise", 1, "exact GP latent + noise, H = 1"),
                 ("gp-delta-latent", 1, "exact GP latent, H = 1"),
                 ("lgmff-delta-noise-M30", 3, "f_d latent + noise, H = 3"),
                 ("lgmff-delta-noise-M30-mc-function", 3,
                  "Monte Carlo, full cov., one function per path, H = 3"))


def write_figures(rows: list[dict[str, Any]], all_logs: dict[tuple[str, int], list[TrialLog]],
                  fig_dir: Path) -> None:
    """Reliability diagram per task (position entries, the FIGURE_CURVES models at M = 30;
    entry-weighted mean of the per-trial curves, trials 3 on when scored) and the data runs'
    per-trial Ks band."""
    for task in sorted({r["task"] for r in rows}):
        curves = {}
        for model, H, label in FIGURE_CURVES:
            sel = [r for r in rows if r["task"] == task and r["model"] == model
                   and r["output"] == "pos" and r["horizon"] == H]
            sel = [r for r in sel if r["trial"] >= 3] or sel  # trial 2: a shift of inputs
            if sel:
                w = np.array([r["n"] for r in sel], float)
                curves[label] = (np.asarray(LEVELS), np.average(
                    [r["reliability"] for r in sel], axis=0, weights=w))
        if curves:
            plot_reliability(curves, fig_dir / f"calibration_reliability_{task}",
                             title=f"{task}: position entries, held-out trials 3+")
    for task in sorted({t for t, _ in all_logs}):
        runs = [lg for (t, _), lg in all_logs.items() if t == task]
        plot_ks_band({f"{task} (data runs)": runs}, fig_dir / f"calibration_ks_band_{task}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one short mixing run, M = 30")
    parser.add_argument("--out", help="JSON (default benchmarks/results/calibration.json)")
    parser.add_argument("--runs-dir", default="runs/calibration", help="closed-loop data cache")
    parser.add_argument("--figures", help="figure folder (default: next to --out)")
    parser.add_argument("--tasks", nargs="+", help="only these tasks of the protocol")
    parser.add_argument("--no-generate", action="store_true",
                        help="score only the runs already complete on disk (run nothing)")
    parser.add_argument("--passes", type=int, nargs="+", help="only these passes (0-based)")
    parser.add_argument("--seeds", type=int, nargs="+", help="only these seeds of the protocol")
    parser.add_argument("--note", default="", help="free text stored in the JSON")
    parser.add_argument("--budget-min", type=float,
                        help="start no new fit after this many minutes (rows so far are kept)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    proto = dict(QUICK if args.quick else FULL)
    out = Path(args.out or ("/tmp/calibration_quick.json" if args.quick
                            else "benchmarks/results/calibration.json"))
    cache = out.with_suffix(".jsonl")
    rows: list[dict[str, Any]] = []
    if cache.exists():
        rows = [json.loads(line) for line in cache.read_text().splitlines() if line.strip()]
    done = {(r["model"], r["task"], r["seed"], r["trial"], r["horizon"]) for r in rows}
    root = Path(args.runs_dir) / ("quick" if args.quick else "")
    t_start, load0, env = time.time(), os.getloadavg()[0], environment()
    all_logs: dict[tuple[str, int], list[TrialLog]] = {}
    for task, seed, trials, steps in proto["runs"]:
        if args.tasks and task not in args.tasks:
            continue
        spec = RunSpec(task, seed, trials, steps, LOOP_M)
        if args.no_generate and len(completed_trials(spec.folder(root))) < trials:
            print(f"skipping {task} seed {seed}: fewer than {trials} trials on disk")
            continue
        all_logs[(task, seed)] = ensure_run(spec, root)
    # item 2 of issue 14: both definitions of ||Sigma_p|| on the same seeds, at the paper's
    # ln alpha = 6 and where latent + noise puts alpha r near 1 (DEFINITION_RUNS)
    definitions = None if args.quick else {
        f"{t}_ln_alpha_{a:g}": compare_definitions(root, t, ln_alpha=a)
        for t, a in DEFINITION_RUNS}
    ks_rows = [r for (task, seed), logs in all_logs.items() for r in ks_summary(task, seed, logs)]

    def write() -> None:
        write_json(out, {"protocol": {**proto, "loop": ("contact-safe ln_as=ln_at=6, M=30, "
                                               "default solver, variance latent+noise"),
                                      "levels": list(LEVELS)},
                         "note": args.note, "environment": env, "loadavg_1min_start": load0,
                         "loadavg_1min_end": os.getloadavg()[0],
                         "wall_s": time.time() - t_start, "rows": compact(rows),
                         "ks_per_trial": ks_rows, "definitions": definitions,
                         "summary": {o: summary(rows, o) for o in ("pos", "pooled")}})

    for i_pass, stage in enumerate(proto["passes"]):
        if args.passes is not None and i_pass not in args.passes:
            continue
        for (task, seed), logs in all_logs.items():
            if args.seeds is not None and seed not in args.seeds:
                continue
            for n in stage["n"]:
                if n > len(logs) - 1:
                    continue
                if args.budget_min is not None and time.time() - t_start > 60 * args.budget_min:
                    break
                new = evaluate(task, seed, logs, n, {**stage, "horizons": proto["horizons"]},
                               done)
                with cache.open("a") as fh:
                    for r in new:
                        fh.write(json.dumps(r) + "\n")
                rows += new
                done |= {(r["model"], r["task"], r["seed"], r["trial"], r["horizon"])
                         for r in new}
                pos = [r for r in new if r["output"] == "pos" and r["horizon"] == 1]
                print(f"{task} seed {seed} n={n}: " + ", ".join(
                    f"{r['model']} cov95={r['coverage_95']:.2f} z={r['z_rms']:.2g}"
                    for r in pos), flush=True)
        write()
    write()  # also when no pass ran: the JSON of the cached rows
    fig_dir = Path(args.figures) if args.figures else out.parent / "figures"
    write_figures(rows, all_logs, fig_dir)
    if not args.quick:  # item 2: Ks per trial under the two definitions (and a larger alpha)
        groups = {name: [r for r in sorted((root / sub).glob("seed_*")) if completed_trials(r)]
                  for name, sub in (("latent, ln a = 6", "mixing100_latent"),
                                    ("latent+noise, ln a = 6", "mixing100"),
                                    ("latent, ln a = 18", "mixing100_latent_ln18"),
                                    ("latent+noise, ln a = 18", "mixing100_ln18"),
                                    ("900 particles, latent, ln a = 13",
                                     "mixing900_latent_ln13"),
                                    ("900 particles, latent+noise, ln a = 13",
                                     "mixing900_ln13"))}
        groups = {k: v for k, v in groups.items() if v}
        if groups:
            plot_ks_band(groups, fig_dir / "calibration_ks_band_definitions")
    print(markdown_table(summary(rows, "pos")))
    print(f"wrote {out} ({len(rows)} rows) and figures in {fig_dir}")


if __name__ == "__main__":
    main()
