"""Fault injection: what must keep holding when runs are killed, files damaged, caches corrupted
or inputs out of range (issue 12). Each test injects the fault and checks the documented
outcome: a clear error naming what to do, a safe fallback, or an untouched result."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import signal
import socket
import struct
import subprocess
import sys
import zipfile
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from faultkit import CONFIG, pendulum_task

from csmbrl.cli import main
from csmbrl.control.limits import LimitsConfig
from csmbrl.control.pmpc import PMPC, PMPCConfig
from csmbrl.loop.mbrl import run_mbrl
from csmbrl.loop.results import (
    STEP_FIELDS,
    TIMING_FIELDS,
    DamagedTrialError,
    load_trials,
    skipping_damaged_trials,
    summarize_run,
    trial_path,
)
from csmbrl.loop.runlock import LOCK_FILE, RunLock, RunLockedError
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.fingerprint import ModelParameters
from csmbrl.model.layout import StateLayout

LAYOUT = StateLayout(2)
D = LAYOUT.D


def _transitions(seed: int, n: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A damped double integrator per joint at dt = 0.1 s."""
    rng = np.random.default_rng(seed)
    th, v = rng.uniform(-1, 1, (n, 2)), rng.uniform(-0.5, 0.5, (n, 2))
    u = rng.uniform(-0.2, 0.2, (n, 2))
    v1 = 0.95 * v + 0.1 * u
    return LAYOUT.from_angles(th, v), u, LAYOUT.from_angles(th + 0.1 * v1, v1)


def _loss() -> ca.Function:
    s, ref = ca.SX.sym("s", 2 * D), ca.SX.sym("ref", 2)
    return ca.Function("l", [s, ref], [ca.sumsqr(s[:2] - ref)], ["s", "ref"], ["l"])


# ---------------------------------------------------------------- model fingerprint (item 7)
@pytest.mark.slow
def test_theta_of_another_model_configuration_is_refused_by_solve() -> None:
    data = _transitions(0)
    delta = DynamicsModel(LAYOUT, n_features=4, seed=0, targets="delta").fit(*data)
    absolute = DynamicsModel(LAYOUT, n_features=4, seed=0, targets="absolute").fit(*data)
    other_seed = DynamicsModel(LAYOUT, n_features=4, seed=1, targets="delta").fit(*data)
    assert delta.parameters().shape == absolute.parameters().shape  # same size, other meaning
    # Ipopt: this M = 4 model's dynamics are far too nonlinear in u for Gauss-Newton steps
    # (the default sqp-gn falls back safely there); the test is about the fingerprint
    pm = PMPC.from_model(delta, _loss(), LimitsConfig(), PMPCConfig(horizon=2, solver="ipopt"))
    s0 = np.concatenate([LAYOUT.from_angles(np.array([0.2, 0.5]), np.zeros(2)), np.zeros(D)])
    refs = np.full((2, 2), 0.3)
    for wrong, what in ((absolute, "targets=absolute"), (other_seed, "seed=1")):
        with pytest.raises(ValueError, match=f"another model configuration .*{what}"):
            pm.solve(s0, refs, wrong.parameters())
    # a refit of the same configuration (fresh object, more data) is the same model
    refit = DynamicsModel(LAYOUT, n_features=4, seed=0, targets="delta").fit(*_transitions(1))
    assert pm.solve(s0, refs, refit.parameters()).success
    # a plain array carries no fingerprint: accepted as it is (documented)
    assert pm.solve(s0, refs, np.asarray(delta.parameters())).success
    theta = delta.parameters()
    assert isinstance(theta, ModelParameters) and theta.copy().fingerprint == delta.fingerprint


# ---------------------------------------------------------------- run folders (items 2, 3, 5, 6)
def _same_trials(a: Path, b: Path, n: int) -> None:
    la, lb = load_trials(a), load_trials(b)
    assert len(la) == len(lb) == n
    for x, y in zip(la, lb, strict=True):
        for name in STEP_FIELDS:
            if name not in TIMING_FIELDS:  # timings, the only non-deterministic fields
                np.testing.assert_array_equal(x[name], y[name], err_msg=name)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """CONFIG run uninterrupted: the numbers every faulted-then-resumed run must give."""
    out = tmp_path_factory.mktemp("faults") / "reference"
    run_mbrl(pendulum_task(), CONFIG, out_dir=out)
    return out


@pytest.mark.slow
def test_refit_error_keeps_the_trial_and_resume_recomputes_the_refit(
        reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    class RefitFailed(RuntimeError):
        pass

    def failing_fit(*args: object, **kwargs: object) -> None:
        raise RefitFailed("injected")

    with monkeypatch.context() as m:
        m.setattr(DynamicsModel, "fit", failing_fit)
        with pytest.raises(RefitFailed):
            run_mbrl(pendulum_task(), CONFIG, out_dir=tmp_path)
    # the trial ended before the refit: its file and the summary are there
    assert [lg.trial for lg in load_trials(tmp_path)] == [0]
    assert summarize_run(tmp_path)["n_trials_done"] == 1
    assert not (tmp_path / LOCK_FILE).exists()  # released on the exception
    run_mbrl(pendulum_task(), CONFIG, out_dir=tmp_path, resume=True)
    _same_trials(reference, tmp_path, CONFIG.n_trials)


@pytest.mark.slow
def test_kill_before_the_refit_keeps_the_trial_and_an_extended_resume_matches(
        reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    child = subprocess.run([sys.executable, str(Path(__file__).with_name("faultkit.py")),
                            str(out)], capture_output=True, text=True, timeout=600)
    assert child.returncode == -signal.SIGKILL, child.stderr[-2000:]
    assert [lg.trial for lg in load_trials(out)] == [0]
    # the lock file of the killed run is left behind: the resume takes it over
    assert json.loads((out / LOCK_FILE).read_text())["pid"] != os.getpid()
    short = replace(CONFIG, n_trials=2)
    with pytest.raises(ValueError, match=r"differs in \['n_trials'\].*larger"):
        run_mbrl(pendulum_task(), short, out_dir=out, resume=True)
    out2 = tmp_path / "short"
    run_mbrl(pendulum_task(), short, out_dir=out2)
    # item 6: a finished 2-trial run extended to 3 gives the uninterrupted 3-trial run
    run_mbrl(pendulum_task(), CONFIG, out_dir=out2, resume=True)
    _same_trials(reference, out2, CONFIG.n_trials)
    assert json.loads((out2 / "config.json").read_text())["n_trials"] == CONFIG.n_trials
    run_mbrl(pendulum_task(), CONFIG, out_dir=out, resume=True)
    _same_trials(reference, out, CONFIG.n_trials)
    with pytest.raises(ValueError, match=r"differs in \['n_trials', 'seed'\]"):
        run_mbrl(pendulum_task(), replace(CONFIG, seed=4, n_trials=5), out_dir=out2,
                 resume=True)


def test_new_run_refuses_another_runs_results_unless_overwrite(
        reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    other = replace(CONFIG, seed=4, n_trials=1)
    run_mbrl(pendulum_task(), other, out_dir=out)
    before = trial_path(out, 0).read_bytes()
    with pytest.raises(ValueError, match="already holds 1 trial file.*--overwrite"):
        run_mbrl(pendulum_task(), CONFIG, out_dir=out)
    assert trial_path(out, 0).read_bytes() == before  # untouched
    run_mbrl(pendulum_task(), CONFIG, out_dir=out, overwrite=True)
    _same_trials(reference, out, CONFIG.n_trials)
    with pytest.raises(ValueError, match="exclude"):
        run_mbrl(pendulum_task(), CONFIG, out_dir=out, overwrite=True, resume=True)


_HOLD = """
import sys, time
from csmbrl.loop.runlock import RunLock
with RunLock(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(600)
"""


@pytest.mark.mujoco
def test_a_second_run_fails_at_once_naming_the_owner_and_a_dead_owner_is_taken_over(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        caplog: pytest.LogCaptureFixture) -> None:
    out = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(out)], stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
        owner = f"pid {holder.pid} on host {socket.gethostname()}"
        with pytest.raises(RunLockedError, match=owner):
            run_mbrl(pendulum_task(), CONFIG, out_dir=out)
        assert not (out / "config.json").exists()  # refused before touching anything
        # the CLI: one error line, non-zero exit, no traceback
        argv = ["run", "mixing", "--trials", "1", "--steps", "1", "--n-particles", "20"]
        assert main([*argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("csmbrl: error: run folder") and owner in err[0]
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
        assert holder.stdout is not None
        holder.stdout.close()
    # the dead owner's lock file stays; the kernel dropped its flock, so it is taken over
    assert json.loads((out / LOCK_FILE).read_text())["pid"] == holder.pid
    with caplog.at_level(logging.WARNING, logger="csmbrl.loop.runlock"):
        with RunLock(out) as lock:
            assert lock.held
            assert json.loads((out / LOCK_FILE).read_text())["pid"] == os.getpid()
            with pytest.raises(RunLockedError, match=f"pid {os.getpid()}"):
                RunLock(out).acquire()  # a second holder in the same process too
    assert f"stale lock of pid {holder.pid}" in caplog.text
    assert not (out / LOCK_FILE).exists()


def _member_middle(path: Path) -> int:
    """Offset of the middle of a zip archive's largest member's data (past its local header:
    30 bytes, the name and the extra field), so a flip hits data a CRC covers, not a header
    field such as the modification time that nothing reads."""
    with zipfile.ZipFile(path) as z:
        info = max(z.infolist(), key=lambda i: i.compress_size)
    raw = path.read_bytes()
    name_len, extra_len = struct.unpack("<HH", raw[info.header_offset + 26:info.header_offset + 30])
    return info.header_offset + 30 + name_len + extra_len + info.compress_size // 2


def _damage(path: Path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "truncate":
        path.write_bytes(bytes(data[: len(data) // 2]))
    elif how == "flip":  # one bit in the middle of the compressed-or-stored member data
        data[_member_middle(path) if zipfile.is_zipfile(path) else len(data) // 3] ^= 0x10
        path.write_bytes(bytes(data))
    else:
        path.write_bytes(b"")


@pytest.mark.slow
@pytest.mark.parametrize("how", ["truncate", "flip", "empty"])
def test_damaged_trial_file_clear_error_and_plot_skips_it(
        reference: Path, tmp_path: Path, how: str, capsys: pytest.CaptureFixture[str],
        caplog: pytest.LogCaptureFixture) -> None:
    run = tmp_path / "run"
    run.mkdir()
    for p in reference.iterdir():
        if p.is_file():
            (run / p.name).write_bytes(p.read_bytes())
    bad = trial_path(run, 1)
    _damage(bad, how)
    with pytest.raises(DamagedTrialError, match=f"cannot read trial file {bad}.*remove it"):
        load_trials(run)
    with pytest.raises(DamagedTrialError, match="cannot read trial file"):
        run_mbrl(pendulum_task(), CONFIG, out_dir=run, resume=True)
    with caplog.at_level(logging.WARNING, logger="csmbrl.loop.results"), skipping_damaged_trials():
        assert [lg.trial for lg in load_trials(run)] == [0, 2]
    assert f"skipping a damaged trial file: cannot read trial file {bad}" in caplog.text
    if how == "truncate":  # past the skip, plot and remedy do not depend on the damage
        # PNG alone: every format reads the same trial files (tests/test_plots.py draws PDFs)
        assert main(["plot", str(run), "--out", str(tmp_path / "fig"), "--format", "png"]) == 0
        assert (tmp_path / "fig" / "learning_curves.png").stat().st_size > 0
        assert not list((tmp_path / "fig").glob("*.pdf"))
        # removing it, as the message says, recomputes that trial and the ones after it
        bad.unlink()
        run_mbrl(pendulum_task(), CONFIG, out_dir=run, resume=True)
        _same_trials(reference, run, CONFIG.n_trials)


def test_run_files_follow_the_umask(reference: Path, tmp_path: Path) -> None:
    old = os.umask(0o027)
    try:
        from csmbrl.loop.results import write_json

        write_json(tmp_path / "a.json", {"x": 1})
    finally:
        os.umask(old)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o640
    expected = 0o666 & ~old
    for p in reference.iterdir():
        if p.is_file():
            assert p.stat().st_mode & 0o777 == expected, p


@pytest.mark.mujoco
def test_cli_maps_expected_errors_to_one_line(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    blocked = tmp_path / "file"
    blocked.write_text("")
    cases = [  # OSError (a file where a folder is meant), OverflowError (e^1000), ValueError
        ["run", "mixing", "--trials", "1", "--steps", "1", "--n-particles", "20", "--out",
         str(blocked / "run")],
        ["run", "mixing", "--ln-alpha-s", "1000", "--out", str(tmp_path / "o")],
        ["plot", str(tmp_path / "missing")],
    ]
    for argv in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("csmbrl: error: "), err


# ---------------------------------------------------------------- compiled cache (item 4)
_BUILD_AND_LOAD = """
import casadi as ca
import numpy as np
from csmbrl.control.codegen import compile_function
x = ca.SX.sym("x", 3)
f = ca.Function("tinyfault", [x], [ca.sin(x) * ca.sumsqr(x)], ["x"], ["y"])
g = compile_function(f)
xv = np.array([0.3, -1.2, 2.0])
print(float(np.max(np.abs(np.asarray(g(xv)).ravel() - np.asarray(f(xv)).ravel()))))
"""


def _build_and_load(cache: Path) -> subprocess.Popen[str]:
    """A fresh process (the test's own never maps the library, so damaging it is safe here)."""
    env = {**os.environ, "CSMBRL_CACHE": str(cache)}
    return subprocess.Popen([sys.executable, "-c", _BUILD_AND_LOAD], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _loads_correctly(proc: subprocess.Popen[str]) -> str:
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    assert float(out.strip()) < 1e-12  # the compiled function gives f's values
    return err


@pytest.mark.slow
def test_two_processes_build_one_entry_and_a_damaged_library_is_rebuilt(tmp_path: Path) -> None:
    from csmbrl.control.codegen import verify_library

    cache = tmp_path / "cache"
    both = [_build_and_load(cache), _build_and_load(cache)]  # at the same time
    for proc in both:
        _loads_correctly(proc)
    (lib,) = sorted(cache.glob("tinyfault_*.so"))
    assert verify_library(lib)
    assert not [p for p in cache.iterdir() if p.is_dir()]  # no temporary build folder left
    good = lib.read_bytes()
    for how in ("truncate", "flip", "empty"):
        _damage(lib, how)
        assert not verify_library(lib)
        err = _loads_correctly(_build_and_load(cache))  # would be a bus error / segfault
        assert f"cached library {lib} fails its checksum" in err
        assert verify_library(lib) and len(lib.read_bytes()) == len(good)
    # an entry without its recorded checksum (older cache) is rebuilt too
    lib.with_name(lib.name + ".sha256").unlink()
    _loads_correctly(_build_and_load(cache))
    assert verify_library(lib)


# ---------------------------------------------------------------- entry points (item 7)
@pytest.mark.mujoco
def test_n_particles_is_capped_by_what_the_bowl_holds() -> None:
    import math as m

    import gymnasium as gym

    from csmbrl.envs.mixing import MixingConfig, build_mixing_spec
    from csmbrl.envs.scooping import ScoopingConfig, build_scooping_spec

    with pytest.raises(ValueError, match=r"n_particles = 1000000 exceeds .* at most \d+ spheres"):
        gym.make("csmbrl/Mixing-v0", n_particles=10**6)  # refused at once, not built
    # scooping source bowl: 0.18 m x 0.06 m, 0.015 m spheres, random loose packing 0.58
    cap = int(0.58 * (m.pi * 0.18**2 / 4 * 0.06) / (m.pi * 0.015**3 / 6))
    base = ScoopingConfig()
    assert (base.bowl_diameter, base.bowl_wall_height, base.particle_diameter) == \
        (0.18, 0.06, 0.015)
    build_scooping_spec(replace(base, n_particles=cap))
    with pytest.raises(ValueError, match=f"n_particles = {cap + 1} exceeds .* at most {cap} "):
        build_scooping_spec(replace(base, n_particles=cap + 1))
    # mixing: the wall height is derived (pile height, capped below the arm); the number in the
    # message is the boundary: it builds, one more is refused
    with pytest.raises(ValueError, match=r"at most (\d+) spheres") as info:
        build_mixing_spec(replace(MixingConfig(), n_particles=5000))
    cap = int(str(info.value).split("at most ")[1].split()[0])
    assert cap >= MixingConfig().n_particles  # the paper's 900 fit
    build_mixing_spec(replace(MixingConfig(), n_particles=cap))
    with pytest.raises(ValueError, match=f"at most {cap} "):
        build_mixing_spec(replace(MixingConfig(), n_particles=cap + 1))


@pytest.mark.mujoco
def test_numbers_accept_numpy_scalars_and_refuse_bools() -> None:
    from csmbrl.loop.mbrl import MBRLConfig

    cfg = LimitsConfig(beta_s=np.float32(0.3), alpha_s=np.float64(2.0), gamma_t=np.int64(0),
                       u_min=np.float32(-0.2), u_max=(np.float32(0.1), 0.2))
    assert type(cfg.beta_s) is float and cfg.beta_s == float(np.float32(0.3))
    assert type(cfg.gamma_t) is float and cfg.u_max == (float(np.float32(0.1)), 0.2)
    for bad in ({"alpha_s": True}, {"beta_s": np.bool_(True)}, {"gamma_t": False},
                {"u_min": (True, -0.2)}, {"u_max": True}, {"beta_s": "0.3"}):
        with pytest.raises(ValueError, match="number"):
            LimitsConfig(**bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="ln_alpha_s must be None .* <= 709.8"):
        LimitsConfig.from_log(1000.0, 6.0)  # e^1000 overflows a float
    mcfg = MBRLConfig(n_trials=np.int64(2), seed=np.int64(1), beta_s=np.float32(0.3),
                      ln_alpha_s=np.float32(6.0), solver_tol=np.float64(1e-6))
    assert type(mcfg.n_trials) is int and type(mcfg.seed) is int
    assert type(mcfg.ln_alpha_s) is float and type(mcfg.beta_s) is float
    json.dumps(dataclasses.asdict(mcfg))  # config.json can hold it
    for bad in ({"seed": True}, {"ln_alpha_s": True}, {"n_steps": True}):
        with pytest.raises(ValueError):
            MBRLConfig(**bad)  # type: ignore[arg-type]
    from csmbrl.envs.mixing import MixingConfig

    assert MixingConfig(kv=np.float32(100.0), particle_diameter=np.float64(0.03)).kv == 100.0
    for bad in ({"kv": True}, {"particle_diameter": True}, {"settle_time": np.bool_(True)}):
        with pytest.raises(ValueError):
            MixingConfig(**bad)  # type: ignore[arg-type]


@pytest.mark.mujoco
def test_settled_pile_cache_is_bounded_lru(monkeypatch: pytest.MonkeyPatch) -> None:
    import csmbrl.envs.base as base
    from csmbrl.envs.mixing import MixingEnv

    monkeypatch.setattr(base, "SETTLED_CACHE_SIZE", 2)
    env = MixingEnv(n_particles=5, settle_time=0.05, wall_height=0.2)
    env.reset(seed=0)
    first = env.data.qpos.copy()  # arm and settled particles
    for seed in range(1, 6):
        env.reset(seed=seed)
        assert base.settled_cache_len() <= 2
    env.reset(seed=0)  # evicted long ago: settled again, to the same state
    np.testing.assert_array_equal(first, env.data.qpos)
    env.close()
