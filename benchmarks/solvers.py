"""Benchmark of the pMPC (paper Eq. 10) by solver and build variant, at the paper's defaults.

Problem: the 2-DoF mixing task, M = 65 frequencies per output, H = 3, D = 6, U = 2, limits at
ln alpha_s = ln alpha_t = 6 (the paper's best setting). The model is trained on exploration data
of ``csmbrl/Mixing-v0`` (uniformly random controls inside the base limits); the problems are the
one-step-ahead planning states of a second exploration rollout, s_hat_{j+1} = f_d([mu_j; 0], u_j)
(so they carry one step of predicted variance), with the env's references, solved in sequence so
that warm starts act as in the closed loop. Every row solves the same problems.

Reference row: the straightforward build, MX graph + Ipopt with the exact Hessian, no warm start,
full last step, on the DEFAULT f_d (``model.fd_function()``, whose Jacobian includes d s_next /
d theta). Every other row is built by ``PMPC.from_model``: the theta-free f_d
(``fd_function(theta_derivatives=False)``, Jacobian in (s, u) only), so the ratio to the
reference shows the whole gain. The confirmation below also runs on the default f_d, independent
of the theta-free one. The problem is non-convex (several local minima; warm starts from the
shifted plan and different solvers reach different ones), so a solution is checked as Ipopt sees
it: Ipopt (exact Hessian, tol 1e-8) is started from it with a barrier parameter of 1e-9 and no push
off the bounds, so that it acts as a local Newton method on the KKT conditions (with its default
mu_init = 0.1 it leaves bang-bang solutions for the opposite corner, another local minimum), and
the solution is "confirmed" when Ipopt converges without lowering the cost by more than
COST_TOL (1 + |cost|), i.e. it is a KKT point of the same NLP to that accuracy. A row
"matches" when it has no failure and every solution is confirmed. ``best_median_ms`` /
``best_p99_ms`` are those of the fastest matching row. Each row also reports its cost against
the reference on the same problems.
The 4-DoF scooping problem (``csmbrl/Scooping-v0``, D = 12, U = 4) is run on a subset of rows.

Usage: ``python benchmarks/solvers.py [--quick] [--out PATH]``; measure with OMP_NUM_THREADS=1.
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
from typing import Any

import numpy as np

from csmbrl.dynamics import DynamicsModel, StateLayout
from csmbrl.limits import LimitsConfig
from csmbrl.pmpc import PMPC, PMPCConfig
from csmbrl.solvers import available_solvers
from csmbrl.tasks import Task, mixing_task, scooping_task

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


def problems(task: Task, n_train: int, n_problems: int, seed: int, horizon: int = 3
             ) -> tuple[DynamicsModel, list[tuple[np.ndarray, np.ndarray]]]:
    """Trained model and (s_plan, refs (H, R)) one-step-ahead planning problems."""
    layout = StateLayout(task.n_joints)
    S, U, S1, _ = explore(task, n_train, seed)
    model = DynamicsModel(layout, n_features=65, seed=seed).fit(S, U, S1)
    mu, u, _, refs = explore(task, n_problems, seed + 1)
    theta = model.parameters()
    fd = model.fd_function()
    out = []
    for j in range(mu.shape[0]):
        s = np.concatenate([mu[j], np.zeros(layout.D)])
        s_plan = np.asarray(fd(s, u[j], theta)).ravel()
        out.append((s_plan, refs[j + 1:j + 1 + horizon]))
    return model, out


def run_row(model: DynamicsModel, task: Task, probs: list, solver: str, variant: str,
            limits: LimitsConfig, straightforward: bool = False,
            options: dict[str, Any] | None = None) -> dict[str, Any]:
    options = options or {}
    settings: dict[str, Any] = {"max_cpu_time": 60.0, "warm_start": not straightforward,
                                "prune_last_step": not straightforward}
    cfg = PMPCConfig(solver=solver, variant=variant, **{**settings, **options})
    t0 = time.perf_counter()
    if straightforward:
        pm = PMPC(model.fd_function(), task.loss, limits, cfg)
    else:
        pm = PMPC.from_model(model, task.loss, limits, cfg)
    build_s = time.perf_counter() - t0
    theta = model.parameters()
    times, iters, costs, u0s, plans, fails = [], [], [], [], [], 0
    for s_plan, refs in probs:
        res = pm.solve(s_plan, refs, theta)
        times.append(res.solve_time_s * 1e3)
        iters.append(res.iterations)
        costs.append(res.cost)
        u0s.append(res.u0)
        plans.append(res.u)
        fails += int(res.fallback is not None or not res.success)
    t = np.array(times)
    return {"solver": solver, "variant": variant, "options": options,
            "straightforward": straightforward,
            "f_d": "exact" if straightforward else "theta_derivatives=False",
            "build_s": build_s, "median_ms": float(np.median(t)),
            "p99_ms": float(np.percentile(t, 99)), "max_ms": float(t.max()),
            "iterations_median": float(np.median(iters)), "iterations_max": int(max(iters)),
            "first_solve_ms": float(t[0]), "failures": fails,
            "n_problems": len(probs), "mean_cost": float(np.mean(costs)),
            "_costs": np.array(costs), "_u0": np.array(u0s), "_plans": plans}


def confirm(model: DynamicsModel, task: Task, probs: list, limits: LimitsConfig,
            rows: list[dict[str, Any]]) -> None:
    """Start Ipopt (exact Hessian, tol 1e-8) from each row's solutions (module docstring)."""
    local = {"mu_init": 1e-9, "bound_push": 1e-12, "bound_frac": 1e-12,
             "warm_start_bound_push": 1e-12, "warm_start_mult_bound_push": 1e-12,
             "warm_start_slack_bound_push": 1e-12}
    checker = PMPC(model.fd_function(), task.loss, limits,
                   PMPCConfig(solver="ipopt", tol=1e-8, warm_start=True, max_cpu_time=60.0,
                              solver_options={"ipopt": local}))
    theta = model.parameters()
    for r in rows:
        gains, moves = [], []
        for (s_plan, refs), u, c in zip(probs, r["_plans"], r["_costs"], strict=True):
            checker.reset()
            res = checker.solve(s_plan, refs, theta, u_init=u)
            ok = res.success and np.isfinite(c)
            gains.append((c - res.cost) / (1 + abs(c)) if ok else np.inf)
            moves.append(float(np.max(np.abs(res.u - u))) if ok else np.inf)
        gains_arr = np.array(gains)
        r["confirmed"] = int(np.sum(gains_arr <= COST_TOL))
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
    print(f"\n{title}")
    print(f"{'solver':12s} {'variant':31s} {'build s':>8s} {'median ms':>10s} {'p99 ms':>8s} "
          f"{'first':>7s} {'iters':>6s} {'max':>4s} {'fails':>5s} {'mean cost':>10s} "
          f"{'ratio':>6s} {'<=ref':>5s} {'confirmed':>9s} match")
    for r in rows:
        name = r["variant"] + ("*" if r["straightforward"] else "")
        if "tol" in r["options"]:
            name += f" tol={r['options']['tol']:g}"
        if "cost_scale" in r["options"]:
            name += f" c={r['options']['cost_scale']:g}"
        if r["options"].get("warm_start") is False:
            name += " cold"
        n = r["n_problems"]
        print(f"{r['solver']:12s} {name:31s} {r['build_s']:8.1f} {r['median_ms']:10.1f} "
              f"{r['p99_ms']:8.1f} {r['first_solve_ms']:7.1f} {r['iterations_median']:6.1f} "
              f"{r['iterations_max']:4d} {r['failures']:5d} "
              f"{r['mean_cost']:10.5f} {r['ratio_to_reference']:6.3f} "
              f"{r['not_worse_than_reference']:2d}/{n:<2d} {r['confirmed']:5d}/{n:<3d} "
              f"{'yes' if r['matches_reference'] else 'no'}")
    print("(* = reference: straightforward MX + Ipopt exact Hessian, no warm start, default f_d; "
          "other rows: PMPC.from_model, theta-free f_d; first: the first (cold) solve; <=ref: "
          "cost not above the reference's; confirmed: Ipopt started there finds no lower cost)")


Grid = list[tuple[str, str, dict[str, Any]]]


def bench(task: Task, n_train: int, n_problems: int, grid: Grid, seed: int) -> dict[str, Any]:
    limits = LimitsConfig.from_log(6.0, 6.0, u_min=task.u_min, u_max=task.u_max)
    t0 = time.perf_counter()
    model, probs = problems(task, n_train, n_problems, seed)
    data_s = time.perf_counter() - t0
    ref = run_row(model, task, probs, "ipopt", "MX", limits, straightforward=True)
    rows = [ref] + [run_row(model, task, probs, s, v, limits, options=o) for s, v, o in grid]
    confirm(model, task, probs, limits, rows)
    compare(rows, ref)
    matching = [r for r in rows if r["matches_reference"]]
    best = min(matching, key=lambda r: r["median_ms"]) if matching else None
    for r in rows:
        for key in ("_costs", "_u0", "_plans"):
            r.pop(key)
    return {"task": task.name, "n_joints": task.n_joints, "M": 65, "H": 3,
            "ln_alpha_s": 6.0, "ln_alpha_t": 6.0, "n_train_samples": n_train,
            "n_problems": len(probs), "data_s": data_s, "rows": rows,
            "best_row": None if best is None else f"{best['solver']}:{best['variant']}",
            "best_median_ms": None if best is None else best["median_ms"],
            "best_p99_ms": None if best is None else best["p99_ms"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer problems and rows (< 2 min)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output path")
    ap.add_argument("--n-particles", type=int, default=100, help="particles in the bowl")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.n_particles < 1:
        ap.error("--n-particles must be >= 1")
    logging.basicConfig(level=logging.ERROR)
    if os.environ.get("OMP_NUM_THREADS") != "1":
        print("note: set OMP_NUM_THREADS=1 for one-core timings")
    solvers = available_solvers()
    fast = {"tol": 1e-4}  # KKT tolerance of the fast rows; checked by the confirmation
    # objective scale c = 100 ~ 1 / curvature of the metre-scale loss in u (PMPCConfig):
    # the BFGS Hessian starts at the identity, so unscaled SQP crawls to the optimum
    scaled = {"tol": 1e-4, "cost_scale": 100.0}
    if args.quick:
        grid: Grid = [(s, "MX", {}) for s in solvers if s != "ipopt"]
        grid += [("sqp-qrqp", "MX", fast), ("sqp-qrqp", "compiled", fast),
                 ("sqp-qpoases", "MX", scaled)]
        grid4: Grid = [("sqp-qrqp", "MX", fast), ("sqp-qpoases", "MX", scaled)]
        n_train, n_prob, n_prob4 = 50, 6, 2
    else:
        # left out: the SX build of Ipopt's exact Hessian (a flat scalar graph of f_d's second
        # derivatives takes seconds per evaluation) and its compiled build (C of the exact
        # Hessian of the whole NLP: gcc time out of proportion to a benchmark)
        grid = [(s, v, {}) for v in ("MX", "SX", "compiled") for s in solvers
                if not (v != "MX" and s == "ipopt")]
        grid += [(s, v, fast) for s in solvers if s.startswith("sqp") for v in ("MX", "compiled")]
        grid += [(s, "MX", scaled) for s in solvers if s.startswith("sqp")]
        grid += [("sqp-qpoases", "MX", {"cost_scale": 100.0}),
                 ("sqp-qpoases", "compiled", scaled),
                 ("sqp-qpoases", "MX", dict(scaled, warm_start=False))]
        grid4 = [("ipopt-lbfgs", "MX", {}), ("sqp-qrqp", "MX", {}), ("sqp-qrqp", "MX", fast),
                 ("sqp-qrqp", "compiled", fast), ("sqp-qpoases", "MX", fast),
                 ("sqp-qpoases", "MX", scaled)]
        n_train, n_prob, n_prob4 = 200, 20, 6
    t0 = time.perf_counter()
    two = bench(mixing_task(args.n_particles), n_train, n_prob, grid, args.seed)
    table(f"2-DoF mixing, M=65, H=3, {two['n_problems']} problems", two["rows"])
    four = bench(scooping_task(args.n_particles), n_train, n_prob4, grid4, args.seed)
    table(f"4-DoF scooping, M=65, H=3, {four['n_problems']} problems", four["rows"])
    result = {
        "rows": two["rows"], "best_row": two["best_row"],
        "best_median_ms": two["best_median_ms"], "best_p99_ms": two["best_p99_ms"],
        "target_median_ms": 5.0, "target_p99_ms": 20.0,
        "problem": {k: v for k, v in two.items() if k not in ("rows",)},
        "four_dof": four, "quick": args.quick, "n_particles": args.n_particles,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "machine": platform.platform(), "processor": platform.processor() or platform.machine(),
        "wall_s": time.perf_counter() - t0,
        # other jobs share the CPU: 1, 5, 15 min load averages at the end of the run
        "load_average": list(os.getloadavg()),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=_json))
    bm = result["best_median_ms"]
    print(f"\nbest matching row {result['best_row']}: median {bm:.1f} ms, p99 "
          f"{result['best_p99_ms']:.1f} ms (target 5 / 20 ms)" if bm is not None else
          "\nno row matches the reference")
    print(f"wrote {args.out} ({result['wall_s']:.0f} s)")


def _json(x: Any) -> Any:
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


if __name__ == "__main__":
    main()
