"""Replayed scooping trials: the replay reproduces the trial file bit for bit, the outcome
records equal the env's own counts and torques, the study statistics and the script's report
follow from them, and a replay that departs from its trial raises."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from csmbrl.loop.mbrl import MBRLConfig, run_mbrl
from csmbrl.loop.replay import (
    SCOOP_MIN_PARTICLES,
    replay_trial,
    scoop_record,
    scooping_outcomes,
    trial_env_seed,
)
from csmbrl.loop.results import TrialLog, load_trials, read_json, top_fraction_mean
from csmbrl.loop.tasks import make_task
from csmbrl.studies.study import scooping_findings_table, scooping_statistics
from csmbrl.studies.sweep import RunSpec, run_job, sweep_specs

pytestmark = [pytest.mark.mujoco, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
N_PARTICLES, STEPS = 20, 4


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """baseline-1 and contact-safe (5, 5), seed 0, 2 trials (random, then pMPC) with the hook."""
    root = tmp_path_factory.mktemp("scoop")
    base = MBRLConfig(n_trials=2, n_steps=STEPS, n_features=10, measure="paper")  # the study's
    for spec in sweep_specs("scooping", ["baseline-1", "contact-safe:5:5"], [0], base, root,
                            n_particles=N_PARTICLES, resume=True,
                            after_run="csmbrl.loop.replay:scooping_outcomes"):
        run_job(spec)
    return root


def test_outcomes_are_the_replayed_env_info(study: Path) -> None:
    run = study / "contact-safe_as5_at5" / "seed_000"
    out = read_json(run / "outcomes.json")
    assert out["scoop_min_particles"] == SCOOP_MIN_PARTICLES
    logs = load_trials(run)
    assert [r["trial"] for r in out["trials"]] == [0, 1]
    task = make_task("scooping", n_particles=N_PARTICLES)
    env = task.make_env(STEPS)
    try:
        rep = replay_trial(task, env, 0, logs[1])
        rec = scoop_record(logs[1], rep)
        # the same numbers as the hook wrote; torques straight from info['joint_torque']
        assert rec == out["trials"][1]
        tau = np.abs(rep["info_joint_torque"])
        assert tau.shape == (STEPS, 4)
        assert rec["max_torque_nm"] == float(tau.max())
        assert rec["top5_torque_nm"] == top_fraction_mean(tau.max(axis=1), 0.05)
        assert rec["transferred"] == int(rep["info_particles_transferred"][-1])
        assert rec["scoop"] == (rec["transferred"] >= SCOOP_MIN_PARTICLES)
        # the loop's own torque log (trial file) is what the replay measures
        np.testing.assert_array_equal(logs[1]["joint_torque"], rep["info_joint_torque"])
        # a changed control departs from the trial file and is refused
        arrays = dict(logs[1].arrays)
        arrays["control"] = arrays["control"] + 0.01
        with pytest.raises(RuntimeError, match="departs from its trial file"):
            replay_trial(task, env, 0, TrialLog(1, arrays))
    finally:
        env.close()


@dataclass(frozen=True)
class _SeedRecorder:
    """Env factory that records the seeds the loop resets with (in a file: runs may spawn)."""

    make_env: Any
    path: str

    def __call__(self, n_steps: int) -> Any:
        recorder, path = self, self.path

        class Recording(gym.Wrapper):
            def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
                with open(path, "a") as f:
                    f.write(f"{seed}\n")
                return super().reset(seed=seed, options=options)

        return Recording(recorder.make_env(n_steps))


def test_replay_resets_with_the_loops_seeds(tmp_path: Path) -> None:
    # the arm's path and the tool force do not depend on the pile when the spoon touches
    # nothing, so the reset seed is checked against the loop itself
    task = make_task("scooping", n_particles=N_PARTICLES)
    rec = tmp_path / "seeds.txt"
    task = replace(task, make_env=_SeedRecorder(task.make_env, str(rec)))
    run_mbrl(task, MBRLConfig(n_trials=2, n_steps=1, n_features=5, seed=7))
    seeds = [int(x) for x in rec.read_text().split()]
    assert seeds == [trial_env_seed(7, 0), trial_env_seed(7, 1)]
    assert len(set(seeds)) == 2


def test_renders_and_no_second_replay(study: Path) -> None:
    run = study / "baseline-1" / "seed_000"
    for which in ("start", "end"):
        from PIL import Image

        img = np.asarray(Image.open(run / f"render_{which}.png"))
        assert img.ndim == 3 and img.shape[2] == 3 and img.std() > 0  # a picture, not a blank
    stamp = (run / "outcomes.json").stat().st_mtime_ns
    task = make_task("scooping", n_particles=N_PARTICLES)
    assert len(scooping_outcomes(task, run, 0)) == 2
    assert (run / "outcomes.json").stat().st_mtime_ns == stamp  # nothing left to replay


def test_scooping_statistics_table_and_report(study: Path, tmp_path: Path) -> None:
    st = scooping_statistics(study)
    assert sorted(st) == ["baseline-1", "contact-safe(ln_as=5,ln_at=5)"]
    for name, r in st.items():
        slug = "baseline-1" if name == "baseline-1" else "contact-safe_as5_at5"
        recs = read_json(study / slug / "seed_000" / "outcomes.json")["trials"]
        assert r["n_seeds"] == 1 and r["n_trials"] == 2
        assert r["spilled_by_trial"] == [float(x["spilled"]) for x in recs]
        assert r["scoops_by_trial"] == [float(x["scoop"]) for x in recs]
        assert r["top5_torque_by_trial_nm"] == [x["top5_torque_nm"] for x in recs]
        assert r["error_by_trial_cm"] == [x["tracking_error_cm"] for x in recs]
        assert np.all(np.isnan(r["n_scoops_ci95"]))  # one seed: no interval
    table = scooping_findings_table(st)
    assert table.count("\n| ") == 4 and "contact-safe(ln_as=5,ln_at=5): " in table
    out = tmp_path / "scoop.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "paper_scooping.py"),
                    "--report-only", "--quick", "--trials", "2", "--seeds", "1",
                    "--runs-dir", str(study), "--out", str(out)], check=True, env=env,
                   cwd=tmp_path, capture_output=True)
    js = read_json(out)
    assert js["baseline-1"]["protocol"]["trials"] == 2
    for key in ("scoops_by_trial", "spilled_by_trial", "top5_torque_by_trial_nm",
                "error_by_trial_cm", "n_seeds"):
        assert key in js["baseline-1"]
    for png in ("torque_band.png", "spilled.png", "bowls.png"):
        assert (tmp_path / "scoop_figures" / png).stat().st_size > 0
    assert out.with_suffix(".md").read_text().startswith("QUICK protocol")


def test_after_run_must_name_a_function(tmp_path: Path) -> None:
    spec = RunSpec("scooping", MBRLConfig(), str(tmp_path))
    for bad in ("csmbrl.loop.replay", "os.system('x'):y", ":f"):
        with pytest.raises(ValueError, match="module:function"):
            replace(spec, after_run=bad)
