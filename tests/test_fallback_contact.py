"""The pMPC's default fallback in contact: a failed solve brakes, and the stick force falls."""

from __future__ import annotations

import numpy as np
import pytest

from csmbrl.control.limits import LimitsConfig, control_limits
from csmbrl.control.pmpc import PMPC, PMPCConfig
from csmbrl.loop.tasks import make_task
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.layout import StateLayout

pytestmark = pytest.mark.mujoco  # the mixing scene


def test_failed_solves_in_the_pile_brake_and_the_force_falls() -> None:
    task = make_task("mixing", n_particles=100)
    layout = StateLayout(2)
    model = DynamicsModel(layout, n_features=8, seed=0)  # the solver never gets to run
    limits = LimitsConfig.from_log(6.0, 6.0, u_min=task.u_min, u_max=task.u_max)
    # a time budget no evaluation fits in: every solve fails and falls back
    pm = PMPC.from_model(model, task.loss, limits,
                         PMPCConfig(time_budget_s=1e-9, brake_dt=task.dt * task.action_scale),
                         loss_hessian=task.loss_hessian)
    theta = model.parameters()
    stir = np.array([0.2, -0.1])  # rad/s per step: the stick ploughs through the pile
    onset, after = 6, 6

    def run(brake: bool) -> list[float]:
        env = task.make_env(onset + after + 1)
        obs, _ = env.reset(seed=0)
        forces = []
        for j in range(onset + after):
            u = stir
            if brake and j >= onset:
                th, vel = task.observe(obs)
                s = np.concatenate([layout.from_angles(th, vel), np.zeros(layout.D)])
                refs = np.vstack([task.reference(env, (j + 1 + k) * task.dt) for k in range(3)])
                res = pm.solve(s, refs, theta)
                assert res.fallback == "brake" and not res.success
                assert control_limits(layout, limits, s).contains(res.u0)
                u = res.u0
            obs, _, _, _, info = env.step((u * task.action_scale).astype(np.float32))
            forces.append(float(info["contact_force"]))
        env.close()
        return forces

    braked, pushed = run(True), run(False)
    assert braked[:onset] == pushed[:onset]  # the same history up to the failure
    at = braked[onset - 1]
    assert at > 1.0  # the stick is in the particles when the solver fails (N)
    # braking: the force ends well below its value at the failure and below the pushed branch
    # (which keeps the previous, accelerating plan: the shifted_plan fallback's behaviour)
    assert braked[-1] < 0.5 * at
    assert max(braked[onset + 2:]) < at
    assert np.mean(braked[onset:]) < np.mean(pushed[onset:])
