"""Benchmark of the pMPC (paper Eq. 10) by solver and build variant, on the problems the closed
loop solves.

Problem sets (``problem_set`` in every row):

- ``closed_loop_2dof`` / ``closed_loop_4dof``: planning problems of real runs of Algorithm 1
  (``csmbrl.run_mbrl``; mixing 2-DoF and scooping 4-DoF, M = 65, H = 3, limits +-0.2,
  contact-safe ln alpha_s = ln alpha_t = 6 and baseline-1). For a step j of trial n the problem
  is exactly what the loop solved for u_{j+1}: the planning state s_hat_{j+1} = f_d(s_j, u_j)
  (logged ``predicted_next``), the references of s_hat_{j+2}..s_hat_{j+H+1}, theta of the model
  refit on trials 1..n-1 (the loop's deterministic refit: a fresh model from the seed and all
  samples), 1/N, and as warm start the plan of the problem before it (solved first, untimed, by
  the same row). Steps are drawn from three stages: the first trained trial (large uncertainty,
  active Ks/Kt), the middle trial, and converged trials (mean tracking error <= 1 mm, where the
  norm loss of Eq. 15 sits at its kink). Runs are made on first use (resumable, ``--runs``).
- ``corner``: the earlier set, one-step-ahead problems of a random-control rollout, whose
  solutions all sit at the bound corner u = +0.2 (a warm solve is one SQP iteration there).

For each problem the reference solution is classified: ``interior`` (no limit active at any
step), ``active_nonlinear`` (a limit of steps 2..H, a nonlinear constraint, active within 1e-6).

Reference row: the straightforward build, MX graph + Ipopt with the exact Hessian, no warm start,
full last step, on the DEFAULT f_d (``model.fd_function()``, whose Jacobian includes d s_next /
d theta). Every other row is built by ``PMPC.from_model``. The problem is non-convex, so a
solution is checked as Ipopt sees it: Ipopt (exact Hessian, tol 1e-8) is started from it with a
barrier parameter of 1e-9 and no push off the bounds (a local Newton method on the KKT
conditions), and the solution is "confirmed" when Ipopt converges without lowering the cost by
more than COST_TOL (1 + |cost|): a KKT point of the same NLP to that accuracy. A row "matches"
when it has no failure and every solution is confirmed. Times are wall clock and the solve's CPU
time on its thread (``cpu_*``), with the load average: the machine is shared.

Usage: ``python benchmarks/solvers.py [--quick] [--out PATH] [--runs DIR]``; measure with
OMP_NUM_THREADS=1.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from csmbrl.control.limits import LimitsConfig
from csmbrl.control.pmpc import PMPC, PMPCConfig
from csmbrl.loop.mbrl import MBRLConfig, run_mbrl
from csmbrl.loop.results import completed_trials, load_trials, read_json
from csmbrl.loop.tasks import Task, mixing_task, scooping_task
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.layout import StateLayout
from csmbrl.provenance import environment

DEFAULT_OUT = Path(__file__).parent / "results" / "solvers.json"
# the loss is in metres (k_s = 1 /m, chordal error weighted by k_o = 1): a cost gap of
# 1e-5 (1 + |cost|) is ~20 um summed over the 3 steps, three orders below the 2 cm tracking target
COST_TOL = 1e-5


def explore(task: Task, n_steps: int, seed: int) -> tuple[np.ndarray, ...]:
    """One rollout of uniformly random controls: mu (N, D), u (N, U), mu_next (N, D), refs."""
    layout = StateLayout(task.n_joints)
    rng = np.random.default_rng(seed)
    env = task.make_env(n_steps)
    lo, hi = LimitsConfig(u_min=task.u_min, u_max=task.u_max).base_limits(task.n_joints)
    try:
        obs, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
        mus, us, nxt, refs = [], [], [], []
        for j in range(n_steps):
            mu = layout.from_angles(*task.observe(obs))
            u = rng.uniform(lo, hi)
            obs, _, terminated, truncated, _ = env.step(u.astype(env.action_space.dtype))
            mus.append(mu)
            us.append(u)
            nxt.append(layout.from_angles(*task.observe(obs)))
            refs.append(task.reference(env, (j + 1) * task.dt))
            if terminated or truncated:
                break
        # references of the H steps after the last one
        refs += [task.reference(env, (len(refs) + k + 1) * task.dt) for k in range(4)]
    finally:
        env.close()
    return np.array(mus), np.array(us), np.array(nxt), np.array(refs)


class Problem(NamedTuple):
    """One planning problem: state (2D,), refs (H, R), theta (P,), 1/N, the setting's limits,
    and the problem before it (s_plan, refs, n_inv) whose plan is the warm start, or None."""

    s_plan: np.ndarray
    refs: np.ndarray
    theta: np.ndarray
    n_inv: float
    setting: str
    stage: str
    prev: tuple[np.ndarray, np.ndarray, float] | None


PROBLEM_SETS = ("closed_loop_2dof", "closed_loop_4dof", "corner")
SETTINGS = {"contact-safe(6,6)": ("contact-safe", 6.0, 6.0), "baseline-1": ("baseline-1",
                                                                          None, None)}


def limits_of(setting: str, task: Task) -> LimitsConfig:
    name, ls, lt = SETTINGS[setting]
    return MBRLConfig(setting=name, ln_alpha_s=ls, ln_alpha_t=lt,
                      measure="paper").limits_config(task.u_min, task.u_max)


def corner_problems(task: Task, n_train: int, n_problems: int, seed: int, horizon: int = 3,
                    features: int = 65) -> tuple[DynamicsModel, list[Problem]]:
    """Trained model and the one-step-ahead problems of a random-control rollout (``corner``)."""
    layout = StateLayout(task.n_joints)
    S, U, S1, _ = explore(task, n_train, seed)
    model = DynamicsModel(layout, n_features=features, seed=seed, include_noise=False).fit(S, U, S1)
    mu, u, _, refs = explore(task, n_problems, seed + 1)
    theta = model.parameters()
    fd = model.fd_function()
    out: list[Problem] = []
    for j in range(mu.shape[0]):
        s = np.concatenate([mu[j], np.zeros(layout.D)])
        s_plan = np.asarray(fd(s, u[j], theta)).ravel()
        prev = None if not out else (out[-1].s_plan, out[-1].refs, 0.0)
        out.append(Problem(s_plan, refs[j + 1:j + 1 + horizon], theta, 0.0,
                           "contact-safe(6,6)", "corner", prev))
    return model, out


def closed_loop_runs(task: Task, runs: Path, trials: int, steps: int, seed: int,
                     features: int = 65) -> list[Path]:
    """Run folders of Algorithm 1 (both settings): finished ones are used as they are (their
    config.json says how they were run), others are made or resumed here."""
    out = []
    for setting, (name, ls, lt) in SETTINGS.items():
        folder = runs / task.name / setting.replace("(", "_").replace(",", "_").rstrip(")")
        if (folder / "config.json").exists() and len(completed_trials(folder)) >= trials:
            out.append(folder)  # a finished run (e.g. of benchmarks/closed_loop.py): reused
            continue
        cfg = MBRLConfig(n_trials=trials, n_steps=steps, n_features=features, seed=seed,
                         setting=name, ln_alpha_s=ls, ln_alpha_t=lt, measure="paper")
        t0 = time.perf_counter()
        run_mbrl(task, cfg, out_dir=folder, resume=(folder / "config.json").exists())
        print(f"  run {folder}: {time.perf_counter() - t0:.0f} s (load {os.getloadavg()[0]:.1f})",
              flush=True)
        out.append(folder)
    return out


def _planned(task: Task, env: Any, log: Any, j: int, n_prev: int,
             horizon: int) -> tuple[np.ndarray, np.ndarray, float]:
    """What the loop solved for u_{j+1} (csmbrl.loop.mbrl): s_hat_{j+1}, the references of
    s_hat_{j+2}..s_hat_{j+H+1}, and 1/N with N the samples before u_{j+1} is applied."""
    refs = np.vstack([task.reference(env, (j + 2 + h) * task.dt) for h in range(horizon)])
    return log["predicted_next"][j], refs, 1.0 / max(n_prev + j + 1, 1)


def closed_loop_problems(task: Task, folders: list[Path], per_stage: int, seed: int,
                         horizon: int = 3) -> tuple[DynamicsModel, list[Problem]]:
    """Problems of the runs in ``folders`` (module docstring), ``per_stage`` per stage and run."""
    rng = np.random.default_rng(seed)
    layout = StateLayout(task.n_joints)
    env = task.make_env(10)
    probs: list[Problem] = []
    template = None
    try:
        for folder in folders:
            cfg = MBRLConfig.from_dict(read_json(folder / "config.json"))  # flat or nested
            setting = next(k for k, v in SETTINGS.items() if v[0] == cfg.setting)
            logs = load_trials(folder, range(cfg.n_trials))
            err = [float(np.mean(lg["tracking_error"])) for lg in logs]
            late = [i for i in range(1, len(logs)) if err[i] <= 1e-3][-2:]
            # (stage, trial, number of steps drawn): converged trials share per_stage steps
            picks = [("early", 1, per_stage), ("middle", max(1, len(logs) // 2), per_stage)]
            picks += [("converged", n, per_stage // len(late)) for n in late] if late else \
                [("late", len(logs) - 1, per_stage)]  # no trial reached 1 mm: labelled so
            for stage, n, k in picks:
                D = layout.D
                S = np.vstack([lg["state"][:, :D] for lg in logs[:n]])
                U = np.vstack([lg["control"] for lg in logs[:n]])
                S1 = np.vstack([lg["observed_next"][:, :D] for lg in logs[:n]])
                # the loop's refit (csmbrl.loop.mbrl): a fresh model from the seed, its variance
                # option
                model = DynamicsModel(layout, n_features=cfg.n_features, seed=cfg.seed,
                                      targets=cfg.model.targets,
                                      include_noise=cfg.model.include_noise).fit(S, U, S1)
                template = template or model
                theta = model.parameters()
                L = logs[n].n_steps
                steps = np.sort(rng.choice(np.arange(1, L - 1), size=min(k, L - 2),
                                           replace=False))
                for j in steps:
                    s_plan, refs, n_inv = _planned(task, env, logs[n], int(j), S.shape[0],
                                                   horizon)
                    probs.append(Problem(s_plan, refs, theta, n_inv, setting, stage,
                                         _planned(task, env, logs[n], int(j) - 1, S.shape[0],
                                                  horizon)))
    finally:
        env.close()
    assert template is not None
    return template, probs


def _solve(pm: PMPC, pr: Problem, warm: bool) -> Any:
    pm.reset()
    if warm and pr.prev is not None:
        pm.solve(pr.prev[0], pr.prev[1], pr.theta, n_inv=pr.prev[2])
    return pm.solve(pr.s_plan, pr.refs, pr.theta, n_inv=pr.n_inv)


def run_row(model: DynamicsModel, task: Task, probs: list[Problem], solver: str, variant: str,
            straightforward: bool = False,
            options: dict[str, Any] | None = None) -> dict[str, Any]:
    options = options or {}
    settings: dict[str, Any] = {"max_cpu_time": 60.0, "warm_start": not straightforward,
                                "prune_last_step": not straightforward}
    cfg = PMPCConfig(solver=solver, variant=variant, **{**settings, **options})
    t0 = time.perf_counter()
    pms = {}
    for setting in sorted({pr.setting for pr in probs}):
        limits = limits_of(setting, task)
        if straightforward:
            pms[setting] = PMPC(model.fd_function(), task.loss, limits, cfg)
        else:
            pms[setting] = PMPC.from_model(model, task.loss, limits, cfg,
                                           loss_hessian=task.loss_hessian)
    build_s = time.perf_counter() - t0
    times, cpus, iters, costs, u0s, plans, fails, results = [], [], [], [], [], [], 0, []
    accepted = 0  # plans used without convergence (PMPCConfig.accept_iterate)
    for pr in probs:
        res = _solve(pms[pr.setting], pr, cfg.warm_start)
        times.append(res.solve_time_s * 1e3)
        cpus.append(res.solve_cpu_s * 1e3)
        iters.append(res.iterations)
        costs.append(res.cost)
        u0s.append(res.u0)
        plans.append(res.u)
        results.append(res)
        fails += int(res.fallback is not None or not res.success)
        accepted += int(res.success and not res.converged)
    t, c = np.array(times), np.array(cpus)
    stages = np.array([pr.stage for pr in probs])
    by_stage = {st: {"n": int(np.sum(stages == st)),
                     "median_ms": float(np.median(t[stages == st])),
                     "p99_ms": float(np.percentile(t[stages == st], 99)),
                     "max_ms": float(t[stages == st].max()),
                     "cpu_median_ms": float(np.median(c[stages == st])),
                     "iterations_median": float(np.median(np.array(iters)[stages == st])),
                     "not_converged": int(sum(not r.converged for r, s_ in zip(results, stages,
                                                                              strict=True)
                                              if s_ == st))}
                for st in sorted(set(stages.tolist()))}
    return {"solver": solver, "variant": variant, "options": options,
            # the budget in force (options {} means PMPCConfig's default of the day)
            "max_evaluations": cfg.max_evaluations,
            "straightforward": straightforward,
            "f_d": "exact" if straightforward else "theta_derivatives=False",
            "build_s": build_s, "median_ms": float(np.median(t)),
            "p99_ms": float(np.percentile(t, 99)), "max_ms": float(t.max()),
            "cpu_median_ms": float(np.median(c)), "cpu_p99_ms": float(np.percentile(c, 99)),
            "cpu_max_ms": float(c.max()),
            "iterations_median": float(np.median(iters)), "iterations_max": int(max(iters)),
            "first_solve_ms": float(t[0]), "failures": fails,
            "accepted_iterates": accepted, "by_stage": by_stage,
            "n_problems": len(probs), "mean_cost": float(np.mean(costs)),
            "load_average_1min": os.getloadavg()[0],
            "_costs": np.array(costs), "_u0": np.array(u0s), "_plans": plans,
            "_results": results}


def activity(task: Task, probs: list[Problem], ref: dict[str, Any]) -> dict[str, Any]:
    """Per stage: shares of problems whose reference solution is interior / has an active
    nonlinear limit (steps 2..H) / an active step-1 bound, within 1e-6."""
    out: dict[str, Any] = {}
    for stage in sorted({pr.stage for pr in probs}):
        idx = [i for i, pr in enumerate(probs) if pr.stage == stage]
        inner, nonlin, first = 0, 0, 0
        for i in idx:
            r = ref["_results"][i]
            act = (np.abs(r.u - r.u_min) <= 1e-6) | (np.abs(r.u_max - r.u) <= 1e-6)
            inner += int(not act.any())
            nonlin += int(act[1:].any())
            first += int(act[0].any())
        out[stage] = {"n": len(idx), "interior_share": inner / len(idx),
                      "active_nonlinear_share": nonlin / len(idx),
                      "active_step1_bound_share": first / len(idx)}
    return out


def confirm(model: DynamicsModel, task: Task, probs: list[Problem],
            rows: list[dict[str, Any]]) -> None:
    """Start Ipopt (exact Hessian, tol 1e-8) from each row's solutions (module docstring)."""
    local = {"mu_init": 1e-9, "bound_push": 1e-12, "bound_frac": 1e-12,
             "warm_start_bound_push": 1e-12, "warm_start_mult_bound_push": 1e-12,
             "warm_start_slack_bound_push": 1e-12}
    checkers = {st: PMPC(model.fd_function(), task.loss, limits_of(st, task),
                         PMPCConfig(solver="ipopt", tol=1e-8, warm_start=True, max_cpu_time=60.0,
                                    solver_options={"ipopt": local}))
                for st in {pr.setting for pr in probs}}
    for r in rows:
        gains, moves = [], []
        for pr, u, c in zip(probs, r["_plans"], r["_costs"], strict=True):
            checker = checkers[pr.setting]
            checker.reset()
            res = checker.solve(pr.s_plan, pr.refs, pr.theta, n_inv=pr.n_inv, u_init=u)
            ok = res.success and np.isfinite(c)
            gains.append((c - res.cost) / (1 + abs(c)) if ok else np.inf)
            moves.append(float(np.max(np.abs(res.u - u))) if ok else np.inf)
        gains_arr = np.array(gains)
        r["confirmed"] = int(np.sum(gains_arr <= COST_TOL))
        for st, rec in r["by_stage"].items():
            rec["confirmed"] = int(sum(g <= COST_TOL for g, pr in zip(gains, probs, strict=True)
                                       if pr.stage == st))
        r["max_relative_gain_by_ipopt"] = float(np.max(gains_arr))
        r["max_move_by_ipopt"] = float(np.max(moves))


def compare(rows: list[dict[str, Any]], ref: dict[str, Any]) -> None:
    for r in rows:
        excess = r["_costs"] - ref["_costs"]
        r["ratio_to_reference"] = r["median_ms"] / ref["median_ms"]
        r["max_cost_excess"] = float(np.max(excess))
        r["max_abs_cost_diff"] = float(np.max(np.abs(excess)))
        r["max_abs_u0_diff"] = float(np.max(np.abs(r["_u0"] - ref["_u0"])))
        tol = COST_TOL * (1 + np.abs(ref["_costs"]))
        r["not_worse_than_reference"] = int(np.sum(excess <= tol))
        r["matches_reference"] = bool(r["failures"] == 0 and r["confirmed"] == r["n_problems"])


def table(title: str, rows: list[dict[str, Any]]) -> None:
    print(f"\n{title} (load {os.getloadavg()[0]:.1f})")
    print(f"{'solver':12s} {'variant':31s} {'build s':>8s} {'median ms':>10s} {'p99 ms':>8s} "
          f"{'cpu med':>8s} {'cpu p99':>8s} {'first':>7s} {'iters':>6s} {'max':>4s} "
          f"{'fails':>5s} {'mean cost':>10s} "
          f"{'ratio':>6s} {'<=ref':>5s} {'confirmed':>9s} match")
    for r in rows:
        name = r["variant"] + ("*" if r["straightforward"] else "")
        if "tol" in r["options"]:
            name += f" tol={r['options']['tol']:g}"
        if "cost_scale" in r["options"]:
            name += f" c={r['options']['cost_scale']:g}"
        if r["options"].get("warm_start") is False:
            name += " cold"
        if "max_evaluations" in r["options"]:
            name += f" evals={r['options']['max_evaluations']}"
        n = r["n_problems"]
        print(f"{r['solver']:12s} {name:31s} {r['build_s']:8.1f} {r['median_ms']:10.1f} "
              f"{r['p99_ms']:8.1f} {r['cpu_median_ms']:8.1f} {r['cpu_p99_ms']:8.1f} "
              f"{r['first_solve_ms']:7.1f} {r['iterations_median']:6.1f} "
              f"{r['iterations_max']:4d} {r['failures']:5d} "
              f"{r['mean_cost']:10.5f} {r['ratio_to_reference']:6.3f} "
              f"{r['not_worse_than_reference']:2d}/{n:<2d} {r['confirmed']:5d}/{n:<3d} "
              f"{'yes' if r['matches_reference'] else 'no'}")
    print("(* = reference: straightforward MX + Ipopt exact Hessian, no warm start, default f_d; "
          "other rows: PMPC.from_model, theta-free f_d; first: the first (cold) solve; <=ref: "
          "cost not above the reference's; confirmed: Ipopt started there finds no lower cost)")


Grid = list[tuple[str, str, dict[str, Any]]]


def bench(task: Task, model: DynamicsModel, probs: list[Problem], grid: Grid,
          problem_set: str) -> dict[str, Any]:
    ref = run_row(model, task, probs, "ipopt", "MX", straightforward=True)
    rows = [ref] + [run_row(model, task, probs, s, v, options=o) for s, v, o in grid]
    confirm(model, task, probs, rows)
    compare(rows, ref)
    act = activity(task, probs, ref)
    matching = [r for r in rows if r["matches_reference"]]
    best = min(matching, key=lambda r: r["median_ms"]) if matching else None
    for r in rows:
        r["problem_set"] = problem_set
        for key in ("_costs", "_u0", "_plans", "_results"):
            r.pop(key)
    stages = {st: sum(pr.stage == st for pr in probs) for st in sorted({p.stage for p in probs})}
    return {"task": task.name, "problem_set": problem_set, "n_joints": task.n_joints,
            "M": int(model.config.n_features),
            "H": 3, "settings": sorted({pr.setting for pr in probs}),
            "n_problems": len(probs), "problems_by_stage": stages, "activity": act,
            "rows": rows,
            "best_row": None if best is None else f"{best['solver']}:{best['variant']}",
            "best_median_ms": None if best is None else best["median_ms"],
            "best_p99_ms": None if best is None else best["p99_ms"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer problems and rows")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output path")
    ap.add_argument("--runs", type=Path, default=Path("runs/solvers"),
                    help="folder of the closed-loop runs the problems are drawn from")
    ap.add_argument("--n-particles", type=int, default=100, help="particles in the bowl")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--features", type=int, default=65, help="M (the paper's: 65)")
    ap.add_argument("--sets", nargs="+", default=list(PROBLEM_SETS), choices=list(PROBLEM_SETS),
                    help="problem sets to run; the rows of the others are kept from --out")
    args = ap.parse_args()
    if args.n_particles < 1:
        ap.error("--n-particles must be >= 1")
    logging.basicConfig(level=logging.ERROR)
    if os.environ.get("OMP_NUM_THREADS") != "1":
        print("note: set OMP_NUM_THREADS=1 for one-core timings")
    # the previous recommendation: BFGS SQP at KKT tolerance 1e-4 with objective scale c = 100
    scaled = {"tol": 1e-4, "cost_scale": 100.0}
    if args.quick:
        grid: Grid = [("sqp-gn", "MX", {}), ("sqp-gn", "MX", {"max_evaluations": None}),
                      ("ipopt-gn", "MX", {}), ("ipopt", "MX", {}), ("sqp-qpoases", "MX", scaled)]
        grid4: Grid = [("sqp-gn", "MX", {}), ("ipopt-gn", "MX", {})]
        n_train, n_corner = 50, 6
        runs2, runs4, per_stage2, per_stage4 = (3, 40), (3, 30), 4, 2
    else:
        # each row costs a KKT confirmation by Ipopt per problem: the solvers a user picks
        # sqp-gn with max_evaluations=None: run to convergence (the default stops at its
        # real-time budget of 2 evaluations and uses the improved iterate; 8: the default
        # before 20 Dec 2026)
        grid = [("sqp-gn", "MX", {}), ("sqp-gn", "MX", {"max_evaluations": 8}),
                ("sqp-gn", "MX", {"max_evaluations": None}),
                ("sqp-gn", "MX", {"warm_start": False}), ("ipopt-gn", "MX", {}),
                ("ipopt", "MX", {}), ("sqp-qpoases", "MX", scaled)]
        # the 4-DoF arm's lin costs ~5 ms: the compiled variant and the hard budget (no
        # extra_evaluations) beside the default
        grid4 = [("sqp-gn", "MX", {}), ("sqp-gn", "MX", {"max_evaluations": 8}),
                 ("sqp-gn", "compiled", {}),
                 ("sqp-gn", "MX", {"extra_evaluations": 0}),
                 ("sqp-gn", "MX", {"max_evaluations": None}),
                 ("ipopt-gn", "MX", {}), ("ipopt", "MX", {})]
        n_train, n_corner = 200, 20
        # 2 settings x (early + middle + converged) x per_stage: >= 200 / >= 60 problems
        runs2, runs4, per_stage2, per_stage4 = (12, 100), (6, 65), 34, 10
    t0 = time.perf_counter()
    old = json.loads(args.out.read_text()) if args.out.exists() else {}
    sets = [{**meta, "rows": [r for r in old.get("rows", []) if r.get("problem_set") == name]}
            for name, meta in old.get("problem_sets", {}).items() if name not in args.sets]
    mixing = mixing_task(args.n_particles)
    scooping = scooping_task(args.n_particles)
    for task, (trials, steps), per_stage, g, name in (
            (mixing, runs2, per_stage2, grid, "closed_loop_2dof"),
            (scooping, runs4, per_stage4, grid4, "closed_loop_4dof")):
        if name not in args.sets:
            continue
        print(f"{name}: runs of Algorithm 1 ({trials} x {steps} steps, M = 65)", flush=True)
        folders = closed_loop_runs(task, args.runs, trials, steps, args.seed, args.features)
        model, probs = closed_loop_problems(task, folders, per_stage, args.seed)
        sets.append(bench(task, model, probs, g, name))
        table(f"{name}: {len(probs)} problems {sets[-1]['problems_by_stage']}", sets[-1]["rows"])
        print("activity by stage:", json.dumps(sets[-1]["activity"]), flush=True)
    if "corner" in args.sets:
        model, probs = corner_problems(mixing, n_train, n_corner, args.seed,
                                       features=args.features)
        sets.append(bench(mixing, model, probs, grid, "corner"))
        table(f"corner (random-control rollout): {len(probs)} problems", sets[-1]["rows"])
    result = {
        "rows": [r for st in sets for r in st["rows"]],
        "problem_sets": {st["problem_set"]: {k: v for k, v in st.items() if k != "rows"}
                         for st in sets},
        "target_median_ms": 5.0, "target_p99_ms": 20.0,
        "quick": args.quick, "n_particles": args.n_particles,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "machine": platform.platform(), "processor": platform.processor() or platform.machine(),
        "wall_s": time.perf_counter() - t0,
        # other jobs share the CPU: 1, 5, 15 min load averages at the end of the run
        "load_average": list(os.getloadavg()),
        "environment": environment(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=_json))
    print(f"wrote {args.out} ({result['wall_s']:.0f} s)")


def _json(x: Any) -> Any:
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


if __name__ == "__main__":
    main()
