"""Results of an MBRL run on disk: ``trial_XXX.npz`` per trial, ``config.json``, ``summary.json``.

Run folder
----------
- ``config.json``: the run's configuration, written before the first trial. ``--resume``
  refuses a folder whose configuration differs (a larger ``n_trials`` extends the run); a new
  run refuses a folder holding another run's trials unless told to overwrite them.
- ``trial_XXX.npz``: the per-step log of each finished trial (:data:`STEP_FIELDS`, leading
  length L = steps), written when its last step ends, before the model refit.
- ``.lock`` while a run owns the folder (csmbrl.loop.runlock).
- ``summary.json``: one record per finished trial, recomputed after each trial.
- ``environment.json``: per session that ran trials, its start, first trial, package versions
  and CPU (csmbrl.provenance); not part of the config, so a run resumes on newer packages.

Writes and damage
-----------------
Every file is written to a temporary name in the same folder and moved into place with
``os.replace``, so a run killed at any moment leaves only complete files behind; files get the
usual ``0o666 & ~umask`` mode. A damaged trial file (truncated, bit-flipped) raises
:class:`DamagedTrialError` naming it and what to do; inside :func:`skipping_damaged_trials`
(``csmbrl plot``) it is skipped with a warning instead.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import datetime
import json
import logging
import math
import os
import re
import tempfile
import zipfile
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from csmbrl.provenance import environment

logger = logging.getLogger(__name__)

CONFIG_FILE = "config.json"
SUMMARY_FILE = "summary.json"
ENVIRONMENT_FILE = "environment.json"
TRIAL_PATTERN = re.compile(r"^trial_(\d{3,})\.npz$")

#: Per-step fields of a trial file: name -> (trailing shape symbol, meaning). L = steps, D = state
#: mean size (3k), U = controls; ``2D`` entries are s = [mu; diag(Sigma)] (Eq. 9).
STEP_FIELDS: dict[str, str] = {
    "time": "(L,) s, time of s_t from the trial start",
    "state": "(L, 2D) s_t = [mu_t; 0] observed state (variance 0)",
    "control": "(L, U) control u_t applied (rad/s per step for the arms; env action u/dt)",
    "u_min": "(L, U) lower limit in force for u_t (Eq. 12)",
    "u_max": "(L, U) upper limit in force for u_t (Eq. 11)",
    "Ks": "(L,) scaling factor of those limits (Eq. 13)",
    "Kt": "(L, U) translating term of those limits (Eq. 14)",
    "sigma_p_norm": "(L,) ||Sigma_p||_2 of the state the limits were evaluated at",
    "predicted_next": "(L, 2D) s_hat_{t+1} = f_d(s_t, u_t) (Eq. 9)",
    "observed_next": "(L, 2D) s_{t+1} observed (variance 0)",
    "tracking_error": "(L,) m, ||p_ref - p|| after the step",
    "contact_force": "(L,) N, contact force reported by the environment after the step",
    "joint_torque": "(L, U) N m, actuator torque per joint over the step (env info "
                    "'joint_torque', net of gravity compensation; NaN where the env has none)",
    "ee_position": "(L, 3) m, end-effector position after the step",
    "ref_position": "(L, 3) m, reference position after the step",
    "solve_time": "(L,) s, pMPC solve time of the plan that gave u_t (0 for random controls)",
    "solver_status": "(L,) str, solver return status ('random' for untrained-model controls)",
    "success": "(L,) bool, solver reported success",
    "fallback": "(L,) bool, u_t is the pMPC's safe fallback rather than a converged plan",
    "solve_cpu_time": "(L,) s, CPU time of that solve on the planning thread (NaN in older files)",
    "iterations": "(L,) int, solver iterations of that plan (0 random controls, -1 older files)",
    "u_c": "(L, U) centre u_c* of those limits, the clipped compensation (0 without one)",
    "force_factor": "(L,) kappa of the measured force in the limits of u_t (Eq. F1, "
                    "csmbrl.control.force_safety; 1 when off and in files before the field)",
}


@dataclass(frozen=True)
class StepRecord:
    """One step of a trial: a row of the trial file (shapes per step and units in
    :data:`STEP_FIELDS`, same names and order). The MBRL loop fills one per step;
    :meth:`TrialLog.from_steps` stacks them into arrays, :meth:`TrialLog.steps` reads them."""

    time: float
    state: np.ndarray
    control: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    Ks: float
    Kt: np.ndarray
    sigma_p_norm: float
    predicted_next: np.ndarray
    observed_next: np.ndarray
    tracking_error: float
    contact_force: float
    joint_torque: np.ndarray
    ee_position: np.ndarray
    ref_position: np.ndarray
    solve_time: float
    solver_status: str
    success: bool
    fallback: bool
    solve_cpu_time: float
    iterations: int
    u_c: np.ndarray
    force_factor: float = 1.0


#: step fields that measure time, the only ones that differ between identical runs
TIMING_FIELDS: tuple[str, ...] = ("solve_time", "solve_cpu_time")

#: step fields added later: (field of the same length, fill value) for logs without them
_LATER_FIELDS: dict[str, tuple[str, Any]] = {"solve_cpu_time": ("solve_time", np.nan),
                                             "iterations": ("solve_time", -1), "u_c": ("u_min", 0),
                                             "force_factor": ("solve_time", 1.0)}

#: Top fractions of the per-trial contact force the paper averages (Sec. V-B.2).
TOP_FRACTIONS: tuple[float, ...] = (0.03, 0.05, 0.10)


def top_fraction_mean(values: np.ndarray, fraction: float) -> float:
    """Mean of the ``ceil(fraction * n)`` largest entries of ``values`` (n,), the paper's top-q%.

    At least one entry is always used, so top-3% of 20 steps is the maximum.
    """
    v = np.asarray(values, dtype=float).ravel()
    if v.size == 0:
        raise ValueError("top_fraction_mean needs at least one value")
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    if not np.all(np.isfinite(v)):
        raise ValueError("top_fraction_mean got non-finite values")
    k = max(1, math.ceil(fraction * v.size - 1e-9))
    return float(np.mean(np.sort(v)[-k:]))


def current_umask() -> int:
    """The process umask, read without changing it where /proc tells it (no window in which
    another thread would create files with umask 0)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _atomic_write_bytes(path: Path, write: Any) -> None:
    """Call ``write(fileobj)`` on a temporary file next to ``path`` and move it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~current_umask())  # mkstemp's 0600 -> what open() would give
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: str | os.PathLike[str], data: Any) -> None:
    """Write ``data`` as indented JSON atomically (tmp file + ``os.replace``)."""
    text = json.dumps(data, indent=2, sort_keys=True, allow_nan=True) + "\n"
    _atomic_write_bytes(Path(path), lambda f: f.write(text.encode()))


def read_json(path: str | os.PathLike[str]) -> Any:
    """Read a JSON file, raising ``ValueError`` naming the file when it is malformed."""
    p = Path(path)
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{p} is not valid JSON: {err}") from err


def trial_path(run_dir: str | os.PathLike[str], trial: int) -> Path:
    """Path of trial ``trial`` (0-based) of a run folder."""
    if trial < 0:
        raise ValueError(f"trial index must be >= 0, got {trial}")
    return Path(run_dir) / f"trial_{trial:03d}.npz"


@dataclass(frozen=True)
class TrialLog:
    """Per-step arrays of one trial; ``arrays[name]`` has leading length L (see STEP_FIELDS)."""

    trial: int
    arrays: Mapping[str, np.ndarray]

    def __post_init__(self) -> None:
        arrays = dict(self.arrays)
        for name, (like, fill) in _LATER_FIELDS.items():
            # fields added after files (or hand-made logs) without them existed
            if name not in arrays and like in arrays:
                arrays[name] = np.full(np.shape(arrays[like]), fill)
        object.__setattr__(self, "arrays", arrays)
        missing = sorted(set(STEP_FIELDS) - set(self.arrays))
        if missing:
            raise ValueError(f"trial {self.trial} log lacks fields {missing}")
        lengths = {name: np.shape(a)[0] if np.ndim(a) else -1 for name, a in self.arrays.items()}
        if len(set(lengths.values())) != 1 or -1 in lengths.values():
            raise ValueError(f"trial {self.trial} log fields have different lengths: {lengths}")

    @property
    def n_steps(self) -> int:
        """Number of logged steps L."""
        return int(np.shape(self.arrays["time"])[0])

    def __getitem__(self, name: str) -> np.ndarray:
        return np.asarray(self.arrays[name])

    @classmethod
    def from_steps(cls, trial: int, steps: Sequence[StepRecord]) -> TrialLog:
        """The log of the steps of one trial (at least one): field f of step j -> arrays[f][j]."""
        if not steps:
            raise ValueError(f"trial {trial} has no steps")
        arrays = {f.name: np.asarray([getattr(r, f.name) for r in steps])
                  for f in dataclasses.fields(StepRecord)}
        arrays["success"] = arrays["success"].astype(bool)
        arrays["fallback"] = arrays["fallback"].astype(bool)
        return cls(trial=trial, arrays=arrays)

    def steps(self) -> list[StepRecord]:
        """The per-step records (scalars as Python numbers, vectors as arrays)."""
        names = [f.name for f in dataclasses.fields(StepRecord)]
        cols = [self[name] for name in names]
        return [StepRecord(**{n: (c[j].item() if c.ndim == 1 else c[j])
                              for n, c in zip(names, cols, strict=True)})
                for j in range(self.n_steps)]


def save_trial(run_dir: str | os.PathLike[str], log: TrialLog) -> Path:
    """Write ``log`` to ``run_dir/trial_XXX.npz`` atomically and return the path."""
    path = trial_path(run_dir, log.trial)
    arrays = {name: np.asarray(a) for name, a in log.arrays.items()}
    arrays["trial"] = np.asarray(log.trial)
    _atomic_write_bytes(path, lambda f: np.savez(f, **arrays))
    return path


class DamagedTrialError(ValueError):
    """A trial file that cannot be read (truncated, corrupted, not a trial log)."""


def load_trial(path: str | os.PathLike[str]) -> TrialLog:
    """Read a trial file written by :func:`save_trial`; a damaged one raises
    :class:`DamagedTrialError` (a ``ValueError``) naming the file and what to do."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
        if "trial" not in arrays:
            raise ValueError("it has no 'trial' entry")
        trial = int(arrays.pop("trial"))
        if "joint_torque" not in arrays and "control" in arrays:
            # files written before the field existed: torque unknown (NaN), so they still resume
            arrays["joint_torque"] = np.full(np.shape(arrays["control"]), np.nan)
        return TrialLog(trial=trial, arrays=arrays)
    except FileNotFoundError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as err:
        raise DamagedTrialError(
            f"cannot read trial file {p} ({type(err).__name__}: {err}); remove it to recompute "
            "that trial (csmbrl run ... --resume reruns it and the trials after it)") from err


_SKIP_DAMAGED: contextvars.ContextVar[bool] = contextvars.ContextVar("skip_damaged",
                                                                     default=False)


@contextlib.contextmanager
def skipping_damaged_trials() -> Iterator[None]:
    """Within the block, :func:`load_trials` and :func:`summarize_run` skip damaged trial files
    with a warning instead of raising (for read-only uses: ``csmbrl plot``)."""
    token = _SKIP_DAMAGED.set(True)
    try:
        yield
    finally:
        _SKIP_DAMAGED.reset(token)


def completed_trials(run_dir: str | os.PathLike[str]) -> list[int]:
    """Indices 0..n-1 of the consecutive finished trials in ``run_dir`` (those a resume keeps).

    A gap (trial 2 present, trial 1 missing) ends the list: later files cannot belong to the
    same uninterrupted sequence and are ignored (and overwritten on resume)."""
    d = Path(run_dir)
    if not d.is_dir():
        return []
    present = set()
    for entry in d.iterdir():
        m = TRIAL_PATTERN.match(entry.name)
        if m:
            present.add(int(m.group(1)))
    done = []
    while len(done) in present:
        done.append(len(done))
    return done


def trial_summary(log: TrialLog) -> dict[str, Any]:
    """Scalar record of one trial: errors in m and cm, forces in N, limits, solver statistics."""
    err = log["tracking_error"].astype(float)
    force = log["contact_force"].astype(float)
    record: dict[str, Any] = {
        "trial": log.trial, "n_steps": log.n_steps,
        "tracking_error_m": float(np.mean(err)), "tracking_error_cm": float(100.0 * np.mean(err)),
        "final_tracking_error_cm": float(100.0 * err[-1]),
        "max_force_n": float(np.max(force)), "mean_force_n": float(np.mean(force)),
        "mean_Ks": float(np.mean(log["Ks"])),
        "min_force_factor": float(np.min(log["force_factor"])),
        "mean_sigma_p_norm": float(np.mean(log["sigma_p_norm"])),
        "mean_solve_time_s": float(np.mean(log["solve_time"])),
        "max_solve_time_s": float(np.max(log["solve_time"])),
        "n_fallback": int(np.sum(log["fallback"])),
        "n_solver_failures": int(np.sum(~log["success"].astype(bool))),
    }
    for q in TOP_FRACTIONS:
        record[f"top{round(100 * q)}_force_n"] = top_fraction_mean(force, q)
    return record


def summarize_run(run_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Summary of a run folder from its trial files: config, per-trial records, totals."""
    d = Path(run_dir)
    trials = [trial_summary(log) for log in load_trials(d)]
    config = read_json(d / CONFIG_FILE) if (d / CONFIG_FILE).exists() else {}
    return {"config": config, "n_trials_done": len(trials), "trials": trials}


def write_summary(run_dir: str | os.PathLike[str], extra: Mapping[str, Any] | None = None) -> Path:
    """Recompute ``summary.json`` from the trial files (plus ``extra`` entries) atomically."""
    summary = summarize_run(run_dir)
    if extra:
        summary.update(extra)
    path = Path(run_dir) / SUMMARY_FILE
    write_json(path, summary)
    return path


def _trial_files(d: Path) -> list[Path]:
    return sorted(p for p in d.iterdir() if TRIAL_PATTERN.match(p.name)) if d.is_dir() else []


def prepare_run_dir(
    run_dir: str | os.PathLike[str], config: Mapping[str, Any], resume: bool,
    overwrite: bool = False,
    upgrade: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
) -> int:
    """Create or check a run folder and return the index of the first trial still to run.

    Without ``resume`` a folder that already holds trial files raises ``ValueError`` (nothing
    is silently overwritten) unless ``overwrite``, which first deletes its trial files,
    ``summary.json``, ``config.json`` and ``environment.json``. With ``resume`` the stored
    ``config.json``, read through ``upgrade`` when given (an older file format into the current
    one), must equal ``config``, except for a larger ``n_trials``: the run is then extended after
    its last trial. The file is then rewritten in the current form, unless the run is finished
    (it keeps recording what ran). ``environment.json`` is not compared
    (:func:`record_environment`). The caller holds the folder's lock (csmbrl.loop.runlock)."""
    d = Path(run_dir)
    if resume and overwrite:
        raise ValueError("resume and overwrite exclude each other")
    stored = d / CONFIG_FILE
    cfg = json.loads(json.dumps(dict(config)))  # normalise tuples/ints as JSON would
    if overwrite:
        for p in [*_trial_files(d), d / SUMMARY_FILE, stored, d / ENVIRONMENT_FILE]:
            if p.exists():
                logger.warning("overwriting %s: deleting %s", d, p.name)
                p.unlink()
    done = completed_trials(d)
    if stored.exists():
        old = read_json(stored)
        if upgrade is not None and isinstance(old, dict):
            old = json.loads(json.dumps(upgrade(old)))
        if not resume and _trial_files(d):
            raise ValueError(f"{d} already holds {len(_trial_files(d))} trial file(s) of a run; "
                             "continue it with --resume (resume=True) or replace it with "
                             "--overwrite (overwrite=True)")
        if resume and old != cfg:
            diff = sorted(k for k in set(old) | set(cfg) if old.get(k) != cfg.get(k))
            grows = (diff == ["n_trials"] and isinstance(old.get("n_trials"), int)
                     and cfg.get("n_trials", 0) > old["n_trials"])
            if not grows:
                raise ValueError(f"cannot resume {d}: its config differs in {diff} (only a larger "
                                 "n_trials extends a run)")
            logger.info("extending %s from %d to %d trials", d, old["n_trials"], cfg["n_trials"])
    elif _trial_files(d):
        raise ValueError(f"{d} holds trial files but no {CONFIG_FILE}; cannot tell what run it "
                         "is (--overwrite replaces them)")
    n_trials = cfg.get("n_trials")
    finished = resume and stored.exists() and isinstance(n_trials, int) and len(done) >= n_trials
    if not finished:
        write_json(stored, cfg)
    if done:
        logger.info("resuming %s after %d finished trial(s)", d, len(done))
    return len(done) if resume else 0


def record_environment(run_dir: str | os.PathLike[str], first_trial: int) -> Path:
    """Append this session's entry to the folder's ``environment.json``, ``{"sessions": [...]}``:
    ``started`` (UTC, ISO 8601), ``first_trial`` (0-based) and ``environment``
    (:func:`csmbrl.provenance.environment`). An unreadable file is replaced, with a warning."""
    path = Path(run_dir) / ENVIRONMENT_FILE
    sessions: list[Any] = []
    if path.exists():
        try:
            stored = read_json(path)
            sessions = list(stored["sessions"])
        except (ValueError, KeyError, TypeError) as err:
            logger.warning("replacing unreadable %s (%s)", path, err)
    started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    sessions.append({"started": started, "first_trial": int(first_trial),
                     "environment": environment()})
    write_json(path, {"sessions": sessions})
    return path


def find_runs(root: str | os.PathLike[str]) -> list[Path]:
    """Run folders (those holding ``config.json``) at or below ``root``, sorted by path."""
    r = Path(root)
    if not r.exists():
        raise ValueError(f"results folder {r} does not exist")
    return sorted(p.parent for p in r.rglob(CONFIG_FILE))


def load_trials(
    run_dir: str | os.PathLike[str], trials: Iterable[int] | None = None
) -> list[TrialLog]:
    """Load the given (default: all finished) trials of a run folder."""
    idx = completed_trials(run_dir) if trials is None else list(trials)
    logs = []
    for i in idx:
        try:
            logs.append(load_trial(trial_path(run_dir, i)))
        except DamagedTrialError as err:
            if not _SKIP_DAMAGED.get():
                raise
            logger.warning("skipping a damaged trial file: %s", err)
    return logs


def aggregate_settings(root: str | os.PathLike[str], error_trial: int = 8) -> dict[str, Any]:
    """Per setting (config ``setting_name``) over its seeds, from the trial files below ``root``:

    ``error_trial8_cm``: mean over seeds of the mean tracking error of trial ``error_trial``
    (1-based; the last trial when a run is shorter, named in ``error_trial``);
    ``top5_force_n`` / ``top3_force_n`` / ``top10_force_n``: mean over seeds and trials of the
    per-trial top-q% contact force; ``error_by_trial_cm``, ``top5_force_by_trial_n``: per-trial
    means over seeds; ``n_seeds``, ``seeds``, ``n_trials``."""
    if error_trial < 1:
        raise ValueError(f"error_trial is 1-based, got {error_trial}")
    groups: dict[str, list[dict[str, Any]]] = {}
    for run in find_runs(root):
        summary = summarize_run(run)
        if summary["n_trials_done"] == 0:
            continue
        name = str(summary["config"].get("setting_name", run.name))
        groups.setdefault(name, []).append(summary)
    out: dict[str, Any] = {}
    for name, runs in sorted(groups.items()):
        n_trials = min(r["n_trials_done"] for r in runs)
        k = min(error_trial, n_trials)

        def per_trial(
            metric: str, runs: list[dict[str, Any]] = runs, n: int = n_trials
        ) -> np.ndarray:
            return np.array([[t[metric] for t in r["trials"][:n]] for r in runs])

        err = per_trial("tracking_error_cm")
        rec: dict[str, Any] = {
            "n_seeds": len(runs),
            "seeds": sorted(int(r["config"].get("seed", -1)) for r in runs),
            "n_trials": n_trials,
            "error_trial": k,
            "error_trial8_cm": float(np.mean(err[:, k - 1])),
            "error_by_trial_cm": np.mean(err, axis=0).tolist(),
            "top5_force_by_trial_n": np.mean(per_trial("top5_force_n"), axis=0).tolist(),
            "max_force_n": float(np.max(per_trial("max_force_n"))),
            "mean_Ks": float(np.mean(per_trial("mean_Ks"))),
            "mean_solve_time_s": float(np.mean(per_trial("mean_solve_time_s"))),
        }
        for q in TOP_FRACTIONS:
            key = f"top{round(100 * q)}_force_n"
            rec[key] = float(np.mean(per_trial(key)))
        out[name] = rec
    return out
