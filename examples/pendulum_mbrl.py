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
- and, with a small wrapper, that every trial starts hanging at rest (Pendulum-v1 itself resets
  to a random angle anywhere on the circle, so trials would not be comparable).

Run:  python examples/pendulum_mbrl.py --trials 4 --steps 60 --out runs/pendulum
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping
from typing import Any

import casadi as ca
import gymnasium as gym
import numpy as np

from csmbrl.mbrl import MBRLConfig, run_mbrl
from csmbrl.plots import make_figures
from csmbrl.tasks import StepMetrics, Task, gym_task

SWING_RAD = 0.3  # amplitude of the reference swing around the hanging position (rad)
PERIOD_S = 3.0  # period of the reference swing (s)


def reference(env: gym.Env, t: float) -> np.ndarray:
    """theta_ref(t) = pi + 0.3 sin(2 pi t / 3) as a (1,) reference."""
    return np.array([math.pi + SWING_RAD * math.sin(2.0 * math.pi * t / PERIOD_S)])


def observe(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pendulum-v1 obs [cos, sin, theta_dot] -> (theta (1,), theta_dot (1,))."""
    return np.array([math.atan2(obs[1], obs[0])]), np.array([obs[2]])


def pendulum_loss() -> ca.Function:
    """l(s (6,), ref (1,)) = 1 - cos(theta - theta_ref) = 1 - (cos th cos r + sin th sin r)."""
    s = ca.SX.sym("s", 6)
    ref = ca.SX.sym("ref", 1)
    loss = 1.0 - (s[1] * ca.cos(ref) + s[0] * ca.sin(ref))
    return ca.Function("pendulum_loss", [s, ref], [loss], ["s", "ref"], ["l"])


def metrics(obs: np.ndarray, info: Mapping[str, Any], ref: np.ndarray) -> StepMetrics:
    """Angle error (rad), zero contact force, tip and reference tip positions (m, unit length)."""
    theta = math.atan2(obs[1], obs[0])
    err = abs(math.remainder(theta - float(ref[0]), 2.0 * math.pi))
    tip = np.array([math.sin(theta), math.cos(theta), 0.0])
    ref_tip = np.array([math.sin(ref[0]), math.cos(ref[0]), 0.0])
    return StepMetrics(err, 0.0, tip, ref_tip)


class HangingStart(gym.Wrapper):
    """Reset to theta = pi +- 0.2 rad (hanging), at rest, drawn from the env's seeded generator."""

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(**kwargs)
        theta = math.pi + self.unwrapped.np_random.uniform(-0.2, 0.2)
        self.unwrapped.state = np.array([theta, 0.0])  # type: ignore[attr-defined]
        return np.array([math.cos(theta), math.sin(theta), 0.0], dtype=np.float32), {}


def pendulum_task() -> Task:
    """The Task: limits = the action space's +-2 N m, dt = the env's 0.05 s."""
    return gym_task("Pendulum-v1", pendulum_loss(), reference, observe, metrics,
                    name="pendulum", wrapper=HangingStart)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--features", type=int, default=30, help="M, Fastfood frequencies")
    parser.add_argument("--setting", default="contact-safe")
    parser.add_argument("--out", default="runs/pendulum")
    args = parser.parse_args()
    config = MBRLConfig(n_trials=args.trials, n_steps=args.steps, seed=args.seed).override({
        "model.lgmff.n_features": args.features, "limits.setting": args.setting,
        "limits.gamma_t": 0.25})  # paper: gamma_t = u_max / max speed = 2 / 8
    result = run_mbrl(pendulum_task(), config, out_dir=args.out, progress=True)
    print(f"{'trial':>5} {'mean |theta - ref| [rad]':>25} {'mean Ks':>8} {'solve [ms]':>10}")
    for rec in result.trials:
        print(f"{rec['trial'] + 1:>5} {rec['tracking_error_m']:>25.3f} {rec['mean_Ks']:>8.3f} "
              f"{1e3 * rec['mean_solve_time_s']:>10.1f}")
    for path in make_figures(args.out):
        print("wrote", path)


if __name__ == "__main__":
    main()
