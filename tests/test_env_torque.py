"""``info["joint_torque"]`` of the arm envs (issue 15, item 1) against MuJoCo and a closed form."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest

from csmbrl.envs.base import ArmSceneEnv
from csmbrl.envs.mixing import MixingEnv
from csmbrl.envs.scooping import ScoopingEnv
from csmbrl.loop.mbrl import MBRLConfig, run_mbrl
from csmbrl.loop.results import load_trial, load_trials
from csmbrl.loop.tasks import make_task

pytestmark = pytest.mark.mujoco


def test_joint_torque_is_the_step_mean_of_mujocos_qfrc_actuator() -> None:
    """Replay one stirring step on a copy of MjData with the documented ramp
    v_cmd = v_0 + u dt j / n and average MuJoCo's qfrc_actuator (the servo force in joint space)
    over the n physics steps: same simulation, so agreement to rounding of the contact solver.
    With MuJoCo 4.2.0 the replay on a copied MjData ends 6e-11 relative off the env's own step
    (the test passed at 1e-12 with the MuJoCo that CI installed before): the tolerance is 1e-8
    relative, where a wrong formula (the last substep's force instead of the mean over the
    ramp) is 3-13 % off here."""
    env = MixingEnv(n_particles=60, wall_height=0.2, settle_time=0.5)
    obs, _ = env.reset(seed=2)
    u = np.array([2.0, -1.5])
    for _ in range(3):  # into the pile first, so the servos carry a contact load
        obs, _, _, _, _ = env.step(u)
    m, d = env.model, env.data
    replay = mujoco.MjData(m)
    mujoco.mj_copyData(replay, m, d)
    dofs = [m.joint(j).dofadr[0] for j in env.joint_names]
    acts = [m.actuator(f"{j}_velocity").id for j in env.joint_names]
    v0 = obs[2:]
    expected = np.zeros(2)
    for j in range(1, env.n_substeps + 1):
        replay.ctrl[acts] = np.clip(v0 + u * env.dt * j / env.n_substeps,
                                    -env.max_velocity, env.max_velocity)
        mujoco.mj_step(m, replay)
        expected += replay.qfrc_actuator[dofs]
    expected /= env.n_substeps
    _, _, _, _, info = env.step(u)
    assert info["joint_torque"].shape == (2,)
    assert np.max(np.abs(expected)) > 0.1  # a real load, not two zeros
    np.testing.assert_allclose(info["joint_torque"], expected, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize(("make", "force"), [
    (lambda: MixingEnv(n_particles=0, velocity_command="integrated"), [3.0, -2.0, 0.0]),
    (lambda: ScoopingEnv(n_particles=0, velocity_command="integrated"), [1.0, 0.5, -2.0]),
])
def test_joint_torque_of_a_static_hold_against_a_known_force(make: object, force: list) -> None:
    """Static hold against a force F (N) at the tool's centre of mass: with u = 0 the servo
    commands v = 0 ("integrated"), so the arm yields at the steady drift v where the servo
    (-kv v), the joint damping (-b v) and J^T F balance; the servo torque is then
    tau = -kv / (kv + b) J^T F (N m), J the (3, k) translational Jacobian of the tool's centre
    of mass. Gravity does not enter: the mixing joints are vertical and the scooping arm is
    gravity-compensated, and ``joint_torque`` is net of that compensation.

    Tolerance: the drift |v| = |J^T F| / (kv + b) <= 0.02 rad/s moves the arm by <= 2e-3 rad
    over a 0.1 s step, which changes J (taken at the end of the step) by about that fraction
    of |tau| <= 1.1 N m; atol 5e-3 N m covers it with a margin."""
    env: ArmSceneEnv = make()  # type: ignore[operator]
    env.reset(seed=0)
    m, d = env.model, env.data
    body = m.body(env.tool_body).id
    d.xfrc_applied[body, :3] = force
    for _ in range(5):  # the drift settles within ~M / (kv + b), milliseconds
        obs, _, _, _, info = env.step(np.zeros(env.n_joints))
    jac = np.zeros((3, m.nv))
    mujoco.mj_jacBodyCom(m, d, jac, None, body)
    dofs = [m.joint(j).dofadr[0] for j in env.joint_names]
    kv = env.config.kv
    tau = -kv / (kv + m.dof_damping[dofs]) * (jac[:, dofs].T @ np.asarray(force))
    np.testing.assert_allclose(info["joint_torque"], tau, rtol=0, atol=5e-3)
    assert np.max(np.abs(tau)) > 0.3  # the check is not on two near-zero numbers
    # the compensated gravity torque is large next to that tolerance: counting it would fail
    if isinstance(env, ScoopingEnv):
        assert np.max(np.abs(d.qfrc_gravcomp[dofs])) > 1.0


def test_joint_torque_in_reset_and_scooping_info() -> None:
    env = ScoopingEnv(n_particles=10, settle_time=0.2)
    _, info = env.reset(seed=0)
    assert info["joint_torque"].shape == (4,) and np.all(np.isfinite(info["joint_torque"]))
    _, _, _, _, info = env.step(np.zeros(4))
    assert info["joint_torque"].shape == (4,)


class _Recorder:
    """Env factory that keeps every step's info, to compare with what the loop logged."""

    def __init__(self, make: Any) -> None:
        self.make, self.infos = make, []  # type: ignore[var-annotated]

    def __call__(self, seed: int) -> Any:
        env = self.make(seed)
        step = env.step

        def recorded(action: Any) -> Any:
            out = step(action)
            self.infos.append(out[4])
            return out

        env.step = recorded
        return env


def test_trial_file_holds_the_envs_joint_torque(tmp_path: Path) -> None:
    task = make_task("mixing", n_particles=20)
    recorder = _Recorder(task.make_env)
    config = MBRLConfig(n_trials=1, n_steps=4, n_features=10, seed=0)
    run_mbrl(replace(task, make_env=recorder), config, out_dir=tmp_path)
    (log,) = load_trials(tmp_path)
    expected = np.array([info["joint_torque"] for info in recorder.infos])
    assert log["joint_torque"].shape == (4, 2)
    np.testing.assert_array_equal(log["joint_torque"], expected)
    # a trial file written before the field existed still loads (resume): torque unknown, NaN
    old = {name: log[name] for name in log.arrays if name != "joint_torque"}
    path = tmp_path / "trial_000.npz"
    np.savez(path, trial=np.asarray(0), **old)
    assert np.all(np.isnan(load_trial(path)["joint_torque"]))
    assert load_trial(path)["joint_torque"].shape == (4, 2)
