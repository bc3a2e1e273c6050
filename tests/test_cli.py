"""The ``csmbrl`` command on a tiny mixing configuration: run, plot, sweep, and a run killed
with SIGKILL and resumed giving the same files as an uninterrupted one."""

from __future__ import annotations

import importlib.metadata
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from csmbrl.cli import SETTINGS, build_parser, main
from csmbrl.loop.results import STEP_FIELDS, TIMING_FIELDS, load_trials
from csmbrl.provenance import environment

pytestmark = pytest.mark.mujoco

# tiny but complete: 2 trials (an untrained and a trained one), few particles, few features
TINY = ["--trials", "2", "--steps", "8", "--n-particles", "20", "--features", "10"]
RUN = ["run", "mixing", "--setting", "contact-safe", "--ln-alpha-s", "6", "--ln-alpha-t", "6",
       "--seed", "1", *TINY]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "run"
    assert main([*RUN, "--out", str(out)]) == 0
    return out


def test_run_writes_trials_and_summary(tiny_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    summary = json.loads((tiny_run / "summary.json").read_text())
    assert summary["n_trials_done"] == 2
    (session,) = json.loads((tiny_run / "environment.json").read_text())["sessions"]
    assert session["first_trial"] == 0 and session["environment"] == environment()
    assert session["environment"]["packages"]["mujoco"] == importlib.metadata.version("mujoco")
    # ln alpha 6 under the run's default measure, "prior" (issue 34)
    assert summary["config"]["setting_name"] == "contact-safe(ln_as=6,ln_at=6,measure=prior)"
    logs = load_trials(tiny_run)
    for rec, log in zip(summary["trials"], logs, strict=True):
        assert log.n_steps == 8
        assert rec["tracking_error_cm"] == pytest.approx(100 * log["tracking_error"].mean(),
                                                         rel=1e-12)
        assert rec["max_force_n"] == float(np.max(log["contact_force"]))


def test_plot_writes_figures(tiny_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plot", str(tiny_run)]) == 0
    out = capsys.readouterr().out
    for stem in ("learning_curves", "ks_over_trials", "force_velocity_map", "control_limits"):
        for ext in ("png", "pdf"):
            path = tiny_run / "figures" / f"{stem}.{ext}"
            assert path.stat().st_size > 0 and str(path) in out


def test_killed_run_resumes_to_the_same_files(tiny_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "csmbrl.cli", *RUN, "--out", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 240
    while not (out / "trial_000.npz").exists():
        if proc.poll() is not None:
            pytest.fail(f"run ended before its first trial: {proc.stderr.read().decode()[-2000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail("no trial file within 240 s")
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    done = sorted(p.name for p in out.glob("trial_*.npz"))
    assert done in (["trial_000.npz"], ["trial_000.npz", "trial_001.npz"])
    assert main([*RUN, "--out", str(out), "--resume"]) == 0
    sessions = json.loads((out / "environment.json").read_text())["sessions"]
    # the killed session, and the resume when a trial was left to run
    assert [s["first_trial"] for s in sessions] == ([0] if len(done) == 2 else [0, 1])
    for a, b in zip(load_trials(tiny_run), load_trials(out), strict=True):
        for name in STEP_FIELDS:
            if name not in TIMING_FIELDS:  # timings
                np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_sweep_runs_settings_by_seeds_in_processes(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    args = ["sweep", "mixing", "--settings", "baseline-1", "contact-safe:6:off", "--seeds", "0",
            "--trials", "1", "--steps", "4", "--n-particles", "20", "--features", "10",
            "--workers", "2", "--out", str(tmp_path)]
    assert main(args) == 0
    agg = json.loads((tmp_path / "sweep_summary.json").read_text())
    # a setting's ln alpha under the run's measure (the default "prior"), named and foldered so
    assert sorted(agg) == ["baseline-1", "contact-safe(ln_as=6,ln_at=off,measure=prior)"]
    assert (tmp_path / "contact-safe_as6_atoff_prior" / "seed_000" / "trial_000.npz").exists()
    assert "error@trial8" in capsys.readouterr().out


def test_scooping_run_smoke(tmp_path: Path) -> None:
    # 4-DoF arm, pose loss with orientation; one untrained and one trained trial
    args = ["run", "scooping", "--setting", "baseline-2", "--trials", "2", "--steps", "3",
            "--n-particles", "20", "--features", "10", "--out", str(tmp_path)]
    assert main(args) == 0
    logs = load_trials(tmp_path)
    assert [lg.n_steps for lg in logs] == [3, 3]
    assert logs[0]["control"].shape == (3, 4) and logs[0]["state"].shape == (3, 24)
    assert set(logs[0]["solver_status"].tolist()) == {"random"}
    assert "random" not in set(logs[1]["solver_status"].tolist())
    for log in logs:  # every applied control inside the limits in force for it
        assert np.all(log["u_min"] <= log["control"]) and np.all(log["control"] <= log["u_max"])


def test_parser_reads_settings_and_rejects_bad_ones(capsys: pytest.CaptureFixture[str]) -> None:
    from csmbrl.loop import mbrl

    assert SETTINGS == mbrl.SETTINGS
    p = build_parser()
    args = p.parse_args(["run", "scooping", "--ln-alpha-s", "off", "--ln-alpha-t", "9",
                         "--out", "x"])
    assert args.ln_alpha_s is None and args.ln_alpha_t == 9.0 and args.trials is None
    for bad in (["run", "mixing", "--out", "x", "--ln-alpha-s", "inf"],
                ["run", "mixing", "--out", "x", "--trials", "0"],
                ["run", "mixing", "--out", "x", "--setting", "careful"],
                ["run", "stirring", "--out", "x"]):
        with pytest.raises(SystemExit) as err:
            p.parse_args(bad)
        assert err.value.code == 2
    assert main(["sweep", "mixing", "--settings", "contact-safe:6", "--out", "x"]) == 2
    assert "contact-safe:LN_ALPHA_S:LN_ALPHA_T" in capsys.readouterr().err
    assert main(["plot", "does/not/exist"]) == 2


def test_force_options_set_the_force_factor() -> None:
    from csmbrl.cli import config_from_args

    p = build_parser()
    on = config_from_args(p.parse_args(["run", "mixing", "--out", "x", "--force-threshold", "60",
                                        "--force-gain", "0.1"]))
    assert (on.force.threshold_n, on.force.gain) == (60.0, 0.1) and on.force.enabled
    assert on.setting_name.endswith("+force(F0=60,gain=0.1)")
    off = config_from_args(p.parse_args(["run", "mixing", "--out", "x"]))
    assert not off.force.enabled and "force" not in off.setting_name
    via_set = config_from_args(p.parse_args(["run", "mixing", "--out", "x", "--set",
                                             "force.threshold_n=45", "--set", "force.beta_f=0.2"]))
    assert (via_set.force.threshold_n, via_set.force.beta_f) == (45.0, 0.2)
    with pytest.raises(ValueError, match="threshold_n"):
        config_from_args(p.parse_args(["run", "mixing", "--out", "x", "--force-threshold",
                                       "-1"]))
