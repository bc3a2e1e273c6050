"""``csmbrl sweep`` on real clusters: a local Dask cluster (``distributed.LocalCluster``) and a
local Ray head (``ray start --head``), each reached by its address as a user would
(``csmbrl sweep ... --address``), run the same 2-run sweep as local processes; the trial files
that come back must be identical but for the wall-clock solve times (docs/mbrl.md, "Running
the study on a cluster").

Needs the ``cluster`` extra (``pip install -e '.[cluster]'``; ``.ci/run`` installs it). Every
server binds this machine only (127.0.0.1) and is stopped by the process id it was started with.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from csmbrl.cli import main
from csmbrl.loop.mbrl import MBRLConfig
from csmbrl.loop.results import STEP_FIELDS, TIMING_FIELDS, completed_trials, load_trials, read_json
from csmbrl.studies.sweep import (
    read_run_files,
    run_cluster_job,
    run_sweep,
    sweep_specs,
    write_run_files,
)

pytestmark = [pytest.mark.mujoco, pytest.mark.slow]

# two settings x one seed; 2 trials so that the second one plans with a trained model (pMPC)
SETTINGS = ["baseline-1", "contact-safe:6:6"]
BASE = MBRLConfig(n_trials=2, n_steps=4, n_features=10)
N_PARTICLES = 20


def _specs(root: Path) -> list:
    return sweep_specs("mixing", SETTINGS, [0], BASE, root, n_particles=N_PARTICLES)


def _cli_sweep(root: Path, *cluster: str) -> None:
    """``csmbrl sweep`` of the same runs as :func:`_specs`, sent to a cluster."""
    args = ["sweep", "mixing", "--settings", *SETTINGS, "--seeds", "0",
            "--trials", str(BASE.n_trials), "--steps", str(BASE.n_steps),
            "--features", str(BASE.n_features), "--n-particles", str(N_PARTICLES),
            "--out", str(root), *cluster]
    assert main(args) == 0
    assert len(read_json(root / "sweep_summary.json")) == len(SETTINGS)


def _assert_same_runs(reference: Path, other: Path) -> None:
    """Every run folder of ``reference`` has a twin under ``other``: the same config and the same
    trial files in every logged field but the wall-clock ``solve_time``."""
    runs = sorted(p.parent.relative_to(reference) for p in reference.rglob("config.json"))
    assert len(runs) == len(SETTINGS)
    assert sorted(p.parent.relative_to(other) for p in other.rglob("config.json")) == runs
    for rel in runs:
        a, b = reference / rel, other / rel
        assert read_json(a / "config.json") == read_json(b / "config.json")
        assert completed_trials(a) == completed_trials(b) == list(range(BASE.n_trials))
        for la, lb in zip(load_trials(a), load_trials(b), strict=True):
            for name in STEP_FIELDS:
                if name not in TIMING_FIELDS:
                    np.testing.assert_array_equal(la[name], lb[name], err_msg=f"{rel}: {name}")
        # the trained trial really planned (a random-control trial compares trivially)
        assert "random" not in set(load_trials(b)[1]["solver_status"].tolist())


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("local")
    res = run_sweep(_specs(root), engine="local", workers=1, progress=False)
    assert sorted(r["setting_name"] for r in res) == [
        "baseline-1", "contact-safe(ln_as=6,ln_at=6,measure=prior)"]
    return root


def test_cluster_job_resumes_from_the_files_it_is_sent(local_sweep: Path, tmp_path: Path) -> None:
    # the worker side alone, in this process: sent the run's config and first trial, it runs
    # the second trial in its own folder and sends back both, leaving out_dir to the driver
    spec = sweep_specs("mixing", SETTINGS, [0], BASE, tmp_path, n_particles=N_PARTICLES,
                       resume=True)[1]
    rel = Path(spec.out_dir).relative_to(tmp_path)
    full = read_run_files(local_sweep / rel)
    sent = {k: v for k, v in full.items() if k in ("config.json", "trial_000.npz")}
    res = run_cluster_job(spec, sent)
    assert res["out_dir"] == spec.out_dir and not Path(spec.out_dir).exists()
    assert sorted(res["files"]) == sorted(full)
    assert res["files"]["trial_000.npz"] == full["trial_000.npz"]  # sent back untouched
    assert [t["trial"] for t in res["trials"]] == [0, 1]
    write_run_files(tmp_path / "back", res["files"])
    (b,), (a,) = load_trials(tmp_path / "back", [1]), load_trials(local_sweep / rel, [1])
    for name in STEP_FIELDS:
        if name not in TIMING_FIELDS:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_run_files_refuse_paths(tmp_path: Path) -> None:
    for bad in ("../x.npz", "sub/x.npz", ".hidden"):
        with pytest.raises(ValueError, match="plain file name"):
            write_run_files(tmp_path, {bad: b""})
    assert read_run_files(tmp_path / "missing") == {}


def test_dask_local_cluster_by_address(local_sweep: Path, tmp_path: Path) -> None:
    from distributed import LocalCluster

    # worker processes (not threads): each job gets its own MuJoCo / CasADi process state
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        _cli_sweep(tmp_path, "--address", address)  # the engine follows tcp://
    _assert_same_runs(local_sweep, tmp_path)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture()
def ray_head(monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """A Ray head on this machine, started as a user would (``ray start --head``), in its own
    process group so that it is stopped by its id; yields its address HOST:PORT."""
    token = secrets.token_hex(32)  # Ray >= 2.5x refuses to start a head without a token
    env = {"RAY_AUTH_TOKEN": token,
           # bind 127.0.0.1 (single-machine cluster) instead of the machine's network address
           "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    port = _free_port()
    # short path: Ray's unix sockets live under the temp dir (107-character limit)
    tmp = tempfile.mkdtemp(prefix="csr_", dir="/tmp")
    ray_cli = Path(sys.executable).with_name("ray")
    cmd = [str(ray_cli), "start", "--head", "--block", f"--port={port}", "--num-cpus=2",
           "--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={tmp}",
           "--node-ip-address=127.0.0.1"]
    proc = subprocess.Popen(cmd, env=dict(os.environ), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines = []
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if "Ray runtime started" in line:
                break
        else:
            pytest.fail("ray start ended without starting:\n" + "".join(lines[-40:]))
        yield f"127.0.0.1:{port}"
    finally:
        # our head's process group only; the head holds no state worth a graceful stop
        for sig, wait_s in ((signal.SIGTERM, 3.0), (signal.SIGKILL, None)):
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                proc.wait(timeout=wait_s)
            except subprocess.TimeoutExpired:
                continue
        if proc.stdout is not None:
            proc.stdout.close()
        shutil.rmtree(tmp, ignore_errors=True)


def test_ray_head_by_address(local_sweep: Path, tmp_path: Path, ray_head: str) -> None:
    import ray

    _cli_sweep(tmp_path, "--engine", "ray", "--address", ray_head)
    assert not ray.is_initialized()  # run_sweep disconnects what it connected
    _assert_same_runs(local_sweep, tmp_path)
