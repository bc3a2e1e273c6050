"""The pMPC's evaluation budget, decided on evidence (issue 36 item 3): the default real-time
iteration (``PMPCConfig().max_evaluations``, 2) against 8 evaluations and against solving to
convergence (None), on the same seeds, task by task.

Each (task, budget, seed) is one run of Algorithm 1 (``csmbrl.run_mbrl``) at the run default's
setting (contact-safe, prior measure, ``DEFAULT_LN_ALPHA``); only ``pmpc.max_evaluations``
differs between the budgets. Protocols (what a user runs):

- ``reacher``, ``pendulum``, ``inverted_pendulum``: the gymnasium examples' tasks and defaults
  (``examples/{reacher,pendulum,inverted_pendulum}_mbrl.py``: 6 x 50, 4 x 60, 6 x 100 steps;
  M = 30, 30, 20), every budget set here (the Reacher example's own 8 is overridden);
- ``mixing100``, ``mixing900``: mixing at 100 and 900 particles, M = 65, 12 x 100 steps of
  0.1 s (benchmarks/closed_loop.py's protocol; 900 is the paper's pile);
- ``scooping``: 300 particles, M = 65, 12 x 65 steps of 0.2 s (closed_loop.py ``--task
  scooping``).

No solve has a wall-clock deadline (``time_budget_s`` None, the loop default), so a run is the
same on a loaded machine; each step's solve wall time is logged, and ``over_period`` counts the
solves that took longer than the task's control period, the ones a deadline would have cut.
Timings depend on the machine and its load: the JSON records the 1-minute load average beside
every run, and runs timed beside other jobs say so (docs/pmpc.md).

Every run's trials are written to ``--runs-dir/<task>/<budget>/seed_XXX`` as they finish;
rerunning the same command resumes them, ``--seeds N`` runs seeds 0..N-1 (so the study runs in
pieces) and ``--collect`` runs nothing and rebuilds the JSON from the runs finished so far.

Writes ``--out`` (default ``benchmarks/results/budget.json``): ``rows``, one per task, with
``task``, ``seeds`` (those finished under every budget), ``period_ms``, ``error_unit``,
``{default,budget8,converged}_error_by_trial`` (mean over seeds of each trial's mean tracking
error), ``..._final_error_by_trial`` (the same for the last step of each trial), per budget
``solve_ms_median`` / ``solve_ms_max`` / ``over_period`` / ``fallbacks`` (over the trained
trials, trial >= 2: trial 1 applies random controls), the paired differences of the last
trial's error (``default_minus_budget8``, ``default_minus_converged``: mean and Student-t 95 %
interval over the seeds) and ``runs``; ``environment`` and ``protocols``.

    python benchmarks/budget.py --tasks reacher pendulum inverted_pendulum --seeds 10
    python benchmarks/budget.py --tasks mixing900 --seeds 4 --workers 2   # a piece
    python benchmarks/budget.py --collect
"""

from __future__ import annotations

import argparse
import os
import runpy
import time
from pathlib import Path
from typing import Any

import numpy as np

from csmbrl.control.pmpc import PMPCConfig
from csmbrl.loop.mbrl import MBRLConfig, run_mbrl
from csmbrl.loop.results import completed_trials, load_trials, write_json
from csmbrl.provenance import environment
from csmbrl.studies.study import mean_ci95
from csmbrl.studies.sweep import RunSpec, run_sweep

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
#: budget name -> pmpc.max_evaluations
BUDGETS: dict[str, int | None] = {"default": PMPCConfig().max_evaluations, "budget8": 8,
                                  "converged": None}
#: task -> protocol: example file (gymnasium) or scene task name, sizes, error unit and scale
PROTOCOLS: dict[str, dict[str, Any]] = {
    "reacher": {"example": "reacher_mbrl.py", "builder": "reacher_task", "trials": 6,
                "steps": 50, "features": 30, "unit": "cm", "scale": 100.0},
    "pendulum": {"example": "pendulum_mbrl.py", "builder": "pendulum_task", "trials": 4,
                 "steps": 60, "features": 30, "unit": "rad", "scale": 1.0},
    "inverted_pendulum": {"example": "inverted_pendulum_mbrl.py",
                          "builder": "inverted_pendulum_task", "trials": 6, "steps": 100,
                          "features": 20, "unit": "rad", "scale": 1.0},
    "mixing100": {"task": "mixing", "particles": 100, "trials": 12, "steps": 100,
                  "features": 65, "unit": "cm", "scale": 100.0},
    "mixing900": {"task": "mixing", "particles": 900, "trials": 12, "steps": 100,
                  "features": 65, "unit": "cm", "scale": 100.0},
    "scooping": {"task": "scooping", "particles": 300, "trials": 12, "steps": 65,
                 "features": 65, "unit": "cm", "scale": 100.0},
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", choices=list(PROTOCOLS), default=list(PROTOCOLS))
    p.add_argument("--budgets", nargs="+", choices=list(BUDGETS), default=list(BUDGETS))
    p.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 (default 10)")
    p.add_argument("--trials", type=int, help="override every task's trials per run")
    p.add_argument("--steps", type=int, help="override every task's steps per trial")
    p.add_argument("--features", type=int, help="override every task's M")
    p.add_argument("--particles", type=int, help="override the scenes' particles")
    p.add_argument("--workers", type=int, help="local processes for the scene tasks "
                                               "(default: all cores)")
    p.add_argument("--runs-dir", type=Path, default=RESULTS / "budget_runs")
    p.add_argument("--out", type=Path, default=RESULTS / "budget.json")
    p.add_argument("--collect", action="store_true",
                   help="run nothing: rebuild --out from the runs finished so far")
    args = p.parse_args(argv)
    for name in ("seeds", "trials", "steps", "features", "particles", "workers"):
        v = getattr(args, name)
        if v is not None and v < 1:
            p.error(f"--{name} must be >= 1")
    return args


def protocol(task: str, args: argparse.Namespace) -> dict[str, Any]:
    """``task``'s protocol with the command line's overrides."""
    proto = dict(PROTOCOLS[task])
    for name in ("trials", "steps", "features"):
        if getattr(args, name) is not None:
            proto[name] = getattr(args, name)
    if args.particles is not None and "task" in proto:
        proto["particles"] = args.particles
    return proto


def make_task(proto: dict[str, Any]) -> Any:
    """The Task of a protocol: a scene by name, or the example's task builder."""
    if "task" in proto:
        from csmbrl.loop.tasks import make_task as scene_task

        return scene_task(proto["task"], n_particles=proto["particles"])
    example = runpy.run_path(str(ROOT / "examples" / proto["example"]))
    return example[proto["builder"]]()


def config_for(proto: dict[str, Any], budget: str, seed: int) -> MBRLConfig:
    """The run default at the protocol's sizes with ``budget``'s pmpc.max_evaluations."""
    return MBRLConfig(n_trials=proto["trials"], n_steps=proto["steps"],
                      n_features=proto["features"], seed=seed).override(
                          {"pmpc.max_evaluations": BUDGETS[budget]})


def run_dir(args: argparse.Namespace, task: str, budget: str, seed: int) -> Path:
    return args.runs_dir / task / budget / f"seed_{seed:03d}"


def run_task(task: str, args: argparse.Namespace) -> None:
    """Run (or resume) every unfinished (budget, seed) of ``task``."""
    proto = protocol(task, args)
    todo = [(b, s) for b in args.budgets for s in range(args.seeds)
            if len(completed_trials(run_dir(args, task, b, s))) < proto["trials"]]
    print(f"budget {task}: {len(args.budgets)} budgets x {args.seeds} seeds, "
          f"{proto['trials']} x {proto['steps']} steps, M = {proto['features']}; "
          f"{len(todo)} runs to do", flush=True)
    if not todo:
        return
    if "task" in proto:  # the scenes: one process per run, resumable trial by trial
        specs = [RunSpec(proto["task"], config_for(proto, b, s), str(run_dir(args, task, b, s)),
                         n_particles=proto["particles"], resume=True) for b, s in todo]
        run_sweep(specs, engine="local", workers=args.workers)
        return
    env_task = make_task(proto)  # the gymnasium examples: short runs, in this process
    for b, s in todo:
        t0 = time.perf_counter()
        run_mbrl(env_task, config_for(proto, b, s), out_dir=run_dir(args, task, b, s),
                 resume=True)
        print(f"  {task} {b} seed {s}: {time.perf_counter() - t0:.1f} s "
              f"(load {os.getloadavg()[0]:.2f})", flush=True)


def run_stats(folder: Path, n_trials: int, period_s: float, scale: float) -> dict[str, Any] | None:
    """Per-run errors per trial (mean and last step, times ``scale``) and the trained trials'
    solve times (ms), solves over the period and fallbacks; None while unfinished."""
    if len(completed_trials(folder)) < n_trials:
        return None
    logs = load_trials(folder)[:n_trials]
    solve = np.concatenate([np.asarray(lg["solve_time"], float) for lg in logs[1:]])
    return {"error": [scale * float(np.mean(lg["tracking_error"])) for lg in logs],
            "final": [scale * float(lg["tracking_error"][-1]) for lg in logs],
            "solve_ms_median": 1e3 * float(np.median(solve)),
            "solve_ms_max": 1e3 * float(np.max(solve)),
            "over_period": int(np.sum(solve > period_s)),
            "fallbacks": int(sum(int(np.sum(lg["fallback"])) for lg in logs[1:]))}


def task_row(task: str, args: argparse.Namespace) -> dict[str, Any] | None:
    """The JSON row of ``task`` over the seeds finished under every budget asked for."""
    proto = protocol(task, args)
    period_s = float(make_task(proto).dt)
    stats = {b: [run_stats(run_dir(args, task, b, s), proto["trials"], period_s, proto["scale"])
                 for s in range(args.seeds)] for b in args.budgets}
    seeds = [s for s in range(args.seeds) if all(stats[b][s] is not None for b in args.budgets)]
    if not seeds:
        return None
    row: dict[str, Any] = {"task": task, "seeds": seeds, "period_ms": 1e3 * period_s,
                           "error_unit": proto["unit"],
                           "max_evaluations": {b: BUDGETS[b] for b in args.budgets}}
    for b in args.budgets:
        runs = [stats[b][s] for s in seeds]
        row[f"{b}_error_by_trial"] = np.mean([r["error"] for r in runs], axis=0).tolist()
        row[f"{b}_final_error_by_trial"] = np.mean([r["final"] for r in runs], axis=0).tolist()
        for key in ("solve_ms_median", "solve_ms_max", "over_period", "fallbacks"):
            agg = np.median if key == "solve_ms_median" else (
                np.max if key == "solve_ms_max" else np.sum)
            row.setdefault(key, {})[b] = float(agg([r[key] for r in runs]))
    for other in ("budget8", "converged"):
        if "default" in args.budgets and other in args.budgets and len(seeds) >= 2:
            diff = [stats["default"][s]["error"][-1] - stats[other][s]["error"][-1]
                    for s in seeds]
            mean, ci = mean_ci95(diff)
            row[f"default_minus_{other}_last_trial"] = {"mean": float(mean),
                                                        "ci95": [float(c) for c in ci]}
    row["runs"] = str(args.runs_dir / task)
    return row


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    t0 = time.perf_counter()
    load0 = os.getloadavg()[0]
    if not args.collect:
        for task in args.tasks:
            run_task(task, args)
    rows = [r for r in (task_row(t, args) for t in args.tasks) if r is not None]
    write_json(args.out, {"rows": rows, "budgets": {b: BUDGETS[b] for b in args.budgets},
                          "protocols": {t: protocol(t, args) for t in args.tasks},
                          "environment": environment(), "wall_s": time.perf_counter() - t0,
                          "load_avg_1min_start": load0, "load_avg_1min_end": os.getloadavg()[0]})
    for r in rows:
        print(f"{r['task']:<18} seeds {len(r['seeds']):>2}  period {r['period_ms']:.0f} ms")
        for b in args.budgets:
            err = " ".join(f"{e:.3g}" for e in r[f"{b}_error_by_trial"])
            print(f"  {b:<10} error/trial [{r['error_unit']}] {err}  solve median "
                  f"{r['solve_ms_median'][b]:.1f} max {r['solve_ms_max'][b]:.1f} ms, over "
                  f"period {r['over_period'][b]:.0f}, fallbacks {r['fallbacks'][b]:.0f}")
        for other in ("budget8", "converged"):
            d = r.get(f"default_minus_{other}_last_trial")
            if d is not None:
                print(f"  default minus {other}, last trial: {d['mean']:+.3g} "
                      f"[{d['ci95'][0]:+.3g}, {d['ci95'][1]:+.3g}] {r['error_unit']}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
