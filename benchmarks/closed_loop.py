"""The pMPC in the closed loop: solver configurations side by side in Algorithm 1, same seeds.

Each configuration runs the MBRL loop (``csmbrl.run_mbrl``) on the mixing task at the paper's
model size (M = 65, H = 3, limits +-0.2, contact-safe ln alpha_s = ln alpha_t = 6 and baseline-1)
with every solve under a wall-clock budget of one control period (``time_budget_s = dt`` =
0.1 s: a solve that would overrun it brakes and is counted as a fallback; ``--budget none``
lifts it, for runs on a loaded machine). It reports, per
configuration, setting and trial, what the loop really solved: the solve time median / p99 /
max, solver iterations, fallbacks, non-converged solves, the tracking error and the top-5% stick
force, and pooled over the trained trials (trial >= 2; trial 1 applies random controls).
Configurations: ``sqp-gn`` (csmbrl's Gauss-Newton SQP, the ``PMPCConfig()`` default, with its
real-time budget of 2 evaluations: real-time iteration), ``sqp-gn-budget4`` /
``sqp-gn-budget8`` (budgets of 4 and 8; 8 was the default before 20 Dec 2026),
``sqp-gn-uncapped`` (no budget), ``ipopt-gn`` (Ipopt with the same Gauss-Newton Hessian),
``ipopt-gn-compiled`` (the same with its linearisation compiled by gcc -O3: Ipopt's real-time
configuration, docs/pmpc.md; needs a C compiler), ``ipopt-gn-rti`` (that build as a real-time
iteration, at most 4 Ipopt iterations), ``sqp-gn-native`` / ``ipopt-gn-rti-native`` (the
default and Ipopt's real-time iteration on f_d as hand-structured C, csmbrl.control.fd_native),
optionally ``ipopt`` (the paper's Ipopt with the exact Hessian; about 0.5 s a solve at M = 65,
so over the budget on most steps).

Same seeds, same scene: the configurations differ only by the solver, so tracking error and force
are compared per (setting, seed, trial) pair: mean difference and its 95% interval (t over the
pairs). Runs are resumable (each run folder under ``--runs``), the JSON is rewritten after each
run, and the 1-minute load average is recorded beside every run (the machine is shared: absolute
times inflate with load; the configurations of one seed run back to back).

``--task scooping`` runs the same on the 4-DoF scooping task (65 steps of 0.2 s, 300 particles,
its control period as the budget; `closed_loop_4dof.json`, with the top-5% joint torque beside
the force).

Machine speed: the shared machine's speed varies by up to ~50 % over hours (the default's median
at 100 particles was 3.4 ms in one evening run and 5.3 ms in another of the same code, both
alone). Each run records ``probe_ms`` beside its load: the median wall time of one fixed solve
(:func:`machine_probe`), so solve times of files measured at different times can be compared
through their ratio to it.

Usage: ``python benchmarks/closed_loop.py [--quick] [--task mixing|scooping] [--out PATH]
[--seeds N] [--configs ...]`` (``--quick``: 4 trials x 50 (scooping 30) steps, 1 seed; full:
12 trials x 100 (scooping 65) steps, 2 seeds; mixing 100 particles by default, where the stick
tracks to 0.02 cm and warm solves converge in 2 evaluations: the paper's 900 particles
(``--particles 900``) hold it 0.5-1 cm off and its solves need 3-5 iterations, docs/pmpc.md).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import time
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from csmbrl.control.pmpc import PMPC, PMPCConfig
from csmbrl.control.solvers import SOLVERS
from csmbrl.loop.mbrl import MBRLConfig, run_mbrl
from csmbrl.loop.results import load_trials, top_fraction_mean
from csmbrl.loop.tasks import make_task
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.layout import StateLayout
from csmbrl.provenance import environment

DEFAULT_OUT = Path(__file__).parent / "results" / "closed_loop.json"
#: configuration name -> PMPCConfig fields (the rest at their defaults)
CONFIGS: dict[str, dict[str, Any]] = {
    "sqp-gn": {"solver": "sqp-gn"},
    # the same solver without its evaluation budget (it runs to convergence unless the
    # control-period deadline stops it): what the default's real-time budget changes
    "sqp-gn-uncapped": {"solver": "sqp-gn", "max_evaluations": None},
    # the default before step 1 came from per-solve constants (csmbrl.model.first_step): the same
    # numbers to round-off, each evaluation of step 1 linearised in full
    "sqp-gn-full-step1": {"solver": "sqp-gn", "first_step_constants_after": None},
    "ipopt-gn": {"solver": "ipopt-gn"},
    # the same with lin (and its first-step parts) in C, behind the same caching callback,
    # built with -O3 (the same iterates as -O2, ~10 % less CPU; PMPCConfig.compile_flags)
    "ipopt-gn-compiled": {"solver": "ipopt-gn", "variant": "compiled", "compile_flags": ("-O3",)},
    # the same as a real-time iteration, as the default: at most 4 Ipopt iterations per control
    # step from the shifted plan, the iterate then used under PMPCConfig.accept_iterate. On the
    # 120 2-DoF problems of the 900-particle runs, interleaved: CPU median 0.61 of the converged
    # build's, cost above its optimum 2.2e-3 at the 90th percentile (3 iterations: 0.50, 6.0e-3;
    # 5: 0.72, 8.5e-4), where the default's one Gauss-Newton step is 1.1e-2 above (docs/pmpc.md)
    "ipopt-gn-rti": {"solver": "ipopt-gn", "variant": "compiled", "compile_flags": ("-O3",),
                     "max_iter": 4},
    # the same with a hard budget: a refused 4-iteration iterate brakes instead of running on
    # (PMPCConfig.extra_solver_runs = 0, the behaviour before 22 Dec 2026)
    "ipopt-gn-rti-hard": {"solver": "ipopt-gn", "variant": "compiled", "compile_flags": ("-O3",),
                          "max_iter": 4, "extra_solver_runs": 0},
    "ipopt": {"solver": "ipopt"},
    # larger real-time budgets than the default's 2 (the default before it, 8): at most that
    # many evaluations per control step (the next step goes on from the shifted plan)
    "sqp-gn-budget4": {"solver": "sqp-gn", "max_evaluations": 4},
    "sqp-gn-budget8": {"solver": "sqp-gn", "max_evaluations": 8},
    # the default with f_d and its linearisation as hand-structured C (csmbrl.control.fd_native,
    # PMPCConfig.native_fd): the same plans to round-off
    "sqp-gn-native": {"solver": "sqp-gn", "native_fd": True},
    # Ipopt's real-time iteration on the same native f_d (the MX variant: the NLP's f_d calls
    # are the compiled C, its linearisation the fused native one)
    "ipopt-gn-rti-native": {"solver": "ipopt-gn", "native_fd": True, "max_iter": 4},
}
#: per task: defaults of --particles, --trials, --steps (full, quick) and the output file. The
#: scooping run is the paper's protocol (65 steps of 0.2 s) on fewer trials than its 40, with
#: 300 particles as benchmarks/paper_scooping.py
TASKS: dict[str, dict[str, Any]] = {
    "mixing": {"particles": 100, "trials": (12, 4), "steps": (100, 50), "out": DEFAULT_OUT,
               "runs": Path("runs/closed_loop")},
    "scooping": {"particles": 300, "trials": (12, 4), "steps": (65, 30),
                 "out": DEFAULT_OUT.with_name("closed_loop_4dof.json"),
                 "runs": Path("runs/closed_loop_scooping")},
}
KEPT_START = "(start kept)"  # the status suffix of a solve that kept its warm start
SETTINGS = {"contact-safe(6,6)": {"setting": "contact-safe", "ln_alpha_s": 6.0,
                                  "ln_alpha_t": 6.0, "measure": "paper"},
            "baseline-1": {"setting": "baseline-1", "ln_alpha_s": None, "ln_alpha_t": None}}
# Student t quantile t_{0.975, n-1} for small n (scipy-free); n >= 31 uses the normal 1.96
_T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306,
         9: 2.262, 10: 2.228, 15: 2.131, 20: 2.086, 30: 2.042}


def _t975(dof: int) -> float:
    keys = [k for k in sorted(_T975) if k >= dof]
    return _T975[keys[0]] if keys else 1.96


def _ci95(x: np.ndarray) -> list[float]:
    """Mean +- t_{0.975} s / sqrt(n) of paired differences x (n,)."""
    x = np.asarray(x, float)
    if x.size < 2:
        return [float("nan"), float("nan")]
    h = _t975(x.size - 1) * float(np.std(x, ddof=1)) / np.sqrt(x.size)
    return [float(x.mean() - h), float(x.mean() + h)]


# solves not timed before each probe: the first after a run or a build is 1.5-2x slower (cold
# caches; measured 9.1 ms against 5.2-5.3 ms for the next ones)
_PROBE_WARMUP = 5


@lru_cache(maxsize=1)
def _probe_problem() -> tuple[PMPC, np.ndarray, np.ndarray, np.ndarray, float]:
    """The probe's fixed problem: the mixing arm (2-DoF, M = 65, H = 3, contact-safe (6, 6)),
    a model fitted on 200 transitions of a fixed synthetic system (seed 0), the planning state
    at mid-range with a small variance, and the references of the task's first steps."""
    task = make_task("mixing", n_particles=1)
    layout = StateLayout(task.n_joints)
    rng = np.random.default_rng(0)
    q = rng.uniform(-1.0, 1.0, (200, 2))
    dq = rng.uniform(-0.5, 0.5, (200, 2))
    u = rng.uniform(-0.2, 0.2, (200, 2))
    # a damped double integrator with a weak coupling: smooth, so the fit is well posed
    dq1 = 0.9 * dq + u + 0.05 * np.sin(q[:, ::-1])
    q1 = q + task.dt * dq1
    model = DynamicsModel(layout, n_features=65, seed=0, include_noise=False).fit(
        layout.from_angles(q, dq), u, layout.from_angles(q1, dq1))
    limits = MBRLConfig(**SETTINGS["contact-safe(6,6)"]).limits_config(task.u_min, task.u_max)
    pm = PMPC.from_model(model, task.loss, limits, PMPCConfig(),
                         loss_hessian=task.loss_hessian)
    mu = layout.from_angles(np.array([0.3, -0.4]), np.array([0.1, 0.05]))
    s0 = np.concatenate([mu, np.full(layout.D, 1e-4)])
    env = task.make_env(10)
    try:
        refs = np.vstack([task.reference(env, (k + 2) * task.dt) for k in range(3)])
    finally:
        env.close()
    return pm, s0, refs, model.parameters(), 1.0 / 200


def machine_probe(repeats: int = 40) -> float:
    """Median wall time (ms) of one fixed solve, the ``PMPCConfig()`` default from a cold start
    on :func:`_probe_problem` (built once per process), over ``repeats`` solves: the speed of
    the machine at that moment, in the units of the solve times."""
    pm, s0, refs, theta, n_inv = _probe_problem()
    times = []
    for k in range(_PROBE_WARMUP + repeats):
        pm.reset()
        res = pm.solve(s0, refs, theta, n_inv=n_inv)
        if res.fallback is not None:  # it would time the fallback, not a solve
            raise RuntimeError(f"the machine probe's solve failed: {res.status}")
        if k >= _PROBE_WARMUP:
            times.append(res.solve_time_s * 1e3)
    return float(np.median(times))


def run_one(config: str, setting: str, seed: int, args: argparse.Namespace,
            runs: Path) -> dict[str, Any]:
    """One MBRL run (resumed if its folder holds finished trials); per-trial statistics."""
    task = make_task(args.task, n_particles=args.particles)
    budget = task.dt if args.budget == "dt" else (None if args.budget == "none"
                                                  else float(args.budget))
    cfg = MBRLConfig(n_trials=args.trials, n_steps=args.steps, n_features=args.features,
                     seed=seed, time_budget_s=budget, **SETTINGS[setting])
    cfg = cfg.override({f"pmpc.{k}": v for k, v in CONFIGS[config].items()})
    # accepted iterates of a solve stopped by its budget (PMPCConfig.accept_iterate): used,
    # but not converged
    limit = SOLVERS[cfg.pmpc.solver].limit_status
    out = runs / config / setting.replace("(", "_").replace(",", "_").rstrip(")") / f"seed{seed}"
    probe0 = machine_probe()
    t0 = time.perf_counter()
    load0 = os.getloadavg()[0]
    run_mbrl(task, cfg, out_dir=out, resume=(out / "config.json").exists())
    wall = time.perf_counter() - t0
    trials = []
    for log in load_trials(out, range(args.trials)):
        a = log.arrays
        solved = a["solver_status"] != "random"
        ms = a["solve_time"][solved] * 1e3
        cpu = a["solve_cpu_time"][solved] * 1e3
        kept = np.char.endswith(a["solver_status"][solved].astype(str), KEPT_START)
        trials.append({
            "trial": log.trial + 1, "solved_steps": int(solved.sum()),
            "solve_ms_median": float(np.median(ms)) if ms.size else None,
            "solve_ms_p99": float(np.percentile(ms, 99)) if ms.size else None,
            "solve_ms_max": float(ms.max()) if ms.size else None,
            "iterations_median": float(np.median(a["iterations"][solved])) if ms.size else None,
            "iterations_max": int(a["iterations"][solved].max()) if ms.size else None,
            "fallbacks": int(a["fallback"][solved].sum()),
            "not_converged": int((~a["success"][solved]).sum()
                                 + np.isin(a["solver_status"][solved], limit).sum()
                                 + kept.sum()),
            "accepted_iterates": int((a["success"][solved] & ~a["fallback"][solved] &
                                      np.isin(a["solver_status"][solved], limit)).sum()),
            # a stopped Ipopt whose iterate lost to its start used the start (csmbrl.control.pmpc)
            "kept_starts": int(kept.sum()),
            "statuses": sorted({str(s) for s in a["solver_status"][solved]}),
            "error_cm": float(np.mean(a["tracking_error"]) * 100),
            "top5_force_n": top_fraction_mean(a["contact_force"], 0.05),
            # scooping: the largest |joint torque| over the joints (N m, net of gravity
            # compensation), as benchmarks/paper_scooping.py
            **({"top5_torque_nm": top_fraction_mean(np.abs(a["joint_torque"]).max(axis=1),
                                                     0.05)} if "joint_torque" in a else {}),
            "solve_cpu_ms_median": float(np.median(cpu)) if ms.size else None,
            "solve_cpu_ms_p99": float(np.percentile(cpu, 99)) if ms.size else None,
            "_solve_ms": ms.tolist(), "_solve_cpu_ms": cpu.tolist(),
        })
    return {"config": config, "setting": setting, "seed": seed, "wall_s": wall,
            "load_avg_1min_start": load0, "load_avg_1min_end": os.getloadavg()[0],
            # the machine's speed before and after the run (machine_probe)
            "probe_ms_start": probe0, "probe_ms_end": machine_probe(), "trials": trials}


def summarize(runs: list[dict[str, Any]], configs: list[str], default: str,
              period_ms: float = 100.0) -> dict[str, Any]:
    """Per configuration: pooled solve statistics of the trained trials, per-setting series,
    and paired differences against ``default``; ``period_ms``: the control period."""
    out: dict[str, Any] = {}
    for c in configs:
        mine = [r for r in runs if r["config"] == c]
        if not mine:
            continue
        trained = [t for r in mine for t in r["trials"] if t["trial"] >= 2]
        ms = np.concatenate([np.array(t["_solve_ms"]) for t in trained]) if trained else None
        cpu = np.concatenate([np.array(t["_solve_cpu_ms"]) for t in trained]) if trained \
            else np.zeros(0)
        by_setting = {}
        for s in SETTINGS:
            rs = [r for r in mine if r["setting"] == s]
            if not rs:
                continue
            n = min(len(r["trials"]) for r in rs)
            by_setting[s] = {
                "error_by_trial_cm": [float(np.mean([r["trials"][k]["error_cm"] for r in rs]))
                                      for k in range(n)],
                "top5_force_by_trial_n": [float(np.mean([r["trials"][k]["top5_force_n"]
                                                         for r in rs])) for k in range(n)],
                # trial 1 applies random controls: no solve (None)
                "solve_ms_median_by_trial": [
                    None if rs[0]["trials"][k]["solve_ms_median"] is None else
                    float(np.median([r["trials"][k]["solve_ms_median"] for r in rs]))
                    for k in range(n)],
                "fallbacks_by_trial": [int(sum(r["trials"][k]["fallbacks"] for r in rs))
                                       for k in range(n)],
            }
            if all("top5_torque_nm" in t for r in rs for t in r["trials"]):
                by_setting[s]["top5_torque_by_trial_nm"] = [
                    float(np.mean([r["trials"][k]["top5_torque_nm"] for r in rs]))
                    for k in range(n)]
        main = by_setting.get("contact-safe(6,6)") or next(iter(by_setting.values()))
        probes = [r[k] for r in mine for k in ("probe_ms_start", "probe_ms_end") if k in r]
        probe = float(np.median(probes)) if probes else None
        out[c] = {
            "solver": CONFIGS[c]["solver"],
            "solve_ms_median": float(np.median(ms)) if ms is not None and ms.size else None,
            "solve_ms_p99": float(np.percentile(ms, 99)) if ms is not None and ms.size else None,
            "solve_ms_max": float(ms.max()) if ms is not None and ms.size else None,
            "n_solves_trained": int(ms.size) if ms is not None else 0,
            # the machine's speed during this configuration's runs (machine_probe), and the
            # median in its units: comparable across files measured at other times
            "probe_ms_median": probe,
            "solve_median_over_probe": (float(np.median(ms)) / probe
                                        if probe and ms is not None and ms.size else None),
            # the solve's own work on its thread: what the wall time would be on a quiet core
            "solve_cpu_ms_median": float(np.median(cpu)) if cpu.size else None,
            "solve_cpu_ms_p99": float(np.percentile(cpu, 99)) if cpu.size else None,
            "solve_cpu_ms_max": float(cpu.max()) if cpu.size else None,
            "iterations_median": float(np.median([t["iterations_median"] for t in trained])),
            "iterations_max": int(max(t["iterations_max"] for t in trained)),
            "fallbacks_trained": int(sum(t["fallbacks"] for t in trained)),
            "not_converged_trained": int(sum(t["not_converged"] for t in trained)),
            "kept_starts_trained": int(sum(t.get("kept_starts", 0) for t in trained)),
            "accepted_iterates_trained": int(sum(t.get("accepted_iterates", 0)
                                                 for t in trained)),
            "over_control_period": int(np.sum(ms >= period_ms)) if ms is not None else 0,
            "error_by_trial_cm": main["error_by_trial_cm"],
            "top5_force_by_trial_n": main["top5_force_by_trial_n"],
            "by_setting": by_setting,
            "is_default": c == default,
        }
    # same (setting, seed, trial): paired differences against the default
    for c in out:
        if c == default:
            continue
        diffs: dict[str, list[float]] = {"error_cm": [], "top5_force_n": []}
        for r in runs:
            if r["config"] != c:
                continue
            twin = [q for q in runs if q["config"] == default and q["setting"] == r["setting"]
                    and q["seed"] == r["seed"]]
            if not twin:
                continue
            for a, b in zip(twin[0]["trials"], r["trials"], strict=False):
                if a["trial"] >= 2:
                    for key in ("error_cm", "top5_force_n", "top5_torque_nm"):
                        if key in a and key in b:
                            diffs.setdefault(key, []).append(a[key] - b[key])
        out[c]["default_minus_this"] = {
            key: {"mean": float(np.mean(v)) if v else None, "ci95": _ci95(np.array(v)),
                  "n_pairs": len(v)} for key, v in diffs.items()}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--task", choices=list(TASKS), default="mixing",
                    help="mixing (2-DoF, the default) or scooping (4-DoF)")
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON (default benchmarks/results/closed_loop.json; scooping: "
                         "closed_loop_4dof.json)")
    ap.add_argument("--runs", type=Path, default=None,
                    help="run folders (default runs/closed_loop[_scooping])")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--configs", nargs="+", default=["sqp-gn", "ipopt-gn"],
                    choices=sorted(CONFIGS))
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--particles", type=int, default=None,
                    help="particles (default mixing 100, scooping 300)")
    ap.add_argument("--features", type=int, default=65)
    ap.add_argument("--trials", type=int, default=None)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--budget", default="dt",
                    help="wall-clock budget per solve: 'dt' (the control period, default), "
                         "seconds, or 'none' (no deadline: bit-reproducible on a loaded machine)")
    args = ap.parse_args()
    task_defaults = TASKS[args.task]
    args.trials = args.trials or task_defaults["trials"][bool(args.quick)]
    args.steps = args.steps or task_defaults["steps"][bool(args.quick)]
    args.particles = args.particles or task_defaults["particles"]
    args.out = args.out or task_defaults["out"]
    args.runs = args.runs or task_defaults["runs"]
    seeds = range(args.seeds or (1 if args.quick else 2))
    logging.basicConfig(level=logging.WARNING)
    default = next(c for c, v in CONFIGS.items() if v["solver"] == PMPCConfig().solver)
    runs: list[dict[str, Any]] = []
    period_ms = make_task(args.task, n_particles=1).dt * 1e3
    protocol = {"task": args.task, "particles": args.particles, "features": args.features,
                "trials": args.trials, "steps": args.steps, "seeds": len(seeds),
                "horizon": 3, "u_max": 0.2, "time_budget": args.budget,
                "settings": args.settings}
    for seed in seeds:
        for setting in args.settings:
            for config in args.configs:
                r = run_one(config, setting, seed, args, args.runs)
                runs.append(r)
                last = r["trials"][-1]
                print(f"{config:9s} {setting:18s} seed {seed}: trial {last['trial']} "
                      f"solve median {last['solve_ms_median']:.1f} ms p99 "
                      f"{last['solve_ms_p99']:.1f} max {last['solve_ms_max']:.1f}, "
                      f"fallbacks {sum(t['fallbacks'] for t in r['trials'][1:])}, error "
                      f"{last['error_cm']:.2f} cm, top-5% force {last['top5_force_n']:.2f} N "
                      f"({r['wall_s']:.0f} s, load {r['load_avg_1min_end']:.1f})", flush=True)
                result = {"benchmark": "closed_loop", "protocol": protocol, "default": default,
                          "configs": summarize(runs, args.configs, default, period_ms),
                          "runs": [{k: v for k, v in r.items() if k != "trials"} |
                                   {"trials": [{k: v for k, v in t.items()
                                                if not k.startswith("_")}
                                               for t in r["trials"]]} for r in runs],
                          "probe": machine_probe.__doc__.split(":")[0].strip() + " "
                                   "(closed_loop.machine_probe)",
                          "machine": platform.platform(), "cpu_count": os.cpu_count(),
                          "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
                          "environment": environment()}
                args.out.parent.mkdir(parents=True, exist_ok=True)
                tmp = args.out.with_suffix(".tmp")
                tmp.write_text(json.dumps(result, indent=1))
                os.replace(tmp, args.out)
    print(f"\n{'config':10s} {'median ms':>9s} {'p99 ms':>8s} {'max ms':>8s} {'cpu med':>8s} "
          f"{'cpu p99':>8s} {'iters':>6s} {'fallbacks':>9s} {'>=period':>8s}  error by trial (cm)")
    for c, v in summarize(runs, args.configs, default, period_ms).items():
        print(f"{c:10s} {v['solve_ms_median']:9.2f} {v['solve_ms_p99']:8.2f} "
              f"{v['solve_ms_max']:8.2f} {v['solve_cpu_ms_median']:8.2f} "
              f"{v['solve_cpu_ms_p99']:8.2f} {v['iterations_median']:6.1f} "
              f"{v['fallbacks_trained']:9d} {v['over_control_period']:8d}  "
              + " ".join(f"{e:.2f}" for e in v["error_by_trial_cm"]))
    print(f"default: {default}; written {args.out}")


if __name__ == "__main__":
    main()
