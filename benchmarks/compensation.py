"""Limits centred on a compensation against limits centred on 0, paired on the same seeds.

Tasks (csmbrl.loop.torque_tasks, all torque-controlled, none with MuJoCo's gravity compensation):
``pendulum_hold`` (Pendulum-v1 held 0.35 rad off hanging, u_c = -(m g l / 2) sin theta),
``vertical_arm`` (the 2-DoF mixing arm in a vertical plane holding itself horizontal) and
``scooping_torque`` (the 4-DoF scooping arm holding a raised pose), u_c = g(theta) by RNEA, and
``scooping_scene_torque`` (the scooping scene with 100 particles, its scoop-and-pour path, torque
motors, no gravcomp; run with --seeds 3 for the committed rows).
For each task, two limit settings and each seed, one run with ``compensation=true`` and one
without (same seed: same features, resets and first-trial draws):

- ``contact-safe``: the paper's limits (r = ||Sigma_p||_2, ln alpha_s = ln alpha_t = 6,
  beta_s = 0.3). On these tasks the model is sure after one trial, so Ks ~ 1 from trial 2 on;
- ``young-model``: baseline-2's r = 1/N (Ks grows with the samples only, Ks < 1 throughout the
  short run), beta_s below the ratio of the holding torque to the box, so that limits centred
  on 0 cannot hold the pose at Ks = beta_s: Pendulum 0.3 x 2 = 0.6 < 1.71 N m (beta_s 0.3);
  the arms 0.1 x 20 = 2 < 4.45 N m (vertical arm, joint1), 0.1 x 40 = 4 < 5.7 N m (scooping
  arm, shoulder) (beta_s 0.1).

Error per trial: the mean tracking error over the second half of each trial (rad for the
pendulum, m of the tool frame for the arms), mean over seeds. "Sagged or failed": a run in
which some planned trial (2..T; trial 1 is random) has that error above one third of the sag
error, the error after 1 s of zero torque from the held pose (the pose falling under gravity;
computed here per task from the env, stored as ``sag_threshold``). Each run's folder is kept
under ``--runs`` (resumable: rerunning skips finished trials and runs); the JSON is rewritten
after every setting, each row naming the command that made it.

    python benchmarks/compensation.py --tasks pendulum_hold vertical_arm scooping_torque
    python benchmarks/compensation.py --tasks scooping_scene_torque --seeds 3
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from csmbrl.loop.mbrl import MBRLConfig, run_mbrl
from csmbrl.loop.results import TrialLog, write_json
from csmbrl.loop.tasks import Task, make_task
from csmbrl.provenance import environment

ROOT = Path(__file__).resolve().parents[1]
#: task -> (trials, steps per trial, beta_s of the young-model setting), derivations above
PROTOCOL: dict[str, tuple[int, int, float]] = {
    "pendulum_hold": (6, 60, 0.3), "vertical_arm": (5, 60, 0.1), "scooping_torque": (4, 40, 0.1),
    "scooping_scene_torque": (4, 30, 0.1),
}
#: particles of the scooping scene (fewer than its 300: a short run; settling is per seed)
SCENE_PARTICLES = 100
#: the error per trial is the mean over the trial's second half (the first half may swing in)
SETTLED_FRACTION = 0.5
#: s of zero torque from the held pose that define the sag error
SAG_TIME_S = 1.0
ERROR_UNIT = {"pendulum_hold": "rad", "vertical_arm": "m", "scooping_torque": "m",
              "scooping_scene_torque": "m"}


def settings(beta_young: float) -> dict[str, dict[str, Any]]:
    """Limit settings by name (module docstring) as MBRLConfig overrides."""
    # the paper's limits, as the committed compensation runs used (made before the default moved)
    paper = {"ln_alpha_s": 6.0, "ln_alpha_t": 6.0}
    return {"contact-safe": {"setting": "contact-safe", "measure": "paper", **paper},
            "young-model": {"setting": "baseline-2", "beta_s": beta_young, **paper}}


def sag_error(task: Task, seed: int = 0) -> float:
    """Tracking error after SAG_TIME_S of zero torque from the reference pose at rest."""
    n = int(round(SAG_TIME_S / task.dt))
    env = task.make_env(n)
    try:
        env.reset(seed=seed)
        ref = task.reference(env, 0.0)
        base = env.unwrapped
        if hasattr(base, "set_state"):  # the torque arm: at theta_ref, at rest
            base.set_state(ref, np.zeros_like(ref))
        elif hasattr(base, "reference_joints"):  # the scooping scene starts on its path
            ref = task.reference(env, SAG_TIME_S)
        else:  # Pendulum-v1
            base.state = np.array([float(ref[0]), 0.0])
        info: dict[str, Any] = {}
        obs = None
        for _ in range(n):
            obs, _, _, _, info = env.step(np.zeros(task.n_joints, dtype=env.action_space.dtype))
        return float(task.metrics(obs, info, ref).tracking_error)
    finally:
        env.close()


def trial_errors(logs: list[TrialLog]) -> list[float]:
    """Mean tracking error of each trial's second half."""
    out = []
    for lg in logs:
        e = np.asarray(lg["tracking_error"], dtype=float)
        out.append(float(np.mean(e[int(SETTLED_FRACTION * e.size):])))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--tasks", nargs="+", default=list(PROTOCOL), choices=list(PROTOCOL))
    ap.add_argument("--features", type=int, default=30, help="M (30: short runs)")
    ap.add_argument("--runs", type=Path, default=Path("runs/compensation"))
    ap.add_argument("--out", type=Path,
                    default=ROOT / "benchmarks" / "results" / "compensation.json")
    argv = sys.argv[1:] if argv is None else list(argv)
    command = " ".join(["python benchmarks/compensation.py", *argv])
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error("--seeds must be >= 1")
    # rows of the tasks not run now are kept (one JSON for several invocations)
    old = json.loads(args.out.read_text())["rows"] if args.out.is_file() else []
    rows: list[dict[str, Any]] = [r for r in old if r["task"] not in args.tasks]
    for name in args.tasks:
        task = make_task(name, n_particles=SCENE_PARTICLES if "scene" in name else None)
        trials, steps, beta = PROTOCOL[name]
        threshold = sag_error(task) / 3.0
        for setting, over in settings(beta).items():
            per: dict[bool, list[dict[str, Any]]] = {True: [], False: []}
            for seed in range(args.seeds):
                for comp in (True, False):
                    cfg = MBRLConfig(n_trials=trials, n_steps=steps, n_features=args.features,
                                     seed=seed).override({**over, "compensation": comp})
                    t0 = time.perf_counter()
                    out = args.runs / name / setting / ("compensated" if comp else "plain")
                    res = run_mbrl(task, cfg, out_dir=out / f"seed_{seed:03d}", resume=True)
                    err = trial_errors(res.logs)
                    per[comp].append({
                        "seed": seed, "error_by_trial": err,
                        "Ks_by_trial": [float(np.mean(lg["Ks"])) for lg in res.logs],
                        "sagged_or_failed": bool(max(err[1:]) > threshold),
                        "fallback_steps": int(sum(int(np.sum(lg["fallback"]))
                                                  for lg in res.logs))})
                    print(f"{name} {setting} comp={comp} seed {seed}: error by trial "
                          f"{np.round(err, 3).tolist()} ({time.perf_counter() - t0:.0f} s)",
                          flush=True)
            for comp in (True, False):
                runs = per[comp]
                rows.append({
                    "task": name, "setting": setting, "compensated": comp,
                    "seeds": [r["seed"] for r in runs], "trials": trials, "steps": steps,
                    "limits": over, "n_features": args.features,
                    "error_by_trial": np.mean([r["error_by_trial"] for r in runs],
                                              axis=0).tolist(),
                    "error_unit": ERROR_UNIT[name], "sag_threshold": threshold,
                    "Ks_by_trial": np.mean([r["Ks_by_trial"] for r in runs], axis=0).tolist(),
                    "sagged_or_failed_runs": int(sum(r["sagged_or_failed"] for r in runs)),
                    "per_seed": runs, "command": command})
            write_json(args.out, {"rows": rows, "environment": environment(),
                                  "commands": sorted({r["command"] for r in rows})})
    print(markdown(rows))
    print(f"wrote {args.out}")


def markdown(rows: list[dict[str, Any]]) -> str:
    """The docs' table: error per trial (mean over seeds), mean Ks, sagged or failed runs."""
    out = ["| task | limits | centred on | error by trial (mean of seeds) | Ks by trial | "
           "sagged or failed |", "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        err = " / ".join(f"{e:.3f}" for e in r["error_by_trial"])
        ks = " / ".join(f"{k:.2f}" for k in r["Ks_by_trial"])
        out.append(f"| {r['task']} | {r['setting']} | {'u_c' if r['compensated'] else '0'} | "
                   f"{err} {r['error_unit']} | {ks} | {r['sagged_or_failed_runs']} / "
                   f"{len(r['seeds'])} |")
    return "\n".join(out)


if __name__ == "__main__":
    main()
