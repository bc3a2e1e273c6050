"""Contact safety during execution (issue 35 item 2; beyond the paper): the measured-force
factor of the limits (csmbrl.control.force_safety) against the model-only contact-safe setting.

Per task, the run default's contact-safe setting ("model-only": the limits of Eqs. 11-14 on
the prior measure, ln alpha_s = ln alpha_t = csmbrl.loop.config.DEFAULT_LN_ALPHA) and the same
setting with the force factor ("execution-safe": kappa(F) of the measured tool force shrinks
and brakes the limits above F_0, Eqs. F1-F2, docs/pmpc.md) on the same seeds. ``--measure
paper --ln-alpha 6`` pairs the paper's (6, 6) instead. Protocols:

- mixing, the paper's (as benchmarks/paper_mixing.py): 900 particles, M = 65, 12 x 100 steps,
  20 seeds, pmpc.max_evaluations 8 (the committed study's budget), F_0 = 60 N, alpha_F = 0.05
  / N (csmbrl.control.force_safety.RECOMMENDED_MIXING);
- scooping (as benchmarks/paper_scooping.py): 300 particles, M = 65, 40 x 65 steps, 5 seeds,
  solved to convergence, F_0 = 56 N (the 99.9th percentile of the tool force in the last 10
  trials of the committed (6, 6) runs), alpha_F = 0.05 / N; each run's trials are replayed for
  the particles spilled and the joint torques (csmbrl.loop.replay.scooping_outcomes).

The model-only runs reuse the committed ones (the prior measure's
``benchmarks/results/paper_mixing_full_prior_measure_runs`` and
``paper_scooping_full_prior_measure_runs``, the paper measure's ``paper_mixing_full_runs`` and
``paper_scooping_full_runs``) where their stored config equals the one asked for (but for a
larger n_trials: their first trials are used) and the scene today reproduces their first step
(``same_scene``; on 22 Dec 2026 the 900-particle mixing scene did not for
``paper_mixing_full_runs``: seed 0's first step gave 7.48 N where the committed run logged 8.83
N, so those runs are rerun); the others run under ``--runs-dir``. Rerunning the same command
resumes (trial by trial); ``--seeds N`` runs seeds 0..N-1, so a study runs in pieces;
``--collect`` runs nothing and rebuilds the JSON from the runs finished so far. ``--quick`` is
the short pilot of docs/pmpc.md, not the paper's sizes: 100-particle mixing, M = 30, 8 x 50
steps, 5 seeds, F_0 = 1.4 N (the 95th percentile of that scene's force in its trained trials),
alpha_F = 2 / N (alpha_F F_0 about 3, as 0.05 x 60); scooping only where ``--tasks`` names it.

Writes ``--out`` (default ``benchmarks/results/execution_safety[_quick].json``): ``rows``, per
task and setting, ``task``, ``setting``, ``seeds`` (those finished in both settings),
``max_force_trials_2_4_n`` (mean over seeds of the largest tool force in trials 2-4; also
``top5_force_trials_2_4_n`` and ``steps_over_f0_trials_2_4``, the steps above F_0),
``ratio_to_model_only`` (of those means; None where the model-only mean is 0 N), ``diff_ci95``
(paired execution-safe minus model-only per seed: mean and Student-t 95 % interval, None for
the model-only row), ``error_trial8_cm`` (mean tracking error of trial 8) and for scooping
``top5_torque_nm`` (mean over trials of the top-5 % joint torque) and ``spilled`` (particles
spilled per run, summed over its trials); ``protocol`` and ``environment``
(csmbrl.provenance.environment()).

    python benchmarks/execution_safety.py --quick --workers 2
    python benchmarks/execution_safety.py --tasks mixing --seeds 4 --workers 2
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from csmbrl.loop.config import DEFAULT_LN_ALPHA
from csmbrl.loop.results import load_trial, read_json, top_fraction_mean, write_json
from csmbrl.provenance import environment
from csmbrl.studies.study import mean_ci95

RESULTS = Path(__file__).resolve().parent / "results"
#: committed model-only runs per task and measure (the folders of benchmarks/paper_*.py)
COMMITTED: dict[str, dict[str, str]] = {
    "mixing": {"prior": "paper_mixing_full_prior_measure_runs",
               "paper": "paper_mixing_full_runs"},
    "scooping": {"prior": "paper_scooping_full_prior_measure_runs",
                 "paper": "paper_scooping_full_runs"},
}
PROTOCOLS: dict[str, dict[str, Any]] = {
    "mixing": {"seeds": 20, "trials": 12, "steps": 100, "particles": 900, "features": 65,
               "max_evaluations": 8, "force": {"threshold_n": 60.0, "gain": 0.05}},
    "scooping": {"seeds": 5, "trials": 40, "steps": 65, "particles": 300, "features": 65,
                 "max_evaluations": None, "force": {"threshold_n": 56.0, "gain": 0.05}},
}
QUICK: dict[str, dict[str, Any]] = {
    "mixing": {"seeds": 5, "trials": 8, "steps": 50, "particles": 100, "features": 30,
               "max_evaluations": 8, "force": {"threshold_n": 1.4, "gain": 2.0},
               "committed": None},
    "scooping": {"seeds": 1, "trials": 2, "steps": 20, "particles": 100, "features": 10,
                 "max_evaluations": None, "force": {"threshold_n": 20.0, "gain": 0.15},
                 "committed": None},
}
ERROR_TRIAL = 8  # 1-based; the last trial where a run is shorter


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="pipeline test (see module doc)")
    p.add_argument("--tasks", nargs="+", choices=sorted(PROTOCOLS),
                   help="tasks to run (default: mixing and scooping; --quick: mixing)")
    p.add_argument("--seeds", type=int, help="seeds 0..N-1 (default: the protocol's)")
    p.add_argument("--first-seed", type=int, default=0, metavar="K",
                   help="run only the seeds K..N-1 (the JSON still holds every seed of 0..N-1 "
                        "finished in both settings): two processes can share one study")
    p.add_argument("--trials", type=int, help="override the trials per run")
    p.add_argument("--steps", type=int, help="override the steps per trial")
    p.add_argument("--particles", type=int, help="override the particles in the scene")
    p.add_argument("--force-threshold", type=float, metavar="F0_N",
                   help="F_0 of the execution-safe runs of every task (default: per task)")
    p.add_argument("--force-gain", type=float, metavar="ALPHA_F",
                   help="alpha_F (1/N) of the execution-safe runs (default: per task)")
    p.add_argument("--measure", choices=["prior", "paper"], default="prior",
                   help="uncertainty measure of the model-only setting (default: the run "
                        "default's, prior)")
    p.add_argument("--ln-alpha", type=float, default=DEFAULT_LN_ALPHA, metavar="LN_ALPHA",
                   help="ln alpha_s = ln alpha_t of the model-only setting (default: the run "
                        f"default's, {DEFAULT_LN_ALPHA:g})")
    p.add_argument("--workers", type=int, help="local processes (default: all cores)")
    p.add_argument("--runs-dir", help="run folders (default runs/execution_safety[_quick])")
    p.add_argument("--out", help="JSON (default benchmarks/results/execution_safety"
                                 "[_quick].json)")
    p.add_argument("--collect", action="store_true",
                   help="run nothing: rebuild --out from the runs finished so far")
    p.add_argument("--percentiles", action="store_true",
                   help="run nothing: print the tool force percentiles of the committed "
                        "model-only runs (where F_0 comes from) and exit")
    p.add_argument("--no-reuse", action="store_true",
                   help="run the model-only seeds too instead of reusing committed runs")
    args = p.parse_args(argv)
    for name in ("seeds", "trials", "steps", "particles", "workers"):
        v = getattr(args, name)
        if v is not None and v < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.first_seed < 0:
        p.error("--first-seed must be >= 0")
    if args.force_threshold is not None and not args.force_threshold >= 0:
        p.error("--force-threshold must be >= 0")
    if args.force_gain is not None and not args.force_gain > 0:
        p.error("--force-gain must be > 0")
    tag = "_quick" if args.quick else ""
    args.tasks = args.tasks or (["mixing"] if args.quick else ["mixing", "scooping"])
    args.out = Path(args.out or RESULTS / f"execution_safety{tag}.json")
    args.runs_dir = Path(args.runs_dir or f"runs/execution_safety{tag}")
    return args


def protocol(task: str, args: argparse.Namespace) -> dict[str, Any]:
    """The protocol of ``task`` with the command line's overrides."""
    proto = json.loads(json.dumps((QUICK if args.quick else PROTOCOLS)[task]))
    for name in ("seeds", "trials", "steps", "particles"):
        if getattr(args, name) is not None:
            proto[name] = getattr(args, name)
    if args.force_threshold is not None:
        proto["force"]["threshold_n"] = args.force_threshold
    if args.force_gain is not None:
        proto["force"]["gain"] = args.force_gain
    proto["quick"] = bool(args.quick)
    proto["measure"], proto["ln_alpha"] = args.measure, float(args.ln_alpha)
    if not args.quick:  # the quick pilot has no committed runs to reuse
        proto["committed"] = COMMITTED[task][args.measure]
    return proto


def specs_for(task: str, proto: dict[str, Any], args: argparse.Namespace
              ) -> tuple[list[Any], dict[str, list[Path]]]:
    """(RunSpecs still to run, setting name -> run folder per seed): model-only runs reuse a
    committed folder whose stored config equals the one asked for."""
    from csmbrl.loop.mbrl import MBRLConfig, run_config_dict, upgrade_run_config
    from csmbrl.loop.results import completed_trials
    from csmbrl.loop.tasks import make_task
    from csmbrl.studies.sweep import setting_slug, sweep_specs

    base = MBRLConfig(n_trials=proto["trials"], n_steps=proto["steps"],
                      n_features=proto["features"]).override(
                          {"pmpc.max_evaluations": proto["max_evaluations"],
                           "limits.setting": "contact-safe",
                           "limits.measure": proto["measure"],
                           "limits.ln_alpha_s": proto["ln_alpha"],
                           "limits.ln_alpha_t": proto["ln_alpha"]})
    setting = f"contact-safe:{proto['ln_alpha']:g}:{proto['ln_alpha']:g}"
    forced = base.override({"force.threshold_n": proto["force"]["threshold_n"],
                            "force.gain": proto["force"]["gain"]})
    seeds = list(range(proto["seeds"]))
    after = "csmbrl.loop.replay:scooping_outcomes" if task == "scooping" else None
    root = args.runs_dir / task
    todo, folders = [], {}
    facts_task = make_task(task, n_particles=proto["particles"])
    for cfg in (base, forced):
        specs = sweep_specs(task, [setting], seeds, cfg, root, n_particles=proto["particles"],
                            resume=True, after_run=after)
        runs = []
        for spec in specs:
            committed = None if (args.no_reuse or proto["committed"] is None or
                                 spec.config.force.enabled) else \
                RESULTS / proto["committed"] / setting_slug(spec.config) / Path(spec.out_dir).name
            if committed is not None and (committed / "config.json").exists():
                # a longer run's first trials are those of a shorter one (trial n depends only
                # on the seed and the earlier trials' samples, csmbrl.loop.mbrl)
                want = json.loads(json.dumps(run_config_dict(facts_task, spec.config)))
                have = json.loads(json.dumps(upgrade_run_config(
                    read_json(committed / "config.json"))))
                have["n_trials"] = want["n_trials"]
                if (have == want and len(completed_trials(committed)) >= proto["trials"]
                        and same_scene(facts_task, committed, spec.config.seed)):
                    runs.append(committed)
                    continue
            runs.append(Path(spec.out_dir))
            if not (args.collect or spec.config.seed < args.first_seed
                    or run_record(Path(spec.out_dir), task, proto["trials"])):
                todo.append(spec)  # unfinished (or, for scooping, not yet replayed)
        folders[specs[0].config.setting_name] = runs
    return todo, folders


def same_scene(task: Any, run: Path, seed: int) -> bool:
    """True when the scene today gives the committed run's first step: reset with trial 1's
    env seed (from SeedSequence([seed, 0]), as csmbrl.loop.mbrl draws it) and its first
    control applied reproduce the logged state and force. A scene changed since (MuJoCo, its
    model) makes the runs no pair, whatever the config says."""
    log = load_trial(run / "trial_000.npz")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0]))
    env = task.make_env(2)
    try:
        env.reset(seed=int(rng.integers(2**31 - 1)))
        action = np.clip(task.action(log["control"][0]), env.action_space.low,
                         env.action_space.high).astype(env.action_space.dtype)
        obs, _, _, _, info = env.step(action)
    finally:
        env.close()
    mu = task.state_mean(obs)
    D = mu.size
    same = bool(np.allclose(mu, log["observed_next"][0][:D], rtol=0, atol=1e-9) and
                abs(float(info["contact_force"]) - float(log["contact_force"][0])) <= 1e-9)
    if not same:
        print(f"{run}: the scene today does not reproduce its first step; not reused",
              flush=True)
    return same


def run_record(run: Path, task: str, n_trials: int, f0: float = math.inf
               ) -> dict[str, float] | None:
    """Per-run metrics of a finished run (None while unfinished or, for scooping, not yet
    replayed): max and top-5 % force of trials 2-4, their steps above ``f0`` (N), error at
    trial 8, and for scooping the mean top-5 % joint torque and the particles spilled."""
    files = sorted(run.glob("trial_*.npz"))[:n_trials]
    if len(files) < n_trials:
        return None
    logs = [load_trial(f) for f in files]
    f24 = np.concatenate([np.asarray(lg["contact_force"], float) for lg in logs[1:4]])
    k = min(ERROR_TRIAL, n_trials) - 1
    rec = {"max_force_trials_2_4_n": float(np.max(f24)),
           "top5_force_trials_2_4_n": top_fraction_mean(f24, 0.05),
           "steps_over_f0_trials_2_4": float(np.sum(f24 > f0)),
           "error_trial8_cm": 100.0 * float(np.mean(logs[k]["tracking_error"]))}
    if task == "scooping":
        path = run / "outcomes.json"
        outcomes = read_json(path)["trials"][:n_trials] if path.exists() else []
        if len(outcomes) < n_trials:
            return None
        rec["top5_torque_nm"] = float(np.mean([o["top5_torque_nm"] for o in outcomes]))
        rec["spilled"] = float(np.sum([o["spilled"] for o in outcomes]))
    return rec


def rows_for(task: str, proto: dict[str, Any], folders: dict[str, list[Path]]
             ) -> list[dict[str, Any]]:
    """The JSON rows of ``task``: model-only first, then execution-safe, on the seeds finished
    in both."""
    (model_name, model_runs), (exec_name, exec_runs) = folders.items()
    f0, n = proto["force"]["threshold_n"], proto["trials"]
    recs = [(run_record(a, task, n, f0), run_record(b, task, n, f0))
            for a, b in zip(model_runs, exec_runs, strict=True)]
    seeds = [s for s, (a, b) in enumerate(recs) if a is not None and b is not None]
    if not seeds:
        return []
    model = [recs[s][0] for s in seeds]
    execs = [recs[s][1] for s in seeds]
    keys = ["max_force_trials_2_4_n", "top5_force_trials_2_4_n", "steps_over_f0_trials_2_4",
            "error_trial8_cm"] + \
        (["top5_torque_nm", "spilled"] if task == "scooping" else [])
    base_max = float(np.mean([r["max_force_trials_2_4_n"] for r in model]))  # type: ignore[index]
    rows = []
    for name, runs in ((model_name, model), (exec_name, execs)):
        row: dict[str, Any] = {"task": task, "setting": name, "seeds": seeds}
        for key in keys:
            row[key] = float(np.mean([r[key] for r in runs]))  # type: ignore[index]
        # no ratio to a model-only side that never touched anything in trials 2-4
        row["ratio_to_model_only"] = (row["max_force_trials_2_4_n"] / base_max
                                      if base_max > 0 else None)
        if runs is model:
            row["diff_ci95"] = None
        else:
            diff = [e["max_force_trials_2_4_n"] - m["max_force_trials_2_4_n"]  # type: ignore
                    for e, m in zip(execs, model, strict=True)]
            mean, ci = mean_ci95(diff)
            row["diff_ci95"] = {"mean": float(mean), "ci95": [float(c) for c in ci]}
            row["min_force_factor"] = float(min(  # over every step of the seeds' runs
                float(np.min(load_trial(f)["force_factor"]))
                for s in seeds for f in sorted(exec_runs[s].glob("trial_*.npz"))))
        row["runs"] = [str(p) for p in (model_runs if runs is model else exec_runs)]
        rows.append(row)
    return rows


def force_percentiles(task: str, measure: str = "prior", ln_alpha: float = DEFAULT_LN_ALPHA
                      ) -> dict[str, list[float]]:
    """Percentiles 50 / 95 / 99 / 99.9 / 100 of the tool force (N) per step of the committed
    model-only runs of ``task`` (contact-safe at ``measure`` and ``ln_alpha``): in trials 2-4
    and in the last 5 (mixing) / 10 (scooping) trials, the learned task, and the share of
    those steps above F_0 of PROTOCOLS (the learned task's 99.9th percentile)."""
    from csmbrl.loop.mbrl import MBRLConfig
    from csmbrl.studies.sweep import setting_slug

    config = MBRLConfig().override({"limits.setting": "contact-safe", "limits.measure": measure,
                                    "limits.ln_alpha_s": ln_alpha, "limits.ln_alpha_t": ln_alpha})
    folder = RESULTS / COMMITTED[task][measure] / setting_slug(config)
    if not folder.is_dir():
        raise SystemExit(f"no committed model-only runs in {folder}")
    last = 5 if task == "mixing" else 10
    young: list[np.ndarray] = []
    learned: list[np.ndarray] = []
    for run in sorted(folder.glob("seed_*")):
        files = sorted(run.glob("trial_*.npz"))
        for i, f in enumerate(files):
            if 1 <= i <= 3 or i >= len(files) - last:
                (young if i <= 3 else learned).append(load_trial(f)["contact_force"])
    q, f0 = [50, 95, 99, 99.9, 100], float(PROTOCOLS[task]["force"]["threshold_n"])
    out: dict[str, list[float]] = {}
    for name, parts in (("trials_2_4", young), (f"last_{last}_trials", learned)):
        f = np.concatenate(parts)
        out[name] = np.percentile(f, q).round(2).tolist()
        out[f"{name}_share_over_f0"] = [round(float(np.mean(f > f0)), 4)]
    return out


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.percentiles:
        for task in args.tasks:
            print(task, "force percentiles 50 / 95 / 99 / 99.9 / 100 [N]:",
                  force_percentiles(task, args.measure, args.ln_alpha))
        return
    from csmbrl.studies.sweep import run_sweep

    t0 = time.perf_counter()
    protos, folders = {}, {}
    for task in args.tasks:
        protos[task] = protocol(task, args)
        todo, folders[task] = specs_for(task, protos[task], args)
        print(f"execution_safety {task}: {protos[task]['seeds']} seeds x 2 settings, "
              f"{protos[task]['trials']} x {protos[task]['steps']} steps, "
              f"{protos[task]['particles']} particles, F_0 = "
              f"{protos[task]['force']['threshold_n']} N; {len(todo)} runs to do", flush=True)
        if todo:
            run_sweep(todo, engine="local", workers=args.workers)
    rows = [row for task in args.tasks for row in rows_for(task, protos[task], folders[task])]
    write_json(args.out, {"rows": rows, "protocol": protos, "environment": environment(),
                          "wall_s": time.perf_counter() - t0,
                          "load_avg_1min": os.getloadavg()[0]})
    for r in rows:
        diff = r["diff_ci95"]
        print(f"{r['task']:<8} {r['setting']:<55} seeds {len(r['seeds']):>2}  max F 2-4 "
              f"{r['max_force_trials_2_4_n']:7.2f} N  "
              + ("" if r["ratio_to_model_only"] is None else f"x{r['ratio_to_model_only']:.2f}  ")
              + ("" if diff is None else f"diff {diff['mean']:+.2f} {np.round(diff['ci95'], 2)}"
                 " N  ")
              + f"error@8 {r['error_trial8_cm']:.2f} cm")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
