"""benchmarks/execution_safety.py: its help, and a tiny paired run end to end (the JSON's rows
recomputed from the run folders it names)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from csmbrl.loop.results import load_trials

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "execution_safety.py"


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


def test_help_names_the_protocol_options() -> None:
    out = subprocess.run([sys.executable, str(SCRIPT), "--help"], capture_output=True,
                         text=True, env=_env(), check=True).stdout
    for option in ("--quick", "--tasks", "--seeds", "--collect", "--force-threshold",
                   "--percentiles", "--runs-dir", "--measure", "--ln-alpha"):
        assert option in out


@pytest.mark.mujoco
def test_model_only_side_is_the_run_default_or_the_named_setting(tmp_path: Path) -> None:
    import runpy

    from csmbrl.loop.mbrl import MBRLConfig

    script = runpy.run_path(str(SCRIPT))
    default = MBRLConfig().setting_name
    for extra, model_only in (([], default),
                              (["--measure", "paper", "--ln-alpha", "6"],
                               "contact-safe(ln_as=6,ln_at=6)")):
        args = script["parse_args"](["--quick", "--seeds", "1", "--collect", "--runs-dir",
                                     str(tmp_path)] + extra)
        proto = script["protocol"]("mixing", args)
        todo, folders = script["specs_for"]("mixing", proto, args)
        assert todo == [] and list(folders) == [model_only, model_only + "+force(F0=1.4,gain=2)"]
    # --first-seed K runs seeds K..N-1 only; the folders (and so the rows) keep every seed
    args = script["parse_args"](["--quick", "--seeds", "3", "--first-seed", "1", "--runs-dir",
                                 str(tmp_path)])
    todo, folders = script["specs_for"]("mixing", script["protocol"]("mixing", args), args)
    assert sorted(spec.config.seed for spec in todo) == [1, 1, 2, 2]
    assert [len(runs) for runs in folders.values()] == [3, 3]


@pytest.mark.mujoco
@pytest.mark.slow
def test_tiny_paired_run_writes_the_rows(tmp_path: Path) -> None:
    out, runs = tmp_path / "es.json", tmp_path / "runs"
    # the paper's (6, 6) pairing: its young limits touch the 20-particle pile in 6 steps, where
    # the run default's (prior measure) stay clear of it and the force ratio has no base
    cmd = [sys.executable, str(SCRIPT), "--quick", "--seeds", "2", "--trials", "4", "--steps",
           "6", "--particles", "20", "--force-threshold", "0", "--measure", "paper",
           "--ln-alpha", "6", "--workers", "1", "--out", str(out), "--runs-dir", str(runs)]
    subprocess.run(cmd, capture_output=True, text=True, env=_env(), cwd=tmp_path, check=True)
    res = json.loads(out.read_text())
    assert "environment" in res and res["protocol"]["mixing"]["force"]["threshold_n"] == 0.0
    model, forced = res["rows"]
    assert model["task"] == forced["task"] == "mixing"
    assert model["seeds"] == forced["seeds"] == [0, 1]
    assert model["ratio_to_model_only"] == 1.0 and model["diff_ci95"] is None
    assert forced["setting"].startswith("contact-safe(ln_as=6,ln_at=6)+force(F0=0")

    def max24(run: str) -> float:
        logs = load_trials(run)
        return float(max(np.max(lg["contact_force"]) for lg in logs[1:4]))

    m = [max24(r) for r in model["runs"]]
    f = [max24(r) for r in forced["runs"]]
    assert model["max_force_trials_2_4_n"] == pytest.approx(np.mean(m), rel=1e-12)
    assert forced["ratio_to_model_only"] == pytest.approx(np.mean(f) / np.mean(m), rel=1e-12)
    assert forced["diff_ci95"]["mean"] == pytest.approx(np.mean(f) - np.mean(m), abs=1e-9)
    lo, hi = forced["diff_ci95"]["ci95"]
    assert lo <= forced["diff_ci95"]["mean"] <= hi
    err8 = [100 * float(np.mean(load_trials(r)[3]["tracking_error"])) for r in model["runs"]]
    assert model["error_trial8_cm"] == pytest.approx(np.mean(err8), rel=1e-12)
    # rerunning resumes: nothing left to run, the same rows
    again = subprocess.run(cmd, capture_output=True, text=True, env=_env(), cwd=tmp_path,
                           check=True)
    assert "0 runs to do" in again.stdout
    assert json.loads(out.read_text())["rows"][1]["max_force_trials_2_4_n"] == \
        forced["max_force_trials_2_4_n"]
    # a committed run is reused only where today's scene reproduces its first step
    import runpy

    from csmbrl.loop.results import TrialLog, load_trial, save_trial
    from csmbrl.loop.tasks import make_task

    same_scene = runpy.run_path(str(SCRIPT))["same_scene"]
    run = Path(model["runs"][0])
    task = make_task("mixing", n_particles=20)
    assert same_scene(task, run, 0)
    log = load_trial(run / "trial_000.npz")
    arrays = dict(log.arrays)
    arrays["contact_force"] = arrays["contact_force"] + 1e-6
    save_trial(run, TrialLog(0, arrays))
    assert not same_scene(task, run, 0)
