"""Scene outcomes of finished trials, measured by replaying them: the trial's env seed and its
logged controls drive a fresh environment again, step by step.

Replay
------
The csmbrl scenes are deterministic (same seed and actions give bit-identical states,
docs/envs.md), and Algorithm 1 resets trial n with the seed drawn from
``SeedSequence([seed, n])`` (docs/mbrl.md), so the replay reproduces the trial exactly; every
replay checks that (end-effector positions and contact forces equal the trial file's to the
bit) and raises otherwise. It gives what a trial file does not keep: the scooping scene's
``particles_transferred`` / ``particles_spilled`` and ``joint_torque`` per step, and rendered
images of the bowls at the start and the end of a trial.

Scooping outcomes
-----------------
:func:`scooping_outcomes` is the ``after_run`` hook of the scooping study
(:class:`csmbrl.studies.sweep.RunSpec`): it writes ``outcomes.json`` (one record per trial, see
:func:`scoop_record`) and, for the runs asked, ``render_start.png`` / ``render_end.png`` of the
last trial into the run folder; trials already in ``outcomes.json`` are not replayed again.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from csmbrl.loop.results import (
    TOP_FRACTIONS,
    completed_trials,
    load_trial,
    read_json,
    top_fraction_mean,
    trial_path,
    write_json,
)
from csmbrl.loop.tasks import Task

logger = logging.getLogger(__name__)

OUTCOMES_FILE = "outcomes.json"
#: a trial is a successful scoop when at least this many particles lie in the target bowl at
#: its end (the spoon holds about a dozen of the 0.015 m spheres, csmbrl.envs.scooping)
SCOOP_MIN_PARTICLES = 3
#: seeds whose last trial is rendered (start and end images) by scooping_outcomes
RENDER_SEEDS = (0,)


def trial_env_seed(seed: int, trial: int) -> int:
    """The env reset seed of trial ``trial`` (0-based) of a run with ``seed``: the first draw
    ``integers(2**31 - 1)`` of ``default_rng(SeedSequence([seed, trial]))`` (Algorithm 1 as
    implemented, docs/mbrl.md; a replay that does not match its trial file raises)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(trial)]))
    return int(rng.integers(2**31 - 1))


def replay_trial(task: Task, env: Any, seed: int, log: Any, render: bool = False
                 ) -> dict[str, Any]:
    """Replay one trial (``log``: a csmbrl.loop.results.TrialLog) on ``env`` (from task.make_env).

    Returns per-step arrays ``info_<key>`` (L, ...) of every numeric info entry after each step
    (e.g. ``info_particles_transferred`` (L,), ``info_joint_torque`` (L, k)) and, with
    ``render``, ``image_start`` / ``image_end`` (H, W, 3) uint8. Raises RuntimeError when the
    replay departs from the logged trial.
    """
    if render:
        env.unwrapped.render_mode = "rgb_array"
    env.reset(seed=trial_env_seed(seed, log.trial))
    out: dict[str, Any] = {}
    if render:
        out["image_start"] = env.render()
    rows: dict[str, list[Any]] = {}
    controls = log["control"]
    for j in range(log.n_steps):
        action = task.action(controls[j]).astype(env.action_space.dtype)
        obs, _, _, _, info = env.step(action)
        for key, v in info.items():
            a = np.asarray(v)
            if a.dtype.kind in "fiub":
                rows.setdefault(key, []).append(a)
        m = task.metrics(obs, info, task.reference(env, (j + 1) * task.dt))
        if not (np.array_equal(np.asarray(m.ee_position, float), log["ee_position"][j])
                and float(m.contact_force) == float(log["contact_force"][j])):
            raise RuntimeError(
                f"replay of trial {log.trial} (seed {seed}) departs from its trial file at step "
                f"{j}: the env or the loop's reset-seed convention changed")
    if render:
        out["image_end"] = env.render()
    out.update({f"info_{k}": np.asarray(v) for k, v in rows.items()})
    return out


def scoop_record(log: Any, rep: dict[str, Any]) -> dict[str, Any]:
    """Per-trial scooping outcome from a trial log and its replay (:func:`replay_trial`):

    ``transferred`` / ``spilled``: particles in the target bowl / on the table at the trial's
    end; ``scoop``: transferred >= SCOOP_MIN_PARTICLES; ``tracking_error_cm``: mean over steps;
    ``top{3,5,10}_torque_nm`` / ``max_torque_nm``: top-q% mean / maximum over steps of the
    largest |joint torque| over the joints (N m, net of gravity compensation); per joint
    ``top5_torque_by_joint_nm`` (k,); ``top5_force_n`` / ``max_force_n``: contact force (N)."""
    if "info_joint_torque" not in rep:
        raise ValueError("the env reports no info['joint_torque'] (needs csmbrl >= issue 15.1)")
    tau = np.abs(np.asarray(rep["info_joint_torque"], float))  # (L, k)
    tau_max = tau.max(axis=1)
    force = np.asarray(log["contact_force"], float)
    transferred = int(rep["info_particles_transferred"][-1])
    rec: dict[str, Any] = {
        "trial": int(log.trial),
        "transferred": transferred,
        "spilled": int(rep["info_particles_spilled"][-1]),
        "scoop": bool(transferred >= SCOOP_MIN_PARTICLES),
        "tracking_error_cm": float(100.0 * np.mean(log["tracking_error"])),
        "max_torque_nm": float(tau_max.max()),
        "top5_torque_by_joint_nm": [top_fraction_mean(tau[:, i], 0.05)
                                    for i in range(tau.shape[1])],
        "max_force_n": float(force.max()),
        "mean_Ks": float(np.mean(log["Ks"])),
    }
    for q in TOP_FRACTIONS:
        rec[f"top{round(100 * q)}_torque_nm"] = top_fraction_mean(tau_max, q)
        rec[f"top{round(100 * q)}_force_n"] = top_fraction_mean(force, q)
    return rec


def _save_png(path: Path, image: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(path)


def scooping_outcomes(task: Task, run_dir: str | os.PathLike[str], seed: int) -> list[dict]:
    """Replay the finished trials of a scooping run not yet in ``run_dir/outcomes.json`` and
    write it (records of :func:`scoop_record`, in trial order); for a seed in RENDER_SEEDS the
    last trial is rendered to ``render_start.png`` / ``render_end.png`` (skipped with a warning
    where offscreen OpenGL is missing). Returns the records."""
    d = Path(run_dir)
    path = d / OUTCOMES_FILE
    done = completed_trials(d)
    old = read_json(path) if path.exists() else {"trials": []}
    records = {r["trial"]: r for r in old["trials"] if r["trial"] in done}
    todo = [t for t in done if t not in records]
    render_last = seed in RENDER_SEEDS and bool(done) and \
        (done[-1] in todo or not (d / "render_end.png").exists())
    if render_last and done[-1] not in todo:
        todo.append(done[-1])
    if not todo:
        return [records[t] for t in done]
    env = task.make_env(load_trial(trial_path(d, done[0])).n_steps)
    try:
        for t in todo:
            log = load_trial(trial_path(d, t))
            render = render_last and t == done[-1]
            try:
                rep = replay_trial(task, env, seed, log, render=render)
            except RuntimeError as err:
                if not render or "OpenGL" not in str(err):
                    raise
                logger.warning("no render of %s: %s", d, err)
                rep = replay_trial(task, env, seed, log)
                render = False
            records[t] = scoop_record(log, rep)
            if render:
                _save_png(d / "render_start.png", rep["image_start"])
                _save_png(d / "render_end.png", rep["image_end"])
            write_json(path, {"scoop_min_particles": SCOOP_MIN_PARTICLES,
                              "trials": [records[k] for k in sorted(records)]})
    finally:
        env.close()
    return [records[t] for t in done]
