"""Algorithm 1 end to end: it learns, it plans one step ahead from f_d, it retrains on all
samples, its limits follow the setting, and a resumed run equals an uninterrupted one."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import casadi as ca
import gymnasium as gym
import numpy as np
import pytest

from csmbrl.control.limits import control_limits
from csmbrl.loop.config import DEFAULT_LN_ALPHA, LimitsSettings
from csmbrl.loop.controller import ContactSafeController
from csmbrl.loop.mbrl import MBRLConfig, run_mbrl
from csmbrl.loop.results import STEP_FIELDS, TIMING_FIELDS, load_trials, read_json
from csmbrl.loop.tasks import StepMetrics, Task, gym_task, make_task
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.layout import StateLayout
from csmbrl.provenance import environment

# ---------------------------------------------------------------- a task on gymnasium's Pendulum


def _pendulum_reference(env: gym.Env, t: float) -> np.ndarray:
    return np.array([math.pi + 0.3 * math.sin(2 * math.pi * t / 3.0)])  # swing around hanging


def _pendulum_observe(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.array([math.atan2(obs[1], obs[0])]), np.array([obs[2]])


def _pendulum_metrics(obs: np.ndarray, info: Mapping[str, Any], ref: np.ndarray) -> StepMetrics:
    theta = math.atan2(obs[1], obs[0])
    err = abs(math.remainder(theta - float(ref[0]), 2 * math.pi))
    return StepMetrics(err, 0.0, np.array([math.sin(theta), math.cos(theta), 0.0]),
                       np.array([math.sin(ref[0]), math.cos(ref[0]), 0.0]))


class HangingStart(gym.Wrapper):
    """Pendulum-v1 reset near the hanging position (theta = pi +- 0.2 rad, at rest), so every
    trial starts from a comparable state."""

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(**kwargs)
        theta = math.pi + self.unwrapped.np_random.uniform(-0.2, 0.2)
        self.unwrapped.state = np.array([theta, 0.0])  # type: ignore[attr-defined]
        return np.array([math.cos(theta), math.sin(theta), 0.0], dtype=np.float32), {}


def pendulum_task() -> Task:
    s = ca.SX.sym("s", 6)
    ref = ca.SX.sym("ref", 1)
    loss = ca.Function("l", [s, ref], [1 - (s[1] * ca.cos(ref) + s[0] * ca.sin(ref))])
    return gym_task("Pendulum-v1", loss, _pendulum_reference, _pendulum_observe,
                    _pendulum_metrics, name="pendulum", wrapper=HangingStart)


# the paper's limits (||Sigma_p||_2, ln alpha 6): the checks below rebuild them from the logs
PEND = MBRLConfig(n_trials=3, n_steps=40, n_features=20, seed=3, gamma_t=0.25, measure="paper",
                  ln_alpha_s=6.0, ln_alpha_t=6.0)


@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, os.PathLike[str]]:
    out = tmp_path_factory.mktemp("pend")
    return run_mbrl(pendulum_task(), PEND, out_dir=out), out


@pytest.mark.slow
def test_learns_on_pendulum(pendulum_run: tuple[Any, os.PathLike[str]]) -> None:
    result, _ = pendulum_run
    err = [t["tracking_error_m"] for t in result.trials]
    assert err[-1] < err[0]
    # the model's one-step prediction error of the state mean falls as samples accumulate
    D = 3
    pred = [np.mean(np.linalg.norm(lg["predicted_next"][:, :D] - lg["observed_next"][:, :D],
                                   axis=1)) for lg in result.logs]
    assert pred[-1] < pred[0]


@pytest.mark.slow
def test_one_step_ahead_plan_and_retraining(pendulum_run: tuple[Any, os.PathLike[str]]) -> None:
    result, out = pendulum_run
    logs = load_trials(out)
    assert [lg.trial for lg in logs] == [0, 1, 2]
    layout = StateLayout(1)
    limits = PEND.limits_config(-2.0, 2.0)
    for n, log in enumerate(logs):
        assert set(STEP_FIELDS) <= set(log.arrays)
        # the model of trial n: a fresh fit on all samples of trials < n (prior for n = 0)
        model = DynamicsModel(layout, n_features=PEND.n_features, seed=PEND.seed,
                              include_noise=PEND.variance == "latent+noise")
        if n:
            prev = logs[:n]
            model.fit(np.vstack([p["state"][:, :3] for p in prev]),
                      np.vstack([p["control"] for p in prev]),
                      np.vstack([p["observed_next"][:, :3] for p in prev]))
        # s_hat_{j+1} = f_d(s_j, u_j) (Eq. 9), and observed states carry variance 0
        np.testing.assert_allclose(model.predict(log["state"], log["control"]),
                                   log["predicted_next"], rtol=1e-9, atol=1e-12)
        assert np.all(log["state"][:, 3:] == 0) and np.all(log["observed_next"][:, 3:] == 0)
        np.testing.assert_array_equal(log["state"][1:], log["observed_next"][:-1])
        # u_j was planned from s_hat_j (u_0 from the observed s_1) within the limits there
        plan_states = np.vstack([log["state"][:1], log["predicted_next"][:-1]])
        for j, s_plan in enumerate(plan_states):
            lim = control_limits(layout, limits, s_plan, 0.0)
            np.testing.assert_allclose([log["u_min"][j], log["u_max"][j]],
                                       [lim.u_min, lim.u_max], rtol=1e-9, atol=1e-12)
            assert lim.contains(log["control"][j], tol=1e-9)
        status = set(log["solver_status"].tolist())
        assert (status == {"random"}) == (n == 0)  # untrained model: random controls only


@pytest.mark.slow
def test_controller_gives_the_loops_exact_controls(
        pendulum_run: tuple[Any, os.PathLike[str]]) -> None:
    # the loop's controls replayed by a ContactSafeController fed the logged states: the
    # untrained trial's random controls (trial rng SeedSequence([seed, n]) after the env seed)
    # and the first trained trial's pMPC controls, one step ahead from s_hat_{j+1}
    _, out = pendulum_run
    logs = load_trials(out)
    task = pendulum_task()
    H = PEND.pmpc.horizon
    for n in (0, 1):
        log = logs[n]
        model = DynamicsModel(StateLayout(1), seed=PEND.seed, config=PEND.model)
        if n:
            model.fit(logs[0]["state"][:, :3], logs[0]["control"], logs[0]["observed_next"][:, :3])
        ctrl = ContactSafeController.for_task(task, PEND, model)
        ctrl.reset()
        rng = np.random.default_rng(np.random.SeedSequence([PEND.seed, n]))
        rng.integers(2**31 - 1)  # the env's reset seed is the trial's first draw

        def refs(step: int, trained: bool = bool(n)) -> np.ndarray | None:
            return np.vstack([_pendulum_reference(None, (step + k + 1) * task.dt)  # type: ignore
                              for k in range(H)]) if trained else None

        n_before = n * PEND.n_steps  # samples of the earlier trials
        step = ctrl.act(log["state"][0], refs(0), n_samples=n_before, rng=rng)
        for j in range(log.n_steps):
            np.testing.assert_array_equal(step.control, log["control"][j], err_msg=f"{n}, {j}")
            np.testing.assert_array_equal([step.Ks, step.sigma_p_norm],
                                          [log["Ks"][j], log["sigma_p_norm"][j]])
            assert step.solver_status == log["solver_status"][j]
            if j + 1 == log.n_steps:
                break
            s_hat, step = ctrl.plan_ahead(log["state"][j], log["control"][j], refs(j + 1),
                                          n_samples=n_before + j + 1, rng=rng)
            np.testing.assert_array_equal(s_hat, log["predicted_next"][j])


@pytest.mark.slow
def test_resume_after_interrupt_equals_uninterrupted(
    pendulum_run: tuple[Any, os.PathLike[str]], tmp_path: os.PathLike[str]
) -> None:
    _, full = pendulum_run
    task = pendulum_task()
    steps_before_kill = PEND.n_steps + 17  # dies in the middle of trial 2

    class Killed(Exception):
        pass

    def dying_env(n_steps: int) -> gym.Env:
        env = task.make_env(n_steps)
        calls = {"n": 0}
        step = env.step

        def counted(action: np.ndarray) -> Any:
            calls["n"] += 1
            if calls["n"] > steps_before_kill:
                raise Killed
            return step(action)

        env.step = counted  # type: ignore[method-assign]
        return env

    with pytest.raises(Killed):
        run_mbrl(replace(task, make_env=dying_env), PEND, out_dir=tmp_path)
    assert [lg.trial for lg in load_trials(tmp_path)] == [0]
    run_mbrl(task, PEND, out_dir=tmp_path, resume=True)
    # each session that ran trials is recorded, beside the config (not part of it)
    sessions = read_json(Path(tmp_path) / "environment.json")["sessions"]
    assert [s["first_trial"] for s in sessions] == [0, 1]
    assert all(s["environment"] == environment() for s in sessions)
    run_mbrl(task, PEND, out_dir=tmp_path, resume=True)  # finished: writes nothing, adds none
    assert read_json(Path(tmp_path) / "environment.json")["sessions"] == sessions
    for a, b in zip(load_trials(full), load_trials(tmp_path), strict=True):
        for name in STEP_FIELDS:
            if name not in TIMING_FIELDS:  # timings, the only non-deterministic fields
                np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    with pytest.raises(ValueError, match="differs"):
        run_mbrl(task, replace(PEND, seed=4), out_dir=tmp_path, resume=True)


def test_settings_give_the_paper_limits() -> None:
    b1 = MBRLConfig(setting="baseline-1").limits_config(-0.2, 0.2)
    assert b1.mode == "unsafe" and b1.alpha_s == b1.alpha_t == 0.0
    b2 = MBRLConfig(setting="baseline-2").limits_config(-0.2, 0.2)  # the run default's alpha
    assert b2.mode == "global" and b2.alpha_s == pytest.approx(math.exp(DEFAULT_LN_ALPHA),
                                                               rel=1e-15)
    b2 = MBRLConfig(limits=LimitsSettings.paper(setting="baseline-2")).limits_config(-0.2, 0.2)
    assert b2.mode == "global" and b2.alpha_s == pytest.approx(math.exp(6.0), rel=1e-15)
    off = MBRLConfig(ln_alpha_s=None, ln_alpha_t=9.0).limits_config(-0.2, 0.2)
    assert off.mode == "model" and off.alpha_s == 0.0
    assert off.alpha_t == pytest.approx(math.exp(9.0), rel=1e-15)
    assert off.beta_s == 0.3 and off.gamma_t == 0.2  # paper Sec. V
    for bad in ({"setting": "safe"}, {"n_trials": 0}, {"ln_alpha_s": math.inf},
                {"beta_s": 0.0}, {"targets": "x"}, {"seed": -1}, {"variance": "noise"}):
        with pytest.raises(ValueError):
            MBRLConfig(**bad)


@pytest.mark.slow
def test_baseline2_scales_with_sample_count(tmp_path: os.PathLike[str]) -> None:
    cfg = PEND.override({"n_trials": 2, "n_steps": 15, "setting": "baseline-2",
                         "ln_alpha_s": 2.0, "ln_alpha_t": 2.0})
    logs = run_mbrl(pendulum_task(), cfg, out_dir=tmp_path).logs
    for n, log in enumerate(logs):
        N = np.maximum(n * cfg.n_steps + np.arange(cfg.n_steps), 1)  # samples before u_j
        beta = cfg.limits.beta_s
        ks = (1 - beta) * np.exp(-math.exp(2.0) / N) + beta  # Eq. 14, r = 1/N
        np.testing.assert_allclose(log["Ks"], ks, rtol=1e-12)


@pytest.mark.slow
def test_latent_plus_noise_variance_in_the_loop(tmp_path: os.PathLike[str]) -> None:
    # variance="latent+noise" (the default): the loop's f_d predicts var f + sigma_n^2 (Eq. 1),
    # the model of trial 2 being the one fitted on trial 1's samples; "latent" (the paper's
    # literal Eq. 6) predicts var f
    assert MBRLConfig().variance == "latent+noise"
    cfg = replace(PEND, n_trials=2, n_steps=15, variance="latent+noise")
    logs = run_mbrl(pendulum_task(), cfg, out_dir=tmp_path).logs
    first = logs[0]
    args = (first["state"][:, :3], first["control"], first["observed_next"][:, :3])
    noisy = DynamicsModel(StateLayout(1), n_features=cfg.model.n_features, seed=cfg.seed,
                          include_noise=True).fit(*args)
    latent = DynamicsModel(StateLayout(1), n_features=cfg.model.n_features,
                           seed=cfg.seed, include_noise=False).fit(*args)
    s, u = logs[1]["state"], logs[1]["control"]
    np.testing.assert_allclose(noisy.predict(s, u), logs[1]["predicted_next"], rtol=1e-9,
                               atol=1e-12)
    # from an observed state (variance 0) the two differ by sigma_n^2 in the variance only
    diff = logs[1]["predicted_next"] - latent.predict(s, u)
    np.testing.assert_allclose(diff[:, :3], 0.0, atol=1e-12)
    np.testing.assert_allclose(diff[:, 3:], np.broadcast_to(noisy.model.noise_var_, (15, 3)),
                               rtol=1e-9, atol=1e-15)


def test_bad_run_arguments_raise(tmp_path: os.PathLike[str]) -> None:
    with pytest.raises(TypeError, match="Task"):
        run_mbrl("pendulum", PEND)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="out_dir"):
        run_mbrl(pendulum_task(), PEND, resume=True)
    with pytest.raises(ValueError, match="unknown task"):
        make_task("stirring")
    task = pendulum_task()
    with pytest.raises(ValueError, match="exceed the action space"):
        run_mbrl(replace(task, u_min=-3.0, u_max=3.0), PEND)


def test_controller_passes_its_models_prior_to_the_limits() -> None:
    """Measure "prior": Sigma_p^0 = the current model's prior_variance()[pos], for the random
    controls of the untrained model and for every solve after a refit."""
    from csmbrl.control.limits import LimitsConfig

    lay = StateLayout(1)
    s_sym, ref = ca.SX.sym("s", 6), ca.SX.sym("ref", 1)
    loss = ca.Function("l", [s_sym, ref], [1 - (s_sym[1] * ca.cos(ref) + s_sym[0] * ca.sin(ref))])
    cfg = LimitsConfig(alpha_s=2.0, alpha_t=3.0, gamma_t=0.2, measure="prior")
    model = DynamicsModel(lay, n_features=6, seed=0, prior_signal_var=0.4)
    ctrl = ContactSafeController(model, loss, cfg)
    np.testing.assert_array_equal(ctrl.var_ref, [0.4, 0.4])
    rng = np.random.default_rng(0)
    s = ctrl.state(np.array([0.3]), np.array([0.5]))
    step = ctrl.act(s, rng=rng)
    assert step.Ks == 1.0 and step.solver_status == "random"  # measured: r = 0
    s_hat, step = ctrl.plan_ahead(s, step.control, rng=rng)
    # one step of the untrained model: r = 1 (up to round-off), Ks = (1 - b) e^{-alpha_s} + b
    assert step.Ks == pytest.approx(0.7 * math.exp(-2.0) + 0.3, abs=1e-13)
    assert step.solver_status == "random" and np.all(step.u_min <= step.control)
    assert np.all(step.control <= step.u_max)
    assert ctrl.limits_at(s_hat).Ks == step.Ks
    # after a refit: the trained model's prior, in every solve
    th, v, u = rng.uniform(-1, 1, (120, 1)), rng.uniform(-1, 1, (120, 1)), rng.uniform(
        -0.2, 0.2, (120, 1))
    v1 = v + u - 0.05 * np.sin(th)
    trained = DynamicsModel(lay, n_features=6, seed=0).fit(
        lay.from_angles(th, v), u, lay.from_angles(th + 0.1 * v1, v1))
    ctrl.set_model(trained)
    var_ref = trained.prior_variance()[lay.pos]
    np.testing.assert_array_equal(ctrl.var_ref, var_ref)
    refs = np.full((ctrl.horizon, 1), 0.5)
    step = ctrl.act(s_hat, refs)
    lim = control_limits(lay, cfg, s_hat, var_ref=var_ref)
    assert step.result is not None and step.Ks == lim.Ks and lim.contains(step.control)
    assert step.result.Ks[0] == pytest.approx(lim.Ks, abs=1e-14)  # the solve's var_ref too
