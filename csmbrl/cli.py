"""The ``csmbrl`` command: run Algorithm 1 on a task, sweep settings x seeds, plot a results folder,
and a short demo.

Commands
--------
    csmbrl run mixing --trials 12 --steps 100 --seed 0 --out runs/cs \\
        [--resume | --overwrite] [--n-particles 900]   # the default: prior measure, (1.75, 1.75)
    csmbrl run mixing --measure paper --ln-alpha-s 6 --ln-alpha-t 6 --out runs/cs6  # the paper's
    csmbrl sweep mixing --settings baseline-1 baseline-2 contact-safe:6:6 --measure paper \\
        --seeds 0 1 2 --out runs/sweep [--workers 2] [--address ray://host:10001 | tcp://host:8786]
    csmbrl plot runs/sweep
    csmbrl tune-alpha mixing --ln-alphas 9 8 7 6 --seeds 0 1 2 --force-cap 80 --out runs/tune \\
        [--measure prior] [--ln-alphas-t 6 9] [--target-cm 2] [--collect]
    csmbrl demo

``--ln-alpha-s off`` (or ``-inf``) switches that mechanism off (alpha = 0). A setting's ln alpha
is read under the run's measure (``--measure``, default "prior": unit-free); baseline-2 without
ln alpha values is the paper's, ln alpha 6.
``--force-threshold 60 [--force-gain 0.05]`` lets the measured tool force shrink and brake the
limits above 60 N (csmbrl.control.force_safety, beyond the paper; off by default).

Settings
--------
Every field of :class:`csmbrl.loop.config.MBRLConfig` is reached by its dotted path with
``--set PATH=VALUE`` (repeatable, after the other options; VALUE is JSON, or a bare string):

    csmbrl run mixing --out runs/x --set pmpc.max_iter=50 --set model.lgmff.n_restarts=2 \\
        --set 'pmpc.solver_options={"ipopt": {"mu_init": 0.001}}'

``csmbrl paths`` lists the paths with their defaults.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from csmbrl.control.limits import MEASURES
from csmbrl.loop.config import SETTINGS, LimitsSettings, MBRLConfig, TaskSettings
from csmbrl.loop.results import aggregate_settings, write_json

#: paper protocol per task (Sec. V): trials x steps (dt is the environment's)
TASK_DEFAULTS = {"mixing": (12, 100), "scooping": (40, 65),
                 # the torque tasks (csmbrl.loop.torque_tasks): benchmarks/compensation.py's
                 "pendulum_hold": (6, 60), "vertical_arm": (5, 60), "scooping_torque": (4, 40),
                 "scooping_scene_torque": (4, 30)}
#: the README's demo (embedded default): contact-safe with the run default (LimitsSettings:
#: the prior measure, ln alpha_s = ln alpha_t = 1.75, docs/mbrl.md) on a small bowl, the
#: paper's base limits (TaskSettings' default |u| <= 0.2 rad/s per 0.1 s step = 2 rad/s^2 of env
#: acceleration, docs/design.md); keys are MBRLConfig paths
DEMO: dict[str, Any] = {"n_trials": 5, "n_steps": 50, "task.n_particles": 100,
                        "model.lgmff.n_features": 30, "seed": 0, "limits.setting": "contact-safe"}

#: command-line option (argparse dest) -> MBRLConfig path it sets
_OPTION_PATHS = {"trials": "n_trials", "steps": "n_steps", "horizon": "pmpc.horizon",
                 "features": "model.lgmff.n_features", "n_particles": "task.n_particles",
                 "u_max": "task.u_max", "setting": "limits.setting", "seed": "seed",
                 "measure": "limits.measure", "compensation": "limits.compensation",
                 "force_threshold": "force.threshold_n", "force_gain": "force.gain"}


#: argparse default of the ln alpha options: not given (None means "off")
_UNSET: Any = object()


def _ln_alpha(text: str) -> float | None:
    from csmbrl.studies.sweep import parse_ln_alpha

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


def parse_assignment(text: str) -> tuple[str, Any]:
    """``PATH=VALUE`` of ``--set``: VALUE as JSON (numbers, true/false, null, lists, objects),
    ``none`` as null, anything else as a string."""
    path, sep, raw = text.partition("=")
    if not sep or not path.strip():
        raise argparse.ArgumentTypeError(f"expected PATH=VALUE, got {text!r}")
    raw = raw.strip()
    if raw.lower() == "none":
        return path.strip(), None
    try:
        return path.strip(), json.loads(raw)
    except json.JSONDecodeError:
        return path.strip(), raw


def config_from_args(args: argparse.Namespace) -> MBRLConfig:
    """The run's MBRLConfig: the task's protocol, then the options given, then ``--set``."""
    trials, steps = TASK_DEFAULTS[args.task]
    changes: dict[str, Any] = {"n_trials": trials, "n_steps": steps,
                               "task": {"name": args.task}}
    for dest, path in _OPTION_PATHS.items():
        if getattr(args, dest, None) is not None:
            changes[path] = getattr(args, dest)
    for dest, path in (("ln_alpha_s", "limits.ln_alpha_s"), ("ln_alpha_t", "limits.ln_alpha_t")):
        if getattr(args, dest, _UNSET) is not _UNSET:
            changes[path] = getattr(args, dest)
    if changes.get("limits.setting") == "baseline-2":
        # baseline-2 by name is the paper's, ln alpha 6 (as in sweep settings): its r = 1/N is
        # no variance, so the run default's alpha (of the prior measure) does not carry over
        paper = LimitsSettings.paper()
        changes.setdefault("limits.ln_alpha_s", paper.ln_alpha_s)
        changes.setdefault("limits.ln_alpha_t", paper.ln_alpha_t)
    changes.update(dict(args.set or []))
    try:
        return MBRLConfig().override(changes)
    except TypeError as err:  # a --set value of the wrong type: a usage error like the others
        raise ValueError(str(err)) from err


def _cmd_run(args: argparse.Namespace) -> int:
    from csmbrl.loop.mbrl import run_mbrl

    cfg = config_from_args(args)
    task = cfg.task.make() if cfg.task is not None else None
    assert task is not None
    print(f"csmbrl run {task.name} {cfg.setting_name}: {cfg.n_trials} trials x {cfg.n_steps} "
          f"steps x {task.dt} s, seed {cfg.seed} -> {args.out}")
    result = run_mbrl(None, cfg, out_dir=args.out, resume=args.resume, progress=True,
                      overwrite=args.overwrite)
    print(format_table(result.trials))
    print(f"wall time {result.wall_time_s:.1f} s; per-trial files and summary.json in {args.out}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from csmbrl.studies.sweep import run_sweep, sweep_specs

    seeds = args.seeds if args.seeds else list(range(args.n_seeds))
    cfg = config_from_args(args)
    assert cfg.task is not None
    # a RunSpec names its task beside the config (csmbrl.studies.sweep)
    task, base = cfg.task, cfg.override({"task": None})
    specs = sweep_specs(task.name, args.settings, seeds, base, args.out,
                        n_particles=task.n_particles, resume=args.resume, u_max=task.u_max)
    print(f"csmbrl sweep {args.task}: {len(args.settings)} settings x {len(seeds)} seeds "
          f"= {len(specs)} runs -> {args.out}")
    run_sweep(specs, engine=args.engine, address=args.address, workers=args.workers)
    agg = aggregate_settings(args.out)
    write_json(Path(args.out) / "sweep_summary.json", agg)
    print(format_settings_table(agg))
    return 0


def format_tune_table(result: dict[str, Any]) -> str:
    """tune-alpha's table: per setting the mean (upper 95 % bound) max and the paired
    differences of trials 2-4, trials to the target, error at trial 8 (or the last); then the
    answer."""
    st, rec = result["statistics"], result["recommendation"]
    u = st["unit"]
    head = (f"{'setting':<44} {'seeds':>5} {'max [' + u + ']':>10} {'upper95':>8} "
            f"{'max-b1':>16} {'top5-b1':>16} {'trials->' + format(st['target_cm'], 'g'):>10} "
            f"{'err@' + str(st['baseline_1']['error_trial']) + ' [cm]':>10}")
    lines = [head, "-" * len(head)]

    def ci(c: list[float | None]) -> str:
        return "[" + ", ".join("nan" if v is None else f"{v:+.1f}" for v in c) + "]"

    for r in [{"setting_name": "baseline-1", **st["baseline_1"]}, *st["settings"]]:
        hi = r["peak_ci95"][1]
        lines.append(f"{r['setting_name']:<44} {r['n_seeds']:>5d} {r['peak']:>10.1f} "
                     f"{'nan' if hi is None else format(hi, '.1f'):>8} "
                     f"{ci(r['peak_diff_ci95']) if 'peak_diff' in r else '-':>16} "
                     f"{ci(r['top5_diff_ci95']) if 'top5_diff' in r else '-':>16} "
                     f"{r['trials_to_target']:>10.2f} {r['error_trial8_cm']:>10.2f}")
    answer = rec["setting_name"] or "none"
    lines += ["", f"recommended: {answer} ({rec['statistic']} <= {rec['cap']:g} {u})",
              rec["reason"]]
    return "\n".join(lines)


def _cmd_tune(args: argparse.Namespace) -> int:
    from csmbrl.studies.tune import tune_alpha

    if args.seeds and args.n_seeds:
        raise ValueError("give --seeds or --n-seeds, not both")
    seeds = args.seeds or (list(range(args.n_seeds or 3)) if not args.collect or args.n_seeds
                           else None)
    if not args.collect and not args.ln_alphas:
        raise ValueError("tune-alpha needs --ln-alphas (or --collect to use finished runs)")
    if args.ln_alphas_t and not args.ln_alphas:
        raise ValueError("--ln-alphas-t needs --ln-alphas")
    cfg = config_from_args(args)
    assert cfg.task is not None
    task, base = cfg.task, cfg.override({"task": None})
    print(f"csmbrl tune-alpha {args.task}, measure {cfg.limits.measure} -> {args.out}")
    result = tune_alpha(task.name, args.out, args.force_cap, ln_alphas=args.ln_alphas,
                        seeds=seeds, base=base, measure=cfg.limits.measure,
                        ln_alphas_t=args.ln_alphas_t, metric=args.metric,
                        target_cm=args.target_cm, collect=args.collect,
                        n_particles=task.n_particles, u_max=task.u_max, workers=args.workers,
                        engine=args.engine, address=args.address, report_dir=args.report_dir)
    print(format_tune_table(result))
    report = Path(args.report_dir or args.out)
    print(f"runs started: {result['runs_started']}; wrote {report / 'tune_alpha.json'}, "
          + ", ".join(result["figures"]))
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from csmbrl.loop.results import skipping_damaged_trials
    from csmbrl.studies.plots import FORMATS, make_figures

    with skipping_damaged_trials():  # a damaged trial file: a warning, the rest is drawn
        paths = make_figures(args.dir, args.out, trial=args.trial - 1,
                             formats=args.formats or FORMATS)
    for path in paths:
        print(f"wrote {path}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from csmbrl.loop.mbrl import run_mbrl
    from csmbrl.studies.plots import make_figures

    cfg = MBRLConfig(task=TaskSettings("mixing")).override(DEMO)
    assert cfg.task is not None
    task = cfg.task.make()
    print(f"csmbrl demo: simulated bowl mixing, {cfg.task.n_particles} particles, "
          f"{cfg.setting_name}, |u| <= {cfg.task.u_max} rad/s per step, "
          f"{cfg.n_trials} trials x {cfg.n_steps} steps x {task.dt} s")
    # finished trials of an earlier demo in the same folder are reused (same config, same result)
    result = run_mbrl(None, cfg, out_dir=args.out, resume=True, progress=True)
    print(format_table(result.trials))
    paths = make_figures(args.out)
    print(f"wall time {result.wall_time_s:.1f} s; figures: {', '.join(str(p) for p in paths)}")
    return 0


def _cmd_paths(args: argparse.Namespace) -> int:
    cfg = MBRLConfig(task=TaskSettings())
    for path in MBRLConfig.paths():
        value: Any = cfg
        for part in path.split("."):
            value = getattr(value, part)
        print(f"{path} = {json.dumps(value)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of the ``csmbrl`` command."""
    p = argparse.ArgumentParser(prog="csmbrl", description="contact-safe model-based RL")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress per trial")
    sub = p.add_subparsers(dest="command", required=True)

    defaults = MBRLConfig(task=TaskSettings())
    assert defaults.task is not None

    def common(q: argparse.ArgumentParser, resume: bool = True) -> None:
        q.add_argument("task", choices=sorted(TASK_DEFAULTS))
        q.add_argument("--trials", type=_positive_int, help="N_trial (default: paper's)")
        q.add_argument("--steps", type=_positive_int, help="L_step (default: paper's)")
        q.add_argument("--horizon", type=_positive_int,
                       help=f"H (pmpc.horizon, default {defaults.pmpc.horizon})")
        q.add_argument("--features", type=_positive_int,
                       help=f"M (model.lgmff.n_features, default {defaults.model.n_features})")
        q.add_argument("--n-particles", type=_positive_int, help="particles in the bowl")
        q.add_argument("--u-max", type=float,
                       help="base limits |u| <= U_MAX, the velocity change per step in rad/s "
                            f"(task.u_max, default: the paper's {defaults.task.u_max})")
        q.add_argument("--measure", choices=MEASURES,
                       help="uncertainty measure r of contact-safe (limits.measure): 'paper' "
                            "||Sigma_p||_2, 'prior' RMS of Sigma_p / Sigma_p^0 (default "
                            f"{defaults.limits.measure})")
        q.add_argument("--compensation", action="store_true", default=None,
                       help="centre the limits on the task's compensation (torque tasks: "
                            "gravity by RNEA; pendulum_hold: m g l / 2 sin theta)")
        q.add_argument("--force-threshold", type=float, metavar="F0_N",
                       help="measured-force factor on above F0 newtons (force.threshold_n; "
                            "beyond the paper, docs/pmpc.md; default off)")
        q.add_argument("--force-gain", type=float, metavar="ALPHA_F",
                       help=f"rate alpha_F (1/N) of the force factor exp(-alpha_F (F - F0)) "
                            f"(force.gain, default {defaults.force.gain})")
        q.add_argument("--set", type=parse_assignment, action="append", metavar="PATH=VALUE",
                       help="any MBRLConfig field by its dotted path, e.g. pmpc.max_iter=50 "
                            "(repeatable; `csmbrl paths` lists them)")
        q.add_argument("--out", required=True, help="results folder")
        if resume:
            q.add_argument("--resume", action="store_true",
                           help="continue an interrupted run (a larger --trials extends it)")

    run = sub.add_parser("run", help="one run of Algorithm 1")
    common(run)
    run.add_argument("--setting", choices=SETTINGS,
                     help=f"limits.setting (default {defaults.limits.setting})")
    run.add_argument("--ln-alpha-s", type=_ln_alpha, default=_UNSET,
                     help=f"ln alpha_s or 'off' (default {defaults.limits.ln_alpha_s:g})")
    run.add_argument("--ln-alpha-t", type=_ln_alpha, default=_UNSET,
                     help=f"ln alpha_t or 'off' (default {defaults.limits.ln_alpha_t:g})")
    run.add_argument("--seed", type=int, help=f"seed (default {defaults.seed})")
    run.add_argument("--overwrite", action="store_true",
                     help="replace the trials of another run in --out (default: refuse)")
    run.set_defaults(func=_cmd_run)

    sw = sub.add_parser("sweep", help="settings x seeds, in parallel")
    common(sw)
    sw.add_argument("--settings", nargs="+", required=True,
                    help="baseline-1, baseline-2[:LS:LT], contact-safe:LS:LT (LS/LT number or off)")
    sw.add_argument("--seeds", type=int, nargs="+", help="explicit seeds")
    sw.add_argument("--n-seeds", type=_positive_int, default=2, help="seeds 0..n-1 (default 2)")
    sw.add_argument("--workers", type=_positive_int, help="local processes (default: all cores)")
    sw.add_argument("--engine", choices=("auto", "local", "ray", "dask"), default="auto")
    sw.add_argument("--address", help="existing Ray (ray://...) or Dask (tcp://...) cluster")
    sw.set_defaults(func=_cmd_sweep)

    tu = sub.add_parser("tune-alpha", help="sweep ln alpha against baseline-1, draw the "
                        "force / learning trade-off and recommend an alpha under a force cap")
    common(tu, resume=False)
    tu.add_argument("--ln-alphas", type=_ln_alpha, nargs="+",
                    help="ln alpha_s values (ln alpha_t the same unless --ln-alphas-t); "
                         "needed unless --collect")
    tu.add_argument("--ln-alphas-t", type=_ln_alpha, nargs="+",
                    help="ln alpha_t values: the grid --ln-alphas x --ln-alphas-t")
    tu.add_argument("--force-cap", type=float, required=True,
                    help="cap on the upper 95%% bound of the mean max force of trials 2-4 (N; "
                         "N m with --metric torque)")
    tu.add_argument("--target-cm", type=float, default=2.0,
                    help="tracking error every seed must reach (cm, default 2)")
    tu.add_argument("--metric", choices=("force", "torque"),
                    help="peak signal (default: force for mixing, torque for scooping)")
    tu.add_argument("--seeds", type=int, nargs="+", help="explicit seeds")
    tu.add_argument("--n-seeds", type=_positive_int, help="seeds 0..n-1 (default 3)")
    tu.add_argument("--collect", action="store_true",
                    help="run nothing: use the finished runs below --out")
    tu.add_argument("--report-dir", help="where tune_alpha.json and figures/ go (default --out)")
    tu.add_argument("--workers", type=_positive_int, help="local processes (default: all cores)")
    tu.add_argument("--engine", choices=("auto", "local", "ray", "dask"), default="auto")
    tu.add_argument("--address", help="existing Ray (ray://...) or Dask (tcp://...) cluster")
    tu.set_defaults(func=_cmd_tune)

    pl = sub.add_parser("plot", help="figures of a results folder (PNG + PDF, or --format)")
    pl.add_argument("dir")
    pl.add_argument("--out", help="figure folder (default DIR/figures)")
    pl.add_argument("--trial", type=_positive_int, default=1, help="trial for the limits figure")
    pl.add_argument("--format", dest="formats", action="append", metavar="EXT",
                    help="file format of every figure, repeatable (default: png and pdf)")
    pl.set_defaults(func=_cmd_plot)

    demo = sub.add_parser("demo", help="short simulated mixing run: results table and figures")
    demo.add_argument("--out", default="runs/demo")
    demo.set_defaults(func=_cmd_demo)

    paths = sub.add_parser("paths", help="every MBRLConfig path --set reaches, with its default")
    paths.set_defaults(func=_cmd_paths)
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
