"""Figures from a results folder: every figure is written as PNG and PDF; the 95% interval is
the Student-t interval."""

from __future__ import annotations

import os

import numpy as np
import pytest
from scipy import stats

from csmbrl.cli import main
from csmbrl.loop.results import TrialLog, load_trials, save_trial, write_json
from csmbrl.model.calibration import reliability
from csmbrl.studies.plots import (
    make_figures,
    mean_ci95,
    plot_control_limits,
    plot_force_factor,
    plot_ks_band,
    plot_reliability,
    trial_curves,
)


def _log(trial: int, rng: np.random.Generator, L: int = 30) -> TrialLog:
    a = 2 * np.pi * np.arange(L) / L
    ee = np.stack([0.45 + 0.05 * np.cos(a), 0.05 * np.sin(a), np.full(L, 0.1)], axis=1)
    arrays = {
        "time": 0.1 * np.arange(L), "state": rng.normal(size=(L, 12)),
        "control": rng.uniform(-0.1, 0.1, (L, 2)), "u_min": np.full((L, 2), -0.2),
        "u_max": np.full((L, 2), 0.2), "Ks": np.full(L, 0.5 + 0.05 * trial),
        "Kt": np.zeros((L, 2)), "sigma_p_norm": rng.uniform(0, 1, L),
        "predicted_next": rng.normal(size=(L, 12)), "observed_next": rng.normal(size=(L, 12)),
        "tracking_error": rng.uniform(0, 0.05, L), "contact_force": rng.exponential(1.0, L),
        "joint_torque": np.zeros((L, 2)),
        "ee_position": ee + rng.normal(0, 0.005, (L, 3)), "ref_position": ee,
        "solve_time": np.full(L, 1e-3), "solver_status": np.array(["ok"] * L),
        "success": np.ones(L, bool), "fallback": np.zeros(L, bool),
    }
    return TrialLog(trial, arrays)


def _make_sweep(root: os.PathLike[str]) -> None:
    rng = np.random.default_rng(0)
    for setting in ("baseline-1", "contact-safe"):
        for seed in (0, 1, 2):
            run = root / setting / f"seed_{seed}"
            write_json(run / "config.json", {"setting_name": setting, "seed": seed, "dt": 0.1,
                                             "bowl_center": [0.45, 0.0], "bowl_radius": 0.12})
            for trial in range(3):
                save_trial(run, _log(trial, rng))


def test_formats_choose_the_files_and_bad_ones_fail_before_any_drawing(
        tmp_path: os.PathLike[str], capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(2)
    run = tmp_path / "run"
    write_json(run / "config.json", {"setting_name": "s", "dt": 0.1})
    save_trial(run, _log(0, rng))
    paths = plot_control_limits({"s": run}, tmp_path / "one" / "limits", formats=["svg"])
    assert [p.name for p in paths] == ["limits.svg"]
    assert paths[0].read_text().lstrip().startswith("<?xml")
    for bad in ([], ["png", "png"], ["jpgg"]):
        with pytest.raises(ValueError, match="formats must be distinct names"):
            make_figures(tmp_path, tmp_path / "bad", formats=bad)
    assert not (tmp_path / "bad").exists()  # refused before any figure was drawn
    assert main(["plot", str(tmp_path), "--out", str(tmp_path / "cli"), "--format", "xyz"]) == 2
    assert "formats must be distinct names" in capsys.readouterr().err


def test_mean_ci95_is_student_t_interval() -> None:
    rng = np.random.default_rng(1)
    v = rng.normal(2.0, 0.5, size=(7, 4))
    mean, lo, hi = mean_ci95(v)
    for j in range(4):
        ref = stats.t.interval(0.95, 6, loc=v[:, j].mean(), scale=stats.sem(v[:, j]))
        assert lo[j] == pytest.approx(ref[0], rel=1e-12)
        assert hi[j] == pytest.approx(ref[1], rel=1e-12)
    one = mean_ci95(v[:1])
    np.testing.assert_array_equal(one[1], one[2])  # one seed: no interval
    with pytest.raises(ValueError, match="n_seeds"):
        mean_ci95(v[0])
    with pytest.raises(ValueError, match="no finite"):
        mean_ci95(np.full((2, 2), np.nan))


@pytest.mark.slow
def test_make_figures_writes_png_and_pdf(tmp_path: os.PathLike[str]) -> None:
    _make_sweep(tmp_path)
    paths = make_figures(tmp_path)
    names = sorted(p.name for p in paths)
    stems = ["control_limits", "force_velocity_map", "ks_band", "ks_over_trials",
             "learning_curves", "reliability"]
    assert names == sorted(f"{s}.{ext}" for s in stems for ext in ("pdf", "png"))
    for p in paths:
        head = p.read_bytes()[:8]
        assert head.startswith(b"\x89PNG" if p.suffix == ".png" else b"%PDF")
        assert p.stat().st_size > 5000  # a drawn figure, not an empty canvas


def _is_drawn(paths: list) -> None:
    assert sorted(p.suffix for p in paths) == [".pdf", ".png"]
    for p in paths:
        assert p.stat().st_size > 5000


@pytest.mark.slow  # figure rendering
def test_ks_band_and_reliability_figures(tmp_path: os.PathLike[str]) -> None:
    _make_sweep(tmp_path)
    runs = sorted((tmp_path / "contact-safe").iterdir())
    # run folders or the runs' trial logs
    _is_drawn(plot_ks_band({"cs": runs}, tmp_path / "f" / "band"))
    _is_drawn(plot_ks_band({"cs": [load_trials(r) for r in runs]}, tmp_path / "f" / "band2"))
    rng = np.random.default_rng(4)
    m, v = rng.normal(size=500), np.exp(rng.normal(size=500))
    y = m + np.sqrt(v) * rng.normal(size=500)
    _is_drawn(plot_reliability({"calibrated": reliability(m, v, y),
                                "over-confident": reliability(m, v / 4, y)},
                               tmp_path / "f" / "rel", title="synthetic"))
    with pytest.raises(ValueError, match="one 1-D shape"):
        plot_reliability({"bad": (np.arange(3.0), np.arange(4.0))}, tmp_path / "f" / "x")
    with pytest.raises(ValueError, match="at least one"):
        plot_reliability({}, tmp_path / "f" / "x")
    with pytest.raises(ValueError, match="at least one"):
        plot_ks_band({}, tmp_path / "f" / "x")


def test_trial_curves_pad_short_runs(tmp_path: os.PathLike[str]) -> None:
    _make_sweep(tmp_path)
    short = tmp_path / "baseline-1" / "seed_0" / "trial_002.npz"
    short.unlink()
    runs = sorted((tmp_path / "baseline-1").iterdir())
    curves = trial_curves(runs, "mean_Ks")
    assert curves.shape == (3, 3)
    assert np.isnan(curves[0, 2]) and np.allclose(curves[1], [0.5, 0.55, 0.6])


def test_bad_plot_inputs_raise(tmp_path: os.PathLike[str]) -> None:
    with pytest.raises(ValueError, match="does not exist"):
        make_figures(tmp_path / "nothing")
    _make_sweep(tmp_path)
    run = tmp_path / "baseline-1" / "seed_0"
    with pytest.raises(ValueError, match="joint 5 out of range"):
        plot_control_limits({"a": run}, tmp_path / "f", joint=5)


def test_limits_figure_draws_the_centre_only_where_there_is_one(
        tmp_path: os.PathLike[str]) -> None:
    sizes = {}
    for name, u_c in (("none", 0.0), ("centred", 0.1)):
        rng = np.random.default_rng(3)  # the same log but its centre
        log = _log(0, rng)
        arrays = {**log.arrays, "u_c": np.full((log.n_steps, 2), u_c)}
        run = tmp_path / name
        write_json(run / "config.json", {"setting_name": name, "dt": 0.1})
        save_trial(run, TrialLog(0, arrays))
        (path,) = plot_control_limits({"s": run}, tmp_path / name / "limits", formats=["svg"])
        sizes[name] = path.read_text().count("<path")
    # the dashed centre line and its legend entry are drawn only for the centred run
    assert sizes["centred"] >= sizes["none"] + 2, sizes


def test_force_factor_figure(tmp_path: os.PathLike[str]) -> None:
    rng = np.random.default_rng(3)
    run = tmp_path / "forced"
    write_json(run / "config.json", {"setting_name": "f", "dt": 0.1,
                                     "force": {"threshold_n": 1.0, "gain": 2.0}})
    log = _log(0, rng)
    arrays = dict(log.arrays)
    arrays["force_factor"] = np.exp(-2.0 * np.maximum(0.0, arrays["contact_force"] - 1.0))
    save_trial(run, TrialLog(0, arrays))
    (path,) = plot_force_factor({"f": run}, tmp_path / "ff", formats=["png"])
    assert path.read_bytes()[:8].startswith(b"\x89PNG") and path.stat().st_size > 5000
    with pytest.raises(ValueError, match="at least one run"):
        plot_force_factor({}, tmp_path / "none")
