"""The scooping arm's saturated velocity servo: no period-2 limit cycle (issue 15, item 4).

A servo tau = clip(kv (v_cmd - v), +-tau_max) on a joint of inertia M, integrated at step h
with the torque clamped, can flip the velocity by tau_max h / M per physics step and stay
saturated (|v_cmd - v| >= tau_max / kv) when tau_max h / M >= 2 tau_max / kv, i.e.
M <= kv h / 2. The bare wrist (about 0.0032 kg m^2) lies far below kv h / 2 = 0.125 kg m^2 and
did this in the study after a contact jolt (|v| ~ 15 rad/s at every step end for seconds);
the default ``joint_armature`` puts every joint above the bound.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from csmbrl.envs.scooping import ScoopingConfig, ScoopingEnv

pytestmark = pytest.mark.mujoco

WRIST = 3  # index of the wrist among the arm joints (ScoopingConfig.joints)


def _kicked_wrist(config: ScoopingConfig, kick: float, n_steps: int) -> np.ndarray:
    """|wrist velocity| after each of ``n_steps`` physics steps, starting from the reset pose
    with the wrist moving at ``kick`` rad/s and the servos commanded to hold (v_cmd = 0)."""
    env = ScoopingEnv(config=config)
    try:
        env.reset(seed=0)
        m, d = env.model, env.data
        dof = m.joint("wrist").dofadr[0]
        d.qvel[dof] = kick
        d.ctrl[:] = 0.0
        out = []
        for _ in range(n_steps):
            mujoco.mj_step(m, d)
            out.append(abs(float(d.qvel[dof])))
        return np.array(out)
    finally:
        env.close()


def test_default_armature_is_kv_h_over_2_on_every_joint() -> None:
    cfg = ScoopingConfig(n_particles=10)
    env = ScoopingEnv(config=cfg)
    try:
        m = env.model
        arm = [m.dof_armature[m.joint(j).dofadr[0]] for j in cfg.joints]
        np.testing.assert_allclose(arm, cfg.kv * cfg.sim.timestep / 2, rtol=0, atol=0)
        # with it, every joint's inertia at the reset pose exceeds the cycle bound kv h / 2
        assert np.all(m.dof_M0[[m.joint(j).dofadr[0] for j in cfg.joints]]
                      > cfg.kv * cfg.sim.timestep / 2)
    finally:
        env.close()


def test_a_kicked_wrist_settles_with_armature_and_chatters_without() -> None:
    """Kick 15 rad/s (what the study's wrist showed). With the default armature the servo
    brakes it: after 0.2 s (one env step) |v| < 0.1 rad/s. With armature 0 the clamped servo
    keeps flipping it: |v| stays above 5 rad/s at every physics step of that 0.2 s."""
    n = 40  # physics steps of one 0.2 s env step at h = 0.005 s
    damped = _kicked_wrist(ScoopingConfig(n_particles=10), 15.0, n)
    assert damped[-1] < 0.1
    bare = _kicked_wrist(ScoopingConfig(n_particles=10, joint_armature=0.0), 15.0, n)
    assert np.all(bare > 5.0), bare.min()


@pytest.mark.parametrize("bad", [-0.1, float("nan"), True, "0.1"])
def test_joint_armature_is_validated(bad: object) -> None:
    with pytest.raises(ValueError, match="joint_armature"):
        ScoopingConfig(joint_armature=bad)  # type: ignore[arg-type]
