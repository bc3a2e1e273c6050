"""Speed and stability of the MuJoCo scenes (issue 4, item 3).

Measures, for the mixing scene with 900 particles (paper Sec. V-A):
- build and settle wall times, and the cached reset;
- the real-time factor RTF = simulated s / wall s (and / process CPU s, which a shared machine
  distorts less) while the stick tracks the reference circle
  with a scripted feed-forward controller (so it stirs the pile), with the contact forces felt;
- the pile at rest: the arm still for 60 s of simulated time, particles left in the bowl;
- the projected wall time of the paper's experiment, 12 trials x 100 steps x 0.1 s = 120 s
  simulated (target: <= 240 s, RTF >= 0.5);
and one scripted scooping episode (transferred / spilled particles, RTF).

Prints a table and writes JSON (default benchmarks/results/scenes.json).
Usage: python benchmarks/scenes.py [--quick] [--out PATH] [--particles N] [--iterations K]
                                   [--render PREFIX]
``--render PREFIX`` also writes PREFIX_mixing.gif / PREFIX_scooping.gif (offscreen, 320 x 240)
and a PNG of each scene's first frame.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from csmbrl.envs.base import ArmSceneEnv
from csmbrl.envs.mixing import MixingEnv
from csmbrl.envs.rendering import record_run, save_frames
from csmbrl.envs.scene import SimulationConfig
from csmbrl.envs.scooping import ScoopingEnv

PAPER_SIMULATED_S = 12 * 100 * 0.1


def tracking_action(env: ArmSceneEnv, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
    """Feed-forward on the reference's joint velocity plus a 0.2-gain position correction."""
    k, dt = env.n_joints, env.dt
    t1 = info["time"] + dt
    q1, q2 = env.reference_joints(t1), env.reference_joints(t1 + dt)
    u = ((q2 - q1) / dt - obs[k:]) / dt + 0.2 * (q1 - obs[:k]) / dt ** 2
    return np.clip(u, -env.max_acceleration, env.max_acceleration)


def particle_speeds(env: ArmSceneEnv) -> np.ndarray:
    """(N,) linear speeds (m/s) of the particles' free joints."""
    m, d = env.model, env.data
    bodies = [m.body(f"particle{i}").id for i in range(len(env.particle_positions()))]
    adr = np.array([m.jnt_dofadr[m.body_jntadr[b]] for b in bodies], dtype=int)
    if len(adr) == 0:
        return np.zeros(0)
    return np.linalg.norm(d.qvel[adr[:, None] + np.arange(3)], axis=1)


def bench_mixing(n: int, stir_s: float, rest_s: float, sim: SimulationConfig) -> dict[str, Any]:
    t = time.perf_counter()
    env = MixingEnv(n_particles=n, sim=sim)
    build = time.perf_counter() - t
    t = time.perf_counter()
    obs, info = env.reset(seed=0)
    settle = time.perf_counter() - t
    t = time.perf_counter()
    env.reset(seed=0)
    cached = time.perf_counter() - t
    in_bowl_start = env.particles_in_bowl()
    obs, info = env.reset(seed=0)
    forces, errors, ncon = [], [], []
    steps = int(round(stir_s / env.dt))
    t, c = time.perf_counter(), time.process_time()
    for _ in range(steps):
        obs, _, _, _, info = env.step(tracking_action(env, obs, info))
        forces.append(info["contact_force"])
        errors.append(info["tracking_error"])
        ncon.append(env.data.ncon)
    stir_wall = time.perf_counter() - t
    stir_cpu = time.process_time() - c
    in_bowl_stir = env.particles_in_bowl()
    # rest: fresh settled pile, arm still
    obs, info = env.reset(seed=0)
    steps_rest = int(round(rest_s / env.dt))
    t, c = time.perf_counter(), time.process_time()
    for _ in range(steps_rest):
        obs, _, _, _, info = env.step(np.zeros(env.n_joints))
    rest_wall = time.perf_counter() - t
    rest_cpu = time.process_time() - c
    speeds = particle_speeds(env)
    rtf = stir_s / stir_wall
    return {
        "n_particles": n, "bowl_wall_height_m": env.bowl.wall_height,
        "build_s": build, "settle_s": settle, "cached_reset_s": cached,
        "particles_in_bowl_after_settle": in_bowl_start,
        "stir_simulated_s": stir_s, "stir_wall_s": stir_wall, "rtf_stirring": rtf,
        "stir_cpu_s": stir_cpu, "rtf_cpu_stirring": stir_s / stir_cpu,
        "contact_force_mean_N": float(np.mean(forces)),
        "contact_force_max_N": float(np.max(forces)),
        "contact_force_p95_N": float(np.percentile(forces, 95)),
        "tracking_error_mean_m": float(np.mean(errors)),
        "tracking_error_max_m": float(np.max(errors)),
        "contacts_mean": float(np.mean(ncon)),
        "particles_in_bowl_after_stirring": in_bowl_stir,
        "rest_simulated_s": rest_s, "rest_wall_s": rest_wall, "rtf_rest": rest_s / rest_wall,
        "rest_cpu_s": rest_cpu, "rtf_cpu_rest": rest_s / rest_cpu,
        "particles_in_bowl_after_rest": env.particles_in_bowl(),
        "particle_speed_max_after_rest_m_s": float(speeds.max()) if len(speeds) else 0.0,
        "arm_speed_max_after_rest_rad_s": float(np.max(np.abs(obs[env.n_joints:]))),
        "paper_experiment_projected_wall_s": PAPER_SIMULATED_S / rtf,
        "paper_experiment_projected_cpu_s": PAPER_SIMULATED_S * stir_cpu / stir_s,
    }


def bench_scooping(n: int, sim: SimulationConfig) -> dict[str, Any]:
    env = ScoopingEnv(n_particles=n, sim=sim)
    t = time.perf_counter()
    obs, info = env.reset(seed=0)
    settle = time.perf_counter() - t
    errors, forces = [], []
    t = time.perf_counter()
    for _ in range(env.max_episode_steps):
        obs, _, _, _, info = env.step(tracking_action(env, obs, info))
        errors.append(info["tracking_error"])
        forces.append(info["contact_force"])
    wall = time.perf_counter() - t
    simulated = env.max_episode_steps * env.dt
    return {
        "n_particles": n, "settle_s": settle, "episode_simulated_s": simulated,
        "episode_wall_s": wall, "rtf": simulated / wall,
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
            return tracking_action(env, obs, info)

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
    parser.add_argument("--particles", type=int, default=None, help="mixing particles")
    parser.add_argument("--stir-seconds", type=float, default=None)
    parser.add_argument("--rest-seconds", type=float, default=None)
    parser.add_argument("--iterations", type=int, default=SimulationConfig.iterations)
    parser.add_argument("--timestep", type=float, default=SimulationConfig.timestep)
    parser.add_argument("--solver", default=SimulationConfig.solver)
    parser.add_argument("--render", type=Path, default=None,
                        help="also write GIFs/PNGs of both scenes with this path prefix")
    args = parser.parse_args()
    n = args.particles if args.particles is not None else (100 if args.quick else 900)
    stir = args.stir_seconds if args.stir_seconds is not None else (5.0 if args.quick else 20.0)
    rest = args.rest_seconds if args.rest_seconds is not None else (10.0 if args.quick else 60.0)
    sim = SimulationConfig(timestep=args.timestep, iterations=args.iterations,
                           solver=args.solver)

    mixing = bench_mixing(n, stir, rest, sim)
    scooping = bench_scooping(60 if args.quick else 300, sim)
    result = {
        "benchmark": "scenes", "quick": args.quick,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "load_avg_1min": os.getloadavg()[0]},
        "sim": {"timestep_s": sim.timestep, "solver": sim.solver, "iterations": sim.iterations,
                "settle_iterations": sim.settle_iterations, "cone": sim.cone,
                "integrator": sim.integrator, "islands": sim.islands},
        "mixing": mixing, "scooping": scooping,
        "target": {"paper_experiment_simulated_s": PAPER_SIMULATED_S, "max_wall_s": 240.0,
                   "rtf_min": 0.5},
    }
    rows = [
        ("mixing particles", f"{mixing['n_particles']}"),
        ("bowl wall height (m)", f"{mixing['bowl_wall_height_m']:.3f}"),
        ("build / settle / cached reset (s)",
         f"{mixing['build_s']:.2f} / {mixing['settle_s']:.2f} / {mixing['cached_reset_s']:.4f}"),
        ("RTF stirring: wall / CPU time",
         f"{mixing['rtf_stirring']:.3f} / {mixing['rtf_cpu_stirring']:.3f}"),
        ("RTF at rest: wall / CPU time",
         f"{mixing['rtf_rest']:.3f} / {mixing['rtf_cpu_rest']:.3f}"),
        ("paper experiment 120 s sim: wall / CPU (s)",
         f"{mixing['paper_experiment_projected_wall_s']:.0f} / "
         f"{mixing['paper_experiment_projected_cpu_s']:.0f} (target <= 240)"),
        ("contact force mean / p95 / max (N)",
         f"{mixing['contact_force_mean_N']:.1f} / {mixing['contact_force_p95_N']:.1f} / "
         f"{mixing['contact_force_max_N']:.1f}"),
        ("tracking error mean / max (cm), scripted",
         f"{100 * mixing['tracking_error_mean_m']:.2f} / "
         f"{100 * mixing['tracking_error_max_m']:.2f}"),
        ("in bowl: settled / stirred / after rest",
         f"{mixing['particles_in_bowl_after_settle']} / "
         f"{mixing['particles_in_bowl_after_stirring']} / "
         f"{mixing['particles_in_bowl_after_rest']} of {mixing['n_particles']}"),
        (f"max particle speed after {rest:.0f} s rest (m/s)",
         f"{mixing['particle_speed_max_after_rest_m_s']:.2e}"),
        ("scooping particles / RTF", f"{scooping['n_particles']} / {scooping['rtf']:.2f}"),
        ("scooping transferred / spilled",
         f"{scooping['particles_transferred']} / {scooping['particles_spilled']}"),
    ]
    width = max(len(r[0]) for r in rows)
    print(f"scenes benchmark ({'quick' if args.quick else 'full'}; solver {sim.solver}, "
          f"h = {sim.timestep} s, {sim.iterations} iterations; load {os.getloadavg()[0]:.1f})")
    for name, value in rows:
        print(f"  {name:<{width}}  {value}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")
    if args.render is not None:
        for path in render(args.render, n, 60 if args.quick else 300):
            print(f"wrote {path}")


if __name__ == "__main__":
    main()
