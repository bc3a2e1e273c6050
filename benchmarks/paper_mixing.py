"""The paper's simulated mixing study (Sec. V-A, Figs. 7-8): settings x seeds of Algorithm 1.

Default, the paper's protocol: baseline-1, baseline-2 (ln alpha_s = ln alpha_t = 6, ||Sigma_p||
replaced by 1/N) and contact-safe with (ln alpha_s, ln alpha_t) in {off, 6, 9} x {off, 6, 9}
(off, off is baseline-1), 20 seeds, 900 particles, M = 65, 12 trials x 100 steps x 0.1 s.
``--quick`` is a laptop size: baseline-1, contact-safe (6, 6) and baseline-2 (6, 6), 2 seeds,
8 trials x 50 steps, 100 particles, M = 30. ``--settings`` / ``--seeds`` / ``--trials``
override either; ``--model paper`` runs the paper-literal model (absolute targets, latent
variance) instead of DynamicsConfig's defaults; ``--measure prior`` the unit-free uncertainty
measure of the limits (folders and JSON of their own, as for ``--model``).

Runs go to local processes (``--workers``, default all cores) or to a running cluster
(``--address tcp://HOST:8786`` Dask, ``ray://HOST:10001`` Ray client, or ``--engine ray
--address HOST:6379`` on a Ray node; docs/mbrl.md). Every run writes its trials under
``--runs-dir`` (default ``runs/paper_mixing_<quick|full>_u<u_max>``); rerunning the same
command resumes where it stopped (locally trial by trial, on a cluster run by run).

Writes ``--out`` (default ``benchmarks/results/paper_mixing_{full,quick}.json``): setting name ->
the record of :func:`csmbrl.studies.study.mixing_statistics` (``error_by_trial_cm``,
``error_trial8_cm``, ``top5_force_n``, ``top5_force_by_trial_n``, ``mean_Ks``, ``n_seeds``,
95% intervals ``*_ci95``, spreads ``*_sd``, ``per_seed``) plus ``protocol`` (particles,
features, trials, steps, seeds, u_max, quick) and the timing with the load average; next to it
``<out>.md``, the findings table (a)-(e) (docs/mbrl.md); figures in ``--runs-dir``/figures.
``--table-only`` rebuilds the table from an existing ``--out``; ``--collect`` rebuilds
``--out``, the table and the figures from the runs finished so far, running nothing (a study
run in pieces: each setting reports the seeds it has, ``n_seeds``).

    python benchmarks/paper_mixing.py --quick --seeds 3 --workers 2
    python benchmarks/paper_mixing.py --address tcp://scheduler:8786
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

from csmbrl.loop.results import read_json, write_json
from csmbrl.provenance import environment
from csmbrl.studies.study import CS66, mixing_findings_table, mixing_statistics

# the run path imports csmbrl.studies.sweep / csmbrl.loop.mbrl (CasADi, MuJoCo) only when it runs
ENGINES = ("auto", "local", "ray", "dask")  # csmbrl.studies.sweep.ENGINES

FULL: dict[str, Any] = {
    "settings": ["baseline-1", "contact-safe:off:6", "contact-safe:off:9",
                 "contact-safe:6:off", "contact-safe:6:6", "contact-safe:6:9",
                 "contact-safe:9:off", "contact-safe:9:6", "contact-safe:9:9",
                 "baseline-2:6:6"],
    "seeds": 20, "trials": 12, "steps": 100, "particles": 900, "features": 65,
}
QUICK: dict[str, Any] = {
    "settings": ["baseline-1", "contact-safe:6:6", "baseline-2:6:6"],
    "seeds": 2, "trials": 8, "steps": 50, "particles": 100, "features": 30,
}
DT_S = 0.1  # mixing step interval (paper Sec. V-A)
#: --model: config overrides of the dynamics model (the paper-literal one: DynamicsConfig.paper)
MODELS: dict[str, dict[str, Any]] = {
    "default": {},
    "paper": {"model.targets": "absolute", "model.include_noise": False},
}
# pmpc.max_evaluations of the committed study (benchmarks/results/paper_mixing_full_runs): the
# default until 20 Dec 2026, when real-time iteration (2) became it; a run resumes only with
# the configuration it started with
STUDY_BUDGET = 8


def _max_evaluations(text: str) -> int | None:
    from csmbrl.studies.sweep import parse_max_evaluations

    return parse_max_evaluations(text)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="laptop size (see module doc)")
    p.add_argument("--out", help="JSON (default benchmarks/results/paper_mixing_{full,quick}.json)")
    p.add_argument("--runs-dir", help="per-run folders (default: runs/paper_mixing_...)")
    p.add_argument("--settings", nargs="+",
                   help="baseline-1, baseline-2[:LS:LT], contact-safe:LS:LT (LS/LT number or off)")
    p.add_argument("--seeds", type=int, help="number of seeds 0..N-1")
    p.add_argument("--trials", type=int, help="override the trials per run")
    p.add_argument("--workers", type=int, help="local processes (default: all cores)")
    p.add_argument("--engine", choices=ENGINES, default="auto")
    p.add_argument("--address", help="Dask tcp://, Ray ray:// or (with --engine ray) HOST:PORT")
    p.add_argument("--u-max", type=float, default=0.2, help="base limit |u| (rad/s per step)")
    p.add_argument("--max-evaluations", type=_max_evaluations, default=STUDY_BUDGET,
                   metavar="N|none",
                   help=f"pmpc.max_evaluations of every run (default {STUDY_BUDGET}: the budget "
                        f"the committed study ran with, so its runs resume; not the "
                        f"PMPCConfig default)")
    p.add_argument("--model", choices=MODELS, default="default",
                   help="default: DynamicsConfig's defaults (delta targets, latent + noise "
                        "variance); paper: the paper-literal model (absolute targets, latent "
                        "variance, Eqs. 6-7; DynamicsConfig.paper)")
    p.add_argument("--measure", choices=("paper", "prior"), default="paper",
                   help="r of the contact-safe settings (LimitsConfig.measure): paper "
                        "||Sigma_p||_2 (Eqs. 13-14), prior the RMS of Sigma_p / Sigma_p^0 "
                        "(unit-free, docs/model.md)")
    p.add_argument("--table-only", action="store_true", help="rebuild <out>.md from --out")
    p.add_argument("--no-figures", action="store_true",
                   help="do not redraw the figures of --runs-dir at the end")
    p.add_argument("--collect", action="store_true",
                   help="run nothing: rebuild --out, its table and the figures from the runs "
                        "finished in --runs-dir (a study run in pieces; each setting counts "
                        "the seeds it has)")
    p.add_argument("--step-cost", type=int, metavar="STEPS",
                   help="only measure the per-step cost at the protocol's sizes (STEPS steps) "
                        "and write <out>_step_cost.json with the study's time estimate")
    args = p.parse_args(argv)
    for name in ("seeds", "trials"):
        v = getattr(args, name)
        if v is not None and v < 1:
            p.error(f"--{name} must be >= 1")
    if args.workers is not None and args.workers < 1:
        p.error("--workers must be >= 1")
    if not args.u_max > 0:
        p.error("--u-max must be > 0")
    for text in args.settings or []:
        from csmbrl.studies.sweep import parse_setting

        try:
            parse_setting(text)
        except ValueError as err:
            p.error(str(err))
    suffix = ("" if args.model == "default" else f"_{args.model}_model") + \
        ("" if args.measure == "paper" else f"_{args.measure}_measure")
    if args.out is None:
        args.out = (f"benchmarks/results/paper_mixing_{'quick' if args.quick else 'full'}"
                    f"{suffix}.json")
    args.runs_suffix = suffix
    return args


def protocol(args: argparse.Namespace) -> dict[str, Any]:
    """The protocol asked for: settings, seeds, trials, steps, particles, features, u_max."""
    proto = dict(QUICK if args.quick else FULL)
    if args.settings:
        proto["settings"] = list(args.settings)
    if args.seeds is not None:
        proto["seeds"] = args.seeds
    if args.trials is not None:
        proto["trials"] = args.trials
    proto["u_max"] = args.u_max
    proto["quick"] = bool(args.quick)
    return proto


def base_config(proto: dict[str, Any], args: argparse.Namespace) -> Any:
    """The MBRLConfig every run of the study starts from (its setting and seed added by
    csmbrl.studies.sweep.sweep_specs)."""
    from csmbrl.loop.mbrl import MBRLConfig

    return MBRLConfig(n_trials=proto["trials"], n_steps=proto["steps"],
                      n_features=proto["features"]).override(
                          {"pmpc.max_evaluations": args.max_evaluations, **MODELS[args.model],
                           "limits.measure": args.measure})


def write_table(out: Path, stats: dict[str, Any]) -> Path:
    """``<out>.md``: the findings table of ``stats`` under a line naming the protocol."""
    any_rec = next(iter(stats.values()))
    pr = any_rec["protocol"]
    head = (f"{'QUICK protocol (not the paper sizes)' if pr.get('quick') else 'Paper protocol'}:"
            f" {pr['particles']} particles, M = {pr['features']}, {pr['trials']} trials x "
            f"{pr['steps']} steps, {pr['seeds']} seeds asked; `{out}`")
    path = out.with_suffix(".md")
    # the findings judge the paper's (6, 6) where the study has it, else its first contact-safe
    cs = [n for n in stats if n.startswith("contact-safe")]
    judged = CS66 if CS66 in stats or not cs else cs[0]
    path.write_text(head + "\n\n" + mixing_findings_table(stats, contact_safe=judged) + "\n")
    return path


def step_cost(args: argparse.Namespace, proto: dict[str, Any], task_name: str,
              n_runs: int) -> None:
    """Measure the per-step cost (csmbrl.studies.study.measure_step_cost, contact-safe (6, 6))
    at the protocol's particles and M, and write it with the study's time estimate."""
    import tempfile

    from csmbrl.loop.mbrl import MBRLConfig
    from csmbrl.loop.tasks import make_task
    from csmbrl.studies.study import measure_step_cost, study_time_estimate

    task = make_task(task_name, n_particles=proto["particles"])
    cfg = MBRLConfig(n_features=proto["features"], setting="contact-safe", ln_alpha_s=6.0,
                     ln_alpha_t=6.0, measure="paper")
    with tempfile.TemporaryDirectory() as tmp:
        cost = measure_step_cost(task, cfg, args.step_cost, tmp)
    cores = args.workers or os.cpu_count() or 1
    est = study_time_estimate(cost, n_runs, proto["trials"], proto["steps"], cores)
    rec = {"protocol": proto, "n_runs": n_runs, "cores": cores, "step_cost": cost,
           "estimate": est,
           "command": "python benchmarks/paper_mixing.py " + " ".join(sys.argv[1:]),
           "environment": environment()}
    path = Path(str(Path(args.out).with_suffix("")) + "_step_cost.json")
    write_json(path, rec)
    print(json.dumps(rec, indent=1))
    print(f"wrote {path}")


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    out = Path(args.out)
    if args.table_only:
        print(write_table(out, read_json(out)).read_text())
        return
    from csmbrl.studies.sweep import ENGINES as SWEEP_ENGINES
    from csmbrl.studies.sweep import run_sweep, sweep_specs

    assert SWEEP_ENGINES == ENGINES, "keep ENGINES in step with csmbrl.studies.sweep"
    proto = protocol(args)
    if args.step_cost:
        step_cost(args, proto, "mixing", len(proto["settings"]) * proto["seeds"])
        return
    runs_dir = Path(args.runs_dir) if args.runs_dir else \
        Path("runs") / (f"paper_mixing_{'quick' if args.quick else 'full'}_u{args.u_max:g}"
                        f"{args.runs_suffix}")
    base = base_config(proto, args)
    specs = sweep_specs("mixing", proto["settings"], list(range(proto["seeds"])), base, runs_dir,
                        n_particles=proto["particles"], resume=True, u_max=args.u_max)
    print(f"paper_mixing{' --quick' if args.quick else ''}: {len(proto['settings'])} settings x "
          f"{proto['seeds']} seeds, {proto['trials']} trials x {proto['steps']} steps x {DT_S} s, "
          f"{proto['particles']} particles, M = {proto['features']}, "
          f"|u| <= {args.u_max} rad/s/step -> {runs_dir}", flush=True)
    previous = read_json(out) if args.collect and out.exists() else {}
    t0 = time.perf_counter()
    results = [] if args.collect else run_sweep(specs, engine=args.engine,
                                                address=args.address, workers=args.workers)
    wall = time.perf_counter() - t0
    load, env = os.getloadavg()[0], environment()
    stats = mixing_statistics(runs_dir, n_trials=proto["trials"])
    asked = {r.config.setting_name for r in specs}
    stats = {k: v for k, v in stats.items() if k in asked}
    sim_s = proto["trials"] * proto["steps"] * DT_S
    for name, rec in stats.items():
        walls = [r["wall_time_s"] for r in results if r["setting_name"] == name]
        rec["protocol"] = {"particles": proto["particles"], "features": proto["features"],
                           "trials": proto["trials"], "steps": proto["steps"],
                           "seeds": proto["seeds"], "dt_s": DT_S, "u_max": args.u_max,
                           "quick": proto["quick"], "model": args.model,
                           "measure": args.measure,
                           "max_evaluations": args.max_evaluations}
        # runs share the cores, and resumed runs count only their new trials: an upper bound
        rec["wall_over_sim_time"] = float(np.mean(walls) / sim_s) if walls else None
        rec["sweep_wall_s"] = wall
        rec["load_avg_1min"] = load
        rec["environment"] = env  # of this session; each run folder's environment.json: its own
        if args.collect:  # the timing of the sweep that ran them, where --out has it
            for key in ("wall_over_sim_time", "sweep_wall_s", "load_avg_1min"):
                rec[key] = previous.get(name, {}).get(key)
    write_json(out, stats)
    for name, r in stats.items():
        print(f"{name:<34} seeds {r['n_seeds']:>2}  error@{r['error_trial']} "
              f"{r['error_trial8_cm']:.3g} cm {np.round(r['error_trial8_cm_ci95'], 3).tolist()}"
              f"  top-5% {r['top5_force_n']:.3g} N {np.round(r['top5_force_n_ci95'], 2).tolist()}"
              f"  mean Ks {r['mean_Ks']:.3f}")
    print(write_table(out, stats).read_text())
    print(f"wall time {wall:.1f} s for {len(results)} runs (load {load:.1f}); wrote {out}")
    if args.no_figures:
        return
    from csmbrl.studies.plots import make_figures

    for path in make_figures(runs_dir):
        print(f"figure {path}")


if __name__ == "__main__":
    main()
