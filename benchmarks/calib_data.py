"""Closed-loop data for ``benchmarks/calibration.py``: runs of Algorithm 1, cached on disk.

Each run is ``csmbrl.run_mbrl`` (contact-safe, ln alpha_s = ln alpha_t = 6, the pMPC's default
solver, ||Sigma_p|| from latent + noise variance as the loop's default, or the paper's latent
variance) on one task and seed, written trial by trial into ``ROOT/<task>[_latent]/seed_XXX``
(resumable: a rerun continues where it stopped; a folder that already holds the trials asked
for is read, not rerun).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import gymnasium as gym
import numpy as np

from csmbrl.loop.mbrl import MBRLConfig, run_mbrl
from csmbrl.loop.results import TrialLog, completed_trials, load_trials
from csmbrl.loop.tasks import StepMetrics, Task, gym_task, make_task

__all__ = ["RunSpec", "ensure_run", "pendulum_task", "task_by_name"]


# ------------------------------------------------------------- Pendulum-v1 (as examples/)
def _pendulum_reference(env: gym.Env, t: float) -> np.ndarray:
    """theta_ref(t) = pi + 0.3 sin(2 pi t / 3) (examples/pendulum_mbrl.py)."""
    return np.array([math.pi + 0.3 * math.sin(2.0 * math.pi * t / 3.0)])


def _pendulum_observe(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.array([math.atan2(obs[1], obs[0])]), np.array([obs[2]])


def _pendulum_loss() -> ca.Function:
    s = ca.SX.sym("s", 6)
    ref = ca.SX.sym("ref", 1)
    loss = 1.0 - (s[1] * ca.cos(ref) + s[0] * ca.sin(ref))
    return ca.Function("pendulum_loss", [s, ref], [loss], ["s", "ref"], ["l"])


def _pendulum_metrics(obs: np.ndarray, info: Mapping[str, Any], ref: np.ndarray) -> StepMetrics:
    theta = math.atan2(obs[1], obs[0])
    err = abs(math.remainder(theta - float(ref[0]), 2.0 * math.pi))
    tip = np.array([math.sin(theta), math.cos(theta), 0.0])
    return StepMetrics(err, 0.0, tip, np.array([math.sin(ref[0]), math.cos(ref[0]), 0.0]))


class _HangingStart(gym.Wrapper):
    """Reset to theta = pi +- 0.2 rad at rest (Pendulum-v1 resets anywhere on the circle)."""

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(**kwargs)
        theta = math.pi + self.unwrapped.np_random.uniform(-0.2, 0.2)
        self.unwrapped.state = np.array([theta, 0.0])  # type: ignore[attr-defined]
        return np.array([math.cos(theta), math.sin(theta), 0.0], dtype=np.float32), {}


def pendulum_task() -> Task:
    """Pendulum-v1 swinging +-0.3 rad around hanging (the task of examples/pendulum_mbrl.py)."""
    return gym_task("Pendulum-v1", _pendulum_loss(), _pendulum_reference, _pendulum_observe,
                    _pendulum_metrics, name="pendulum", wrapper=_HangingStart)


def task_by_name(name: str) -> Task:
    """``mixing100``, ``mixing900``, ``scooping`` or ``pendulum``."""
    if name.startswith("mixing"):
        return make_task("mixing", n_particles=int(name[len("mixing"):]))
    if name == "scooping":
        return make_task("scooping")
    if name == "pendulum":
        return pendulum_task()
    raise ValueError(f"unknown task {name!r}")


@dataclass(frozen=True)
class RunSpec:
    """One closed-loop run: task name, seed, trials x steps, loop M, limits' variance
    (``MBRLConfig.variance``: "latent+noise", the loop's default, or "latent"), ln alpha."""

    task: str
    seed: int
    trials: int
    steps: int
    features: int = 30
    variance: str = "latent+noise"
    ln_alpha: float = 6.0

    def folder(self, root: Path) -> Path:
        tag = "" if self.variance == "latent+noise" else f"_{self.variance.replace('+', '_')}"
        if self.ln_alpha != 6.0:
            tag += f"_ln{self.ln_alpha:g}"
        return root / f"{self.task}{tag}" / f"seed_{self.seed:03d}"

    def config(self) -> MBRLConfig:
        extra: dict[str, Any] = {"gamma_t": 0.25} if self.task == "pendulum" else {}
        return MBRLConfig(n_trials=self.trials, n_steps=self.steps, n_features=self.features,
                          seed=self.seed, setting="contact-safe", ln_alpha_s=self.ln_alpha,
                          ln_alpha_t=self.ln_alpha, measure="paper", variance=self.variance,
                          **extra)


def ensure_run(spec: RunSpec, root: Path, progress: bool = True) -> list[TrialLog]:
    """The trials of ``spec``: read from its folder, after running the missing ones."""
    folder = spec.folder(root)
    if len(completed_trials(folder)) < spec.trials:
        run_mbrl(task_by_name(spec.task), spec.config(), out_dir=folder, resume=True,
                 progress=progress)
    return load_trials(folder, range(spec.trials))
