"""Contact-safe MBRL on an environment nobody here wrote: gymnasium's classic-control Pendulum-v1.

Pendulum-v1 observes [cos theta, sin theta, theta_dot] (theta = 0 upright) and takes a torque in
[-2, 2] N m; it is a 1-joint "arm" with a Box action space, so Algorithm 1 runs on it unchanged
once we say

- how to read (theta, theta_dot) from the observation: theta = atan2(obs[1], obs[0]);
- the stage loss as a casadi.Function of the state s = [sin; cos; theta_dot; variances] and a
  reference: here l = 1 - cos(theta - theta_ref), smooth and 0 on the reference;
- the reference over time: a swing of +-0.3 rad around the hanging position, period 3 s (the
  torque needed to hold 0.3 rad off the bottom is 5 sin(0.3) = 1.5 N m < 2, so it is reachable);
- what to log after a step: tracking error |theta - theta_ref| (rad), no contact force, and the
  tip position (unit length) for the figures;
- with a small wrapper, that every trial starts hanging at rest (Pendulum-v1 itself resets
  to a random angle anywhere on the circle, so trials would not be comparable);
- gamma_t by the paper's rule: torque bound 2 N m / the env's speed bound 8 rad/s = 0.25.

Run:  python examples/pendulum_mbrl.py                (3 seeds, 4 trials of 60 steps = 3 s)
      python examples/pendulum_mbrl.py --seeds 0 --out runs/pendulum   (run folder + figures)
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from csmbrl.cli import parse_assignment
from csmbrl.loop.mbrl import MBRLConfig, run_mbrl
from csmbrl.loop.tasks import Task, gym_task, random_actions
from csmbrl.loop.torque_tasks import (
    PendulumHangingStart,
    pendulum_angle_loss,
    pendulum_angle_metrics,
)
from csmbrl.studies.plots import make_figures

SWING_RAD = 0.3  # amplitude of the reference swing around the hanging position (rad)
PERIOD_S = 3.0  # period of the reference swing (s)
VELOCITY_BOUND = 8.0  # rad/s, Pendulum-v1's speed limit (its observation space)


def reference(env: gym.Env, t: float) -> np.ndarray:
    """theta_ref(t) = pi + 0.3 sin(2 pi t / 3) as a (1,) reference."""
    return np.array([math.pi + SWING_RAD * math.sin(2.0 * math.pi * t / PERIOD_S)])


def observe(obs: np.ndarray) -> np.ndarray:
    """Pendulum-v1 obs [cos, sin, theta_dot] -> x = [theta, theta_dot] (the 1-joint arm layout
    StateLayout(1), gym_task's default for one action)."""
    return np.array([math.atan2(obs[1], obs[0]), float(obs[2])])


def pendulum_task() -> Task:
    """The Task: torque box +-2 N m, dt = the env's 0.05 s, gamma_t = 2 / 8 by the paper's rule
    (the env's speed bound 8 rad/s, its observation space), braking = damping -0.25 theta_dot."""
    return gym_task("Pendulum-v1", pendulum_angle_loss(), reference, observe,
                    pendulum_angle_metrics, name="pendulum", wrapper=PendulumHangingStart,
                    velocity_bound=VELOCITY_BOUND)


def run(seed: int, trials: int, steps: int, features: int, setting: str,
        out: str | None, overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """One MBRL run and the random-action reference on as many episodes; JSON-able summary.
    ``overrides``: MBRLConfig paths or flat keys (``--set``, e.g. ``measure=paper``)."""
    task = pendulum_task()
    config = MBRLConfig(n_trials=trials, n_steps=steps, n_features=features, setting=setting,
                        seed=seed).override(dict(overrides or {}))
    out_dir = None if out is None else f"{out}/seed{seed}"
    result = run_mbrl(task, config, out_dir=out_dir)
    if out_dir is not None:
        make_figures(out_dir)
    rows = [{"trial": lg.trial + 1, "mean_err_rad": float(np.mean(lg["tracking_error"])),
             "max_abs_u": float(np.max(np.abs(lg["control"])))} for lg in result.logs]
    rand = random_actions(task, steps, trials, seed=1000 + seed)
    return {"seed": seed, "trials": rows,
            "random": {"mean_err_rad": float(np.mean([r.mean_error for r in rand]))}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--features", type=int, default=30, help="M, Fastfood frequencies")
    parser.add_argument("--setting", default="contact-safe")
    parser.add_argument("--out", default=None, help="run folders and figures (default: none)")
    parser.add_argument("--json", default=None, help="write the table as JSON here")
    parser.add_argument("--set", type=parse_assignment, action="append", default=[],
                        metavar="PATH=VALUE", help="any MBRLConfig path or flat key, e.g. "
                        "measure=paper (repeatable; `csmbrl paths` lists them)")
    args = parser.parse_args()
    results = []
    for seed in args.seeds:
        res = run(seed, args.trials, args.steps, args.features, args.setting, args.out,
                  dict(args.set))
        results.append(res)
        print(f"seed {seed}: mean |theta - ref| (rad), random actions: "
              f"{res['random']['mean_err_rad']:.3f}")
        print(f"{'trial':>5} {'mean |theta - ref| [rad]':>25} {'max |u| [N m]':>14}")
        for r in res["trials"]:
            print(f"{r['trial']:>5} {r['mean_err_rad']:>25.3f} {r['max_abs_u']:>14.3f}",
                  flush=True)
        if args.json:  # after every seed, so a long run keeps what it finished
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
