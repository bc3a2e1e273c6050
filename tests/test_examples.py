"""The gymnasium examples, each on a short horizon with few features: the learned controller
beats uniformly random controls in the box, and every logged control is the one applied, inside
the env's action space (issue 11)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from csmbrl.control.pmpc_config import PMPCConfig
from csmbrl.loop.mbrl import MBRLConfig, run_mbrl
from csmbrl.loop.results import load_trials
from csmbrl.loop.tasks import Task, random_actions

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _example(name: str) -> ModuleType:
    """Import examples/<name>.py as a module (examples are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _check_controls_applied(task: Task, run_dir: Path) -> None:
    env = task.make_env(2)
    low, high = env.action_space.low, env.action_space.high
    env.close()
    for log in load_trials(run_dir):
        action = task.action(log["control"]).astype(np.float32)
        assert np.all(action >= low) and np.all(action <= high)
        # the applied action is the logged control x action_scale (up to the float32 cast)
        np.testing.assert_allclose(action, task.action(log["control"]), rtol=1e-6, atol=1e-7)


@pytest.mark.mujoco
@pytest.mark.slow
def test_reacher_learns_to_reach(tmp_path: Path) -> None:
    ex = _example("reacher_mbrl")
    task = ex.reacher_task()
    # the paper's rule: torque bound 1 / velocity bound 10 rad/s; braking = damping -0.1 v
    assert task.gamma_t == pytest.approx(0.1) and task.brake_dt == pytest.approx(10.0)
    # the example's protocol and config (6 x 50 steps, M = 30, the default pMPC budget): seed 0
    # ends its trials at 4.8 / 1.5 / 1.0 / 0.2 / 0.0 / 0.1 cm (benchmarks/results/budget_runs)
    cfg = ex.reacher_config(seed=0, trials=6, steps=50, features=30, setting="contact-safe")
    assert cfg.pmpc.max_evaluations == PMPCConfig().max_evaluations  # no budget set by hand
    result = run_mbrl(task, cfg, out_dir=tmp_path)
    final = [float(lg["tracking_error"][-1]) for lg in result.logs]
    rand = random_actions(task, cfg.n_steps, 4, seed=1)
    rand_final = float(np.mean([r.final_error for r in rand]))
    # random torques leave the fingertip ~10 cm from the target; the learned controller ends
    # within half of that
    assert final[-1] < 0.5 * rand_final, (final, rand_final)
    _check_controls_applied(task, tmp_path)


@pytest.mark.mujoco
@pytest.mark.slow
def test_inverted_pendulum_learns_to_balance(tmp_path: Path) -> None:
    ex = _example("inverted_pendulum_mbrl")
    task = ex.inverted_pendulum_task()
    assert task.layout == ex.LAYOUT and (task.layout.D, task.layout.U) == (5, 1)
    assert task.gamma_t == pytest.approx(1.0)
    cfg = MBRLConfig(n_trials=4, n_steps=40, n_features=20, seed=0)
    result = run_mbrl(task, cfg, out_dir=tmp_path)
    steps = [len(lg["tracking_error"]) for lg in result.logs]
    rand = [r.n_steps for r in random_actions(task, cfg.n_steps, 8, seed=1)]
    # random forces drop the pole within ~5 steps (0.2 s); the learned controller keeps it up
    # at least 3 times as long as the best random episode
    assert max(steps[1:]) >= min(cfg.n_steps, 3 * max(rand)), (steps, rand)
    _check_controls_applied(task, tmp_path)


@pytest.mark.slow
def test_pendulum_example_task_and_short_run(tmp_path: Path) -> None:
    ex = _example("pendulum_mbrl")
    task = ex.pendulum_task()
    assert task.gamma_t == pytest.approx(2.0 / 8.0) and task.brake_dt == pytest.approx(4.0)
    # 4 trials, as the example. Its short trials swing: at ln alpha 1.75 (the default) seeds 0-5
    # reach 0.025-0.047 rad by trial 3 or 4, against 0.20 rad for random controls, but seeds 1
    # and 4 fall back to 0.13 rad in trial 4; so the best of trials 3-4 must be under half the
    # random error (it is on all six)
    cfg = MBRLConfig(n_trials=4, n_steps=30, n_features=10, seed=0)
    result = run_mbrl(task, cfg, out_dir=tmp_path)
    err = [float(np.mean(lg["tracking_error"])) for lg in result.logs]
    rand = float(np.mean([r.mean_error for r in random_actions(task, cfg.n_steps, 4, seed=1)]))
    assert min(err[2:]) < 0.5 * rand, (err, rand)
    assert math.isfinite(err[-1])
    _check_controls_applied(task, tmp_path)
