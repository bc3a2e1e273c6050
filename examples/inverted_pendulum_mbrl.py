"""Contact-safe MBRL on gymnasium's InvertedPendulum-v5: balance a pole on a cart.

InvertedPendulum-v5 pushes a cart (a prismatic joint, 1 m either way) with a force in [-3, 3]
(the control here, action_scale 1), steps every dt = 0.04 s, observes [x (m), theta (rad),
x_dot (m/s), theta_dot (rad/s)] and ends the episode once |theta| > 0.2 rad. It is not an arm:
a plain position, an unactuated angle, and only the cart's velocity driven by the control.

- layout: kinds (position, angle, velocity, velocity), actuated = (2,) (the cart's x_dot):
  mu = [sin theta; cos theta; x; x_dot; theta_dot], D = 5, U = 1; ||Sigma_p|| reads the
  variances of sin theta, cos theta and x, Kt the cart velocity;
- the loss of Eq. 10: l = (1 - cos theta) + W_X (x - x_ref)^2 + W_W theta_dot^2, upright, near
  the middle, the pole at rest (dimensionless weights on m^2 and (rad/s)^2);
- the reference: x_ref = 0 (m);
- gamma_t by the paper's rule: force bound 3 / velocity bound 3 m/s = 1 per m/s;
- the result per trial: the steps balanced out of --steps (the env ends a trial on a fall).

Run:  python examples/inverted_pendulum_mbrl.py         (3 seeds, 6 trials of 100 steps = 4 s)
      python examples/inverted_pendulum_mbrl.py --seeds 0 --trials 4 --json runs/ip.json
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import casadi as ca
import gymnasium as gym
import numpy as np

from csmbrl.cli import parse_assignment
from csmbrl.loop.mbrl import MBRLConfig, run_mbrl
from csmbrl.loop.tasks import StepMetrics, Task, gym_task, random_actions
from csmbrl.model.layout import StateLayout

LAYOUT = StateLayout(kinds=("position", "angle", "velocity", "velocity"), actuated=(2,))
W_X = 0.01  # weight of the cart's offset (1/m^2)
W_W = 0.01  # weight of the pole's angular velocity (s^2/rad^2)
VELOCITY_BOUND = 3.0  # m/s, the largest cart speed we want (gamma_t = 3 / 3)


def observe(obs: np.ndarray) -> np.ndarray:
    """x = the observation itself: [x, theta, x_dot, theta_dot]."""
    return np.asarray(obs, dtype=float).ravel()


def balance_loss() -> ca.Function:
    """l(s (10,), ref (1,)) on mu = [sin th, cos th, x, x_dot, th_dot] (LAYOUT)."""
    s = ca.SX.sym("s", 2 * LAYOUT.D)
    ref = ca.SX.sym("ref", 1)
    cos_th = s[LAYOUT.cos][0]
    x = s[LAYOUT.position][0]
    th_dot = s[LAYOUT.velocities][1]
    loss = (1.0 - cos_th) + W_X * (x - ref[0]) ** 2 + W_W * th_dot**2
    return ca.Function("balance_loss", [s, ref], [loss], ["s", "ref"], ["l"])


def reference(env: gym.Env, t: float) -> np.ndarray:
    """x_ref = 0 m: balance over the middle of the rail."""
    return np.zeros(1)


def metrics(obs: np.ndarray, info: Mapping[str, Any], ref: np.ndarray) -> StepMetrics:
    """|theta| (rad) as the error, no contact force, the pole tip (0.6 m pole) and the cart."""
    x, theta = float(obs[0]), float(obs[1])
    tip = np.array([x + 0.6 * np.sin(theta), 0.0, 0.6 * np.cos(theta)])
    return StepMetrics(abs(theta), 0.0, tip, np.array([float(ref[0]), 0.0, 0.6]))


def inverted_pendulum_task() -> Task:
    """The Task: force box +-3, dt = 0.04 s, gamma_t = 3 / VELOCITY_BOUND."""
    return gym_task("InvertedPendulum-v5", balance_loss(), reference, observe, metrics,
                    name="inverted_pendulum", layout=LAYOUT, velocity_bound=VELOCITY_BOUND)


def run(seed: int, trials: int, steps: int, features: int, setting: str,
        out: str | None, overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """One MBRL run and the random-action reference on as many episodes; JSON-able summary.
    ``overrides``: MBRLConfig paths or flat keys (``--set``, e.g. ``measure=paper``)."""
    task = inverted_pendulum_task()
    config = MBRLConfig(n_trials=trials, n_steps=steps, n_features=features, setting=setting,
                        seed=seed).override(dict(overrides or {}))
    result = run_mbrl(task, config, out_dir=None if out is None else f"{out}/seed{seed}")
    rows = [{"trial": lg.trial + 1, "steps": int(len(lg["tracking_error"])),
             "mean_abs_theta": float(np.mean(lg["tracking_error"])),
             "max_abs_u": float(np.max(np.abs(lg["control"])))} for lg in result.logs]
    rand = random_actions(task, steps, trials, seed=1000 + seed)
    return {"seed": seed, "n_steps": steps, "trials": rows,
            "random": {"steps": float(np.mean([r.n_steps for r in rand]))}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--trials", type=int, default=6)
    parser.add_argument("--steps", type=int, default=100, help="steps per trial (0.04 s each)")
    parser.add_argument("--features", type=int, default=20, help="M, Fastfood frequencies")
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
        print(f"seed {seed}: steps balanced of {args.steps}, random actions: "
              f"{res['random']['steps']:.1f}")
        print(f"{'trial':>5} {'steps':>6} {'mean |theta| [rad]':>19} {'max |u|':>8}")
        for r in res["trials"]:
            print(f"{r['trial']:>5} {r['steps']:>6} {r['mean_abs_theta']:>19.3f} "
                  f"{r['max_abs_u']:>8.3f}", flush=True)
        if args.json:  # after every seed, so a long run keeps what it finished
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
