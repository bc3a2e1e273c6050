"""MBRLConfig composes the component configs: dotted paths, the nested config.json form, old
flat config.json files, ``--set`` on the command line, and the constructors' config objects."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from csmbrl.cli import build_parser, config_from_args, main, parse_assignment
from csmbrl.control.limits import LimitsConfig
from csmbrl.control.pmpc import PMPCConfig
from csmbrl.loop.config import (
    DEFAULT_LN_ALPHA,
    DEFAULT_MEASURE,
    FLAT_KEYS,
    LimitsSettings,
    MBRLConfig,
    TaskSettings,
)
from csmbrl.loop.mbrl import run_config_dict, upgrade_run_config
from csmbrl.loop.results import prepare_run_dir, read_json
from csmbrl.loop.tasks import PAPER_U_MAX, StepMetrics, Task
from csmbrl.model.dynamics import DynamicsConfig, DynamicsModel
from csmbrl.model.layout import StateLayout
from csmbrl.model.lgmff import LGMFF, LGMFFConfig

#: config.json of a 2 x 6 pendulum run written by the flat MBRLConfig (commit f803a8c):
#: MBRLConfig(n_trials=2, n_steps=6, n_features=10, seed=3, gamma_t=0.25) on the test pendulum
FLAT_FILE = Path(__file__).parent / "data" / "config_flat_pendulum.json"


def _value(config: object, path: str) -> object:
    for part in path.split("."):
        config = getattr(config, part)
    return config


def _pendulum_like_task() -> Task:
    """The facts of tests/test_mbrl.py's pendulum task (name, dt, limits), without gymnasium."""
    s, ref = ca.SX.sym("s", 6), ca.SX.sym("ref", 1)
    loss = ca.Function("l", [s, ref], [1 - (s[1] * ca.cos(ref) + s[0] * ca.sin(ref))])
    return Task(name="pendulum", make_env=lambda n: None, n_joints=1, loss=loss,  # type: ignore
                reference=lambda env, t: np.zeros(1), observe=lambda o: (o[:1], o[1:]),
                metrics=lambda o, i, r: StepMetrics(0.0, 0.0, np.zeros(3), np.zeros(3)),
                dt=0.05, u_min=(-2.0,), u_max=(2.0,))


def test_groups_hold_the_component_defaults() -> None:
    cfg = MBRLConfig()
    assert cfg.pmpc == PMPCConfig() and cfg.task is None
    # a run predicts var f + sigma_n^2 (variance="latent+noise", the calibrated choice)
    assert cfg.model == DynamicsConfig(include_noise=True) and cfg.variance == "latent+noise"
    assert cfg.model.lgmff == LGMFFConfig() and cfg.model.n_features == 65  # paper Sec. V
    # a run's default: the prior measure at ln alpha 1.75 (chosen from issue 34's studies)
    lim = cfg.limits_config(-PAPER_U_MAX, PAPER_U_MAX)
    assert lim == LimitsConfig(u_min=-PAPER_U_MAX, u_max=PAPER_U_MAX, alpha_s=math.exp(1.75),
                               alpha_t=math.exp(1.75), measure="prior")
    assert cfg.limits.ln_alpha_s == DEFAULT_LN_ALPHA == 1.75 and cfg.measure == DEFAULT_MEASURE
    assert cfg.setting_name == "contact-safe(ln_as=1.75,ln_at=1.75,measure=prior)"
    # the paper's best setting is LimitsConfig's own default, and LimitsSettings.paper()
    paper = MBRLConfig(limits=LimitsSettings.paper())
    assert paper.limits_config(-PAPER_U_MAX, PAPER_U_MAX) == LimitsConfig(u_min=-PAPER_U_MAX,
                                                                          u_max=PAPER_U_MAX)
    assert paper.setting_name == "contact-safe(ln_as=6,ln_at=6)"
    assert LimitsSettings.paper(beta_s=0.5).beta_s == 0.5


def test_override_reaches_every_path_and_refuses_unknown_ones() -> None:
    full = MBRLConfig(task=TaskSettings())
    paths = MBRLConfig.paths()
    assert {"pmpc.max_iter", "pmpc.warm_start", "pmpc.solver_options", "model.lgmff.n_restarts",
            "model.include_noise", "limits.gamma_t", "task.n_particles"} <= set(paths)
    for path in paths:  # each path set to its own value gives the same config
        assert full.override({path: _value(full, path)}) == full, path
    cfg = full.override({"pmpc.max_iter": 50, "model.lgmff.n_restarts": 2, "n_features": 20,
                         "limits": {"setting": "baseline-2", "ln_alpha_t": None}})
    assert (cfg.pmpc.max_iter, cfg.model.lgmff.n_restarts, cfg.model.n_features) == (50, 2, 20)
    assert cfg.limits == LimitsSettings(setting="baseline-2", ln_alpha_t=None)
    assert cfg.pmpc.horizon == full.pmpc.horizon  # untouched fields keep their values
    with pytest.raises(ValueError, match="unknown config field 'pmpc.maxiter'"):
        full.override({"pmpc.maxiter": 50})
    with pytest.raises(ValueError, match="pmpc: max_iter"):
        full.override({"pmpc.max_iter": 0})
    with pytest.raises(ValueError, match="setting must be one of"):
        full.override({"limits.setting": "safe"})


def test_flat_names_map_to_their_fields() -> None:
    flat = {"horizon": 4, "solver": "sqp-qpoases", "pmpc_variant": "SX", "solver_tol": 1e-4,
            "cost_scale": 100.0, "n_features": 12, "targets": "absolute", "setting": "baseline-2",
            "ln_alpha_s": 2.0, "ln_alpha_t": None, "beta_s": 0.5, "gamma_t": 0.1,
            "time_budget_s": 0.1, "measure": "prior", "compensation": True,
            "force_threshold_n": 60.0, "force_gain": 0.1}
    assert set(flat) | {"variance"} == set(FLAT_KEYS)
    cfg = MBRLConfig(**flat)
    for key, value in flat.items():
        assert _value(cfg, FLAT_KEYS[key]) == value, key
    # variance names the model's include_noise (calibration, issue 14)
    assert MBRLConfig(variance="latent+noise").model.include_noise
    assert not MBRLConfig(variance="latent").model.include_noise


def test_numpy_scalars_are_stored_as_python_numbers() -> None:
    cfg = MBRLConfig(n_trials=np.int64(3), seed=np.int32(2), beta_s=np.float32(0.5))
    assert type(cfg.n_trials) is int and type(cfg.seed) is int
    assert type(cfg.limits.beta_s) is float and cfg.limits.beta_s == 0.5
    with pytest.raises(ValueError, match="n_trials"):
        MBRLConfig(n_trials=True)


def test_nested_form_round_trips_through_json() -> None:
    cfg = MBRLConfig(task=TaskSettings("scooping", 20)).override(
        {"pmpc.solver_options": {"ipopt": {"mu_init": 1e-3}}, "model.lgmff.n_restarts": 1})
    assert MBRLConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_old_flat_config_json_upgrades_to_the_current_form(tmp_path: Path) -> None:
    old = read_json(FLAT_FILE)
    task = _pendulum_like_task()
    # the file predates the variance option: its run predicted var f only ("latent")
    cfg = MBRLConfig(n_trials=2, n_steps=6, n_features=10, seed=3, gamma_t=0.25,
                     variance="latent", solver="ipopt",  # the solver of that time
                     limits=LimitsSettings.paper())  # ln alpha 6 in the file, paper measure
    new = json.loads(json.dumps(run_config_dict(task, cfg)))
    assert "pmpc" in new and "horizon" not in new  # nested form
    assert json.loads(json.dumps(upgrade_run_config(old))) == new
    # a folder with the old file and a finished trial resumes (and the file is rewritten)
    (tmp_path / "config.json").write_text(FLAT_FILE.read_text())
    (tmp_path / "trial_000.npz").write_bytes(b"")
    assert prepare_run_dir(tmp_path, new, resume=True, upgrade=upgrade_run_config) == 1
    assert read_json(tmp_path / "config.json") == new
    # a nested file without a field added later reads with that field's default
    del old["solver_tol"]
    shorter = {k: v for k, v in new.items()}
    shorter["pmpc"] = {k: v for k, v in new["pmpc"].items() if k != "max_cpu_time"}
    assert json.loads(json.dumps(upgrade_run_config(shorter))) == new
    assert json.loads(json.dumps(upgrade_run_config(old))) == new
    for other, diff in ((dataclasses.replace(cfg, seed=4), "seed"),
                        (dataclasses.replace(cfg, variance="latent+noise"), "model")):
        with pytest.raises(ValueError, match=rf"differs in \['{diff}'\]"):
            prepare_run_dir(tmp_path, run_config_dict(task, other), resume=True,
                            upgrade=upgrade_run_config)


def test_cli_set_reaches_nested_fields(tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    p = build_parser()
    args = p.parse_args(["run", "scooping", "--out", "x", "--features", "10", "--seed", "2",
                         "--ln-alpha-t", "off", "--set", "pmpc.max_iter=50",
                         "--set", "model.lgmff.n_restarts=2", "--set", "limits.beta_s=0.5",
                         "--set", 'pmpc.solver_options={"ipopt": {"mu_init": 0.001}}',
                         "--set", "pmpc.solver=sqp-qpoases", "--set", "task.n_particles=30"])
    cfg = config_from_args(args)
    assert (cfg.n_trials, cfg.n_steps, cfg.seed) == (40, 65, 2)  # scooping protocol (Sec. V-C)
    assert cfg.pmpc.max_iter == 50 and cfg.pmpc.solver == "sqp-qpoases"
    assert cfg.pmpc.solver_options == {"ipopt": {"mu_init": 0.001}}
    assert cfg.model.lgmff.n_restarts == 2 and cfg.model.n_features == 10
    assert cfg.limits.beta_s == 0.5 and cfg.limits.ln_alpha_t is None
    assert cfg.limits.ln_alpha_s == DEFAULT_LN_ALPHA  # not given: the default
    assert cfg.task == TaskSettings("scooping", 30, PAPER_U_MAX)
    # --set comes last: it wins over the option
    args = p.parse_args(["run", "mixing", "--out", "x", "--horizon", "2",
                         "--set", "pmpc.horizon=5"])
    assert config_from_args(args).pmpc.horizon == 5
    assert parse_assignment("limits.ln_alpha_s=none") == ("limits.ln_alpha_s", None)
    assert parse_assignment("pmpc.tol=1e-4") == ("pmpc.tol", 1e-4)
    out = str(tmp_path / "never_written")
    assert main(["run", "mixing", "--out", out, "--set", "pmpc.max_itr=5"]) == 2
    assert "unknown config field 'pmpc.max_itr'" in capsys.readouterr().err
    assert main(["run", "mixing", "--out", out, "--set", "pmpc.horizon=1.5"]) == 2
    assert "pmpc: horizon must be an int" in capsys.readouterr().err
    assert not (tmp_path / "never_written").exists()
    with pytest.raises(SystemExit):
        p.parse_args(["run", "mixing", "--out", "x", "--set", "pmpc.max_iter"])
    assert main(["paths"]) == 0
    listed = capsys.readouterr().out
    assert "pmpc.max_iter = 100" in listed and "model.lgmff.n_features = 65" in listed


def test_constructors_take_their_config_object() -> None:
    layout = StateLayout(2)
    by_kwargs = DynamicsModel(layout, n_features=4, seed=1, targets="absolute", n_restarts=1)
    config = DynamicsConfig(targets="absolute", lgmff=LGMFFConfig(n_features=4, n_restarts=1))
    by_config = DynamicsModel(layout, seed=1, config=config)
    assert by_kwargs.config == by_config.config and by_config.model.config == config.lgmff
    np.testing.assert_array_equal(by_kwargs.parameters(), by_config.parameters())
    assert LGMFF(4, seed=0, max_iter=5).config == LGMFF(seed=0, config=LGMFFConfig(4, 0, 5)).config
    with pytest.raises(ValueError, match="either as config or as keywords"):
        DynamicsModel(layout, n_features=4, config=config)
    with pytest.raises(ValueError, match="either as config or as keywords"):
        LGMFF(4, config=LGMFFConfig())
    with pytest.raises(TypeError, match="DynamicsConfig"):
        DynamicsModel(layout, config=LGMFFConfig())  # type: ignore[arg-type]
    assert math.isclose(DynamicsModel(layout).config.prior_signal_var, 1.0)


def test_the_limits_measure_is_a_setting_of_runs(tmp_path: Path) -> None:
    """limits.measure (flat ``measure``, ``--measure``): recorded in config.json; files written
    before the option read as the paper's measure, so those runs resume."""
    from csmbrl.studies.sweep import setting_slug

    cfg = MBRLConfig(limits=LimitsSettings.paper())
    assert cfg.limits.measure == "paper" and cfg.measure == "paper"
    assert cfg.limits_config(-0.2, 0.2).measure == "paper"
    assert MBRLConfig().measure == "prior"  # a run's default (issue 34)
    prior = cfg.override({"measure": "prior"})
    assert prior == cfg.override({"limits.measure": "prior"}) == MBRLConfig(
        measure="prior", ln_alpha_s=6.0, ln_alpha_t=6.0)
    assert prior.limits_config(-0.2, 0.2) == LimitsConfig(measure="prior")
    assert prior.setting_name == "contact-safe(ln_as=6,ln_at=6,measure=prior)"
    assert setting_slug(prior) == "contact-safe_as6_at6_prior"
    assert setting_slug(cfg) == "contact-safe_as6_at6"
    # named only where it applies (contact-safe's r)
    for setting in ("baseline-1", "baseline-2"):
        other = prior.override({"setting": setting})
        assert "measure" not in other.setting_name and "prior" not in setting_slug(other)
    with pytest.raises(ValueError, match="measure"):
        LimitsSettings(measure="relative")
    p = build_parser()
    for argv, want in ((["--measure", "paper"], "paper"), (["--set", "measure=paper"], "paper"),
                       (["--set", "limits.measure=paper"], "paper"), ([], "prior")):
        args = p.parse_args(["run", "mixing", "--out", "x", *argv])
        assert config_from_args(args).limits.measure == want
    with pytest.raises(SystemExit):
        p.parse_args(["run", "mixing", "--out", "x", "--measure", "relative"])
    # baseline-2 by name is the paper's ln alpha 6 (r = 1/N is no variance); given values win
    for argv, want in (([], (6.0, 6.0)), (["--ln-alpha-s", "3"], (3.0, 6.0)),
                       (["--set", "ln_alpha_t=1"], (6.0, 1.0)),
                       (["--set", "limits.ln_alpha_s=4"], (4.0, 6.0))):
        b2 = config_from_args(p.parse_args(["run", "mixing", "--out", "x", "--setting",
                                            "baseline-2", *argv])).limits
        assert (b2.ln_alpha_s, b2.ln_alpha_t) == want, argv
    assert main(["run", "mixing", "--out", str(tmp_path / "no"), "--set", "measure=x"]) == 2
    # config.json holds it; a file without it (older runs) upgrades to "paper" and resumes
    task = _pendulum_like_task()
    new = json.loads(json.dumps(run_config_dict(task, cfg)))
    assert new["limits"]["measure"] == "paper"
    assert json.loads(json.dumps(run_config_dict(task, prior)))["limits"]["measure"] == "prior"
    old = json.loads(json.dumps(new))
    del old["limits"]["measure"]
    assert json.loads(json.dumps(upgrade_run_config(old))) == new
    (tmp_path / "config.json").write_text(json.dumps(old))
    (tmp_path / "trial_000.npz").write_bytes(b"")
    assert prepare_run_dir(tmp_path, new, resume=True, upgrade=upgrade_run_config) == 1
    with pytest.raises(ValueError, match=r"differs in \['limits', 'setting_name'\]"):
        prepare_run_dir(tmp_path, run_config_dict(task, prior), resume=True,
                        upgrade=upgrade_run_config)


def test_compensation_is_off_by_default_and_named_when_on() -> None:
    cfg = MBRLConfig(limits=LimitsSettings.paper())
    assert MBRLConfig().limits.compensation is False
    assert cfg.setting_name == "contact-safe(ln_as=6,ln_at=6)"  # as before the option
    on = cfg.override({"compensation": True})
    assert on.limits.compensation is True
    assert on.setting_name == "contact-safe(ln_as=6,ln_at=6)+compensation"
    assert MBRLConfig.from_dict(on.to_dict()) == on
    with pytest.raises(TypeError, match="compensation must be a bool"):
        cfg.override({"limits.compensation": 1})
