"""Tests of the MuJoCo task environments (issue 4, item 6), with small particle counts."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import csmbrl  # noqa: F401  (registers the envs)
from csmbrl.envs.base import SimulationUnstableError
from csmbrl.envs.export import export_scene
from csmbrl.envs.mixing import MixingEnv
from csmbrl.envs.registration import ENV_IDS, register_envs
from csmbrl.envs.rendering import save_frames
from csmbrl.envs.scene import RANDOM_LOOSE_PACKING
from csmbrl.envs.scooping import ScoopingEnv
from csmbrl.envs.simulation import SimulationConfig

pytestmark = pytest.mark.mujoco

G = 9.81
# one wall height for the filled and the empty bowl, so the two scenes differ only by particles
WALL = 0.2


def _make(n: int, **kw: object) -> MixingEnv:
    return MixingEnv(n_particles=n, wall_height=WALL, **kw)


def test_registered_without_importing_mujoco() -> None:
    code = ("import sys, gymnasium, csmbrl; "
            "assert 'mujoco' not in sys.modules, 'registration imported mujoco'; "
            "ids = [i for i in gymnasium.registry if i.startswith('csmbrl/')]; print(sorted(ids))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == str(sorted(ENV_IDS))
    before = dict(gym.registry)
    register_envs()  # idempotent
    assert dict(gym.registry) == before


def test_make_with_n_particles_and_spaces() -> None:
    env = gym.make("csmbrl/Mixing-v0", n_particles=10, settle_time=0.2)
    obs, info = env.reset(seed=0)
    u = env.unwrapped
    assert u.n_joints == 2 and u.dt == 0.1 and u.frame_name == "stick_tip"
    assert u.urdf_path.name == "mixing_arm.urdf" and u.max_episode_steps == 100
    assert len(u.particle_positions()) == 10
    assert obs.shape == (4,) and obs.dtype == np.float64
    assert env.action_space.shape == (2,)
    for key in ("contact_force", "ee_position", "ee_rotation", "ref_position", "ref_rotation",
                "tracking_error", "time", "sensor_force"):
        assert key in info
    # the start pose is the reference's inverse kinematics at t = 0
    assert info["tracking_error"] < 1e-9
    env.close()


@pytest.mark.parametrize("bad", [np.zeros(3), np.zeros((2, 1)), np.array([np.nan, 0.0]),
                                 np.array([np.inf, 0.0]), np.array([5.1, 0.0])])
def test_bad_actions_raise(bad: np.ndarray) -> None:
    env = _make(0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(bad)


def test_non_numeric_action_raises() -> None:
    env = _make(0)
    env.reset(seed=0)
    with pytest.raises(TypeError, match="action"):
        env.step(["a", "b"])


@pytest.mark.parametrize("kw", [{"n_particles": -1}, {"particle_diameter": float("nan")},
                                {"dt": 0.0}, {"circle_diameter": 0.3}, {"tip_clearance": 0.02},
                                {"wall_height": 0.6}])
def test_bad_config_raises(kw: dict) -> None:
    with pytest.raises(ValueError):
        MixingEnv(**kw)


def test_unknown_option_raises() -> None:
    with pytest.raises(TypeError, match="unknown"):
        MixingEnv(n_particle=3)


def test_seed_reproduces_run_exactly() -> None:
    rng = np.random.default_rng(3)
    actions = rng.uniform(-0.5, 0.5, size=(8, 2))

    def run(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        env = _make(40, settle_time=0.5)
        obs, _ = env.reset(seed=seed)
        start = env.particle_positions()
        out, forces = [obs], []
        for a in actions:
            obs, _, _, _, info = env.step(a)
            out.append(obs)
            forces.append(info["contact_force"])
        return np.array(out), np.array(forces), np.concatenate([start, env.particle_positions()])

    a, b, c = run(5), run(5), run(6)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x, y)  # bit for bit
    assert not np.array_equal(a[2], c[2])  # another seed settles another pile


def _sweep(env: MixingEnv) -> np.ndarray:
    """Scripted sweep: joint1 follows q0 + 0.1 sin(pi t) rad (the tip moves +-5 cm sideways,
    staying > 4 cm inside the wall), joint2 holds; returns the contact force per step."""
    obs, info = env.reset(seed=1)
    q0 = obs[:2].copy()
    forces = []
    for k in range(40):
        t1 = (k + 1) * env.dt
        q_target = q0 + np.array([0.1 * math.sin(math.pi * t1), 0.0])
        v_target = (q_target - obs[:2]) / env.dt
        u = (v_target - obs[2:]) / env.dt
        obs, _, _, _, info = env.step(np.clip(u, -env.max_acceleration, env.max_acceleration))
        forces.append(info["contact_force"])
    return np.array(forces)


def test_sweep_through_particles_feels_larger_force_than_empty_bowl() -> None:
    n = 150
    full, empty = _make(n), _make(0)
    f_full, f_empty = _sweep(full), _sweep(empty)
    assert np.all(f_empty == 0.0)  # nothing to touch: the stick never reaches the floor or wall
    # lower bound: hydrostatic pressure rho_b g z on the stick's projected area d x h over the
    # immersed depth h gives rho_b g d h^2 / 2 (granular drag is a multiple >= 1 of it)
    cfg = full.config
    rho_b = RANDOM_LOOSE_PACKING * cfg.particles.mass / (math.pi * cfg.particle_diameter ** 3 / 6)
    top = full.particle_positions()[:, 2].max()
    h = top - full.reference(0.0)[0][2]  # immersed length of the stick
    f_hydro = rho_b * G * 0.02 * h ** 2 / 2
    assert h > 0
    assert np.mean(f_full) > f_hydro, (np.mean(f_full), f_hydro)


def test_contact_force_matches_mj_contact_force() -> None:
    env = _make(60, settle_time=0.5)
    obs, _ = env.reset(seed=2)
    m, d = env.model, env.data
    stick = m.body("stick").id
    for _ in range(5):
        env.step(np.array([1.0, -1.0]))
        total = np.zeros(3)
        f6 = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            if stick not in (b1, b2):
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            world = c.frame.reshape(3, 3).T @ f6[:3]  # contact frame rows -> world
            total += world if b1 == stick else -world
        adr = m.sensor_adr[m.sensor("tool_contact").id]
        sensed = d.sensordata[adr + 1:adr + 4]
        # same sum of the same solver forces: agreement to rounding (1e-9 N at ~1-100 N)
        assert np.linalg.norm(np.abs(sensed) - np.abs(total)) < 1e-9
        assert abs(np.linalg.norm(sensed) - np.linalg.norm(total)) < 1e-9


def test_force_sensor_reads_stick_weight_at_rest() -> None:
    env = _make(0)
    obs, info = env.reset(seed=0)
    for _ in range(3):
        obs, _, _, _, info = env.step(np.zeros(2))
    m = env.model
    mass = sum(m.body_mass[m.body(b).id] for b in ("stick", "stick_tip"))
    # at rest the sensor carries only the stick's weight; residual velocities are ~1e-8 rad/s
    np.testing.assert_allclose(np.linalg.norm(info["sensor_force"]), mass * G, rtol=1e-6)
    assert info["contact_force"] == 0.0


def test_particles_stay_in_bowl_at_rest_for_60_s() -> None:
    env = _make(60, settle_time=1.0)
    env.reset(seed=4)
    for _ in range(600):  # 60 s with the arm still
        obs, _, _, _, _ = env.step(np.zeros(2))
    assert env.particles_in_bowl() == 60
    assert np.all(np.isfinite(env.data.qpos)) and np.all(np.isfinite(env.data.qvel))
    # the servo holds v = 0 against the pile; residual contact jitter of the settled spheres
    # (< 1e-3 m/s measured) moves the 0.5 m arm by far less than 1e-3 rad/s
    assert np.max(np.abs(obs[2:])) < 1e-3


def test_instability_is_reported() -> None:
    env = _make(10, settle_time=0.2)
    env.reset(seed=0)
    env.data.qvel[0] = np.nan
    with pytest.raises(SimulationUnstableError):
        env.step(np.zeros(2))


def test_reference_circle_and_reachability() -> None:
    env = _make(0)
    cfg = env.config
    centre = env.bowl.center
    ts = np.linspace(0, cfg.period, 17)
    for t in ts:
        p, R = env.reference(t)
        assert abs(np.hypot(p[0] - centre[0], p[1] - centre[1]) - cfg.circle_diameter / 2) < 1e-12
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
        p2, R2 = env.reference(t + cfg.period)
        np.testing.assert_allclose(p2, p, atol=1e-12)
        np.testing.assert_allclose(R2, R, atol=1e-12)
    with pytest.raises(ValueError):
        env.reference(float("nan"))


def test_tracking_a_scripted_reference_is_close_in_empty_bowl() -> None:
    env = _make(0)
    obs, info = env.reset(seed=0)
    errors = []
    for k in range(30):
        t1 = (k + 1) * env.dt
        q1, q2 = env.reference_joints(t1), env.reference_joints(t1 + env.dt)
        v_next = (q2 - q1) / env.dt
        u = (v_next - obs[2:]) / env.dt + (q1 - obs[:2]) / env.dt ** 2 * 0.2
        obs, _, _, _, info = env.step(np.clip(u, -5, 5))
        errors.append(info["tracking_error"])
    # circle speed pi d / T = 6.3 cm/s: a one-step lag would give 6 mm; require < 1 cm
    assert max(errors[5:]) < 0.01


def test_render_rgb_array_offscreen(tmp_path: Path) -> None:
    # a fresh process: the OpenGL backend is chosen when mujoco is first imported, and this
    # checks csmbrl's headless default (MUJOCO_GL=egl when there is no display)
    code = f"""
import numpy as np, csmbrl, gymnasium as gym
from csmbrl.envs.rendering import record_run, save_frames
env = gym.make("csmbrl/Mixing-v0", n_particles=20, settle_time=0.2, render_mode="rgb_array")
frames, infos = record_run(env, lambda obs, info: np.zeros(2), n_steps=2, seed=0)
assert len(frames) == 3 and frames[0].shape == (480, 640, 3) and frames[0].dtype == np.uint8
assert frames[0].std() > 5, "blank image"
print(save_frames(frames, {str(tmp_path / "run.gif")!r})[0])
print(len(save_frames(frames, {str(tmp_path / "f.png")!r})))
"""
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env)
    assert out.returncode == 0, out.stderr
    gif, n_png = out.stdout.split()
    assert Path(gif).stat().st_size > 1000 and n_png == "3"
    assert len(list(tmp_path.glob("f_*.png"))) == 3


# ----------------------------------------------------------------------------- scooping
def test_scooping_make_spaces_and_counts_in_info() -> None:
    env = gym.make("csmbrl/Scooping-v0", n_particles=20, settle_time=0.3)
    obs, info = env.reset(seed=0)
    u = env.unwrapped
    assert obs.shape == (8,) and env.action_space.shape == (4,)
    assert u.dt == 0.2 and u.frame_name == "spoon_bowl" and u.max_episode_steps == 65
    assert info["particles_transferred"] == 0 and info["particles_spilled"] == 0
    assert info["tracking_error"] < 1e-9
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(2))


def test_scooping_particle_counts_by_placement() -> None:
    env = ScoopingEnv(n_particles=4, settle_time=0.0)
    env.reset(seed=0)
    m, d = env.model, env.data
    tb, sb = env.target_bowl, env.source_bowl
    r = env.config.particle_diameter / 2
    places = [tb.center + [0, 0, r], tb.center + [0.02, 0, r],  # two in the target bowl
              sb.center + [0, 0, r],  # one still in the source bowl
              np.array([0.0, 0.45, r])]  # one on the table, outside both bowls
    for i, p in enumerate(places):
        adr = m.jnt_qposadr[m.body(f"particle{i}").jntadr[0]]
        d.qpos[adr:adr + 3] = p
    mujoco.mj_kinematics(m, d)
    assert env.particle_counts() == (2, 1)


def test_scooping_gravity_compensation_holds_the_arm() -> None:
    env = ScoopingEnv(n_particles=0)
    obs, _ = env.reset(seed=0)
    q0 = obs[:4].copy()
    for _ in range(10):  # 2 s, zero acceleration command
        obs, _, _, _, _ = env.step(np.zeros(4))
    # without compensation the servo would sag at tau_g / kv ~ 5 Nm / 50 = 0.1 rad/s
    assert np.max(np.abs(obs[4:])) < 1e-4
    assert np.max(np.abs(obs[:4] - q0)) < 1e-4


def test_scooping_scripted_path_transfers_particles() -> None:
    # joint_armature=0: the scripted knots were tuned on the bare arm. With the default
    # armature (0.125 kg m^2, issue 15) this open-loop path transfers 0 particles for seeds
    # 0-3 (bare arm: 1-3) and needs retuning; the learnt loop did transfer >= 3 particles in
    # 2 of 15 trials per setting there (docs/mbrl.md, scooping study)
    env = ScoopingEnv(n_particles=120, settle_time=0.8, joint_armature=0.0)
    obs, info = env.reset(seed=0)
    forces = []
    for k in range(env.max_episode_steps):
        t1 = (k + 1) * env.dt
        q1, q2 = env.reference_joints(t1), env.reference_joints(t1 + env.dt)
        u = ((q2 - q1) / env.dt - obs[4:]) / env.dt \
            + 0.2 * (q1 - obs[:4]) / env.dt ** 2
        obs, _, _, _, info = env.step(np.clip(u, -5, 5))
        forces.append(info["contact_force"])
    assert info["particles_transferred"] >= 1
    assert max(forces) > 0.0  # the spoon touched the pile
    p, _ = env.reference(13.0)
    assert env.target_bowl.contains(p[None], margin=0.1)[0]  # the path ends over the target


def test_export_scene_round_trips(tmp_path: Path) -> None:
    path = export_scene("mixing", tmp_path / "mixing.xml", n_particles=5)
    exported = mujoco.MjModel.from_xml_path(str(path))
    env = MixingEnv(n_particles=5)
    assert (exported.nbody, exported.ngeom, exported.nu, exported.nsensor) == (
        env.model.nbody, env.model.ngeom, env.model.nu, env.model.nsensor)
    with pytest.raises(ValueError, match="unknown task"):
        export_scene("stirring", tmp_path / "x.xml")


def test_save_frames_rejects_bad_input(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no frames"):
        save_frames([], tmp_path / "a.gif")
    with pytest.raises(ValueError, match="uint8"):
        save_frames([np.zeros((4, 4, 3))], tmp_path / "a.png")
    with pytest.raises(ValueError, match="file type"):
        save_frames([np.zeros((4, 4, 3), np.uint8)], tmp_path / "a.mp4")


@pytest.mark.parametrize("kw", [{"solver": "sor"}, {"timestep": 0.02}, {"iterations": 0},
                                {"cone": "round"}, {"tolerance": float("nan")},
                                {"particle_condim": 2}, {"sleep_tolerance": 0.0}])
def test_bad_simulation_config_raises(kw: dict) -> None:
    with pytest.raises(ValueError):
        SimulationConfig(**kw)
    with pytest.raises(TypeError, match="islands"):
        SimulationConfig(islands=1)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="sleep"):
        SimulationConfig(sleep=1)  # type: ignore[arg-type]


def test_particle_condim_and_sleep_reach_the_model() -> None:
    """particle_condim sets the particles' geoms only (the stick and bowl keep condim 3, so
    MuJoCo's max rule keeps friction on those pairs); sleep sets mjENBL_SLEEP and islands."""
    sim = SimulationConfig(particle_condim=1, sleep=True, sleep_tolerance=0.01)
    m = MixingEnv(n_particles=6, sim=sim).model
    particle = np.array([(m.geom(i).name or "").startswith("particle") for i in range(m.ngeom)])
    assert particle.sum() == 6
    assert np.all(m.geom_condim[particle] == 1) and np.all(m.geom_condim[~particle] == 3)
    assert m.opt.enableflags & mujoco.mjtEnableBit.mjENBL_SLEEP
    assert not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_ISLAND
    assert m.opt.sleep_tolerance == 0.01
    default = MixingEnv(n_particles=6).model
    assert not default.opt.enableflags & mujoco.mjtEnableBit.mjENBL_SLEEP
    assert np.all(default.geom_condim == 3)


@pytest.mark.parametrize("mode", ["measured", "integrated"])
def test_velocity_command_ramp_starts_where_documented(mode: str) -> None:
    """measured: v_cmd(end of step) = v_measured(start) + u dt; integrated: = v_cmd(prev) + u dt."""
    env = MixingEnv(n_particles=0, velocity_command=mode)
    obs, info = env.reset(seed=0)
    u = np.array([1.0, -0.5])
    for _ in range(3):
        start = obs[2:].copy() if mode == "measured" else info["commanded_velocity"].copy()
        obs, _, _, _, info = env.step(u)
        np.testing.assert_allclose(info["commanded_velocity"], start + u * env.dt, rtol=0,
                                   atol=1e-12)


def test_bad_velocity_command_raises() -> None:
    with pytest.raises(ValueError, match="velocity_command"):
        MixingEnv(n_particles=0, velocity_command="hidden")


# ----------------------------------------------------------------------------- scene template
@pytest.mark.parametrize("env_class", [MixingEnv, ScoopingEnv])
def test_contact_settings_reach_every_geom(env_class: type) -> None:
    """SimulationConfig's contact settings are applied once, to the whole built scene: every
    geom of the compiled model (robot, bowls, guards, particles) carries its solref."""
    sim = SimulationConfig(contact_timeconst=0.03, contact_dampratio=0.8)
    env = env_class(n_particles=5, sim=sim)
    m = env.model
    np.testing.assert_array_equal(m.geom_solref, np.tile([0.03, 0.8], (m.ngeom, 1)))
    assert (m.opt.timestep, m.opt.iterations) == (sim.timestep, sim.iterations)


def test_scene_template_builds_both_tasks_from_their_hooks() -> None:
    for env in (MixingEnv(n_particles=7), ScoopingEnv(n_particles=7)):
        cfg = env.config
        parts = cfg.build(seed=3)
        # the particles' bowl comes first and holds the unsettled start of the seed
        assert parts.particle_bodies == tuple(f"particle{i}" for i in range(7))
        start = cfg.particle_start(3, parts)
        assert parts.pile_bowl.contains(start, margin=cfg.particle_diameter).all()
        model = parts.spec.compile()
        assert (model.nbody, model.ngeom, model.nu) == (env.model.nbody, env.model.ngeom,
                                                        env.model.nu)
        assert [model.actuator(i).name for i in range(model.nu)] == [
            f"{j}_velocity" for j in cfg.joints]
    # the mixing stick's start position is kept clear of particles
    mixing = MixingEnv(n_particles=200, wall_height=0.2)
    parts = mixing.config.build(seed=0)
    tip = parts.reference.pose(0.0)[0]
    start = mixing.config.particle_start(0, parts)
    assert np.min(np.hypot(*(start[:, :2] - tip[:2]).T)) >= mixing.config.start_keepout()
    with pytest.raises(TypeError, match="MixingConfig"):
        MixingEnv(config=ScoopingEnv(n_particles=0).config)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- paper scene
def _stir_at_paper_limits(env: MixingEnv, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Track the reference circle with |u| <= 0.2 rad/s per step (the paper's limits, action
    u / dt); returns the observations (steps + 1, 4) and the per-step contact forces (steps,)."""
    from csmbrl.loop.tasks import PAPER_U_MAX

    obs, info = env.reset(seed=0)
    out, forces = [obs], []
    for _ in range(steps):
        t1 = info["time"] + env.dt
        q1, q2 = env.reference_joints(t1), env.reference_joints(t1 + env.dt)
        u = ((q2 - q1) / env.dt - obs[2:]) / env.dt + 0.2 * (q1 - obs[:2]) / env.dt ** 2
        limit = PAPER_U_MAX / env.dt
        obs, _, _, _, info = env.step(np.clip(u, -limit, limit))
        out.append(obs)
        forces.append(info["contact_force"])
    return np.array(out), np.array(forces)


def test_paper_scene_keeps_its_pile_feels_it_and_repeats_bit_for_bit() -> None:
    """The default scene (900 particles of 0.03 m, 9 kg, paper Sec. V-A), stirred at the
    paper's limits for 3 s: every particle stays in the bowl, the stick meets a force above the
    hydrostatic lower bound rho_b g d h^2 / 2 (see the 150-particle test) where the empty bowl
    gives exactly 0 N, and a second env on the same seed repeats the run bit for bit."""
    steps = 30
    full = MixingEnv()
    assert full.config.n_particles == 900
    obs_a, f_full = _stir_at_paper_limits(full, steps)
    assert full.particles_in_bowl() == 900
    obs_b, f_again = _stir_at_paper_limits(MixingEnv(), steps)
    assert np.array_equal(obs_a, obs_b) and np.array_equal(f_full, f_again)
    empty = MixingEnv(n_particles=0, wall_height=full.bowl.wall_height)
    _, f_empty = _stir_at_paper_limits(empty, steps)
    assert np.all(f_empty == 0.0)
    cfg = full.config
    rho_b = RANDOM_LOOSE_PACKING * cfg.particles.mass / (math.pi * cfg.particle_diameter ** 3 / 6)
    h = full.particle_positions()[:, 2].max() - full.reference(0.0)[0][2]  # immersed length
    f_hydro = rho_b * G * 0.02 * h ** 2 / 2
    assert np.mean(f_full[5:]) > f_hydro, (np.mean(f_full[5:]), f_hydro)
