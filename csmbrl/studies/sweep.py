"""Settings x seeds sweeps of Algorithm 1 on local processes or an existing cluster engine.

Jobs
----
Each job is one :class:`RunSpec` (task name, MBRLConfig, run folder) executed by
:func:`run_job` in a worker. Jobs go to an existing executor, never to a scheduler of our own:

- ``engine="local"`` (default): ``concurrent.futures.ProcessPoolExecutor`` (spawned processes,
  so MuJoCo/CasADi threads are never forked); one worker runs the jobs in this process;
- ``engine="ray"``: ``ray.init(address)`` and one ``ray.remote`` task per job;
- ``engine="dask"``: ``dask.distributed.Client(address)`` and ``client.map``.

Ray and Dask are imported only when asked for (``pip install csmbrl[cluster]``).

Results and resume
------------------
A local run writes its trials to its own folder as they finish, so a sweep can be resumed trial
by trial. A cluster job (:func:`run_cluster_job`) runs in a temporary folder on its worker,
seeded with the files this machine already has for that run (so ``resume`` continues there),
and sends every file of the finished run back; :func:`run_sweep` writes them into the run's
``out_dir`` here as each job finishes. Results therefore always land on the machine that
started the sweep, with or without a file system shared with the workers; a cluster sweep
resumes run by run (a job killed mid-run restarts from the trials that reached this machine).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import importlib
import logging
import math
import multiprocessing
import os
import re
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from csmbrl.loop.config import SETTINGS, LimitsSettings, MBRLConfig, format_ln_alpha
from csmbrl.loop.tasks import PAPER_U_MAX

logger = logging.getLogger(__name__)

ENGINES = ("auto", "local", "ray", "dask")


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: task name, config, run folder and environment options."""

    #: task name known to csmbrl.loop.tasks.make_task ("mixing", "scooping")
    task: str
    config: MBRLConfig
    out_dir: str
    #: particles in the bowl (None: the environment's default)
    n_particles: int | None = None
    resume: bool = False
    #: base control limit |u| <= u_max (rad/s per step for the arms), Eqs. 11-12
    u_max: float = PAPER_U_MAX
    #: "module:function" called as f(task, out_dir, seed) in the worker after the run (e.g.
    #: csmbrl.loop.replay:scooping_outcomes); its files in out_dir travel back with the run's
    after_run: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.config, MBRLConfig):
            raise TypeError(f"config must be an MBRLConfig, got {type(self.config).__name__}")
        if not self.task or not self.out_dir:
            raise ValueError("a RunSpec needs a task name and an out_dir")
        if self.n_particles is not None and (not isinstance(self.n_particles, int)
                                             or self.n_particles < 1):
            raise ValueError(f"n_particles must be an int >= 1 or None, got {self.n_particles!r}")
        if not (isinstance(self.u_max, (int, float)) and math.isfinite(self.u_max)
                and self.u_max > 0):
            raise ValueError(f"u_max must be a positive number, got {self.u_max!r}")
        if self.after_run is not None and not re.fullmatch(r"[\w.]+:\w+", self.after_run):
            raise ValueError(f"after_run must be 'module:function', got {self.after_run!r}")


def parse_ln_alpha(text: str) -> float | None:
    """ln alpha from text: a finite number, or ``off`` / ``-inf`` / ``none`` for alpha = 0
    (returned as None). Raises ValueError otherwise."""
    if text.lower() in ("off", "-inf", "none"):
        return None
    try:
        x = float(text)
    except ValueError as err:
        raise ValueError(f"ln alpha must be a number or 'off', got {text!r}") from err
    if not math.isfinite(x):
        raise ValueError(f"ln alpha must be finite or 'off', got {text!r}")
    return x


def parse_max_evaluations(text: str) -> int | None:
    """``--max-evaluations`` of the study scripts: an int >= 1 or "none" (no budget)."""
    if text.lower() == "none":
        return None
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"--max-evaluations must be >= 1 or none, got {text}")
    return n


def parse_setting(text: str) -> tuple[str, float | None, float | None]:
    """``"baseline-1"``, ``"baseline-2[:LS:LT]"`` or ``"contact-safe:LS:LT"`` -> (setting,
    ln alpha_s, ln alpha_t); ``off`` (or ``-inf``) for LS / LT means alpha = 0.

    Baseline-2 defaults to ln alpha = 6 (paper Fig. 8). Raises ValueError on anything else.
    """
    parts = text.strip().split(":")
    name = parts[0]
    if name not in SETTINGS:
        raise ValueError(f"unknown setting {name!r} in {text!r}; use one of {SETTINGS}")

    def ln(v: str) -> float | None:
        try:
            return parse_ln_alpha(v)
        except ValueError as err:
            raise ValueError(f"bad ln alpha {v!r} in setting {text!r}: {err}") from err

    if name == "baseline-1":
        if len(parts) != 1:
            raise ValueError(f"baseline-1 takes no ln alpha values, got {text!r}")
        return name, None, None
    if len(parts) == 1 and name == "baseline-2":
        paper = LimitsSettings.paper()
        return name, paper.ln_alpha_s, paper.ln_alpha_t
    if len(parts) != 3:
        raise ValueError(f"setting {text!r} needs the form {name}:LN_ALPHA_S:LN_ALPHA_T")
    return name, ln(parts[1]), ln(parts[2])


def setting_slug(config: MBRLConfig) -> str:
    """Folder name of a setting, e.g. ``contact-safe_as6_at6``, ``baseline-1``; a measure other
    than the paper's is appended where it applies (``contact-safe_as6_at6_prior``), the
    force factor where it is on (``contact-safe_as6_at6_force60_gain0.05``)."""
    lim, force = config.limits, config.force
    suffix = "" if not force.enabled else \
        "_force" + force.label.replace("F0=", "").replace(",", "_").replace("=", "")
    if lim.setting == "baseline-1":
        return "baseline-1" + suffix
    measure = f"_{lim.measure}" if lim.setting == "contact-safe" and lim.measure != "paper" else ""
    return (f"{lim.setting}_as{format_ln_alpha(lim.ln_alpha_s)}"
            f"_at{format_ln_alpha(lim.ln_alpha_t)}{measure}{suffix}")


def sweep_specs(
    task: str,
    settings: Sequence[str],
    seeds: Sequence[int],
    base: MBRLConfig,
    out_dir: str | os.PathLike[str],
    n_particles: int | None = None,
    resume: bool = False,
    u_max: float = PAPER_U_MAX,
    after_run: str | None = None,
) -> list[RunSpec]:
    """The settings x seeds grid as RunSpecs in ``out_dir/<setting>/seed_XXX``."""
    if not settings:
        raise ValueError("a sweep needs at least one setting")
    if not seeds:
        raise ValueError("a sweep needs at least one seed")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct, got {list(seeds)}")
    specs = []
    for text in settings:
        name, ls, lt = parse_setting(text)
        for seed in seeds:
            cfg = base.override({"limits.setting": name, "limits.ln_alpha_s": ls,
                                 "limits.ln_alpha_t": lt, "seed": int(seed)})
            run_dir = Path(out_dir) / setting_slug(cfg) / f"seed_{int(seed):03d}"
            specs.append(RunSpec(task, cfg, str(run_dir), n_particles, resume, u_max, after_run))
    return specs


def run_job(spec: RunSpec) -> dict[str, Any]:
    """Worker entry point: run one spec (then its ``after_run`` hook) and return
    {out_dir, setting_name, seed, trials, wall_time_s}."""
    from csmbrl.loop.mbrl import run_mbrl
    from csmbrl.loop.tasks import make_task

    task = make_task(spec.task, n_particles=spec.n_particles, u_max=spec.u_max)
    result = run_mbrl(task, spec.config, out_dir=spec.out_dir, resume=spec.resume)
    if spec.after_run is not None:
        module, name = spec.after_run.split(":")
        getattr(importlib.import_module(module), name)(task, spec.out_dir, spec.config.seed)
    return {"out_dir": spec.out_dir, "setting_name": spec.config.setting_name,
            "seed": spec.config.seed, "trials": result.trials, "wall_time_s": result.wall_time_s}


def read_run_files(run_dir: str | os.PathLike[str]) -> dict[str, bytes]:
    """The files of a run folder (``config.json``, ``summary.json``, ``trial_XXX.npz``) by name;
    empty when the folder does not exist. Temporary files (leading dot) are left out."""
    d = Path(run_dir)
    if not d.is_dir():
        return {}
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())
            if p.is_file() and not p.name.startswith(".")}


def write_run_files(run_dir: str | os.PathLike[str], files: Mapping[str, bytes]) -> None:
    """Write ``files`` (name -> bytes) into ``run_dir``, each to a temporary name first and
    moved into place with ``os.replace`` (a killed driver leaves only complete files)."""
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        if Path(name).name != name or name.startswith("."):
            raise ValueError(f"run file name {name!r} is not a plain file name")
        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=d)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, d / name)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise


def run_cluster_job(spec: RunSpec, files: Mapping[str, bytes]) -> dict[str, Any]:
    """Cluster worker entry point: run ``spec`` in a temporary folder on the worker that first
    receives ``files`` (the run's files on the driver, :func:`read_run_files`), and return
    :func:`run_job`'s record with ``out_dir = spec.out_dir`` and ``files``, every file of the
    finished run folder (name -> bytes)."""
    with tempfile.TemporaryDirectory(prefix="csmbrl_run_") as tmp:
        write_run_files(tmp, files)
        res = run_job(replace(spec, out_dir=tmp))
        res["files"] = read_run_files(tmp)
    res["out_dir"] = spec.out_dir
    return res


def _resolve_engine(engine: str, address: str | None) -> str:
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    if engine != "auto":
        if engine != "local" and not address:
            raise ValueError(f"engine {engine!r} needs a cluster address")
        if engine == "local" and address:
            raise ValueError(f"engine 'local' takes no cluster address, got {address!r}")
        return engine
    if not address:
        return "local"
    if address.startswith("ray://"):
        return "ray"
    if address.startswith(("tcp://", "tls://")):
        return "dask"
    # a Ray head's GCS address (HOST:PORT, 'auto') reads like any other: the caller says which
    raise ValueError(f"cannot tell the engine from address {address!r}; pass engine='ray' "
                     "(Ray head HOST:PORT) or 'dask', or use ray://HOST:PORT / tcp://HOST:PORT")


def _local(specs: Sequence[RunSpec], workers: int) -> Iterator[dict[str, Any]]:
    if workers == 1:
        for spec in specs:
            yield run_job(spec)
        return
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = [pool.submit(run_job, spec) for spec in specs]
        for fut in cf.as_completed(futures):
            yield fut.result()


def _ray(specs: Sequence[RunSpec], address: str) -> Iterator[dict[str, Any]]:
    try:
        import ray
    except ImportError as err:
        raise ImportError("engine 'ray' needs ray: pip install 'csmbrl[cluster]'") from err
    connected_here = not ray.is_initialized()
    if connected_here:
        ray.init(address=address, log_to_driver=False)
    try:
        # one CPU per job: a run is single-threaded (MuJoCo step, Ipopt with MUMPS)
        remote = ray.remote(num_cpus=1)(run_cluster_job)
        pending = [remote.remote(spec, read_run_files(spec.out_dir)) for spec in specs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        if connected_here:
            ray.shutdown()


def _dask(specs: Sequence[RunSpec], address: str) -> Iterator[dict[str, Any]]:
    try:
        from dask.distributed import Client, as_completed
    except ImportError as err:
        msg = "engine 'dask' needs dask.distributed: pip install 'csmbrl[cluster]'"
        raise ImportError(msg) from err
    with Client(address) as client:
        futures = [client.submit(run_cluster_job, spec, read_run_files(spec.out_dir), pure=False)
                   for spec in specs]
        for fut in as_completed(futures):
            yield fut.result()


def run_sweep(
    specs: Sequence[RunSpec],
    engine: str = "auto",
    address: str | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run every spec and return their results (in completion order).

    ``workers`` (local engine) defaults to ``os.cpu_count()``; with ``address`` and
    ``engine="auto"`` the engine follows the address (``ray://`` Ray client, ``tcp://`` Dask);
    a Ray head's own address (``HOST:6379``, for a driver on a node of that cluster) needs
    ``engine="ray"``. Cluster jobs send their run folders back, written here into each spec's
    ``out_dir`` as the jobs finish (module doc).
    """
    if not specs:
        raise ValueError("run_sweep got no runs")
    kind = _resolve_engine(engine, address)
    n = workers if workers is not None else (os.cpu_count() or 1)
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    if kind == "local":
        stream = _local(specs, min(n, len(specs)))
    elif kind == "ray":
        stream = _ray(specs, str(address))
    else:
        stream = _dask(specs, str(address))
    results = []
    with tqdm(total=len(specs), disable=not progress, desc="sweep", unit="run") as bar:
        for res in stream:
            files = res.pop("files", None)
            if files is not None:  # a cluster job: its run folder comes back to this machine
                write_run_files(res["out_dir"], files)
            results.append(res)
            bar.update(1)
            logger.info("finished %s seed %d", res["setting_name"], res["seed"])
    return results
