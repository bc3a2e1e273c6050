"""benchmarks/budget.py: its help, and a tiny three-budget study end to end on Pendulum-v1 (the
JSON's rows recomputed from the run folders, the budgets' configs, resume)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from csmbrl.loop.results import load_trials, read_json

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "budget.py"


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


def test_help_names_the_options() -> None:
    out = subprocess.run([sys.executable, str(SCRIPT), "--help"], capture_output=True,
                         text=True, env=_env(), check=True).stdout
    for option in ("--tasks", "--budgets", "--seeds", "--collect", "--runs-dir", "--out"):
        assert option in out


@pytest.mark.slow
def test_tiny_study_writes_the_rows(tmp_path: Path) -> None:
    out, runs = tmp_path / "budget.json", tmp_path / "runs"
    cmd = [sys.executable, str(SCRIPT), "--tasks", "pendulum", "--seeds", "2", "--trials", "3",
           "--steps", "6", "--features", "8", "--out", str(out), "--runs-dir", str(runs)]
    first = subprocess.run(cmd, capture_output=True, text=True, env=_env(), check=True)
    assert "6 runs to do" in first.stdout
    data = json.loads(out.read_text())
    assert "environment" in data and data["budgets"] == {"default": 2, "budget8": 8,
                                                         "converged": None}
    (row,) = data["rows"]
    assert row["task"] == "pendulum" and row["seeds"] == [0, 1] and row["error_unit"] == "rad"
    assert row["period_ms"] == pytest.approx(50.0)  # Pendulum-v1's dt
    for budget, evaluations in data["budgets"].items():
        folders = [runs / "pendulum" / budget / f"seed_{s:03d}" for s in (0, 1)]
        for f in folders:  # only the budget differs from the run default
            cfg = read_json(f / "config.json")
            assert cfg["pmpc"]["max_evaluations"] == evaluations
            assert cfg["limits"]["measure"] == "prior" and cfg["n_trials"] == 3
        logs = [load_trials(f) for f in folders]
        err = np.mean([[np.mean(lg["tracking_error"]) for lg in run] for run in logs], axis=0)
        assert row[f"{budget}_error_by_trial"] == pytest.approx(err.tolist(), rel=1e-12)
        solve = np.concatenate([lg["solve_time"] for run in logs for lg in run[1:]])
        assert row["solve_ms_max"][budget] == pytest.approx(1e3 * solve.max(), rel=1e-12)
        assert row["over_period"][budget] == float(np.sum(solve > 0.05))
        assert row["fallbacks"][budget] == float(sum(np.sum(lg["fallback"]) for run in logs
                                                     for lg in run[1:]))
    d = row["default_minus_converged_last_trial"]
    assert d["ci95"][0] <= d["mean"] <= d["ci95"][1]
    # rerunning resumes: nothing left to run, the same rows
    again = subprocess.run(cmd, capture_output=True, text=True, env=_env(), check=True)
    assert "0 runs to do" in again.stdout
    assert json.loads(out.read_text())["rows"][0]["default_error_by_trial"] == \
        row["default_error_by_trial"]
