"""Sweep specs: setting strings, the settings x seeds grid and its folders, engine selection."""

from __future__ import annotations

from pathlib import Path

import pytest

from csmbrl.loop.config import DEFAULT_LN_ALPHA, format_ln_alpha
from csmbrl.loop.mbrl import MBRLConfig
from csmbrl.studies.sweep import RunSpec, parse_setting, run_sweep, setting_slug, sweep_specs


def test_parse_setting_forms() -> None:
    assert parse_setting("baseline-1") == ("baseline-1", None, None)
    assert parse_setting("baseline-2") == ("baseline-2", 6.0, 6.0)  # paper Fig. 8
    assert parse_setting("contact-safe:6:6") == ("contact-safe", 6.0, 6.0)
    assert parse_setting("contact-safe:off:9") == ("contact-safe", None, 9.0)
    assert parse_setting("baseline-2:5:-inf") == ("baseline-2", 5.0, None)
    for bad, msg in (("careful", "unknown setting"), ("baseline-1:6:6", "takes no"),
                     ("contact-safe", "needs the form"), ("contact-safe:6", "needs the form"),
                     ("contact-safe:x:6", "bad ln alpha"), ("contact-safe:nan:6", "finite")):
        with pytest.raises(ValueError, match=msg):
            parse_setting(bad)


def test_sweep_specs_grid_and_folders(tmp_path: Path) -> None:
    base = MBRLConfig(n_trials=2, n_steps=5, measure="paper")
    specs = sweep_specs("mixing", ["baseline-1", "contact-safe:9:off"], [3, 1], base, tmp_path,
                        n_particles=50)
    assert len(specs) == 4
    names = [(s.config.limits.setting, s.config.limits.ln_alpha_s, s.config.limits.ln_alpha_t,
              s.config.seed) for s in specs]
    assert names == [("baseline-1", None, None, 3), ("baseline-1", None, None, 1),
                     ("contact-safe", 9.0, None, 3), ("contact-safe", 9.0, None, 1)]
    assert Path(specs[2].out_dir) == tmp_path / "contact-safe_as9_atoff" / "seed_003"
    assert all(s.config.n_trials == 2 and s.n_particles == 50 for s in specs)
    assert setting_slug(MBRLConfig(setting="baseline-2", ln_alpha_s=6.5)) == \
        f"baseline-2_as6.5_at{format_ln_alpha(DEFAULT_LN_ALPHA)}"  # ln alpha_t: the run default
    with pytest.raises(ValueError, match="distinct"):
        sweep_specs("mixing", ["baseline-1"], [1, 1], base, tmp_path)
    with pytest.raises(ValueError, match="at least one setting"):
        sweep_specs("mixing", [], [1], base, tmp_path)


def test_engine_selection_errors(tmp_path: Path) -> None:
    specs = sweep_specs("mixing", ["baseline-1"], [0], MBRLConfig(n_trials=1, n_steps=1),
                        tmp_path)
    with pytest.raises(ValueError, match="needs a cluster address"):
        run_sweep(specs, engine="ray")
    with pytest.raises(ValueError, match="cannot tell the engine"):
        run_sweep(specs, address="http://host:1234")
    with pytest.raises(ValueError, match="cannot tell the engine"):
        run_sweep(specs, address="127.0.0.1:6379")  # a Ray head's address needs engine="ray"
    with pytest.raises(ValueError, match="takes no cluster address"):
        run_sweep(specs, engine="local", address="tcp://127.0.0.1:8786")
    with pytest.raises(ValueError, match="engine must be one of"):
        run_sweep(specs, engine="slurm")
    with pytest.raises(ValueError, match="workers"):
        run_sweep(specs, workers=0)
    with pytest.raises(ValueError, match="no runs"):
        run_sweep([])
    with pytest.raises(ValueError, match="u_max"):
        RunSpec("mixing", MBRLConfig(), str(tmp_path), u_max=0.0)
    with pytest.raises(ValueError, match="n_particles"):
        RunSpec("mixing", MBRLConfig(), str(tmp_path), n_particles=0)
    with pytest.raises(TypeError, match="MBRLConfig"):
        RunSpec("mixing", {"seed": 0}, str(tmp_path))  # type: ignore[arg-type]
