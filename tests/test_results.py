"""Run folders on disk: trial files round-trip, summaries equal the per-step data, resume rules."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest

from csmbrl.loop.results import (
    STEP_FIELDS,
    StepRecord,
    TrialLog,
    aggregate_settings,
    completed_trials,
    load_trial,
    prepare_run_dir,
    read_json,
    record_environment,
    save_trial,
    summarize_run,
    top_fraction_mean,
    trial_path,
    trial_summary,
    write_json,
    write_summary,
)
from csmbrl.provenance import environment


def synthetic_log(trial: int, rng: np.random.Generator, L: int = 40, k: int = 2) -> TrialLog:
    """A trial log with every field filled by seeded random numbers of the right shapes."""
    D, U = 3 * k, k
    a = {
        "time": 0.1 * np.arange(L),
        "state": rng.normal(size=(L, 2 * D)),
        "control": rng.uniform(-0.2, 0.2, size=(L, U)),
        "u_min": np.full((L, U), -0.2),
        "u_max": np.full((L, U), 0.2),
        "Ks": rng.uniform(0.3, 1.0, size=L),
        "Kt": rng.normal(size=(L, U)),
        "sigma_p_norm": rng.uniform(0, 1, size=L),
        "predicted_next": rng.normal(size=(L, 2 * D)),
        "observed_next": rng.normal(size=(L, 2 * D)),
        "tracking_error": rng.uniform(0, 0.1, size=L),
        "contact_force": rng.exponential(2.0, size=L),
        "joint_torque": np.zeros((L, U)),
        "ee_position": rng.normal(size=(L, 3)),
        "ref_position": rng.normal(size=(L, 3)),
        "solve_time": rng.uniform(0, 0.01, size=L),
        "solver_status": np.array(["Solve_Succeeded"] * (L - 1) + ["Maximum_Iterations_Exceeded"]),
        "success": np.arange(L) < L - 1,
        "fallback": np.arange(L) == L - 1,
        "iterations": rng.integers(0, 10, size=L),
        "solve_cpu_time": rng.uniform(0, 0.01, size=L),
        "u_c": rng.uniform(-0.2, 0.2, size=(L, U)),
        "force_factor": rng.uniform(0, 1, size=L),
    }
    assert set(a) == set(STEP_FIELDS)
    return TrialLog(trial=trial, arrays=a)


def test_top_fraction_mean_is_mean_of_largest() -> None:
    rng = np.random.default_rng(0)
    v = rng.normal(size=100)
    # top 5% of 100 values = the 5 largest; top 3% of 20 = ceil(0.6) = 1 value, the maximum
    assert top_fraction_mean(v, 0.05) == pytest.approx(np.mean(np.sort(v)[-5:]), rel=1e-15)
    assert top_fraction_mean(v[:20], 0.03) == np.max(v[:20])
    assert top_fraction_mean(v, 1.0) == pytest.approx(np.mean(v), rel=1e-12)
    for bad in (0.0, 1.5, -0.1):
        with pytest.raises(ValueError, match="fraction"):
            top_fraction_mean(v, bad)
    with pytest.raises(ValueError, match="non-finite"):
        top_fraction_mean(np.array([1.0, np.nan]), 0.5)
    with pytest.raises(ValueError, match="at least one"):
        top_fraction_mean(np.array([]), 0.5)


def test_trial_file_round_trip_is_exact(tmp_path: os.PathLike[str]) -> None:
    log = synthetic_log(3, np.random.default_rng(1))
    path = save_trial(tmp_path, log)
    assert path == trial_path(tmp_path, 3)
    back = load_trial(path)
    assert back.trial == 3 and back.n_steps == log.n_steps
    for name in STEP_FIELDS:
        np.testing.assert_array_equal(back[name], log[name])
        assert back[name].dtype == np.asarray(log[name]).dtype
    assert [p.name for p in tmp_path.iterdir()] == ["trial_003.npz"]  # no temporary left


def test_step_records_are_the_rows_of_the_trial_file(tmp_path: os.PathLike[str]) -> None:
    # StepRecord has the fields of STEP_FIELDS, in that order; rows -> file -> rows is exact
    assert [f.name for f in dataclasses.fields(StepRecord)] == list(STEP_FIELDS)
    log = synthetic_log(2, np.random.default_rng(4), L=5)
    steps = log.steps()
    assert len(steps) == 5 and isinstance(steps[0], StepRecord)
    assert isinstance(steps[0].Ks, float) and isinstance(steps[4].solver_status, str)
    assert steps[4].fallback is True and steps[0].success is True
    np.testing.assert_array_equal(steps[3].state, log["state"][3])
    back = load_trial(save_trial(tmp_path, TrialLog.from_steps(2, steps)))
    for name in STEP_FIELDS:
        np.testing.assert_array_equal(back[name], log[name], err_msg=name)
        assert back[name].dtype == log[name].dtype, name
    with pytest.raises(ValueError, match="no steps"):
        TrialLog.from_steps(0, [])


def test_summary_matches_per_step_files(tmp_path: os.PathLike[str]) -> None:
    rng = np.random.default_rng(2)
    write_json(tmp_path / "config.json", {"setting_name": "x", "seed": 0})
    logs = [synthetic_log(i, rng) for i in range(3)]
    for log in logs:
        save_trial(tmp_path, log)
    write_summary(tmp_path)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["n_trials_done"] == 3
    for rec, log in zip(summary["trials"], logs, strict=True):
        force = np.sort(log["contact_force"])
        assert rec["tracking_error_cm"] == pytest.approx(100 * log["tracking_error"].mean(), 1e-12)
        assert rec["top5_force_n"] == pytest.approx(force[-2:].mean(), 1e-12)  # ceil(0.05*40)=2
        assert rec["top10_force_n"] == pytest.approx(force[-4:].mean(), 1e-12)
        assert rec["top3_force_n"] == pytest.approx(force[-2:].mean(), 1e-12)  # ceil(1.2)=2
        assert rec["max_force_n"] == force[-1]
        assert rec["mean_Ks"] == pytest.approx(log["Ks"].mean(), 1e-12)
        assert rec["n_fallback"] == 1 and rec["n_solver_failures"] == 1
    assert summary == json.loads(json.dumps(summarize_run(tmp_path)))


def test_completed_trials_stop_at_first_gap(tmp_path: os.PathLike[str]) -> None:
    rng = np.random.default_rng(3)
    for i in (0, 1, 3):
        save_trial(tmp_path, synthetic_log(i, rng, L=5))
    (tmp_path / ".trial_002.npz.abc.tmp").write_bytes(b"partial")  # a killed write
    assert completed_trials(tmp_path) == [0, 1]
    assert completed_trials(tmp_path / "missing") == []


def test_prepare_run_dir_resume_rules(tmp_path: os.PathLike[str]) -> None:
    cfg = {"seed": 1, "n_trials": 4, "setting": "baseline-1"}
    assert prepare_run_dir(tmp_path, cfg, resume=False) == 0
    save_trial(tmp_path, synthetic_log(0, np.random.default_rng(4), L=5))
    with pytest.raises(ValueError, match="--resume"):
        prepare_run_dir(tmp_path, cfg, resume=False)
    with pytest.raises(ValueError, match=r"differs in \['seed'\]"):
        prepare_run_dir(tmp_path, {**cfg, "seed": 2}, resume=True)
    assert prepare_run_dir(tmp_path, cfg, resume=True) == 1
    # a finished run's file is left as written (it records what ran), byte for byte, also when
    # it reads as the current config only through the upgrade (a field added since)
    done = {**cfg, "n_trials": 1}
    (Path(tmp_path) / "config.json").write_text(json.dumps({"seed": 1, "n_trials": 1}))
    before = (Path(tmp_path) / "config.json").read_bytes()
    assert prepare_run_dir(tmp_path, done, resume=True,
                           upgrade=lambda old: {**old, "setting": "baseline-1"}) == 1
    assert (Path(tmp_path) / "config.json").read_bytes() == before
    orphan = tmp_path / "orphan"
    save_trial(orphan, synthetic_log(0, np.random.default_rng(5), L=5))
    with pytest.raises(ValueError, match="no config.json"):
        prepare_run_dir(orphan, cfg, resume=True)


def test_environment_is_appended_per_session_and_not_part_of_the_config(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    cfg = {"seed": 1, "n_trials": 4}
    assert prepare_run_dir(tmp_path, cfg, resume=False) == 0
    path = record_environment(tmp_path, 0)
    assert path == tmp_path / "environment.json"
    (first,) = read_json(path)["sessions"]
    assert first["first_trial"] == 0 and first["environment"] == environment()
    assert first["started"].endswith("+00:00")  # UTC, ISO 8601
    assert read_json(tmp_path / "config.json") == cfg  # the environment stays out of it
    # an earlier session on other versions (an older numpy) does not stop a resume
    old = {**first, "environment": {**first["environment"],
                                    "packages": {**first["environment"]["packages"],
                                                 "numpy": "1.24.0"}}}
    write_json(path, {"sessions": [old]})
    save_trial(tmp_path, synthetic_log(0, np.random.default_rng(4), L=5))
    assert prepare_run_dir(tmp_path, cfg, resume=True) == 1
    record_environment(tmp_path, 1)
    sessions = read_json(path)["sessions"]
    assert sessions[0] == old
    assert sessions[1]["first_trial"] == 1 and sessions[1]["environment"] == environment()
    path.write_text("{broken")  # unreadable: replaced by this session's entry, with a warning
    record_environment(tmp_path, 1)
    assert [s["first_trial"] for s in read_json(path)["sessions"]] == [1]
    assert "replacing unreadable" in caplog.text
    assert prepare_run_dir(tmp_path, cfg, resume=False, overwrite=True) == 0
    assert not path.exists()  # --overwrite forgets the replaced run's sessions


def test_failed_write_leaves_old_file_and_no_temporary(
    tmp_path: os.PathLike[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "summary.json"
    write_json(target, {"old": 1})

    def broken_replace(src: str, dst: str) -> None:
        raise OSError("disk gone")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk gone"):
        write_json(target, {"new": 2})
    monkeypatch.undo()
    assert json.loads(target.read_text()) == {"old": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_malformed_inputs_raise(tmp_path: os.PathLike[str]) -> None:
    bad = tmp_path / "trial_000.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="cannot read trial file"):
        load_trial(bad)
    (tmp_path / "config.json").write_text("{broken")
    with pytest.raises(ValueError, match="not valid JSON"):
        prepare_run_dir(tmp_path, {}, resume=True)
    log = synthetic_log(0, np.random.default_rng(6), L=5)
    arrays = dict(log.arrays)
    arrays.pop("Ks")
    with pytest.raises(ValueError, match="lacks fields"):
        TrialLog(0, arrays)
    arrays = {**log.arrays, "Ks": np.zeros(4)}
    with pytest.raises(ValueError, match="different lengths"):
        TrialLog(0, arrays)
    with pytest.raises(ValueError, match=">= 0"):
        trial_path(tmp_path, -1)


def test_aggregate_settings_means_over_seeds(tmp_path: os.PathLike[str]) -> None:
    rng = np.random.default_rng(7)
    expected_err, expected_top5 = [], []
    for seed in (0, 1):
        run = tmp_path / "cs" / f"seed_{seed}"
        write_json(run / "config.json", {"setting_name": "cs", "seed": seed})
        logs = [synthetic_log(i, rng, L=20) for i in range(9)]
        for log in logs:
            save_trial(run, log)
        expected_err.append(100 * logs[7]["tracking_error"].mean())  # trial 8 (1-based)
        expected_top5.append(np.mean([np.max(lg["contact_force"]) for lg in logs]))  # 1 of 20
    agg = aggregate_settings(tmp_path)
    assert list(agg) == ["cs"]
    rec = agg["cs"]
    assert rec["n_seeds"] == 2 and rec["seeds"] == [0, 1] and rec["error_trial"] == 8
    assert rec["error_trial8_cm"] == pytest.approx(np.mean(expected_err), rel=1e-12)
    assert rec["top5_force_n"] == pytest.approx(np.mean(expected_top5), rel=1e-12)
    assert len(rec["error_by_trial_cm"]) == 9
    with pytest.raises(ValueError, match="1-based"):
        aggregate_settings(tmp_path, error_trial=0)


def test_trial_summary_of_constant_force() -> None:
    log = synthetic_log(0, np.random.default_rng(8), L=10)
    arrays = {**log.arrays, "contact_force": np.full(10, 3.5)}
    rec = trial_summary(TrialLog(0, arrays))
    assert rec["top3_force_n"] == rec["top5_force_n"] == rec["top10_force_n"] == 3.5
