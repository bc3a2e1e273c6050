"""Contact-safe MBRL on gymnasium's Reacher-v5: bring the fingertip of a 2-link arm to a target.

Reacher-v5 takes two joint torques in [-1, 1] (the control here, action_scale 1), steps every
dt = 0.02 s and observes [cos q (2); sin q (2); target (2); q_dot (2); fingertip - target (2)];
every reset draws a new target within 0.2 m. What the task needs to be said:

- coordinates: the two joint angles and velocities, x = [q1, q2, q1_dot, q2_dot]: an arm, so the
  default layout StateLayout(2), mu = [sin q; cos q; q_dot] (angles read with atan2);
- the loss of Eq. 10 on the fingertip, from the 2-link kinematics of reacher.xml (link 0.1 m,
  fingertip 0.11 m beyond the elbow) written in sin/cos:
  p = 0.1 [c1, s1] + 0.11 [c1 c2 - s1 s2, s1 c2 + c1 s2], l = sqrt(||p - ref||^2 + eps^2);
- the reference: the target position (x, y) (m), fixed within a trial;
- gamma_t by the paper's rule: torque bound 1 N m / velocity bound 10 rad/s = 0.1 N m per rad/s;
  the braking fallback is then the damping u = -0.1 q_dot, inside the box.

Run:  python examples/reacher_mbrl.py            (3 seeds, 6 trials of 50 steps, ~1-3 min/seed)
      python examples/reacher_mbrl.py --seeds 0 --trials 3 --json runs/reacher.json
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import casadi as ca
import gymnasium as gym
import numpy as np

from csmbrl.cli import parse_assignment
from csmbrl.loop.mbrl import MBRLConfig, run_mbrl
from csmbrl.loop.tasks import StepMetrics, Task, gym_task, random_actions

LINK_1 = 0.1  # m, shoulder to elbow (reacher.xml)
LINK_2 = 0.11  # m, elbow to fingertip
VELOCITY_BOUND = 10.0  # rad/s, the largest joint speed we want (gamma_t = 1 / 10)
EPS = 1e-4  # m, smoothing of the distance at 0 (finite gradient)


def observe(obs: np.ndarray) -> np.ndarray:
    """x = [q1, q2, q1_dot, q2_dot] from obs [cos q (2); sin q (2); target; q_dot; delta]."""
    o = np.asarray(obs, dtype=float)
    return np.array([math.atan2(o[2], o[0]), math.atan2(o[3], o[1]), o[6], o[7]])


def fingertip(mu: Any) -> Any:
    """Fingertip (x, y) (m) from mu = [s1, s2, c1, c2, ...] (CasADi or numpy)."""
    s1, s2, c1, c2 = mu[0], mu[1], mu[2], mu[3]
    return (LINK_1 * c1 + LINK_2 * (c1 * c2 - s1 * s2),
            LINK_1 * s1 + LINK_2 * (s1 * c2 + c1 * s2))


def reacher_loss() -> ca.Function:
    """l(s (12,), ref (2,)) = ||fingertip(s) - ref|| (m), smoothed at 0 (Eq. 15's position term)."""
    s = ca.SX.sym("s", 12)
    ref = ca.SX.sym("ref", 2)
    x, y = fingertip(s)
    loss = ca.sqrt((x - ref[0]) ** 2 + (y - ref[1]) ** 2 + EPS**2) - EPS
    return ca.Function("reacher_loss", [s, ref], [loss], ["s", "ref"], ["l"])


def reference(env: gym.Env, t: float) -> np.ndarray:
    """The target (x, y) (m) of this episode."""
    return np.asarray(env.unwrapped.get_body_com("target")[:2], dtype=float)  # type: ignore


def metrics(obs: np.ndarray, info: Mapping[str, Any], ref: np.ndarray) -> StepMetrics:
    """Fingertip-target distance (m), no contact force, fingertip and target positions."""
    delta = np.asarray(obs[8:10], dtype=float)
    tip = np.array([ref[0] + delta[0], ref[1] + delta[1], 0.0])
    return StepMetrics(float(np.linalg.norm(delta)), 0.0, tip,
                       np.array([ref[0], ref[1], 0.0]))


def reacher_task() -> Task:
    """The Task: torque box +-1 N m, dt = 0.02 s, gamma_t = 1 / VELOCITY_BOUND."""
    return gym_task("Reacher-v5", reacher_loss(), reference, observe, metrics, name="reacher",
                    velocity_bound=VELOCITY_BOUND)


def reacher_config(seed: int, trials: int, steps: int, features: int, setting: str,
                   overrides: Mapping[str, Any] | None = None) -> MBRLConfig:
    """The run's MBRLConfig: the sizes given, ``overrides`` (MBRLConfig paths or flat keys,
    ``--set``) on top. The pMPC keeps its default budget (real-time iteration): on this task's
    protocol it tracks as well as 8 evaluations or a converged solve, within the 20 ms period
    (benchmarks/results/budget.json, docs/pmpc.md)."""
    config = MBRLConfig(n_trials=trials, n_steps=steps, n_features=features, setting=setting,
                        seed=seed)
    return config.override(dict(overrides or {}))


def run(seed: int, trials: int, steps: int, features: int, setting: str,
        out: str | None, overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """One MBRL run and the random-action reference on as many episodes; JSON-able summary.
    ``overrides``: MBRLConfig paths or flat keys (``--set``, e.g. ``measure=paper``)."""
    task = reacher_task()
    config = reacher_config(seed, trials, steps, features, setting, overrides)
    result = run_mbrl(task, config, out_dir=None if out is None else f"{out}/seed{seed}")
    rows = [{"trial": lg.trial + 1, "mean_cm": 100 * float(np.mean(lg["tracking_error"])),
             "final_cm": 100 * float(lg["tracking_error"][-1]),
             "max_abs_u": float(np.max(np.abs(lg["control"])))} for lg in result.logs]
    rand = random_actions(task, steps, trials, seed=1000 + seed)
    return {"seed": seed, "trials": rows,
            "random": {"mean_cm": 100 * float(np.mean([r.mean_error for r in rand])),
                       "final_cm": 100 * float(np.mean([r.final_error for r in rand]))}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--trials", type=int, default=6)
    parser.add_argument("--steps", type=int, default=50, help="steps per trial (1 s)")
    parser.add_argument("--features", type=int, default=30, help="M, Fastfood frequencies")
    parser.add_argument("--setting", default="contact-safe")
    parser.add_argument("--out", default=None, help="run folders (default: none written)")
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
        print(f"seed {seed}: fingertip-target distance (cm), random actions: mean "
              f"{res['random']['mean_cm']:.1f}, final {res['random']['final_cm']:.1f}")
        print(f"{'trial':>5} {'mean [cm]':>10} {'final [cm]':>11} {'max |u| [N m]':>14}")
        for r in res["trials"]:
            print(f"{r['trial']:>5} {r['mean_cm']:>10.2f} {r['final_cm']:>11.2f} "
                  f"{r['max_abs_u']:>14.3f}", flush=True)
        if args.json:  # after every seed, so a long run keeps what it finished
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
