"""Helpers of tests/test_faults.py: a tiny run of Algorithm 1 on gymnasium's Pendulum-v1, and the
same run in a child process that kills itself (SIGKILL) between a trial's end and the refit.

    python tests/faultkit.py OUT     # run CONFIG into OUT, SIGKILL at the first model refit
"""

from __future__ import annotations

import math
import os
import signal
import sys
from collections.abc import Mapping
from typing import Any

import casadi as ca
import gymnasium as gym
import numpy as np

from csmbrl.loop.mbrl import MBRLConfig, run_mbrl
from csmbrl.loop.tasks import StepMetrics, Task, gym_task
from csmbrl.model.dynamics import DynamicsModel

#: 3 trials (an untrained one, then trained ones), 8 steps, M = 6: seconds per run
CONFIG = MBRLConfig(n_trials=3, n_steps=8, n_features=6, seed=3, gamma_t=0.25, measure="paper",
                    ln_alpha_s=6.0, ln_alpha_t=6.0)  # the configuration these checks were made on


def _reference(env: gym.Env, t: float) -> np.ndarray:
    return np.array([math.pi + 0.3 * math.sin(2 * math.pi * t / 3.0)])


def _observe(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.array([math.atan2(obs[1], obs[0])]), np.array([obs[2]])


def _metrics(obs: np.ndarray, info: Mapping[str, Any], ref: np.ndarray) -> StepMetrics:
    theta = math.atan2(obs[1], obs[0])
    err = abs(math.remainder(theta - float(ref[0]), 2 * math.pi))
    return StepMetrics(err, 0.0, np.array([math.sin(theta), math.cos(theta), 0.0]),
                       np.array([math.sin(ref[0]), math.cos(ref[0]), 0.0]))


def pendulum_task() -> Task:
    """Pendulum-v1 swinging around the hanging position; loss 1 - cos(theta - theta_ref)."""
    s, ref = ca.SX.sym("s", 6), ca.SX.sym("ref", 1)
    loss = ca.Function("l", [s, ref], [1 - (s[1] * ca.cos(ref) + s[0] * ca.sin(ref))])
    return gym_task("Pendulum-v1", loss, _reference, _observe, _metrics, name="pendulum")


def _die(*args: Any, **kwargs: Any) -> None:
    os.kill(os.getpid(), signal.SIGKILL)


if __name__ == "__main__":
    DynamicsModel.fit = _die  # type: ignore[method-assign]  # the refit after trial 1 kills
    run_mbrl(pendulum_task(), CONFIG, out_dir=sys.argv[1])
    sys.exit("the injected kill did not happen")
