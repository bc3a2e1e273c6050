"""benchmarks/closed_loop.py end to end on a tiny protocol: the JSON its checks rely on, for both
tasks, and the pairing of configurations on the same seeds."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from csmbrl.loop.results import load_trials, top_fraction_mean

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.mujoco, pytest.mark.slow]  # child processes running the scenes


@pytest.mark.parametrize("task", ["mixing", "scooping"])
def test_closed_loop_script_writes_the_configs_side_by_side(task: str, tmp_path: Path) -> None:
    out, runs = tmp_path / "cl.json", tmp_path / "runs"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "closed_loop.py"), "--quick",
                    "--task", task, "--particles", "20", "--trials", "2", "--steps", "6",
                    "--settings", "baseline-1", "--configs", "sqp-gn", "sqp-gn-budget8",
                    "--budget", "none", "--out", str(out), "--runs", str(runs)],
                   capture_output=True, text=True, env=env, cwd=tmp_path, check=True)
    res = json.loads(out.read_text())
    assert res["default"] == "sqp-gn"  # the configuration PMPCConfig() is
    assert res["protocol"]["task"] == task and res["protocol"]["particles"] == 20
    for name in ("sqp-gn", "sqp-gn-budget8"):
        c = res["configs"][name]
        for key in ("solve_ms_median", "solve_ms_p99", "solve_ms_max", "fallbacks_trained",
                    "error_by_trial_cm", "top5_force_by_trial_n"):
            assert key in c, key
        # the numbers are those of the run's trial files
        logs = load_trials(runs / name / "baseline-1" / "seed0", range(2))
        np.testing.assert_allclose(c["error_by_trial_cm"],
                                   [100 * np.mean(lg["tracking_error"]) for lg in logs])
        np.testing.assert_allclose(c["top5_force_by_trial_n"],
                                   [top_fraction_mean(lg["contact_force"], 0.05) for lg in logs])
        planned = logs[1]["solver_status"] != "random"
        assert c["n_solves_trained"] == int(planned.sum()) == 6
        assert c["solve_ms_max"] == pytest.approx(1e3 * logs[1]["solve_time"][planned].max())
        torque = c["by_setting"]["baseline-1"]["top5_torque_by_trial_nm"]
        np.testing.assert_allclose(torque, [top_fraction_mean(
            np.abs(lg["joint_torque"]).max(axis=1), 0.05) for lg in logs])
        # the machine's speed beside the run: a solve's time, in the files' units
        (run,) = [r for r in res["runs"] if r["config"] == name]
        probes = [run["probe_ms_start"], run["probe_ms_end"]]
        assert all(np.isfinite(probes)) and min(probes) > 0
        assert c["probe_ms_median"] == pytest.approx(np.median(probes))
        assert c["solve_median_over_probe"] == pytest.approx(c["solve_ms_median"]
                                                             / c["probe_ms_median"])
    # the same seed: the random first trial is the same run, the budgets differ from trial 2
    a = load_trials(runs / "sqp-gn" / "baseline-1" / "seed0", range(2))
    b = load_trials(runs / "sqp-gn-budget8" / "baseline-1" / "seed0", range(2))
    np.testing.assert_array_equal(a[0]["control"], b[0]["control"])
    pairs = res["configs"]["sqp-gn-budget8"]["default_minus_this"]
    assert {k: v["n_pairs"] for k, v in pairs.items()} == {
        "error_cm": 1, "top5_force_n": 1, "top5_torque_nm": 1}
    assert pairs["error_cm"]["mean"] == pytest.approx(
        res["configs"]["sqp-gn"]["error_by_trial_cm"][1]
        - res["configs"]["sqp-gn-budget8"]["error_by_trial_cm"][1])
