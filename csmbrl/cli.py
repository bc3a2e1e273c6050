"""The ``csmbrl`` command: run Algorithm 1 on a task, sweep settings x seeds, plot a results folder,
and a short demo.

    csmbrl run mixing --setting contact-safe --ln-alpha-s 6 --ln-alpha-t 6 --trials 12 \\
        --steps 100 --seed 0 --out runs/cs6 [--resume | --overwrite] [--n-particles 900]
    csmbrl sweep mixing --settings baseline-1 baseline-2 contact-safe:6:6 --seeds 0 1 2 \\
        --out runs/sweep [--workers 2] [--address ray://host:10001 | tcp://host:8786]
    csmbrl plot runs/sweep
    csmbrl demo

``--ln-alpha-s off`` (or ``-inf``) switches that mechanism off (alpha = 0).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from csmbrl.results import aggregate_settings, write_json

if TYPE_CHECKING:
    from csmbrl.mbrl import MBRLConfig

#: the settings of csmbrl.mbrl (kept here so that ``csmbrl plot`` / ``--help`` import no solver)
SETTINGS = ("baseline-1", "baseline-2", "contact-safe")

#: paper protocol per task (Sec. V): trials x steps (dt is the environment's)
TASK_DEFAULTS = {"mixing": (12, 100), "scooping": (40, 65)}
#: the README's demo (embedded default): contact-safe with the paper's best setting
#: ln alpha_s = ln alpha_t = 6 on a small bowl, the paper's base limits |u| <= 0.2 rad/s per
#: 0.1 s step (= 2 rad/s^2 of env acceleration, docs/design.md)
DEMO: dict[str, Any] = {"trials": 5, "steps": 50, "n_particles": 100, "n_features": 30,
                        "seed": 0, "u_max": 0.2, "ln_alpha": 6.0}


def _ln_alpha(text: str) -> float | None:
    from csmbrl.sweep import parse_ln_alpha

    try:
        return parse_ln_alpha(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from err
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def format_table(trials: Sequence[dict[str, Any]]) -> str:
    """Per-trial table: tracking error (cm), top-5% and max contact force (N), mean Ks, solve ms."""
    head = f"{'trial':>5} {'error [cm]':>10} {'top5% F [N]':>11} {'max F [N]':>9} " \
           f"{'mean Ks':>7} {'solve [ms]':>10} {'fallbacks':>9}"
    lines = [head, "-" * len(head)]
    for t in trials:
        lines.append(f"{t['trial'] + 1:>5} {t['tracking_error_cm']:>10.2f} "
                     f"{t['top5_force_n']:>11.2f} {t['max_force_n']:>9.2f} {t['mean_Ks']:>7.3f} "
                     f"{1e3 * t['mean_solve_time_s']:>10.1f} {t['n_fallback']:>9d}")
    return "\n".join(lines)


def format_settings_table(agg: dict[str, Any]) -> str:
    """One line per setting: seeds, tracking error at trial 8 (cm), mean top-5% force (N)."""
    head = f"{'setting':<34} {'seeds':>5} {'error@trial8 [cm]':>17} {'top5% F [N]':>11} " \
           f"{'max F [N]':>9} {'mean Ks':>7}"
    lines = [head, "-" * len(head)]
    for name, r in agg.items():
        lines.append(f"{name:<34} {r['n_seeds']:>5d} {r['error_trial8_cm']:>17.2f} "
                     f"{r['top5_force_n']:>11.2f} {r['max_force_n']:>9.2f} {r['mean_Ks']:>7.3f}")
    return "\n".join(lines)


def _config(args: argparse.Namespace, setting: str = "contact-safe") -> MBRLConfig:
    from csmbrl.mbrl import MBRLConfig

    trials, steps = TASK_DEFAULTS[args.task]
    return MBRLConfig(
        n_trials=args.trials or trials, n_steps=args.steps or steps, horizon=args.horizon,
        n_features=args.features, setting=setting, seed=args.seed,
    )


def _cmd_run(args: argparse.Namespace) -> int:
    from csmbrl.mbrl import run_mbrl
    from csmbrl.tasks import make_task

    cfg = replace(_config(args, args.setting), ln_alpha_s=args.ln_alpha_s,
                  ln_alpha_t=args.ln_alpha_t)
    task = make_task(args.task, n_particles=args.n_particles, u_max=args.u_max)
    print(f"csmbrl run {args.task} {cfg.setting_name}: {cfg.n_trials} trials x {cfg.n_steps} "
          f"steps x {task.dt} s, seed {cfg.seed} -> {args.out}")
    result = run_mbrl(task, cfg, out_dir=args.out, resume=args.resume, progress=True,
                      overwrite=args.overwrite)
    print(format_table(result.trials))
    print(f"wall time {result.wall_time_s:.1f} s; per-trial files and summary.json in {args.out}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from csmbrl.sweep import run_sweep, sweep_specs

    seeds = args.seeds if args.seeds else list(range(args.n_seeds))
    specs = sweep_specs(args.task, args.settings, seeds, _config(args), args.out,
                        n_particles=args.n_particles, resume=args.resume, u_max=args.u_max)
    print(f"csmbrl sweep {args.task}: {len(args.settings)} settings x {len(seeds)} seeds "
          f"= {len(specs)} runs -> {args.out}")
    run_sweep(specs, engine=args.engine, address=args.address, workers=args.workers)
    agg = aggregate_settings(args.out)
    write_json(Path(args.out) / "sweep_summary.json", agg)
    print(format_settings_table(agg))
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from csmbrl.plots import make_figures
    from csmbrl.results import skipping_damaged_trials

    with skipping_damaged_trials():  # a damaged trial file: a warning, the rest is drawn
        paths = make_figures(args.dir, args.out, trial=args.trial - 1)
    for path in paths:
        print(f"wrote {path}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from csmbrl.mbrl import MBRLConfig, run_mbrl
    from csmbrl.plots import make_figures
    from csmbrl.tasks import make_task

    cfg = MBRLConfig(n_trials=DEMO["trials"], n_steps=DEMO["steps"],
                     n_features=DEMO["n_features"], seed=DEMO["seed"], setting="contact-safe",
                     ln_alpha_s=DEMO["ln_alpha"], ln_alpha_t=DEMO["ln_alpha"])
    task = make_task("mixing", n_particles=DEMO["n_particles"], u_max=DEMO["u_max"])
    print(f"csmbrl demo: simulated bowl mixing, {DEMO['n_particles']} particles, "
          f"{cfg.setting_name}, |u| <= {DEMO['u_max']} rad/s per step, "
          f"{cfg.n_trials} trials x {cfg.n_steps} steps x {task.dt} s")
    # finished trials of an earlier demo in the same folder are reused (same config, same result)
    result = run_mbrl(task, cfg, out_dir=args.out, resume=True, progress=True)
    print(format_table(result.trials))
    paths = make_figures(args.out)
    print(f"wall time {result.wall_time_s:.1f} s; figures: {', '.join(str(p) for p in paths)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of the ``csmbrl`` command."""
    p = argparse.ArgumentParser(prog="csmbrl", description="contact-safe model-based RL")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress per trial")
    sub = p.add_subparsers(dest="command", required=True)

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("task", choices=sorted(TASK_DEFAULTS))
        q.add_argument("--trials", type=_positive_int, help="N_trial (default: paper's)")
        q.add_argument("--steps", type=_positive_int, help="L_step (default: paper's)")
        q.add_argument("--horizon", type=_positive_int, default=3, help="H (default 3)")
        q.add_argument("--features", type=_positive_int, default=65, help="M (default 65)")
        q.add_argument("--n-particles", type=_positive_int, help="particles in the bowl")
        q.add_argument("--u-max", type=float, default=0.2,
                       help="base limits |u| <= U_MAX, the velocity change per step in rad/s "
                            "(default: the paper's 0.2)")
        q.add_argument("--out", required=True, help="results folder")
        q.add_argument("--resume", action="store_true",
                       help="continue an interrupted run (a larger --trials extends it)")

    run = sub.add_parser("run", help="one run of Algorithm 1")
    common(run)
    run.add_argument("--setting", choices=SETTINGS, default="contact-safe")
    run.add_argument("--ln-alpha-s", type=_ln_alpha, default=6.0, help="ln alpha_s or 'off'")
    run.add_argument("--ln-alpha-t", type=_ln_alpha, default=6.0, help="ln alpha_t or 'off'")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--overwrite", action="store_true",
                     help="replace the trials of another run in --out (default: refuse)")
    run.set_defaults(func=_cmd_run)

    sw = sub.add_parser("sweep", help="settings x seeds, in parallel")
    common(sw)
    sw.add_argument("--settings", nargs="+", required=True,
                    help="baseline-1, baseline-2[:LS:LT], contact-safe:LS:LT (LS/LT number or off)")
    sw.add_argument("--seeds", type=int, nargs="+", help="explicit seeds")
    sw.add_argument("--n-seeds", type=_positive_int, default=2, help="seeds 0..n-1 (default 2)")
    sw.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    sw.add_argument("--workers", type=_positive_int, help="local processes (default: all cores)")
    sw.add_argument("--engine", choices=("auto", "local", "ray", "dask"), default="auto")
    sw.add_argument("--address", help="existing Ray (ray://...) or Dask (tcp://...) cluster")
    sw.set_defaults(func=_cmd_sweep)

    pl = sub.add_parser("plot", help="figures of a results folder (PNG + PDF)")
    pl.add_argument("dir")
    pl.add_argument("--out", help="figure folder (default DIR/figures)")
    pl.add_argument("--trial", type=_positive_int, default=1, help="trial for the limits figure")
    pl.set_defaults(func=_cmd_plot)

    demo = sub.add_parser("demo", help="short simulated mixing run: results table and figures")
    demo.add_argument("--out", default="runs/demo")
    demo.set_defaults(func=_cmd_demo)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``csmbrl`` console script."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except (OSError, ValueError, OverflowError) as err:  # expected: bad input, files, folders
        print(f"csmbrl: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
