"""Study statistics over seeds: intervals against closed forms and scipy, the per-setting record
against the trial files of a synthetic study folder, the findings table and its script entry."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import stats as sps

from csmbrl.loop.results import STEP_FIELDS, TrialLog, save_trial, top_fraction_mean, write_json
from csmbrl.studies.study import (
    diff_ci95,
    mean_ci95,
    mixing_findings_table,
    mixing_statistics,
    scalar_record,
    sd_ci95,
    series_record,
    solve_statistics,
)

ROOT = Path(__file__).resolve().parents[1]


def test_mean_ci95_is_the_student_t_interval() -> None:
    x = np.array([[1.0, 10.0], [2.0, 14.0], [4.0, 12.0]])
    mean, ci = mean_ci95(x)
    half = sps.t.ppf(0.975, 2) * x.std(axis=0, ddof=1) / math.sqrt(3)
    np.testing.assert_allclose(mean, [7 / 3, 12.0], rtol=1e-15)
    np.testing.assert_allclose(ci, np.stack([mean - half, mean + half], axis=-1), rtol=1e-14)
    m1, c1 = mean_ci95(np.array([3.0, 5.0]))  # (S,) gives a scalar and one interval
    assert m1 == 4.0 and c1.shape == (2,)
    _, c_one = mean_ci95(np.array([[1.0, 2.0]]))  # one seed: no interval
    assert np.all(np.isnan(c_one))
    with pytest.raises(ValueError, match="non-finite"):
        mean_ci95([1.0, math.nan])


def test_sd_ci95_bootstrap_covers_the_sd_and_is_seeded() -> None:
    rng = np.random.default_rng(4)
    x = rng.normal(0.0, 2.0, size=(20, 3))
    sd, ci = sd_ci95(x)
    np.testing.assert_allclose(sd, x.std(axis=0, ddof=1), rtol=1e-15)
    assert np.all(ci[:, 0] < sd) and np.all(sd < ci[:, 1])
    np.testing.assert_array_equal(ci, sd_ci95(x)[1])  # same seed, same interval
    # the bootstrap's spread shrinks with more seeds (sd of the sd ~ sigma / sqrt(2 S))
    _, ci_big = sd_ci95(rng.normal(0.0, 2.0, size=(400, 3)))
    assert np.all(ci_big[:, 1] - ci_big[:, 0] < ci[:, 1] - ci[:, 0])
    assert np.all(np.isnan(sd_ci95(x[:1])[1]))


def test_diff_ci95_is_welchs_interval() -> None:
    rng = np.random.default_rng(1)
    a, b = rng.normal(1.0, 1.0, 12), rng.normal(0.0, 3.0, 7)
    d, (lo, hi) = diff_ci95(a, b)
    ref = sps.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    assert d == pytest.approx(a.mean() - b.mean(), rel=1e-14)
    assert (lo, hi) == pytest.approx((ref.low, ref.high), rel=1e-10)
    assert all(math.isnan(v) for v in diff_ci95([1.0], [2.0, 3.0])[1])


def _log(trial: int, rng: np.random.Generator, L: int = 20, k: int = 2) -> TrialLog:
    a = {"time": 0.1 * np.arange(L), "state": np.zeros((L, 6 * k)),
         "control": rng.uniform(-0.2, 0.2, (L, k)), "u_min": np.full((L, k), -0.2),
         "u_max": np.full((L, k), 0.2), "Ks": rng.uniform(0.3, 1.0, L), "Kt": np.zeros((L, k)),
         "sigma_p_norm": np.zeros(L), "predicted_next": np.zeros((L, 6 * k)),
         "observed_next": np.zeros((L, 6 * k)), "tracking_error": rng.uniform(0, 0.05, L),
         "contact_force": rng.exponential(2.0, L), "ee_position": np.zeros((L, 3)),
         "ref_position": np.zeros((L, 3)), "solve_time": np.full(L, 0.01),
         "solver_status": np.array(["Solve_Succeeded"] * L), "success": np.ones(L, bool),
         "fallback": np.zeros(L, bool)}
    for name in STEP_FIELDS:  # fields added later (e.g. joint torque): per-joint zeros
        a.setdefault(name, np.zeros((L, k)))
    return TrialLog(trial, a)


NAMES = {"baseline-1": ("baseline-1", None, None),
         "contact-safe(ln_as=6,ln_at=6)": ("contact-safe", 6.0, 6.0),
         "baseline-2(ln_as=6,ln_at=6)": ("baseline-2", 6.0, 6.0)}


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """3 settings x 3 seeds x 4 trials of seeded random logs, and the logs by setting."""
    root = tmp_path_factory.mktemp("study")
    logs: dict[str, list[list[TrialLog]]] = {}
    rng = np.random.default_rng(7)
    for name, (setting, ls, lt) in NAMES.items():
        for seed in range(3):
            run = root / name.split("(")[0] / f"seed_{seed:03d}"
            write_json(run / "config.json", {"setting_name": name, "setting": setting,
                                             "ln_alpha_s": ls, "ln_alpha_t": lt, "seed": seed})
            run_logs = [_log(t, rng) for t in range(4)]
            for lg in run_logs:
                save_trial(run, lg)
            logs.setdefault(name, []).append(run_logs)
    return root, logs


def test_mixing_statistics_equal_the_trial_files(study: tuple[Path, dict]) -> None:
    root, logs = study
    st = mixing_statistics(root, error_trial=3)
    assert sorted(st) == sorted(NAMES)
    for name, runs in logs.items():
        r = st[name]
        assert r["n_seeds"] == 3 and r["seeds"] == [0, 1, 2] and r["n_trials"] == 4
        err = np.array([[100 * lg["tracking_error"].mean() for lg in run] for run in runs])
        top5 = np.array([[top_fraction_mean(lg["contact_force"], 0.05) for lg in run]
                         for run in runs])
        ks = np.array([[lg["Ks"].mean() for lg in run] for run in runs])
        np.testing.assert_allclose(r["error_by_trial_cm"], err.mean(axis=0), rtol=1e-12)
        np.testing.assert_allclose(r["error_by_trial_cm_ci95"], mean_ci95(err)[1], rtol=1e-12)
        assert r["error_trial8_cm"] == pytest.approx(err[:, 2].mean(), rel=1e-12)
        np.testing.assert_allclose(r["top5_force_by_trial_n"], top5.mean(axis=0), rtol=1e-12)
        np.testing.assert_allclose(r["top5_force_by_trial_n_sd"], top5.std(axis=0, ddof=1),
                                   rtol=1e-12)
        assert r["top5_force_n"] == pytest.approx(top5.mean(), rel=1e-12)
        assert r["mean_Ks"] == pytest.approx(ks.mean(), rel=1e-12)
        np.testing.assert_allclose(r["Ks_sd_by_trial"],
                                   np.mean([[lg["Ks"].std() for lg in run] for run in runs],
                                           axis=0), rtol=1e-12)
        assert len(r["top5_force_n_ci95"]) == 2 and np.shape(r["mean_Ks_by_trial_ci95"]) == (4, 2)
        assert r["solver"]["n_solves"] == 3 * 4 * 20  # every step of the synthetic logs planned
    # runs shorter than asked are left out
    assert mixing_statistics(root, n_trials=5) == {}


def test_solve_statistics_pool_the_planned_steps(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    falls, wall, cpu, iters, status = [], [], [], [], []
    for seed in range(2):
        run = tmp_path / f"seed_{seed}"
        write_json(run / "config.json", {"setting_name": "x", "seed": seed, "dt": 0.1})
        for t in range(3):
            lg = _log(t, rng, L=30)
            a = lg.arrays
            st = np.array(["random"] * 30 if t == 0 else
                          rng.choice(["Solve_Succeeded", "Evaluation_Limit"], 30))
            a["solver_status"] = st
            a["solve_time"] = rng.exponential(0.03, 30)
            a["solve_cpu_time"] = 0.8 * a["solve_time"]
            a["iterations"] = rng.integers(1, 9, 30)
            a["fallback"] = rng.random(30) < 0.1
            save_trial(run, lg)
            if t < 2:  # n_trials = 2 below: trial 3 is left out
                keep = st != "random"
                wall.append(a["solve_time"][keep])
                cpu.append(a["solve_cpu_time"][keep])
                iters.append(a["iterations"][keep])
                status.append(st[keep])
                falls.append(a["fallback"][keep].sum())
    rec = solve_statistics([tmp_path / "seed_0", tmp_path / "seed_1"], n_trials=2)
    w, c = 1e3 * np.concatenate(wall), 1e3 * np.concatenate(cpu)
    assert rec["n_solves"] == w.size == 60  # trial 1 of each run is random: not a solve
    assert rec["solve_ms_median"] == pytest.approx(np.median(w), rel=1e-12)
    assert rec["solve_ms_p99"] == pytest.approx(np.percentile(w, 99), rel=1e-12)
    assert rec["solve_cpu_ms_max"] == pytest.approx(c.max(), rel=1e-12)
    assert rec["iterations_median"] == float(np.median(np.concatenate(iters)))
    assert rec["fallbacks"] == int(sum(falls))
    assert rec["over_period"] == int(np.sum(w >= 100.0)) > 0
    st = np.concatenate(status)
    assert rec["statuses"] == {k: int(np.sum(st == k)) for k in sorted(set(st.tolist()))}
    assert solve_statistics([tmp_path / "seed_0"], n_trials=1)["n_solves"] == 0


def test_records_and_findings_table(study: tuple[Path, dict]) -> None:
    assert series_record("x", [[1.0, 2.0], [3.0, 4.0]])["x"] == [2.0, 3.0]
    assert scalar_record("y", [1.0, 3.0])["y"] == 2.0
    st = mixing_statistics(study[0])
    table = mixing_findings_table(st)
    lines = table.splitlines()
    assert len(lines) == 2 + 5 and all(line.startswith("| (") for line in lines[2:])
    assert "not run (no ln alpha_s = 9" in lines[4]  # finding (c) needs an ln alpha_s = 9 run
    assert "trial 4: sd of top-5% force" in lines[5]  # later trials clipped to the 4 there are
    b1 = np.mean(st["baseline-1"]["per_seed"]["top5_force_n"], axis=1)
    cs = np.mean(st["contact-safe(ln_as=6,ln_at=6)"]["per_seed"]["top5_force_n"], axis=1)
    d, ci = diff_ci95(cs, b1)
    assert f"difference {d:.2f} N" in lines[3] or f"difference {d:.2g} N" in lines[3]
    assert "settings missing" in mixing_findings_table({})
    # another contact-safe setting judged by name: the same numbers under its own label
    other = {("contact-safe(ln_as=2,ln_at=2,measure=prior)"
              if k == "contact-safe(ln_as=6,ln_at=6)" else k): v for k, v in st.items()}
    assert "settings missing" in mixing_findings_table(other).splitlines()[2]
    renamed = mixing_findings_table(other, contact_safe="contact-safe(ln_as=2,ln_at=2,"
                                    "measure=prior)")
    assert renamed == table.replace("contact-safe (6, 6)",
                                    "contact-safe(ln_as=2,ln_at=2,measure=prior)").replace(
        "contact-safe(ln_as=6,ln_at=6)", "contact-safe(ln_as=2,ln_at=2,measure=prior)")


@pytest.mark.slow
def test_script_rebuilds_the_table_from_json(study: tuple[Path, dict], tmp_path: Path) -> None:
    st = mixing_statistics(study[0])
    for rec in st.values():
        rec["protocol"] = {"particles": 20, "features": 10, "trials": 4, "steps": 20,
                           "seeds": 3, "quick": True}
    out = tmp_path / "mix.json"
    out.write_text(json.dumps(st))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "paper_mixing.py"),
                          "--table-only", "--out", str(out)], capture_output=True, text=True,
                         env=env, cwd=tmp_path, check=True)
    md = (tmp_path / "mix.md").read_text()
    assert md.startswith("QUICK protocol") and mixing_findings_table(st) in md
    assert "| (a)" in res.stdout


@pytest.mark.slow
def test_script_collects_a_study_run_in_pieces(study: tuple[Path, dict], tmp_path: Path) -> None:
    """--collect runs nothing: the JSON is mixing_statistics of the finished runs of the
    settings asked (each with the seeds it has), the timing kept from the previous JSON."""
    root, _ = study
    out = tmp_path / "mix.json"
    out.write_text(json.dumps({"baseline-1": {"sweep_wall_s": 123.0, "load_avg_1min": 1.5}}))
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "paper_mixing.py"), "--collect",
                    "--no-figures", "--quick", "--settings", "baseline-1", "contact-safe:6:6",
                    "--seeds", "20", "--trials", "4", "--runs-dir", str(root), "--out", str(out)],
                   capture_output=True, text=True, env=env, cwd=tmp_path, check=True)
    # no run started or resumed, no figure drawn
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before
    got = json.loads(out.read_text())
    st = mixing_statistics(root, n_trials=4)
    assert sorted(got) == ["baseline-1", "contact-safe(ln_as=6,ln_at=6)"]
    for name, rec in got.items():
        assert rec["n_seeds"] == 3 and rec["protocol"]["seeds"] == 20
        np.testing.assert_allclose(rec["error_by_trial_cm"], st[name]["error_by_trial_cm"],
                                   rtol=1e-12)
        assert rec["top5_force_n"] == pytest.approx(st[name]["top5_force_n"], rel=1e-12)
    assert got["baseline-1"]["sweep_wall_s"] == 123.0 and got["baseline-1"]["load_avg_1min"] == 1.5
    assert got["contact-safe(ln_as=6,ln_at=6)"]["sweep_wall_s"] is None
    assert (tmp_path / "mix.md").read_text().count("| (") == 5


@pytest.mark.mujoco  # the step cost is measured on the mixing scene
def test_time_estimate_and_step_cost(tmp_path: Path) -> None:
    from csmbrl.loop.mbrl import MBRLConfig
    from csmbrl.loop.tasks import make_task
    from csmbrl.studies.study import measure_step_cost, study_time_estimate

    cost = {"n_steps": 10, "random_trial_cpu_s": 20.0, "trained_step_cpu_s": 0.5}
    est = study_time_estimate(cost, n_runs=6, n_trials=12, n_steps=100, n_cores=2)
    per_run = 100 * (2.0 + 11 * 0.5)  # the first trial random, 11 trained ones
    assert est["run_cpu_hours"] == pytest.approx(per_run / 3600, rel=1e-12)
    assert est["cpu_hours"] == pytest.approx(6 * per_run / 3600, rel=1e-12)
    assert est["wall_hours"] == pytest.approx(3 * per_run / 3600, rel=1e-12)
    assert study_time_estimate(cost, 1, 12, 100, 16)["wall_hours"] == est["run_cpu_hours"]
    task = make_task("mixing", n_particles=10)
    m = measure_step_cost(task, MBRLConfig(n_features=5), 3, tmp_path)
    assert m["n_steps"] == 3 and m["sim_step_cpu_s"] > 0 and m["random_trial_cpu_s"] > 0
    assert m["solve_wall_s_median"] > 0 and m["fallbacks"] >= 0  # trial 2 was planned
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trials1", "trials2"]


def _script(name: str) -> types.ModuleType:
    """benchmarks/<name>.py as a module (a script, not part of the package)."""
    import importlib.util

    spec_ = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    assert spec_ is not None and spec_.loader is not None
    module = importlib.util.module_from_spec(spec_)
    spec_.loader.exec_module(module)
    return module


def _paper_mixing_script() -> types.ModuleType:
    return _script("paper_mixing")


def _assert_stored_configs_are_asked(task_name: str, specs: list[Any], n_particles: int,
                                     **task_kw: Any) -> None:
    """Every spec's committed config.json, read in today's form, is the config it asks for:
    the study resumes (csmbrl.loop.results refuses a differing configuration)."""
    from csmbrl.loop.mbrl import run_config_dict, upgrade_run_config
    from csmbrl.loop.tasks import make_task

    task = make_task(task_name, n_particles=n_particles, **task_kw)
    for spec in specs:
        stored = json.loads((Path(spec.out_dir) / "config.json").read_text())
        asked = json.loads(json.dumps(run_config_dict(task, spec.config)))
        assert json.loads(json.dumps(upgrade_run_config(stored))) == asked, spec.out_dir


@pytest.mark.mujoco  # the task facts of a run's config come from the mixing scene
def test_the_committed_mixing_study_resumes_with_the_scripts_defaults() -> None:
    # paper_mixing.py pins the budget its committed runs were made with (PMPCConfig's default
    # changed since) and the paper's measure: with its default arguments every run's
    # configuration is the stored one, so rerunning the study resumes
    from csmbrl.studies.sweep import sweep_specs

    pm = _paper_mixing_script()
    args = pm.parse_args([])
    proto = pm.protocol(args)
    runs = ROOT / "benchmarks" / "results" / "paper_mixing_full_runs"
    settings = ["baseline-1", "contact-safe:6:6", "baseline-2:6:6"]
    specs = sweep_specs("mixing", settings, [0], pm.base_config(proto, args), runs,
                        n_particles=proto["particles"], resume=True, u_max=args.u_max)
    _assert_stored_configs_are_asked("mixing", specs, proto["particles"], u_max=args.u_max)


def test_paper_mixing_runs_the_paper_literal_model_and_the_prior_measure_on_request() -> None:
    # --model paper: absolute targets and the latent variance (Eqs. 6-7), in folders and a
    # JSON of its own, so the default model's committed study is never resumed with it
    pm = _paper_mixing_script()
    args = pm.parse_args(["--model", "paper"])
    cfg = pm.base_config(pm.protocol(args), args)
    assert (cfg.model.targets, cfg.model.include_noise) == ("absolute", False)
    assert args.out.endswith("paper_mixing_full_paper_model.json")
    default = pm.parse_args([])
    assert pm.base_config(pm.protocol(default), default).model.targets == "delta"
    assert pm.base_config(pm.protocol(default), default).limits.measure == "paper"
    prior = pm.parse_args(["--measure", "prior"])
    assert pm.base_config(pm.protocol(prior), prior).limits.measure == "prior"
    assert prior.out.endswith("paper_mixing_full_prior_measure.json")


@pytest.mark.mujoco  # the task facts of a run's config come from the scooping scene
def test_the_committed_scooping_study_resumes_and_the_prior_measure_has_its_own_folders() -> None:
    # --measure prior only changes limits.measure; with the default measure every committed
    # run's configuration is the stored one, so the same command resumes the study
    from csmbrl.studies.sweep import sweep_specs

    ps = _script("paper_scooping")
    proto = dict(ps.FULL) | {"quick": False}
    default = ps.parse_args([])
    runs = ROOT / "benchmarks" / "results" / "paper_scooping_full_runs"
    specs = sweep_specs("scooping", ps.SETTINGS, [0], ps.base_config(proto, default), runs,
                        n_particles=proto["particles"], resume=True)
    _assert_stored_configs_are_asked("scooping", specs, proto["particles"])
    prior = ps.parse_args(["--measure", "prior", "--settings", "contact-safe:2:2"])
    cfg = ps.base_config(proto, prior)
    assert cfg.limits.measure == "prior" and cfg.pmpc.max_evaluations is None
    (spec,) = sweep_specs("scooping", prior.settings, [0], cfg, runs, resume=True)
    assert Path(spec.out_dir).parent.name == "contact-safe_as2_at2_prior"
    with pytest.raises(SystemExit):
        ps.parse_args(["--measure", "other"])
