"""tune-alpha: statistics against hand computation, the recommendation rule, reuse and resume of
runs, the figures and the command line, on synthetic run folders written with the loop's
writers (no MuJoCo)."""

from __future__ import annotations

import json
import math
import runpy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import stats as sps

from csmbrl.cli import main
from csmbrl.loop.config import DEFAULT_MEASURE, MBRLConfig
from csmbrl.loop.results import TrialLog, save_trial, write_json
from csmbrl.studies import safety_plots, tune
from csmbrl.studies.study import mean_ci95
from csmbrl.studies.sweep import RunSpec

L, T = 20, 5  # steps per trial, trials per run


def _log(trial: int, force: np.ndarray, err_m: float, ks: float,
         torque: np.ndarray | None = None) -> TrialLog:
    z2 = np.zeros((L, 2))
    arrays = {
        "time": 0.1 * np.arange(L), "state": np.zeros((L, 8)), "control": z2,
        "u_min": z2 - 0.2, "u_max": z2 + 0.2, "Ks": np.full(L, ks), "Kt": z2,
        "sigma_p_norm": np.zeros(L), "predicted_next": np.zeros((L, 8)),
        "observed_next": np.zeros((L, 8)), "tracking_error": np.full(L, err_m),
        "contact_force": force, "joint_torque": z2 if torque is None else torque,
        "ee_position": np.zeros((L, 3)), "ref_position": np.zeros((L, 3)),
        "solve_time": np.zeros(L), "solver_status": np.array(["ok"] * L),
        "success": np.ones(L, bool), "fallback": np.zeros(L, bool),
    }
    return TrialLog(trial, arrays)


def _config(setting: str, ls: float | None, lt: float | None, seed: int,
            measure: str = "paper", n_trials: int = T) -> dict[str, Any]:
    cfg = MBRLConfig(n_trials=n_trials, n_steps=L).override(
        {"limits.setting": setting, "limits.ln_alpha_s": ls, "limits.ln_alpha_t": lt,
         "limits.measure": measure, "seed": seed})
    d = cfg.to_dict()
    d.pop("task")
    return {**d, "setting_name": cfg.setting_name, "task": "mixing", "n_particles": 10,
            "u_max": 0.2}


def _write_run(run: Path, cfg: dict[str, Any], forces: list[np.ndarray], errs_cm: list[float],
               ks: list[float], torques: list[np.ndarray] | None = None) -> None:
    write_json(run / "config.json", cfg)
    for t, (f, e, k) in enumerate(zip(forces, errs_cm, ks, strict=True)):
        save_trial(run, _log(t, f, e / 100.0, k, None if torques is None else torques[t]))


def _forces(rng: np.random.Generator, scale: float) -> list[np.ndarray]:
    return [scale * rng.exponential(1.0, L) for _ in range(T)]


def _make_study(root: Path, seeds: tuple[int, ...] = (0, 1, 2)) -> dict[str, Any]:
    """baseline-1 and contact-safe (9, 9) and (6, 6), paper measure, with known forces."""
    rng = np.random.default_rng(7)
    truth: dict[str, Any] = {}
    for slug, setting, ls, scale, errs in (
            ("baseline-1", "baseline-1", None, 10.0, [8.0, 3.0, 1.5, 1.0, 0.8]),
            ("contact-safe_as6_at6", "contact-safe", 6.0, 9.0, [8.0, 4.0, 2.5, 1.9, 1.0]),
            ("contact-safe_as9_at9", "contact-safe", 9.0, 5.0, [8.0, 5.0, 4.0, 3.0, 1.8])):
        for seed in seeds:
            f = _forces(rng, scale)
            _write_run(root / slug / f"seed_{seed:03d}", _config(setting, ls, ls, seed), f,
                       errs, [0.3, 0.6, 0.8, 0.9, 1.0])
            truth.setdefault(slug, {})[seed] = np.concatenate(f[1:4])
    return truth


def test_statistics_match_a_hand_computation(tmp_path: Path) -> None:
    truth = _make_study(tmp_path)
    # the study's runs use the paper's measure; the default (the run default's) finds none
    assert tune.tune_statistics(tmp_path)["settings"] == []
    st = tune.tune_statistics(tmp_path, measure="paper")
    assert [r["setting_name"] for r in st["settings"]] == [
        "contact-safe(ln_as=6,ln_at=6)", "contact-safe(ln_as=9,ln_at=9)"]
    b = truth["baseline-1"]
    for row, slug in zip(st["settings"], ("contact-safe_as6_at6", "contact-safe_as9_at9"),
                         strict=True):
        a = truth[slug]
        peak = np.array([a[s].max() for s in (0, 1, 2)])
        k = 3  # top-5 % of the 60 steps of trials 2-4 (3 x L): the 3 largest
        top5 = np.array([np.sort(a[s])[-k:].mean() for s in (0, 1, 2)])
        d = peak - np.array([b[s].max() for s in (0, 1, 2)])
        half = sps.t.ppf(0.975, 2) * d.std(ddof=1) / math.sqrt(3)
        assert row["peak"] == pytest.approx(peak.mean(), rel=1e-12)
        assert row["top5"] == pytest.approx(top5.mean(), rel=1e-12)
        assert row["peak_diff"] == pytest.approx(d.mean(), rel=1e-12)
        assert row["peak_diff_ci95"] == pytest.approx([d.mean() - half, d.mean() + half],
                                                      rel=1e-10)
        assert row["peak_ratio"] == pytest.approx(
            peak.mean() / np.mean([b[s].max() for s in (0, 1, 2)]), rel=1e-12)
        assert row["ks_by_trial"] == pytest.approx([0.3, 0.6, 0.8, 0.9, 1.0])
        assert row["ks_by_trial_ci95"][0] == pytest.approx([0.3, 0.3])  # no spread: no width
    # first trial with mean error <= 2 cm: baseline-1 trial 3, (6, 6) trial 4, (9, 9) trial 5
    assert st["baseline_1"]["trials_to_target"] == 3
    assert [r["trials_to_target"] for r in st["settings"]] == [4, 5]
    assert st["settings"][0]["error_trial8_cm"] == pytest.approx(1.0)  # 5 trials: the last
    assert st["settings"][0]["error_trial"] == T


def test_never_reaching_the_target_counts_as_n_trials_plus_one(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    for seed, errs in ((0, [5.0, 4.0, 3.0, 1.0, 1.0]), (1, [5.0, 4.0, 3.0, 3.0, 3.0])):
        _write_run(tmp_path / f"r{seed}", _config("baseline-1", None, None, seed),
                   _forces(rng, 1.0), errs, [1.0] * T)
    runs = tune.collect_records(tmp_path)["baseline-1"]["runs"]
    assert [runs[s]["trials_to_target"] for s in (0, 1)] == [4, None]
    st = tune.paired_statistics(runs, None)
    assert st["trials_to_target"] == pytest.approx((4 + T + 1) / 2)
    assert st["n_reached"] == 1


def _stats(rows: list[tuple[float | None, float | None, float, int, int]],
           b1_hi: float = 120.0) -> dict[str, Any]:
    """A tune_statistics-like record: (ln_as, ln_at, upper bound of the peak, seeds reached,
    seeds)."""
    def row(ls: float | None, lt: float | None, hi: float, reached: int, n: int
            ) -> dict[str, Any]:
        return {"setting_name": f"cs({ls},{lt})", "ln_alpha_s": ls, "ln_alpha_t": lt,
                "peak": hi - 5, "peak_ci95": [hi - 10, hi], "n_seeds": n, "n_reached": reached,
                "trials_to_target": 4.0}

    return {"unit": "N", "what": "contact force", "window": [2, 4], "target_cm": 2.0,
            "baseline_1": {"peak_ci95": [80.0, b1_hi]},
            "settings": [row(*r) for r in rows]}


def test_recommendation_rule_on_constructed_cases() -> None:
    # least conservative that meets the cap and reaches: ln alpha 7, not 8 or 9 (also fine)
    st = _stats([(9.0, 9.0, 60.0, 5, 5), (7.0, 7.0, 79.0, 5, 5), (8.0, 8.0, 70.0, 5, 5),
                 (6.0, 6.0, 95.0, 5, 5)])
    rec = tune.recommend(st, 80.0)
    assert (rec["ln_alpha_s"], rec["ln_alpha_t"]) == (7.0, 7.0)
    assert not rec["baseline_1_meets_cap"]
    # a cheaper setting that misses the target is passed over
    st = _stats([(9.0, 9.0, 60.0, 5, 5), (7.0, 7.0, 70.0, 4, 5)])
    assert tune.recommend(st, 80.0)["ln_alpha_s"] == 9.0
    # grid order: ln alpha_s first, off lowest
    st = _stats([(6.0, None, 70.0, 5, 5), (None, 9.0, 79.0, 5, 5), (6.0, 9.0, 60.0, 5, 5)])
    rec = tune.recommend(st, 80.0)
    assert (rec["ln_alpha_s"], rec["ln_alpha_t"]) == (None, 9.0)
    # the cap is on the upper bound, not the mean: mean 75 < 80 < bound 80.5 fails
    assert tune.recommend(_stats([(6.0, 6.0, 80.5, 5, 5)]), 80.0)["setting_name"] is None
    # baseline-1 under the cap is said
    assert tune.recommend(_stats([(6.0, 6.0, 50.0, 5, 5)], b1_hi=60.0), 80.0)[
        "baseline_1_meets_cap"]


def test_no_setting_meets_the_cap_gives_a_clear_answer() -> None:
    rec = tune.recommend(_stats([(9.0, 9.0, 90.0, 5, 5), (6.0, 6.0, 120.0, 5, 5)]), 50.0)
    assert rec["setting_name"] is None and rec["ln_alpha_s"] is None
    assert "no setting meets the cap of 50 N" in rec["reason"]
    assert "90" in rec["reason"] and "cs(9.0,9.0)" in rec["reason"]
    rec = tune.recommend(_stats([(9.0, 9.0, 40.0, 3, 5)]), 50.0)
    assert rec["setting_name"] is None and "not every seed reaches 2 cm" in rec["reason"]
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="force cap must be a positive"):
            tune.recommend(_stats([(9.0, 9.0, 40.0, 5, 5)]), bad)
    with pytest.raises(ValueError, match=">= 2 seeds"):
        tune.recommend(_stats([(9.0, 9.0, 40.0, 1, 1)]), 50.0)


def test_tasks_without_the_signal_raise(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    _write_run(tmp_path / "r", _config("baseline-1", None, None, 0),
               [np.zeros(L)] * T, [1.0] * T, [1.0] * T)
    with pytest.raises(ValueError,
                       match="contact force is 0 at every step of every trial.*--metric torque"):
        tune.run_record(tmp_path / "r", "force")
    with pytest.raises(ValueError, match="metric must be one of"):
        tune.run_record(tmp_path / "r", "speed")
    nan = [np.full((L, 2), np.nan)] * T
    _write_run(tmp_path / "s", _config("baseline-1", None, None, 0), _forces(rng, 1.0),
               [1.0] * T, [1.0] * T, torques=nan)
    with pytest.raises(ValueError, match="logs no largest .joint torque.*NaN"):
        tune.run_record(tmp_path / "s", "torque")
    with pytest.raises(ValueError, match="no peak signal known for task 'reacher'"):
        tune.tune_alpha("reacher", tmp_path, 10.0, collect=True)


def test_torque_metric_is_the_largest_joint_torque_per_step(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    tau = [rng.normal(0, 3, (L, 2)) for _ in range(T)]
    _write_run(tmp_path / "r", _config("baseline-1", None, None, 0), _forces(rng, 1.0),
               [1.0] * T, [1.0] * T, torques=tau)
    per_step = np.concatenate([np.abs(t).max(axis=1) for t in tau[1:4]])
    rec = tune.run_record(tmp_path / "r", "torque")
    assert rec is not None and rec["peak"] == pytest.approx(per_step.max())
    assert rec["top5"] == pytest.approx(np.sort(per_step)[-3:].mean())


def _fake_sweep(calls: list[list[RunSpec]]) -> Any:
    """run_sweep stand-in: writes each spec's run folder (the loop's files), records the specs."""
    def run(specs: list[RunSpec], **_: Any) -> list[dict[str, Any]]:
        calls.append(list(specs))
        rng = np.random.default_rng(len(calls))
        for s in specs:
            lim = s.config.limits
            cfg = _config(lim.setting, lim.ln_alpha_s, lim.ln_alpha_t, s.config.seed,
                          lim.measure, s.config.n_trials)
            scale = 10.0 if lim.ln_alpha_s is None else 10.0 - lim.ln_alpha_s / 2
            _write_run(Path(s.out_dir), cfg, _forces(rng, scale), [5, 3, 1.5, 1, 1],
                       [1.0] * T)
        return []
    return run


def test_tune_alpha_reuses_finished_runs_and_resumes_the_rest(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[list[RunSpec]] = []
    monkeypatch.setattr(tune, "run_sweep", _fake_sweep(calls))
    base = MBRLConfig(n_trials=T, n_steps=L)
    kw = {"ln_alphas": [6.0, 9.0], "seeds": [0, 1], "base": base, "n_particles": 10,
          "measure": "prior"}
    # one run already finished, one stopped after 2 of its 5 trials
    done = tune.tune_specs("mixing", [9.0], [1], base, tmp_path, n_particles=10,
                           measure="prior")[-1]
    _fake_sweep([])([done])
    part = tune.tune_specs("mixing", [6.0], [0], base, tmp_path, n_particles=10,
                           measure="prior")[-1]
    _fake_sweep([])([part])
    for p in sorted(Path(part.out_dir).glob("trial_*.npz"))[2:]:
        p.unlink()
    res = tune.tune_alpha("mixing", tmp_path, 100.0, **kw)
    (todo,) = calls
    assert len(todo) == 5 and done.out_dir not in [s.out_dir for s in todo]
    assert all(s.resume for s in todo)  # the partial run continues where it stopped
    assert part.out_dir in [s.out_dir for s in todo]
    assert res["runs_started"] == 5
    assert [r["setting_name"] for r in res["statistics"]["settings"]] == [
        "contact-safe(ln_as=6,ln_at=6,measure=prior)",
        "contact-safe(ln_as=9,ln_at=9,measure=prior)"]
    b1 = [s for s in todo if s.config.limits.setting == "baseline-1"]
    assert len(b1) == 2 and all(s.config.limits.measure == "paper" for s in b1)
    saved = json.loads((tmp_path / "tune_alpha.json").read_text())
    assert saved["recommendation"] == res["recommendation"]
    again = tune.tune_alpha("mixing", tmp_path, 100.0, **kw)
    assert again["runs_started"] == 0 and len(calls) == 1  # everything reused
    # a run of another config is not reused but handed to run_mbrl's resume (which refuses it)
    other = tune.tune_alpha("mixing", tmp_path, 100.0, **{**kw, "base": base.override(
        {"pmpc.max_iter": 7})})
    assert other["runs_started"] == 6


def test_the_measure_defaults_to_the_base_configs_as_the_cli(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[list[RunSpec]] = []
    monkeypatch.setattr(tune, "run_sweep", _fake_sweep(calls))
    base = MBRLConfig(n_trials=T, n_steps=L)
    assert base.limits.measure == DEFAULT_MEASURE == "prior"
    specs = tune.tune_specs("mixing", [2.0], [0], base, tmp_path, n_particles=10)
    assert [s.config.limits.measure for s in specs] == ["paper", "prior"]  # baseline-1 first
    paper = base.override({"limits.measure": "paper"})
    specs = tune.tune_specs("mixing", [2.0], [0], paper, tmp_path, n_particles=10)
    assert [s.config.limits.measure for s in specs] == ["paper", "paper"]
    res = tune.tune_alpha("mixing", tmp_path, 100.0, ln_alphas=[2.0], seeds=[0, 1], base=base,
                          n_particles=10)
    assert res["statistics"]["measure"] == "prior"
    assert [r["setting_name"] for r in res["statistics"]["settings"]] == [
        "contact-safe(ln_as=2,ln_at=2,measure=prior)"]
    assert {s.config.limits.measure for s in calls[0]} == {"paper", "prior"}


def test_figures_render_png(tmp_path: Path) -> None:
    _make_study(tmp_path / "runs")
    res = tune.tune_alpha("mixing", tmp_path / "runs", 30.0, collect=True, measure="paper",
                          report_dir=tmp_path / "rep")
    assert sorted(Path(p).name for p in res["figures"]) == ["ks_by_trial.png", "tradeoff.png"]
    for p in res["figures"]:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    runs = sorted((tmp_path / "runs" / "contact-safe_as9_at9").iterdir())
    paths = safety_plots.plot_ks_by_measure({"paper": {"cs": runs}, "prior": {"cs": runs[:2]}},
                                            tmp_path / "ks2", formats=["png"])
    assert paths[0].read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="at least one panel"):
        safety_plots.plot_ks_by_measure({}, tmp_path / "x")
    with pytest.raises(ValueError, match="at least one setting"):
        safety_plots.plot_tradeoff({**res["statistics"], "settings": []}, tmp_path / "y")


def test_cli_collect_and_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _make_study(tmp_path)
    # the study's runs use the paper's measure; the run default (prior) finds none of them
    assert main(["tune-alpha", "mixing", "--collect", "--force-cap", "30", "--out",
                 str(tmp_path)]) == 2
    assert "no contact-safe setting with finished runs" in capsys.readouterr().err
    assert main(["tune-alpha", "mixing", "--collect", "--force-cap", "30", "--measure", "paper",
                 "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "contact-safe(ln_as=9,ln_at=9)" in out and "recommended:" in out
    rec = json.loads((tmp_path / "tune_alpha.json").read_text())["recommendation"]
    assert rec["statistic"].startswith("upper 95 % bound of the mean")
    for argv, msg in (
            (["--force-cap", "30"], "needs --ln-alphas"),
            (["--force-cap", "-3", "--collect"], "force cap must be a positive"),
            (["--force-cap", "30", "--ln-alphas", "off", "--ln-alphas-t", "off"],
             "is baseline-1"),
            (["--force-cap", "30", "--ln-alphas", "6", "6"], "distinct"),
            (["--force-cap", "30", "--ln-alphas-t", "6"], "needs --ln-alphas"),
            (["--force-cap", "30", "--collect", "--seeds", "0", "--n-seeds", "2"], "not both"),
            (["--force-cap", "30", "--collect", "--seeds", "7"], "no finished baseline-1")):
        assert main(["tune-alpha", "mixing", "--out", str(tmp_path), *argv]) == 2, argv
        assert msg in capsys.readouterr().err, argv
    with pytest.raises(SystemExit):
        main(["tune-alpha", "mixing", "--out", str(tmp_path), "--ln-alphas", "x",
              "--force-cap", "3"])
    assert "ln alpha must be a number" in capsys.readouterr().err


def test_contact_safety_script_pairs_by_preset_and_seed(tmp_path: Path) -> None:
    script = runpy.run_path(str(Path(__file__).parents[1] / "benchmarks" / "contact_safety.py"),
                            run_name="contact_safety")
    truth = _make_study(tmp_path / "grid", seeds=(0, 1, 2))
    _make_study(tmp_path / "paper", seeds=(0, 1))
    rng = np.random.default_rng(11)
    for seed in (1, 2, 5):  # seed 5 has no grid baseline-1: left out of the pairing
        _write_run(tmp_path / "prior" / "cs" / f"seed_{seed:03d}",
                   _config("contact-safe", 1.0, 1.0, seed, "prior"), _forces(rng, 3.0),
                   [5, 3, 1, 1, 1], [0.5] * T)
    # scooping runs with their replayed outcomes: seed s of a setting scoops in `scoops[s]`
    # trials and spills `spill[s]` particles in each trial
    outcomes = {"b1": ((1, 0), (2, 3)), "cs": ((2, 2), (1, 1)), "csp": ((3, 4), (0, 2))}
    for root, slug, setting, ls, measure in (
            ("scoop", "b1", "baseline-1", None, "paper"), ("scoop", "cs", "contact-safe", 6.0,
                                                           "paper"),
            ("scoop_prior", "csp", "contact-safe", 2.0, "prior")):
        for seed in (0, 1):
            run = tmp_path / root / slug / f"seed_{seed:03d}"
            _write_run(run, _config(setting, ls, ls, seed, measure), _forces(rng, 1.0),
                       [5.0] * T, [1.0] * T, torques=[rng.normal(0, 2, (L, 2)) for _ in range(T)])
            scoops, spill = outcomes[slug][0][seed], outcomes[slug][1][seed]
            (run / "outcomes.json").write_text(json.dumps({"trials": [
                {"scoop": t < scoops, "spilled": spill} for t in range(T)]}))
    (tmp_path / "ex").mkdir()
    # the examples' --json per setting: final error 1 + s (baseline-1) and 1.5 + 2 s (prior)
    for tag, final in (("baseline-1", lambda s: 1.0 + s), ("prior22", lambda s: 1.5 + 2 * s)):
        (tmp_path / "ex" / f"reacher_{tag}.json").write_text(json.dumps(
            [{"seed": s, "trials": [{"final_cm": 9.0}, {"final_cm": final(s)}]}
             for s in (0, 1, 2)]))
    out = tmp_path / "cs.json"
    script["main"](["--grid", str(tmp_path / "grid"), "--paper-model", str(tmp_path / "paper"),
                    "--prior", str(tmp_path / "prior"), "--scooping", str(tmp_path / "scoop"),
                    "--scooping-prior", str(tmp_path / "scoop_prior"),
                    "--examples", str(tmp_path / "ex"), "--out", str(out),
                    "--figures", str(tmp_path / "fig")])
    data = json.loads(out.read_text())
    assert data["default"] == "contact-safe(ln_as=1.75,ln_at=1.75,measure=prior)"
    assert "packages" in data["environment"]
    rows = {(r["task"], Path(r.get("run_folder", "ex/x")).parent.name, r["setting"]): r
            for r in data["rows"]}
    prior = rows[("mixing", "prior", "contact-safe(ln_as=1,ln_at=1,measure=prior)")]
    assert prior["seeds"] == [1, 2] and prior["baseline_1_folder"].endswith("grid/baseline-1")
    peak = [truth["contact-safe_as9_at9"][s].max() for s in (0, 1, 2)]
    b1 = [truth["baseline-1"][s].max() for s in (0, 1, 2)]
    cs9 = rows[("mixing", "grid", "contact-safe(ln_as=9,ln_at=9)")]
    assert cs9["max_force_trials_2_4_n"] == pytest.approx(np.mean(peak))
    assert cs9["max_force_ratio_to_baseline_1"] == pytest.approx(np.mean(peak) / np.mean(b1))
    assert cs9["max_force_diff_ci95"] == pytest.approx(
        list(mean_ci95(np.subtract(peak, b1))[1]))
    assert rows[("mixing", "grid", "baseline-1")]["max_force_diff_ci95"] is None
    assert rows[("mixing", "grid", "contact-safe(ln_as=6,ln_at=6)")]["seeds"] == [0, 1, 2]
    assert rows[("mixing", "paper", "contact-safe(ln_as=6,ln_at=6)")]["seeds"] == [0, 1]
    assert data["prior_measure_baseline_check"]["same_config"]
    scoop = rows[("scooping", "scoop", "contact-safe(ln_as=6,ln_at=6)")]
    assert "top5_torque_nm" in scoop and "top5_torque_diff_ci95" in scoop
    assert not any(k.endswith("force_trials_2_4_n") for k in scoop)
    sp = rows[("scooping", "scoop_prior", "contact-safe(ln_as=2,ln_at=2,measure=prior)")]
    assert sp["baseline_1_folder"].endswith("scoop/b1") and sp["seeds"] == [0, 1]
    # scoops 3, 4 against baseline-1's 1, 0; spilled T * (0, 2) against T * (2, 3)
    assert sp["scoops_per_seed"] == 3.5 and sp["spilled_per_seed"] == T * 1.0
    assert sp["scoops_diff_ci95"] == pytest.approx(list(mean_ci95(np.array([2.0, 4.0]))[1]))
    assert sp["spilled_diff_ci95"] == pytest.approx(
        list(mean_ci95(np.array([-2.0 * T, -1.0 * T]))[1]))
    assert rows[("scooping", "scoop", "baseline-1")]["scoops_diff_ci95"] is None
    cut = tmp_path / "scoop_prior" / "csp" / "seed_001" / "outcomes.json"
    cut.write_text(json.dumps({"trials": [{"scoop": True, "spilled": 0}]}))  # replay cut short
    with pytest.raises(ValueError, match="holds 1 replayed trials of 5"):
        script["main"](["--grid", str(tmp_path / "grid"), "--paper-model", str(tmp_path / "paper"),
                        "--prior", str(tmp_path / "prior"), "--scooping", str(tmp_path / "scoop"),
                        "--scooping-prior", str(tmp_path / "scoop_prior"),
                        "--examples", str(tmp_path / "ex"), "--out", str(out),
                        "--figures", str(tmp_path / "fig")])
    ex = {r["setting"]: r for r in data["rows"] if r["task"] == "Reacher-v5"}
    assert set(ex) == {"baseline-1", "contact-safe(ln_as=2,ln_at=2,measure=prior)"}
    pr = ex["contact-safe(ln_as=2,ln_at=2,measure=prior)"]
    # finals 1.5 / 3.5 / 5.5 against 1 / 2 / 3: differences 0.5 / 1.5 / 2.5
    assert pr["final_error"] == pytest.approx(3.5) and pr["final_error_baseline_1"] == 2.0
    assert pr["final_error_diff"] == pytest.approx(1.5)
    assert pr["final_error_diff_ci95"] == pytest.approx(
        list(mean_ci95(np.array([0.5, 1.5, 2.5]))[1]))
    assert pr["not_worse_than_baseline_1"] is (pr["final_error_diff_ci95"][0] <= 0.0)
    assert "final_error_diff" not in ex["baseline-1"]
    assert len(list((tmp_path / "fig").glob("contact_safety_*.png"))) == 6
    assert script["preset"]({"model": {"targets": "absolute"}}) == "paper-literal"
    assert script["preset"]({"model": {"targets": "delta"}}) == "delta"


@pytest.mark.mujoco
def test_tune_alpha_runs_mixing_and_resumes_a_killed_run(tmp_path: Path) -> None:
    """Real runs (10 particles, 4 trials x 30 steps, M = 10, in this process): a second sweep
    with one more ln alpha reuses the finished runs and resumes one cut after 3 trials: its
    first 3 trial files stay byte for byte and only the 4th is made again, from the same reset.
    The resumed trial's equality with the original is test_mbrl's (bit for bit on the
    pendulum); on this granular scene the refit from the files differs in round-off (2.4e-10
    relative on the newest packages), which the particles amplify to O(1) within a trial on
    others (measured on the lowest allowed versions), so it is not asserted here."""
    from csmbrl.loop.results import load_trial

    base = MBRLConfig(n_trials=4, n_steps=30, n_features=10)
    kw: dict[str, Any] = {"seeds": [0, 1], "base": base, "n_particles": 10, "workers": 1,
                          "progress": False, "measure": "paper"}
    first = tune.tune_alpha("mixing", tmp_path, 500.0, ln_alphas=[9.0], **kw)
    assert first["runs_started"] == 4
    cut = tmp_path / "contact-safe_as9_at9" / "seed_001"
    kept = {f.name: f.read_bytes() for f in sorted(cut.glob("trial_00[012].npz"))}
    assert len(kept) == 3
    original = load_trial(cut / "trial_003.npz")
    (cut / "trial_003.npz").unlink()
    second = tune.tune_alpha("mixing", tmp_path, 500.0, ln_alphas=[9.0, 7.0], **kw)
    assert second["runs_started"] == 3  # (7, 7) x 2 seeds and the cut run
    assert {f.name: f.read_bytes() for f in sorted(cut.glob("trial_00[012].npz"))} == kept
    again = load_trial(cut / "trial_003.npz")
    assert again["state"].shape == original["state"].shape
    np.testing.assert_array_equal(again["state"][0], original["state"][0])  # the same reset
    rows = second["statistics"]["settings"]
    assert [r["ln_alpha_s"] for r in rows] == [7.0, 9.0] and all(r["n_seeds"] == 2 for r in rows)
