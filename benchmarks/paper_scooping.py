"""The paper's scooping study (Sec. V-B, Figs. 11-12) in simulation: baseline-1 against
contact-safe (ln alpha_s, ln alpha_t) = (5, 5) and (6, 6) on ``csmbrl/Scooping-v0``.

Default, the paper's protocol: 40 trials x 65 steps x 0.2 s, M = 65, 5 seeds, the scene's 300
particles. ``--quick`` is a laptop size (see QUICK); ``--measure prior`` the unit-free
uncertainty measure of the limits (LimitsConfig.measure, docs/model.md). Runs go to local processes
(``--workers``) or to a running cluster (``--address`` / ``--engine``, docs/mbrl.md); each run
writes its trials under ``--runs-dir`` and rerunning the same command resumes. After each run
its trials are replayed (csmbrl.loop.replay.scooping_outcomes, in the worker) for the scene outcomes
a trial file does not keep: particles transferred and spilled, joint torques, and images of the
bowls at the start and end of the last trial of seed 0.

The pMPC is the default (``PMPCConfig``: "sqp-gn") but, by default here, without its
real-time evaluation budget (``--max-evaluations none``, solved to convergence as the paper's
Ipopt): on the 4-DoF arm the budget of 8 linearisations (the default then) stopped most
solves of the first trained trials at an iterate that violates the uncertainty-dependent
limits, and the pMPC then braked instead (measured before PMPCConfig.iterate_violation_tol
existed: 8 of 8 trained steps of ``--step-cost 8 --max-evaluations 8``, 16 of 30 steps of trial
3; with it, 0 of 8, so the budget may do now, untested over a whole study; docs/mbrl.md).
The committed study ran with none.

A run whose scene becomes unstable (``csmbrl.envs.SimulationUnstableError``: MuJoCo's
bad-acceleration warning, seen in baseline-1 runs when the spoon is driven into the pile at
full range) loses only the trial in progress: with ``--retry-unstable K`` (default 3) it is
resumed from its trial files up to K times per invocation (a resumed trial is not the lost
one: its first plan starts cold), and every loss is recorded in the run's ``unstable.json``
and the JSON's ``unstable_by_seed``.

A trial is a **successful scoop** when at least ``csmbrl.loop.replay.SCOOP_MIN_PARTICLES`` (3)
particles lie in the target bowl at its end (``particles_transferred``).

Writes ``--out`` (default ``benchmarks/results/paper_scooping[_quick].json``): setting name ->
:func:`csmbrl.studies.study.scooping_statistics` (``scoops_by_trial``, ``spilled_by_trial``,
``top5_torque_by_trial_nm``, ``error_by_trial_cm``, ``n_seeds``, ``n_scoops``, ... with
``*_ci95``) plus ``protocol`` and timing with the load average; ``<out>.md`` (the table of the
paper's statements against ours) and figures in ``--figures-dir``: the per-trial torque band
per joint (like Fig. 12), particles spilled per setting, and the rendered bowls.

    python benchmarks/paper_scooping.py --quick --workers 2
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from csmbrl.loop.results import find_runs, read_json, write_json
from csmbrl.provenance import environment
from csmbrl.studies.study import mean_ci95, scooping_findings_table, scooping_statistics

SETTINGS = ["baseline-1", "contact-safe:5:5", "contact-safe:6:6"]
FULL: dict[str, Any] = {"seeds": 5, "trials": 40, "steps": 65, "particles": 300,
                        "features": 65}
QUICK: dict[str, Any] = {"seeds": 2, "trials": 2, "steps": 65, "particles": 100,
                         "features": 30}
DT_S = 0.2  # scooping step interval (paper Sec. V-B)
ENGINES = ("auto", "local", "ray", "dask")  # csmbrl.studies.sweep.ENGINES
JOINTS = ("base_yaw", "shoulder", "elbow", "wrist")


def _max_evaluations(text: str) -> int | None:
    from csmbrl.studies.sweep import parse_max_evaluations  # the run path's imports, when used

    return parse_max_evaluations(text)


def pmpc_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The study's changes to the default pMPC (MBRLConfig.override keys)."""
    return {"pmpc.max_evaluations": args.max_evaluations}


def base_config(proto: dict[str, Any], args: argparse.Namespace) -> Any:
    """The MBRLConfig every run starts from (its setting and seed added by
    csmbrl.studies.sweep.sweep_specs): the protocol's sizes, the pMPC overrides, the measure."""
    from csmbrl.loop.mbrl import MBRLConfig

    return MBRLConfig(n_trials=proto["trials"], n_steps=proto["steps"],
                      n_features=proto["features"]).override(
                          {**pmpc_overrides(args), "limits.measure": args.measure})


UNSTABLE_FILE = "unstable.json"  # per run folder: the trials lost to an unstable scene


def run_retrying(spec: Any, retries: int) -> dict[str, Any]:
    """csmbrl.studies.sweep.run_job, resumed from the trial files after a SimulationUnstableError
    (at most ``retries`` times); each loss is appended to ``<run>/unstable.json``."""
    from csmbrl.envs import SimulationUnstableError
    from csmbrl.loop.results import completed_trials
    from csmbrl.studies.sweep import run_job

    path = Path(spec.out_dir) / UNSTABLE_FILE
    for attempt in range(retries + 1):
        try:
            return run_job(spec)
        except SimulationUnstableError as exc:
            lost = {"trial": len(completed_trials(spec.out_dir)) + 1, "error": str(exc),
                    "attempt": attempt}
            crashes = read_json(path)["lost"] if path.exists() else []
            write_json(path, {"lost": [*crashes, lost]})
            print(f"{spec.out_dir}: trial {lost['trial']} lost to an unstable scene ({exc})",
                  flush=True)
            if attempt == retries:
                raise
    raise AssertionError("unreachable")


def run_all(specs: list[Any], args: argparse.Namespace) -> list[dict[str, Any]]:
    """The runs on local processes with :func:`run_retrying`, or on a cluster (no retry)."""
    if args.address is not None or args.engine in ("ray", "dask"):
        from csmbrl.studies.sweep import run_sweep

        return run_sweep(specs, engine=args.engine, address=args.address, workers=args.workers)
    import concurrent.futures as cf
    import multiprocessing

    n = min(args.workers or os.cpu_count() or 1, len(specs))
    if n == 1:
        return [run_retrying(spec, args.retry_unstable) for spec in specs]
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=n, mp_context=ctx) as pool:
        futures = [pool.submit(run_retrying, spec, args.retry_unstable) for spec in specs]
        results = []
        for fut in cf.as_completed(futures):
            res = fut.result()
            print(f"finished {res['setting_name']} seed {res['seed']}", flush=True)
            results.append(res)
    return results


def unstable_by_seed(runs_dir: Path) -> dict[str, dict[str, int]]:
    """setting name -> {seed: trials lost to an unstable scene} from the runs' unstable.json."""
    out: dict[str, dict[str, int]] = {}
    for run in find_runs(runs_dir):
        cfg = read_json(run / "config.json")
        path = run / UNSTABLE_FILE
        n = len(read_json(path)["lost"]) if path.exists() else 0
        out.setdefault(cfg.get("setting_name", "?"), {})[str(cfg.get("seed", -1))] = n
    return out


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="laptop size (QUICK)")
    p.add_argument("--out", help="JSON (default benchmarks/results/paper_scooping[_quick].json)")
    p.add_argument("--runs-dir", help="per-run folders (default runs/paper_scooping_...)")
    p.add_argument("--figures-dir", help="figures (default: <out> without .json + _figures)")
    p.add_argument("--settings", nargs="+", default=SETTINGS)
    p.add_argument("--seeds", type=int, help="number of seeds 0..N-1")
    p.add_argument("--trials", type=int, help="override the trials per run")
    p.add_argument("--workers", type=int, help="local processes (default: all cores)")
    p.add_argument("--engine", choices=ENGINES, default="auto")
    p.add_argument("--address", help="Dask tcp://, Ray ray:// or (with --engine ray) HOST:PORT")
    p.add_argument("--max-evaluations", type=_max_evaluations, default=None, metavar="N|none",
                   help="pmpc.max_evaluations of every run (default none: solve to "
                        "convergence within pmpc.max_iter; the PMPCConfig default is 8)")
    p.add_argument("--measure", choices=("paper", "prior"), default="paper",
                   help="r of the contact-safe settings (LimitsConfig.measure): paper "
                        "||Sigma_p||_2 (default), prior RMS of Sigma_p / Sigma_p^0 (docs/model.md)")
    p.add_argument("--retry-unstable", type=int, default=3, metavar="K",
                   help="resume a run whose scene became unstable up to K times (default 3)")
    p.add_argument("--step-cost", type=int, metavar="STEPS",
                   help="only measure the per-step cost at the protocol's sizes (STEPS steps) "
                        "and write <out>_step_cost.json with the study's time estimate")
    p.add_argument("--report-only", action="store_true",
                   help="rebuild JSON, table and figures from --runs-dir without running")
    args = p.parse_args(argv)
    for name in ("seeds", "trials", "workers"):
        v = getattr(args, name)
        if v is not None and v < 1:
            p.error(f"--{name} must be >= 1")
    if args.retry_unstable < 0:
        p.error("--retry-unstable must be >= 0")
    if args.out is None:
        args.out = f"benchmarks/results/paper_scooping{'_quick' if args.quick else ''}.json"
    if args.figures_dir is None:
        args.figures_dir = str(Path(args.out).with_suffix("")) + "_figures"
    if args.runs_dir is None:
        args.runs_dir = f"runs/paper_scooping_{'quick' if args.quick else 'full'}"
    return args


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    return path


def _band(ax: Any, per_seed: np.ndarray, label: str) -> None:
    t = np.arange(1, per_seed.shape[1] + 1)
    mean, ci = mean_ci95(per_seed)
    ax.plot(t, mean, marker="o", ms=3, label=label)
    if per_seed.shape[0] > 1:
        ax.fill_between(t, ci[:, 0], ci[:, 1], alpha=0.25)


def figures(stats: dict[str, Any], runs_dir: Path, out_dir: Path) -> list[Path]:
    """Torque band per joint, particles spilled per setting, rendered bowls (PNG)."""
    paths = []
    fig = Figure(figsize=(10, 6))
    axes = fig.subplots(2, 2, sharex=True).ravel()
    for name, r in stats.items():
        tau = np.asarray(r["per_seed"]["top5_torque_by_joint_nm"])  # (S, T, k)
        for j, ax in enumerate(axes[:tau.shape[2]]):
            _band(ax, tau[:, :, j], name)
    for j, ax in enumerate(axes):
        ax.set_title(f"joint {j + 1} ({JOINTS[j]})")
        ax.set_ylabel("top-5% |torque| [N m]")
        ax.set_xlabel("trial")
    axes[0].legend(fontsize=7)
    fig.suptitle("joint torque net of gravity compensation, mean and 95% band over seeds")
    paths.append(_save(fig, out_dir / "torque_band.png"))

    fig = Figure(figsize=(10, 3.5))
    ax1, ax2 = fig.subplots(1, 2)
    for i, (name, r) in enumerate(stats.items()):
        spilled = np.asarray(r["per_seed"]["spilled"])
        _band(ax1, spilled, name)
        tot = spilled.sum(axis=1)
        ax2.bar(i, tot.mean(), alpha=0.5)
        ax2.plot(np.full(tot.size, i), tot, "k.", ms=5)
        if tot.size > 1:
            lo, hi = r["spilled_total_ci95"]
            ax2.errorbar(i, tot.mean(), yerr=[[tot.mean() - lo], [hi - tot.mean()]],
                         color="k", capsize=4)
    ax1.set_xlabel("trial")
    ax1.set_ylabel("particles spilled in the trial")
    ax1.legend(fontsize=7)
    ax2.set_xticks(range(len(stats)), [n.replace("(", "\n(") for n in stats], fontsize=7)
    ax2.set_ylabel("spilled over all trials")
    paths.append(_save(fig, out_dir / "spilled.png"))

    renders = []
    for run in find_runs(runs_dir):
        name = read_json(run / "config.json").get("setting_name")
        if name in stats and (run / "render_end.png").exists():
            renders.append((name, run))
    if renders:
        from PIL import Image

        fig = Figure(figsize=(8, 3 * len(renders)))
        axes = fig.subplots(len(renders), 2, squeeze=False)
        for (name, run), row in zip(sorted(renders), axes, strict=True):
            trial = len(read_json(run / "outcomes.json")["trials"])
            for ax, which in zip(row, ("start", "end"), strict=True):
                ax.imshow(np.asarray(Image.open(run / f"render_{which}.png")))
                ax.set_title(f"{name}, {run.name}: {which} of trial {trial}", fontsize=8)
                ax.axis("off")
        paths.append(_save(fig, out_dir / "bowls.png"))
    return paths


def report(args: argparse.Namespace, proto: dict[str, Any], extra: dict[str, Any]) -> None:
    runs_dir, out = Path(args.runs_dir), Path(args.out)
    stats = scooping_statistics(runs_dir, n_trials=proto["trials"])
    if not stats:
        raise SystemExit(f"no finished scooping runs with {proto['trials']} trials in {runs_dir}")
    unstable, env = unstable_by_seed(runs_dir), environment()
    for name, rec in stats.items():
        rec["environment"] = env  # of this session; each run folder's environment.json: its own
        rec["unstable_by_seed"] = unstable.get(name, {})
        rec["protocol"] = {k: proto[k] for k in ("particles", "features", "trials", "steps",
                                                  "seeds", "quick")} | {"dt_s": DT_S}
        rec.update(extra)
    write_json(out, stats)
    head = (f"{'QUICK protocol (not the paper sizes)' if proto['quick'] else 'Paper protocol'}"
            f": {proto['particles']} particles, M = {proto['features']}, {proto['trials']} "
            f"trials x {proto['steps']} steps x {DT_S} s, {proto['seeds']} seeds; `{out}`")
    table = head + "\n\n" + scooping_findings_table(stats) + "\n"
    out.with_suffix(".md").write_text(table)
    for name, r in stats.items():
        print(f"{name:<32} seeds {r['n_seeds']}  scoops {r['n_scoops']:.2f} "
              f"{np.round(r['n_scoops_ci95'], 2).tolist()}  spilled {r['spilled_total']:.1f}  "
              f"top-5% torque {r['top5_torque_nm']:.3f} N m  error/trial "
              f"{np.round(r['error_by_trial_cm'], 2).tolist()} cm")
    print(table)
    for path in figures(stats, runs_dir, Path(args.figures_dir)):
        print(f"figure {path}")
    print(f"wrote {out}")


def step_cost(args: argparse.Namespace, proto: dict[str, Any], task_name: str,
              n_runs: int) -> None:
    """Measure the per-step cost (csmbrl.studies.study.measure_step_cost, contact-safe (5, 5))
    at the protocol's particles and M, and write it with the study's time estimate."""
    import tempfile

    from csmbrl.loop.mbrl import MBRLConfig
    from csmbrl.loop.tasks import make_task
    from csmbrl.studies.study import measure_step_cost, study_time_estimate

    task = make_task(task_name, n_particles=proto["particles"])
    cfg = MBRLConfig(n_features=proto["features"], setting="contact-safe", ln_alpha_s=5.0,
                     ln_alpha_t=5.0).override(
                         {**pmpc_overrides(args), "limits.measure": args.measure})
    with tempfile.TemporaryDirectory() as tmp:
        cost = measure_step_cost(task, cfg, args.step_cost, tmp)
    cores = args.workers or os.cpu_count() or 1
    est = study_time_estimate(cost, n_runs, proto["trials"], proto["steps"], cores)
    # the after-run replay (csmbrl.loop.replay) steps the scene once more per step
    replay_h = n_runs * proto["trials"] * proto["steps"] * cost["sim_step_cpu_s"] / 3600.0
    est |= {"replay_cpu_hours": replay_h, "cpu_hours_with_replay": est["cpu_hours"] + replay_h,
            "wall_hours_with_replay": (est["cpu_hours"] + replay_h)
            / max(1, min(cores, n_runs))}
    rec = {"protocol": proto, "n_runs": n_runs, "cores": cores, "step_cost": cost,
           "estimate": est, "pmpc": pmpc_overrides(args), "solver": cfg.pmpc.solver,
           "command": "python benchmarks/paper_scooping.py " + " ".join(sys.argv[1:]),
           "environment": environment()}
    path = Path(str(Path(args.out).with_suffix("")) + "_step_cost.json")
    write_json(path, rec)
    print(json.dumps(rec, indent=1))
    print(f"wrote {path}")


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    proto = dict(QUICK if args.quick else FULL)
    for key in ("seeds", "trials"):
        if getattr(args, key) is not None:
            proto[key] = getattr(args, key)
    proto["quick"] = bool(args.quick)
    if args.report_only:
        report(args, proto, {})
        return
    if args.step_cost:
        step_cost(args, proto, "scooping", len(args.settings) * proto["seeds"])
        return
    from csmbrl.studies.sweep import sweep_specs

    base = base_config(proto, args)
    specs = sweep_specs("scooping", args.settings, list(range(proto["seeds"])), base,
                        args.runs_dir, n_particles=proto["particles"], resume=True,
                        after_run="csmbrl.loop.replay:scooping_outcomes")
    print(f"paper_scooping{' --quick' if args.quick else ''}: {len(args.settings)} settings x "
          f"{proto['seeds']} seeds, {proto['trials']} trials x {proto['steps']} steps x {DT_S} s,"
          f" {proto['particles']} particles, M = {proto['features']} -> {args.runs_dir}",
          flush=True)
    t0 = time.perf_counter()
    results = run_all(specs, args)
    wall = time.perf_counter() - t0
    steps = sum(len(r["trials"]) for r in results) * proto["steps"]
    report(args, proto, {"sweep_wall_s": wall, "load_avg_1min": os.getloadavg()[0],
                         "run_wall_s": [r["wall_time_s"] for r in results],
                         "steps_in_sweep": steps, "pmpc": pmpc_overrides(args),
                         "measure": args.measure})
    print(f"wall time {wall:.1f} s for {len(specs)} runs (load {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
