"""What the uncertainty measure r of Eqs. 13-14 is on five tasks: the paper's and the prior one.

For each task (mixing at 100 particles, scooping, and the gymnasium examples Reacher-v5,
Pendulum-v1 and InvertedPendulum-v5), each measure and each seed, a short contact-safe run of
Algorithm 1, then per trial: the mean Ks of the executed steps, the median r behind it
(||Sigma_p||_2 itself for the paper's; Eq. 13 inverted for the prior one), the median
||Sigma_p||_2 and the mean tracking error (the task's unit). The measures:

- ``paper``: r = ||Sigma_p||_2 (Eqs. 13-14 as published), ln alpha_s = ln alpha_t = 6, the
  paper's best setting, whose meaning depends on the task's units, dt and state layout;
- ``prior``: r = RMS of Sigma_p / Sigma_p^0 (docs/model.md), alpha_s = alpha_t =
  ``LimitsConfig.alpha_for(0.5, 0.5)`` = 2.51: Ks = 0.5 where the model still has half its
  prior variance.

What it answers: whether one alpha means the same on every task (r on one scale under
``prior``, orders of magnitude apart under ``paper``). It chooses no default: that needs the
20-seed force studies of issue 34. Each run's folder is kept under ``--runs`` (resumable:
rerunning skips finished runs), and the JSON is rewritten after every run.

    python benchmarks/uncertainty_measures.py --seeds 2
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from csmbrl.control.limits import LimitsConfig
from csmbrl.loop.mbrl import MBRLConfig, run_mbrl
from csmbrl.loop.results import write_json
from csmbrl.loop.tasks import Task, make_task
from csmbrl.provenance import environment

ROOT = Path(__file__).resolve().parents[1]
PAPER_LN_ALPHA = 6.0
#: alpha of measure "prior": Ks = 0.5 at r = 0.5 (half the prior variance), beta_s = 0.3
PRIOR_ALPHA = LimitsConfig.alpha_for(0.5, 0.5)
#: task -> (trials, steps per trial): short runs, long enough for two refits
PROTOCOL: dict[str, tuple[int, int]] = {
    "mixing": (4, 50), "scooping": (3, 40), "reacher": (4, 50), "pendulum": (4, 60),
    "inverted_pendulum": (4, 50),
}


def _example(name: str) -> ModuleType:
    """examples/<name>.py as a module (its task factory is the one a user runs)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def make(task: str) -> Task:
    """The task by name: the paper's scenes, or the gymnasium examples' tasks."""
    if task == "mixing":
        return make_task("mixing", n_particles=100)
    if task == "scooping":
        return make_task("scooping")
    factory = {"reacher": ("reacher_mbrl", "reacher_task"),
               "pendulum": ("pendulum_mbrl", "pendulum_task"),
               "inverted_pendulum": ("inverted_pendulum_mbrl", "inverted_pendulum_task")}[task]
    return getattr(_example(factory[0]), factory[1])()


def config(measure: str, seed: int, trials: int, steps: int, features: int) -> MBRLConfig:
    """Contact-safe Algorithm 1 with the measure's alpha (module docstring)."""
    ln_alpha = PAPER_LN_ALPHA if measure == "paper" else math.log(PRIOR_ALPHA)
    return MBRLConfig(n_trials=trials, n_steps=steps, n_features=features, seed=seed,
                      setting="contact-safe", ln_alpha_s=ln_alpha, ln_alpha_t=ln_alpha,
                      measure=measure)


def trial_rows(logs: list[Any], measure: str, alpha_s: float,
               beta_s: float) -> dict[str, list[float]]:
    """Per trial: mean Ks, median r, median ||Sigma_p||, mean error. r is ||Sigma_p|| itself
    under "paper"; under "prior", Eq. 13 inverted (exact while alpha_s r stays far below the
    ~700 where exp underflows: alpha_s = 2.51 here)."""
    ks, r, norm, err = [], [], [], []
    for lg in logs:
        k = np.asarray(lg["Ks"], dtype=float)
        frac = np.clip((k - beta_s) / (1.0 - beta_s), np.finfo(float).tiny, 1.0)
        ks.append(float(np.mean(k)))
        r.append(float(np.median(lg["sigma_p_norm"] if measure == "paper" else
                                 -np.log(frac) / alpha_s)))
        norm.append(float(np.median(lg["sigma_p_norm"])))
        err.append(float(np.mean(lg["tracking_error"])))
    return {"ks_by_trial": ks, "r_by_trial": r, "sigma_p_norm_by_trial": norm,
            "error_by_trial": err}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--tasks", nargs="+", default=list(PROTOCOL), choices=list(PROTOCOL))
    ap.add_argument("--features", type=int, default=30, help="M (30: short runs)")
    ap.add_argument("--runs", type=Path, default=Path("runs/uncertainty_measures"))
    ap.add_argument("--out", type=Path,
                    default=ROOT / "benchmarks" / "results" / "uncertainty_measures.json")
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error("--seeds must be >= 1")
    rows: list[dict[str, Any]] = []
    for name in args.tasks:
        task, (trials, steps) = make(name), PROTOCOL[name]
        for measure in ("paper", "prior"):
            per_seed = []
            for seed in range(args.seeds):
                cfg = config(measure, seed, trials, steps, args.features)
                t0, load = time.perf_counter(), os.getloadavg()[0]
                res = run_mbrl(task, cfg, out_dir=args.runs / name / measure / f"seed{seed}",
                               resume=True)
                lim = cfg.limits_config(task.u_min, task.u_max)
                per_seed.append(trial_rows(res.logs, measure, lim.alpha_s, lim.beta_s))
                print(f"{name:<18} {measure:<5} seed {seed}: Ks by trial "
                      f"{np.round(per_seed[-1]['ks_by_trial'], 3).tolist()}, r "
                      f"{np.round(per_seed[-1]['r_by_trial'], 4).tolist()} "
                      f"({time.perf_counter() - t0:.0f} s, load {load:.1f})", flush=True)
            mean = {k: np.mean([p[k] for p in per_seed], axis=0).tolist() for k in per_seed[0]}
            rows.append({"task": name, "measure": measure, "alpha_s": lim.alpha_s,
                         "alpha_t": lim.alpha_t, "seeds": args.seeds, "trials": trials,
                         "steps": steps, "n_features": args.features, "error_unit":
                         "task's tracking error (m for the arms and Reacher, rad otherwise)",
                         **mean, "per_seed": per_seed})
            write_json(args.out, {"rows": rows, "environment": environment(),
                                  "command": "python benchmarks/uncertainty_measures.py "
                                             + " ".join(argv or [])})
    print(json.dumps([{k: r[k] for k in ("task", "measure", "ks_by_trial", "r_by_trial")}
                      for r in rows], indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
