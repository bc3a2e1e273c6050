"""The measured-force factor in the MBRL loop (csmbrl.control.force_safety, beyond the paper):
the trial logs hold kappa per step, each control reacts to the force measured one step
before it, stays in the logged limits, and the factor off leaves the run bit-identical."""

from __future__ import annotations

import math

import numpy as np
import pytest

from csmbrl.loop.config import MBRLConfig
from csmbrl.loop.mbrl import run_mbrl
from csmbrl.loop.tasks import make_task

pytestmark = pytest.mark.mujoco

BASE = MBRLConfig(n_trials=2, n_steps=25, n_features=6, seed=1).override(
    {"pmpc.max_evaluations": 8})
#: a threshold below the 100-particle scene's forces (0.5-3 N, docs/pmpc.md) so the factor acts
F0, GAIN = 0.3, 2.0


def test_loop_logs_the_factor_and_reacts_within_one_step(tmp_path) -> None:
    task = make_task("mixing", n_particles=100)
    on = BASE.override({"force.threshold_n": F0, "force.gain": GAIN})
    res = run_mbrl(task, on, out_dir=tmp_path / "on")
    kappas = []
    for log in res.logs:
        f, k = log["contact_force"], log["force_factor"]
        assert k[0] == 1.0  # no force is measured before a trial's first step
        # u_{j+1} carries at most kappa(F_{j+1}), the force measured right after u_j
        expect = np.exp(-GAIN * np.maximum(0.0, f[:-1] - F0))
        assert np.all(k[1:] <= expect * (1 + 1e-12))
        u, lo, hi = log["control"], log["u_min"], log["u_max"]
        assert np.all(lo <= u) and np.all(u <= hi) and np.all(np.abs(u) <= task.u_max)
        kappas.append(k)
    assert np.min(np.concatenate(kappas)) < math.exp(-GAIN * 0.5)  # it acted
    assert res.trials[0]["min_force_factor"] == pytest.approx(float(np.min(kappas[0])))
    assert "+force(F0=0.3,gain=2)" in on.setting_name


def test_factor_off_is_bit_identical_to_a_huge_threshold(tmp_path) -> None:
    """Off (the default) and a threshold no force reaches give the same logs bit for bit (the
    factor is exactly 1, and then the limits are those of Eqs. 11-14)."""
    task = make_task("mixing", n_particles=100)
    cfg = BASE.override({"n_steps": 15})
    a = run_mbrl(task, cfg).logs[1]
    b = run_mbrl(task, cfg.override({"force.threshold_n": 1e9})).logs[1]
    for name in ("control", "u_min", "u_max", "Ks", "Kt", "contact_force", "state"):
        np.testing.assert_array_equal(a[name], b[name])
    assert np.all(a["force_factor"] == 1.0) and set(a["solver_status"]) != {"random"}
