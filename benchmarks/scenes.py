"""Speed and fidelity of the MuJoCo scenes (issue 10, item 1).

For the mixing scene (paper Sec. V-A: 900 particles) and each particle count asked for:
- build and settle wall times, and the cached reset;
- the real-time factor while the stick stirs at the paper's limits (a tracking controller whose
  action is clipped to u_max / dt, |u| <= 0.2 rad/s per step): ``rtf_wall`` = simulated s /
  wall s and ``rtf_cpu`` = simulated s / process CPU s (one core; a shared machine inflates wall
  time far more than CPU time), with the 1-minute load average beside them;
- the stick force statistics while stirring (mean, p95, top-5 %, max) and in the empty bowl,
  and the particles left in the bowl after stirring and after a rest with the arm still;
- the projected time of the paper's protocol, 12 trials x 100 steps x 0.1 s = 120 s simulated;
and one scripted scooping episode (transferred / spilled particles, RTF).

``--variants A,B`` (instead of the above) compares physics variants (:data:`VARIANTS`) side by
side in one run, one worker process each (one core each, CPU time per process), on the mixing
scene. ``--protocol`` (instead of the above) runs the paper's protocol on the mixing scene
(12 trials x 100 steps, a new pile each trial, ``--workers`` processes) and counts the
particles in the bowl after every trial.

Prints a table and writes JSON (default benchmarks/results/scenes.json); ``rtf`` maps scene ->
particle count -> {rtf_wall, rtf_cpu, load_avg_1min}.
Usage: python benchmarks/scenes.py [--quick] [--out PATH] [--particles N [N ...]]
                                   [--variants A,B] [--protocol] [--render PREFIX]
``--render PREFIX`` also writes PREFIX_mixing.gif / PREFIX_scooping.gif (offscreen, 320 x 240)
and a PNG of each scene's first frame.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from csmbrl.envs.base import ArmSceneEnv
from csmbrl.envs.mixing import MixingEnv
from csmbrl.envs.rendering import record_run, save_frames
from csmbrl.envs.scooping import ScoopingEnv
from csmbrl.envs.simulation import SimulationConfig
from csmbrl.loop.results import top_fraction_mean
from csmbrl.loop.tasks import PAPER_U_MAX
from csmbrl.provenance import environment

PAPER_SIMULATED_S = 12 * 100 * 0.1

#: physics variants measured against the default (SimulationConfig overrides); docs/envs.md
#: tabulates what each costs
VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "tolerance 1e-3": {"tolerance": 1e-3},
    "15 iterations": {"iterations": 15},
    "ls_iterations 3": {"ls_iterations": 3},
    "elliptic cones": {"cone": "elliptic"},
    "h 6.25 ms": {"timestep": 0.00625},
    "h 10 ms / 20 it": {"timestep": 0.01},
    "h 10 ms / 30 it": {"timestep": 0.01, "iterations": 30},
    "h 10 ms / 40 it": {"timestep": 0.01, "iterations": 40},
    "frictionless pairs": {"particle_condim": 1},
    "sleep": {"sleep": True},
    "islands": {"islands": True},
    "pgs": {"solver": "pgs"},
}


def tracking_action(env: ArmSceneEnv, obs: np.ndarray, info: dict[str, Any],
                    u_max: float = PAPER_U_MAX) -> np.ndarray:
    """Feed-forward on the reference's joint velocity plus a 0.2-gain position correction,
    clipped to the paper's limits |u| <= u_max rad/s per step (action u / dt)."""
    k, dt = env.n_joints, env.dt
    t1 = info["time"] + dt
    q1, q2 = env.reference_joints(t1), env.reference_joints(t1 + dt)
    u = ((q2 - q1) / dt - obs[k:]) / dt + 0.2 * (q1 - obs[:k]) / dt ** 2
    limit = min(u_max / dt, env.max_acceleration)
    return np.clip(u, -limit, limit)


def particle_speeds(env: ArmSceneEnv) -> np.ndarray:
    """(N,) linear speeds (m/s) of the particles' free joints."""
    m, d = env.model, env.data
    bodies = [m.body(f"particle{i}").id for i in range(len(env.particle_positions()))]
    adr = np.array([m.jnt_dofadr[m.body_jntadr[b]] for b in bodies], dtype=int)
    if len(adr) == 0:
        return np.zeros(0)
    return np.linalg.norm(d.qvel[adr[:, None] + np.arange(3)], axis=1)


def _stir(env: ArmSceneEnv, seconds: float) -> tuple[dict[str, float], np.ndarray]:
    """Stir from a fresh reset (seed 0) for ``seconds``: timing and the per-step forces."""
    obs, info = env.reset(seed=0)
    forces, errors, ncon = [], [], []
    steps = int(round(seconds / env.dt))
    t, c = time.perf_counter(), time.process_time()
    for _ in range(steps):
        obs, _, _, _, info = env.step(tracking_action(env, obs, info))
        forces.append(info["contact_force"])
        errors.append(info["tracking_error"])
        ncon.append(env.data.ncon)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    return {"stir_simulated_s": seconds, "stir_wall_s": wall, "stir_cpu_s": cpu,
            "rtf_wall": seconds / wall, "rtf_cpu": seconds / cpu,
            "load_avg_1min": os.getloadavg()[0],
            "tracking_error_mean_m": float(np.mean(errors)),
            "tracking_error_max_m": float(np.max(errors)),
            "contacts_mean": float(np.mean(ncon))}, np.asarray(forces)


def force_stats(forces: np.ndarray, prefix: str = "contact_force") -> dict[str, float]:
    """Mean, p95, top-5 % (the paper's statistic) and max of per-step forces (N)."""
    return {f"{prefix}_mean_N": float(np.mean(forces)),
            f"{prefix}_p95_N": float(np.percentile(forces, 95)),
            f"{prefix}_top5_N": top_fraction_mean(forces, 0.05),
            f"{prefix}_max_N": float(np.max(forces))}


def bench_mixing(n: int, stir_s: float, rest_s: float, sim: SimulationConfig) -> dict[str, Any]:
    """Build, settle, stir at the paper's limits, stir the empty bowl, rest (see module doc)."""
    t = time.perf_counter()
    env = MixingEnv(n_particles=n, sim=sim)
    build = time.perf_counter() - t
    t, c = time.perf_counter(), time.process_time()
    env.reset(seed=0)
    settle, settle_cpu = time.perf_counter() - t, time.process_time() - c
    t = time.perf_counter()
    env.reset(seed=0)
    cached = time.perf_counter() - t
    in_bowl_start = env.particles_in_bowl()
    stir, forces = _stir(env, stir_s)
    in_bowl_stir = env.particles_in_bowl()
    top_z = float(env.particle_positions()[:, 2].max()) if n else 0.0
    _, empty = _stir(MixingEnv(n_particles=0, sim=sim, wall_height=env.bowl.wall_height),
                     min(stir_s, 5.0))
    result: dict[str, Any] = {
        "n_particles": n, "bowl_wall_height_m": env.bowl.wall_height,
        "build_s": build, "settle_s": settle, "settle_cpu_s": settle_cpu,
        "cached_reset_s": cached, "particles_in_bowl_after_settle": in_bowl_start,
        **stir, **force_stats(forces), **force_stats(empty, "empty_bowl_force"),
        "particles_in_bowl_after_stirring": in_bowl_stir,
        "top_particle_z_after_stirring_m": top_z,
        "paper_experiment_projected_wall_s": PAPER_SIMULATED_S / stir["rtf_wall"],
        "paper_experiment_projected_cpu_s": PAPER_SIMULATED_S / stir["rtf_cpu"],
    }
    if rest_s > 0:
        obs, info = env.reset(seed=0)
        t, c = time.perf_counter(), time.process_time()
        for _ in range(int(round(rest_s / env.dt))):
            obs, _, _, _, info = env.step(np.zeros(env.n_joints))
        wall, cpu = time.perf_counter() - t, time.process_time() - c
        speeds = particle_speeds(env)
        result.update({
            "rest_simulated_s": rest_s, "rest_wall_s": wall, "rtf_wall_rest": rest_s / wall,
            "rest_cpu_s": cpu, "rtf_cpu_rest": rest_s / cpu,
            "particles_in_bowl_after_rest": env.particles_in_bowl(),
            "particle_speed_max_after_rest_m_s": float(speeds.max()) if len(speeds) else 0.0,
            "arm_speed_max_after_rest_rad_s": float(np.max(np.abs(obs[env.n_joints:])))})
    return result


def bench_variant(name: str, n: int, stir_s: float) -> dict[str, Any]:
    """One physics variant of :data:`VARIANTS` (run in its own worker process)."""
    sim = replace(SimulationConfig(), **VARIANTS[name])
    try:
        out = bench_mixing(n, stir_s, 0.0, sim)
    except Exception as exc:  # a variant that diverges is a result, not a crash
        out = {"error": f"{type(exc).__name__}: {exc}"}
    return {"variant": name, "sim": asdict(sim), **out}


def _protocol_trial(n: int, trial: int, steps: int) -> dict[str, Any]:
    env = MixingEnv(n_particles=n)
    obs, info = env.reset(seed=trial)
    forces = []
    c = time.process_time()
    for _ in range(steps):
        obs, _, _, _, info = env.step(tracking_action(env, obs, info))
        forces.append(info["contact_force"])
    cpu = time.process_time() - c
    return {"trial": trial, "particles_in_bowl": env.particles_in_bowl(),
            "top_particle_z_m": float(env.particle_positions()[:, 2].max()),
            "stir_cpu_s": cpu, "rtf_cpu": steps * env.dt / cpu,
            "load_avg_1min": os.getloadavg()[0], **force_stats(np.asarray(forces))}


def bench_protocol(n: int, trials: int = 12, steps: int = 100, workers: int = 1
                   ) -> dict[str, Any]:
    """The paper's protocol: ``trials`` x ``steps`` of stirring, a new pile (seed = trial) each
    trial, as the MBRL loop resets the env; trials run in ``workers`` processes."""
    with ProcessPoolExecutor(max_workers=workers) as pool:
        per_trial = list(pool.map(_protocol_trial, [n] * trials, range(trials),
                                  [steps] * trials))
    for t in per_trial:
        print(f"  protocol trial {t['trial'] + 1}/{trials}: in bowl {t['particles_in_bowl']}/{n}"
              f", mean force {t['contact_force_mean_N']:.1f} N, RTF CPU {t['rtf_cpu']:.3f}")
    return {"n_particles": n, "trials": trials, "steps": steps, "per_trial": per_trial,
            "min_particles_in_bowl": min(t["particles_in_bowl"] for t in per_trial),
            "rtf_cpu": trials * steps * 0.1 / sum(t["stir_cpu_s"] for t in per_trial)}


def bench_scooping(n: int, sim: SimulationConfig) -> dict[str, Any]:
    env = ScoopingEnv(n_particles=n, sim=sim)
    t = time.perf_counter()
    obs, info = env.reset(seed=0)
    settle = time.perf_counter() - t
    errors, forces = [], []
    t, c = time.perf_counter(), time.process_time()
    for _ in range(env.max_episode_steps):
        # the scripted scoop needs the actuator's range, not the learning limits
        obs, _, _, _, info = env.step(tracking_action(env, obs, info, u_max=np.inf))
        errors.append(info["tracking_error"])
        forces.append(info["contact_force"])
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    simulated = env.max_episode_steps * env.dt
    return {
        "n_particles": n, "settle_s": settle, "episode_simulated_s": simulated,
        "episode_wall_s": wall, "episode_cpu_s": cpu, "rtf_wall": simulated / wall,
        "rtf_cpu": simulated / cpu, "load_avg_1min": os.getloadavg()[0],
        "particles_transferred": info["particles_transferred"],
        "particles_spilled": info["particles_spilled"],
        "tracking_error_mean_m": float(np.mean(errors)),
        "contact_force_max_N": float(np.max(forces)),
    }


def render(prefix: Path, n_mixing: int, n_scooping: int) -> list[Path]:
    """GIFs of 5 s of mixing and of one scooping episode, tracked by ``tracking_action``."""
    written = []
    for name, env in (("mixing", MixingEnv(n_particles=n_mixing, render_mode="rgb_array")),
                      ("scooping", ScoopingEnv(n_particles=n_scooping,
                                               render_mode="rgb_array"))):
        def policy(obs: np.ndarray, info: dict[str, Any], env: ArmSceneEnv = env
                   ) -> np.ndarray:
            return tracking_action(env, obs, info,
                                   u_max=np.inf if isinstance(env, ScoopingEnv) else PAPER_U_MAX)

        n_steps = 50 if name == "mixing" else env.max_episode_steps
        frames, _ = record_run(env, policy, n_steps=n_steps, seed=0, every=2)
        small = [f[::2, ::2] for f in frames]  # 320 x 240 keeps the GIF small
        written += save_frames(small, prefix.with_name(f"{prefix.name}_{name}.gif"), fps=5)
        written += save_frames(frames[:1], prefix.with_name(f"{prefix.name}_{name}.png"))
        env.close()
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="100 particles, 5 s stirring, 10 s rest, 60 scooping particles")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/scenes.json"))
    parser.add_argument("--particles", type=int, nargs="+", default=None,
                        help="mixing particle counts")
    parser.add_argument("--stir-seconds", type=float, default=None)
    parser.add_argument("--rest-seconds", type=float, default=None)
    parser.add_argument("--variants", default=None,
                        help=f"comma-separated physics variants, or 'all': {sorted(VARIANTS)}")
    parser.add_argument("--protocol", action="store_true",
                        help="only the paper's 12 x 100-step protocol at the first count")
    parser.add_argument("--workers", type=int, default=1, help="processes for --protocol")
    parser.add_argument("--trials", type=int, default=12, help="trials of --protocol")
    parser.add_argument("--no-scooping", action="store_true")
    parser.add_argument("--render", type=Path, default=None,
                        help="also write GIFs/PNGs of both scenes with this path prefix")
    args = parser.parse_args()
    counts = args.particles or [100 if args.quick else 900]
    stir = args.stir_seconds if args.stir_seconds is not None else (5.0 if args.quick else 20.0)
    rest = args.rest_seconds if args.rest_seconds is not None else (10.0 if args.quick else 30.0)
    sim = SimulationConfig()
    result: dict[str, Any] = {
        "benchmark": "scenes", "quick": args.quick,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "load_avg_1min_start": os.getloadavg()[0]},
        "sim": asdict(sim), "stirring": f"tracking, |u| <= {PAPER_U_MAX} rad/s per step",
        "mixing": {}, "rtf": {"mixing": {}}, "environment": environment(),
    }

    def write() -> None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))

    only = bool(args.variants or args.protocol)  # those runs measure nothing else
    for n in [] if only else counts:
        mixing = bench_mixing(n, stir, rest, sim)
        result["mixing"][str(n)] = mixing
        result["rtf"]["mixing"][str(n)] = {k: mixing[k] for k in
                                           ("rtf_wall", "rtf_cpu", "load_avg_1min")}
        write()
        print(f"mixing {n}: RTF wall {mixing['rtf_wall']:.3f} / CPU {mixing['rtf_cpu']:.3f} "
              f"(load {mixing['load_avg_1min']:.1f}); force mean / top-5% "
              f"{mixing['contact_force_mean_N']:.1f} / {mixing['contact_force_top5_N']:.1f} N, "
              f"empty bowl {mixing['empty_bowl_force_mean_N']:.2f} N; in bowl "
              f"{mixing['particles_in_bowl_after_stirring']}"
              f"/{mixing.get('particles_in_bowl_after_rest', '-')} of {n} (stirred/rested)",
              flush=True)
    if not (args.no_scooping or only):
        n_scoop = 60 if args.quick else 300
        scooping = bench_scooping(n_scoop, sim)
        result["scooping"] = scooping
        result["rtf"]["scooping"] = {str(n_scoop): {k: scooping[k] for k in
                                                    ("rtf_wall", "rtf_cpu", "load_avg_1min")}}
        write()
        print(f"scooping {n_scoop}: RTF wall {scooping['rtf_wall']:.2f} / CPU "
              f"{scooping['rtf_cpu']:.2f}; transferred / spilled "
              f"{scooping['particles_transferred']} / {scooping['particles_spilled']}")
    if args.variants:
        names = sorted(VARIANTS) if args.variants == "all" else args.variants.split(",")
        unknown = set(names) - set(VARIANTS)
        if unknown:
            parser.error(f"unknown variants {sorted(unknown)}; known: {sorted(VARIANTS)}")
        # side by side: one worker process per variant, all at once, so each sees the same load
        with ProcessPoolExecutor(max_workers=len(names)) as pool:
            futures = [pool.submit(bench_variant, v, counts[0], stir) for v in names]
            result["variants"] = {}
            for f in futures:
                r = f.result()
                result["variants"][r["variant"]] = r
                write()
        print(f"{'variant':<22} {'RTF cpu':>8} {'wall':>6} {'F mean':>7} {'top5%':>6} "
              f"{'in bowl':>8} {'top z':>6}")
        for name, r in result["variants"].items():
            if "error" in r:
                print(f"{name:<22} {r['error']}")
                continue
            print(f"{name:<22} {r['rtf_cpu']:8.3f} {r['rtf_wall']:6.3f} "
                  f"{r['contact_force_mean_N']:7.1f} {r['contact_force_top5_N']:6.1f} "
                  f"{r['particles_in_bowl_after_stirring']:8d} "
                  f"{r['top_particle_z_after_stirring_m']:6.3f}")
    if args.protocol:
        result["protocol"] = bench_protocol(counts[0], trials=args.trials,
                                            workers=args.workers)
        write()
    result["machine"]["load_avg_1min_end"] = os.getloadavg()[0]
    write()
    print(f"wrote {args.out}")
    if args.render is not None:
        for path in render(args.render, counts[0], 60 if args.quick else 300):
            print(f"wrote {path}")


if __name__ == "__main__":
    main()
