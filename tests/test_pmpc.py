"""pMPC (Eq. 10) with the limits of Eqs. 11-14: references, solvers, safety of the output."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from csmbrl.control.acceptance import filter_acceptable
from csmbrl.control.codegen import cache_dir
from csmbrl.control.limits import LimitsConfig, control_limits
from csmbrl.control.pmpc import PMPC, PMPCConfig
from csmbrl.control.solvers import available_solvers, solver_options
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.layout import StateLayout
from csmbrl.model.moments import MomentParams

LAYOUT = StateLayout(2)
D, U = LAYOUT.D, LAYOUT.U
M = 8  # small feature count: the same graphs as M = 65, fast to solve in tests
L1, L2 = 0.35, 0.3


def _transitions(seed: int, n: int = 150) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A damped double integrator per joint at dt = 0.1 s (velocity-controlled arm)."""
    rng = np.random.default_rng(seed)
    th, v = rng.uniform(-1, 1, (n, 2)), rng.uniform(-0.5, 0.5, (n, 2))
    u = rng.uniform(-0.2, 0.2, (n, 2))
    v1 = 0.95 * v + 0.1 * u
    return LAYOUT.from_angles(th, v), u, LAYOUT.from_angles(th + 0.1 * v1, v1)


def _planar_loss() -> ca.Function:
    """||p_ref - p_ee||^2 of a planar two-link arm, joint angles by atan2 (a test-only loss)."""
    s, ref = ca.SX.sym("s", 2 * D), ca.SX.sym("ref", 2)
    q = ca.atan2(s[0:2], s[2:4])
    p = ca.vertcat(L1 * ca.cos(q[0]) + L2 * ca.cos(q[0] + q[1]),
                   L1 * ca.sin(q[0]) + L2 * ca.sin(q[0] + q[1]))
    return ca.Function("l", [s, ref], [ca.sumsqr(p - ref)], ["s", "ref"], ["l"])


@pytest.fixture(scope="module")
def model() -> DynamicsModel:
    return DynamicsModel(LAYOUT, n_features=M, seed=0).fit(*_transitions(0))


@pytest.fixture(scope="module")
def loss() -> ca.Function:
    return _planar_loss()


def _s0(theta=(0.2, 0.5), v=(0.1, -0.2), var=1e-3) -> np.ndarray:
    return np.concatenate([LAYOUT.from_angles(np.array(theta), np.array(v)), np.full(D, var)])


REFS = np.array([[0.45, 0.35]] * 3)


def _known_theta(layout: StateLayout, n_features: int, gain: float = 0.5,
                 var_growth: float = 0.02, frequency: float = 1.0) -> np.ndarray:
    """theta (P,) of a hand-set LGM-FF model (no fit: the same numbers under every numpy, scipy
    and casadi) whose f_d is known in closed form. Per joint j, one frequency reads u_j alone
    (no state input, so the state's variance does not enter the moments):

        sin_j += gain sin(frequency u_j),   v_j += sin(u_j),   every other mean entry kept,
        var(sin_j) += var_growth sin(frequency u_j)^2,   every other variance kept

    (the weight variance var_growth M on that sine feature: Gamma = w w' + it). The pMPC on it
    is built by ``PMPC.from_model`` from an untrained DynamicsModel of the same M, whose f_d
    graph takes any theta of its shape."""
    D, U = layout.D, layout.U
    M = n_features
    W, b = np.zeros((D, M, D + U)), np.zeros((D, M))
    w, Gamma = np.zeros((D, 2 * M)), np.zeros((D, 2 * M, 2 * M))
    sin_rows, vel_rows = np.arange(D)[layout.sin], np.arange(D)[layout.vel]
    for j in range(U):
        for i, freq, amplitude, var in ((sin_rows[j], frequency, gain, var_growth),
                                         (vel_rows[j], 1.0, 1.0, 0.0)):
            W[i, 0, D + j] = freq  # feature 0 of output i: cos / sin(freq u_j) / sqrt(M)
            w[i, M] = amplitude * np.sqrt(M)
            Gamma[i] = np.outer(w[i], w[i])
            Gamma[i, M, M] += var * M
    params = MomentParams(W=W, b=b, w=w, Gamma=Gamma, y_mean=np.zeros(D))
    return np.concatenate([params.pack(), np.zeros(D)])  # sigma_n^2 = 0


def _known_step(layout: StateLayout, s: np.ndarray, u: np.ndarray, gain: float = 0.5,
                var_growth: float = 0.02, frequency: float = 1.0) -> np.ndarray:
    """s_next of ``_known_theta``'s model, in numpy from its closed form."""
    D = layout.D
    out = np.array(s, dtype=float)
    sin_u = np.sin(frequency * u)
    out[layout.sin] += gain * sin_u
    out[layout.vel] += np.sin(u)
    out[D:][layout.sin] += var_growth * sin_u**2
    return out


@pytest.fixture(scope="module")
def known_model() -> DynamicsModel:
    """Untrained: its f_d graph, for the hand-set thetas of ``_known_theta``."""
    return DynamicsModel(LAYOUT, n_features=M, seed=0)


def test_the_hand_set_model_is_its_closed_form(known_model) -> None:
    rng = np.random.default_rng(7)
    for lay, model, kwargs in ((LAYOUT, known_model, {}),
                               (StateLayout(4), DynamicsModel(StateLayout(4), n_features=4),
                                {"gain": 0.1, "var_growth": 0.0, "frequency": 15.0})):
        theta = _known_theta(lay, model.config.n_features, **kwargs)
        f_d = model.fd_function()
        for _ in range(3):
            s = np.concatenate([lay.from_angles(rng.uniform(-1, 1, lay.U),
                                                rng.uniform(-0.5, 0.5, lay.U)),
                                rng.uniform(0.0, 1e-2, lay.D)])
            u = rng.uniform(-0.2, 0.2, lay.U)
            np.testing.assert_allclose(np.asarray(f_d(s, u, theta)).ravel(),
                                       _known_step(lay, s, u, **kwargs), rtol=1e-13, atol=1e-15)


def test_alpha_zero_equals_the_same_nlp_with_simple_bounds(model, loss) -> None:
    cfg = LimitsConfig(alpha_s=0.0, alpha_t=0.0, mode="model")  # limits constant = base
    pm = PMPC.from_model(model, loss, cfg,
                         PMPCConfig(solver="ipopt", tol=1e-10, warm_start=False))
    res = pm.solve(_s0(), REFS, model.parameters())
    # reference: the same cost, plain lbx/ubx bounds on every u_k, no nonlinear constraints
    x = ca.MX.sym("u", 3 * U)
    s, cost = ca.DM(_s0()), 0
    for k in range(3):
        s = model.fd_function()(s, x[k * U:(k + 1) * U], model.parameters())
        cost += loss(s, REFS[k])
    ref = ca.nlpsol("ref", "ipopt", {"x": x, "f": cost},
                    {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-10}})
    sol = ref(x0=0, lbx=-0.2, ubx=0.2)
    assert res.success and ref.stats()["success"]
    # both at KKT tolerance 1e-10; the late controls are the flattest directions of the cost,
    # curvature ~1e-3 there, so their error is ~sqrt(1e-10 / 1e-3) ~ 3e-4 at worst
    assert res.cost == pytest.approx(float(sol["f"]), rel=1e-8, abs=1e-12)
    np.testing.assert_allclose(res.u.ravel(), np.asarray(sol["x"]).ravel(), atol=3e-4)
    np.testing.assert_allclose(res.u0, np.asarray(sol["x"]).ravel()[:U], atol=1e-6)


def test_limits_hold_at_every_planned_step_and_are_reported(model, loss) -> None:
    cfg = LimitsConfig.from_log(6.0, 6.0)
    pm = PMPC.from_model(model, loss, cfg, PMPCConfig(solver="ipopt"))
    s0 = _s0(v=(0.4, -0.4), var=2e-3)
    res = pm.solve(s0, REFS, model.parameters())
    assert res.success, res.status
    for k in range(3):
        lim = control_limits(LAYOUT, cfg, res.states[k])
        np.testing.assert_allclose(res.u_min[k], lim.u_min, atol=1e-12)
        np.testing.assert_allclose(res.u_max[k], lim.u_max, atol=1e-12)
        assert res.Ks[k] == pytest.approx(lim.Ks, abs=1e-12)
        # Ipopt keeps the constraints within its tolerance 1e-6 (constr_viol_tol)
        assert np.all(res.u[k] >= lim.u_min - 1e-6) and np.all(res.u[k] <= lim.u_max + 1e-6)
    # step 1 is exact after the final projection
    assert control_limits(LAYOUT, cfg, s0).contains(res.u0)
    # the limits shrank: predicted variance is large and both joints move
    assert np.all(res.Ks < 1.0) and np.all(res.u_max[:, 0] < 0.2)
    # the states are the f_d rollout of the plan
    s = s0
    for k in range(3):
        s = pm.predict(s, res.u[k], model.parameters())
        np.testing.assert_allclose(res.states[k + 1], s, rtol=1e-12, atol=1e-14)


def test_translation_makes_the_planner_brake(model, loss) -> None:
    cfg = LimitsConfig(alpha_s=0.0, alpha_t=math.exp(10))
    pm = PMPC.from_model(model, loss, cfg)
    # fast motion in a state of high variance: Kt = gamma_t v exceeds u_max for joint 1
    res = pm.solve(_s0(v=(1.5, -1.5), var=0.05), REFS, model.parameters())
    assert res.u0[0] <= 0.2 - 0.2 * 1.5 + 1e-12 < 0.0
    assert res.u0[1] >= -0.2 + 0.2 * 1.5 - 1e-12 > 0.0


# Ipopt with the Gauss-Newton Hessian converges linearly on large residuals (this reference is
# out of reach, cost 0.33): it is compared on a reachable reference below
@pytest.mark.parametrize("solver", [s for s in available_solvers() if s not in ("ipopt",
                                                                                "ipopt-gn")])
def test_solvers_agree_with_ipopt(model, loss, solver: str) -> None:
    cfg = LimitsConfig.from_log(6.0, 6.0)
    states = [_s0(), _s0(theta=(-0.5, 1.2), v=(-0.3, 0.2), var=5e-4)]
    ref = PMPC.from_model(model, loss, cfg,
                          PMPCConfig(solver="ipopt", tol=1e-9, warm_start=False))
    other = PMPC.from_model(model, loss, cfg,
                 PMPCConfig(solver=solver, tol=1e-9, warm_start=False, max_iter=500,
                            max_evaluations=None))
    for s0 in states:
        a = ref.solve(s0, REFS, model.parameters())
        b = other.solve(s0, REFS, model.parameters())
        assert a.success and b.success and b.converged, (a.status, b.status)
        # costs ~5e-2; solvers stopped at KKT tolerance 1e-9 agree to ~1e-9 absolute in cost
        assert b.cost == pytest.approx(a.cost, abs=1e-8)
        np.testing.assert_allclose(b.u0, a.u0, atol=1e-4)


@pytest.mark.parametrize("solver", ["ipopt", "sqp-qrqp"])
def test_theta_free_fd_gives_the_solution_of_the_exact_fd(model, loss, solver: str) -> None:
    cfg = LimitsConfig.from_log(6.0, 6.0)
    opts = PMPCConfig(solver=solver, tol=1e-9, warm_start=False, max_iter=300,
                      max_evaluations=None)
    exact = PMPC(model.fd_function(), loss, cfg, opts)
    free = PMPC.from_model(model, loss, cfg, opts)
    # from_model builds on the theta-free f_d: no structural derivative in theta at all
    assert free.f_d.jacobian().sparsity_out("jac_s_next_theta").nnz() == 0
    assert exact.f_d.jacobian().sparsity_out("jac_s_next_theta").nnz() > 0
    theta = model.parameters()
    for s0 in (_s0(v=(0.4, -0.4), var=2e-3), _s0(theta=(-0.5, 1.2), v=(-0.3, 0.2), var=5e-4)):
        a, b = exact.solve(s0, REFS, theta), free.solve(s0, REFS, theta)
        assert a.success and b.success, (a.status, b.status)
        # the (s, u) derivatives are the same numbers (first and, for Ipopt, second order),
        # so the iterates differ by round-off growth only, as between the build variants
        assert b.iterations == a.iterations
        np.testing.assert_allclose(b.u, a.u, atol=1e-8)
        assert b.cost == pytest.approx(a.cost, abs=1e-12)
    with pytest.raises(TypeError, match="DynamicsModel"):
        PMPC.from_model(model.fd_function(), loss, cfg)  # type: ignore[arg-type]


def test_cost_scale_keeps_the_solution(model, loss) -> None:
    cfg = LimitsConfig.from_log(6.0, 6.0)
    base = dict(solver="sqp-qrqp", tol=1e-9, warm_start=False, max_iter=500)
    plain = PMPC.from_model(model, loss, cfg, PMPCConfig(**base))
    scaled = PMPC.from_model(model, loss, cfg, PMPCConfig(cost_scale=100.0, **base))
    theta = model.parameters()
    for s0 in (_s0(), _s0(theta=(-0.5, 1.2), v=(-0.3, 0.2), var=5e-4)):
        a, b = plain.solve(s0, REFS, theta), scaled.solve(s0, REFS, theta)
        assert a.success and b.success, (a.status, b.status)
        # the reported cost is the unscaled one; both at KKT tolerance 1e-9 (the scaled one
        # at 1e-11 in the unscaled cost), as in test_solvers_agree_with_ipopt
        assert b.cost == pytest.approx(a.cost, abs=1e-8)
        np.testing.assert_allclose(b.u0, a.u0, atol=1e-4)
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="cost_scale"):
            PMPCConfig(cost_scale=bad)


def test_no_registry_solver_asks_for_parameter_sensitivities() -> None:
    # the theta-free f_d has a structurally zero theta Jacobian: lam_p would be silently 0
    for name in available_solvers():
        spec, opts = solver_options(name, max_iter=10, max_cpu_time=1.0, tol=1e-6)
        if spec.plugin == "csmbrl-sqp":
            # csmbrl's SQP is no nlpsol: it evaluates only its (x, p) linearisation, whose
            # derivatives are in x alone (horizon.build_gauss_newton)
            assert "calc_lam_p" not in opts and spec.hessian == "gauss-newton"
        else:
            assert opts["calc_lam_p"] is False, name


@pytest.mark.slow
def test_horizon_one_is_no_worse_than_a_grid_search(model, loss) -> None:
    cfg = LimitsConfig.from_log(6.0, 6.0)
    pm = PMPC.from_model(model, loss, cfg, PMPCConfig(solver="ipopt", horizon=1, tol=1e-10))
    theta = model.parameters()
    fdm, lm = model.fd_function().map(41 * 41), loss.map(41 * 41)
    for s0, ref in ((_s0(), np.array([[0.45, 0.35]])), (_s0(v=(0.5, 0.5)), np.array([[0.6, 0.1]]))):
        res = pm.solve(s0, ref, theta)
        lim = control_limits(LAYOUT, cfg, s0)
        # a 41 x 41 grid over the box (spacing 1/40 of its width), then a 41 x 41 grid over
        # the +-1.5 cells around its best point (spacing 1/533 of the width there, finer than
        # a 121 x 121 grid over the whole box and 5% of its evaluations)
        lo, hi = lim.u_min, lim.u_max
        best = None
        for _ in range(2):
            g1, g2 = (np.linspace(lo[i], hi[i], 41) for i in range(U))
            grid = np.column_stack([a.ravel() for a in np.meshgrid(g1, g2)])
            S1 = np.asarray(fdm(np.tile(s0[:, None], grid.shape[0]), grid.T, theta))
            costs = np.asarray(lm(S1, np.tile(ref.T, grid.shape[0]))).ravel()
            best = costs.min() if best is None else min(best, costs.min())
            cell = 1.5 * (hi - lo) / 40
            centre = grid[np.argmin(costs)]
            lo, hi = np.maximum(centre - cell, lim.u_min), np.minimum(centre + cell, lim.u_max)
        assert res.success
        assert lim.contains(res.u0)
        # Ipopt's complementarity tolerance 1e-10 bounds the duality gap, so the cost is
        # optimal to 2 tol (two bounds can be active)
        assert res.cost <= best + 2e-10


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    angles=st.lists(st.floats(-math.pi, math.pi), min_size=2, max_size=2),
    vel=st.lists(st.floats(-2.0, 2.0), min_size=2, max_size=2),
    log_var=st.floats(-8.0, 0.0),
    model_seed=st.integers(0, 2),
    ln_alpha=st.floats(0.0, 10.0),
    ref=st.lists(st.floats(-0.6, 0.6), min_size=2, max_size=2),
)
def test_returned_control_never_violates_the_limits(models, loss, angles, vel, log_var,
                                                     model_seed, ln_alpha, ref) -> None:
    cfg = LimitsConfig.from_log(ln_alpha, ln_alpha)
    pm = _cached_pmpc(models[0], loss, cfg)
    s0 = _s0(theta=angles, v=vel, var=10.0 ** log_var)
    res = pm.solve(s0, np.tile(ref, (3, 1)), models[model_seed].parameters())
    assert control_limits(LAYOUT, cfg, s0).contains(res.u0)  # exact, no tolerance
    assert res.u.shape == (3, U) and np.all(np.isfinite(res.u0))


_PMPC_CACHE: dict[LimitsConfig, PMPC] = {}


def _cached_pmpc(model: DynamicsModel, loss: ca.Function, cfg: LimitsConfig) -> PMPC:
    if cfg not in _PMPC_CACHE:
        _PMPC_CACHE.clear()
        _PMPC_CACHE[cfg] = PMPC.from_model(model, loss, cfg,
                                           PMPCConfig(solver="sqp-qrqp", max_iter=30))
    return _PMPC_CACHE[cfg]


@pytest.fixture(scope="module")
def models() -> list[DynamicsModel]:
    return [DynamicsModel(LAYOUT, n_features=M, seed=0).fit(*_transitions(seed, 60 + 40 * seed))
            for seed in range(3)]


def test_retraining_changes_values_not_the_graph(models, loss) -> None:
    cfg = LimitsConfig()
    pm = PMPC.from_model(models[0], loss, cfg, PMPCConfig(warm_start=False))
    solver = pm.solver
    a = pm.solve(_s0(), REFS, models[1].parameters())
    b = pm.solve(_s0(), REFS, models[2].parameters())
    assert pm.solver is solver
    fresh = PMPC.from_model(models[0], loss, cfg, PMPCConfig(warm_start=False))
    c = fresh.solve(_s0(), REFS, models[2].parameters())
    assert b.cost == pytest.approx(c.cost, rel=1e-12) and abs(a.cost - b.cost) > 1e-6
    np.testing.assert_allclose(b.u, c.u, atol=1e-12)


@pytest.mark.parametrize("solver", ["sqp-gn", "ipopt-gn"])
def test_weights_changed_in_place_are_seen_by_the_next_call(models, loss, solver) -> None:
    # the pMPC compares the weights once per solve and keeps a copy: an array the caller
    # overwrites between calls is a new model, for solve and for predict alike
    cfg = LimitsConfig()
    opts = PMPCConfig(solver=solver, warm_start=False)
    pm = PMPC.from_model(models[0], loss, cfg, opts)
    theta = np.array(models[1].parameters())
    s0, u = _s0(), np.array([0.1, -0.05])
    pm.solve(s0, REFS, theta)
    theta[:] = models[2].parameters()
    fresh = PMPC.from_model(models[0], loss, cfg, opts)
    np.testing.assert_array_equal(pm.predict(s0, u, theta),
                                  fresh.predict(s0, u, models[2].parameters()))
    assert np.abs(pm.predict(s0, u, theta) - pm.predict(s0, u, models[1].parameters())).max() \
        > 1e-6
    theta[:] = models[1].parameters()
    a = pm.solve(s0, REFS, theta)
    b = fresh.solve(s0, REFS, models[1].parameters())
    assert a.status == b.status and a.iterations == b.iterations
    np.testing.assert_array_equal(a.u, b.u)
    theta[:] = models[2].parameters()  # after the solve: its trajectory is still its own
    np.testing.assert_array_equal(a.states, b.states)
    assert a.cost == b.cost


def test_warm_start_and_plan_ahead(model, loss) -> None:
    theta = model.parameters()
    pm = PMPC.from_model(model, loss, LimitsConfig(), PMPCConfig(solver="sqp-qrqp"))
    s_t = _s0(var=0.0)  # a measured state has zero variance
    first = pm.solve(s_t, REFS, theta)
    s_next, ahead = pm.plan_ahead(s_t, first.u0, REFS, theta)
    expected = np.asarray(model.fd_function()(s_t, first.u0, theta)).ravel()
    np.testing.assert_allclose(s_next, expected, rtol=1e-14)
    assert ahead.success
    # the problem is non-convex (several local minima): a warm-started local solver must end
    # no worse than its start, the previous plan shifted by one step
    shifted = np.vstack([first.u[1:], first.u[-1:]])
    s, start_cost = s_next, 0.0
    for k in range(3):
        s = pm.predict(s, shifted[k], theta)
        start_cost += float(loss(s, REFS[k]))
    assert ahead.cost <= start_cost + 1e-12
    assert control_limits(LAYOUT, LimitsConfig(), s_next).contains(ahead.u0)


def test_nan_state_brakes_within_beta_scaled_limits(model, loss) -> None:
    cfg = LimitsConfig(beta_s=0.3)
    pm = PMPC.from_model(model, loss, cfg, PMPCConfig(brake_dt=0.1))
    s0 = _s0(v=(0.01, -1.0))
    s0[0] = np.nan
    res = pm.solve(s0, REFS, model.parameters())
    assert res.fallback == "brake" and not res.success and "state" in res.status
    # u = clip(-v / dt, 0.3 * -0.2, 0.3 * 0.2) = clip([-0.1, 10], -0.06, 0.06)
    np.testing.assert_allclose(res.u0, [-0.06, 0.06], rtol=1e-15)
    # a NaN model at a finite state: braking inside the limits evaluated at that state
    s1 = _s0(v=(0.002, 0.0), var=1e-2)
    theta = model.parameters().copy()
    theta[5] = np.nan
    res = pm.solve(s1, REFS, theta)
    lim = control_limits(LAYOUT, cfg, s1)
    assert res.fallback == "brake" and "theta" in res.status and lim.contains(res.u0)
    np.testing.assert_allclose(res.u0, lim.clip(np.array([-0.02, 0.0])), rtol=1e-15)
    s_next, ahead = pm.plan_ahead(_s0(), np.array([np.nan, 0.0]), REFS, model.parameters())
    assert np.all(np.isnan(s_next)) and ahead.fallback == "brake"


def test_iteration_limit_and_failed_solves_fall_back_safely(model, loss) -> None:
    cfg = LimitsConfig.from_log(6.0, 6.0)
    theta = model.parameters()
    pm = PMPC.from_model(model, loss, cfg, PMPCConfig(solver="ipopt", max_iter=1,
                                                      fallback="shifted_plan",
                                                      accept_iterate=False))
    s0 = _s0(v=(0.6, 0.6), var=1e-3)
    lim = control_limits(LAYOUT, cfg, s0)
    res = pm.solve(s0, REFS, theta)
    assert not res.success and res.fallback == "clipped_iterate" and lim.contains(res.u0)
    res2 = pm.solve(s0, REFS, theta)
    assert res2.fallback == "shifted_plan" and lim.contains(res2.u0)
    np.testing.assert_allclose(res2.u[1:], np.vstack([res.u[2:], res.u[2:]]))
    # weights that overflow the features: NaN inside the solver, no previous plan
    bad = theta * 1e200
    pm.reset()
    res3 = pm.solve(s0, REFS, bad)
    assert not res3.success and res3.fallback in ("zero_plan", "clipped_iterate")
    assert lim.contains(res3.u0) and np.all(np.isfinite(res3.u0))


def test_bad_input_raises(model, loss) -> None:
    pm = PMPC(model.fd_function(), loss, LimitsConfig())
    theta = model.parameters()
    with pytest.raises(ValueError, match="s0"):
        pm.solve(np.zeros(6), REFS, theta)
    with pytest.raises(ValueError, match="refs"):
        pm.solve(_s0(), REFS[:2], theta)
    with pytest.raises(ValueError, match="theta"):
        pm.solve(_s0(), REFS, theta[:-1])
    with pytest.raises(ValueError, match="n_inv"):
        pm.solve(_s0(), REFS, theta, n_inv=-1.0)
    with pytest.raises(TypeError):
        PMPC("f_d", loss)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="loss"):
        PMPC(model.fd_function(), ca.Function("l", [ca.SX.sym("s", 3), ca.SX.sym("r", 2)],
                                              [ca.SX(0)]))
    with pytest.raises(ValueError):
        PMPCConfig(horizon=0)
    with pytest.raises(ValueError):
        PMPCConfig(solver="snopt")
    with pytest.raises(ValueError):
        PMPCConfig(variant="GPU")
    with pytest.raises(ValueError):
        PMPCConfig(max_cpu_time=-1.0)
    with pytest.raises(TypeError):
        PMPC(model.fd_function(), loss, PMPCConfig())  # type: ignore[arg-type]


@pytest.mark.slow
def test_compiled_variant_matches_mx_and_is_cached(model, loss, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("CSMBRL_CACHE", str(tmp_path))
    cfg = LimitsConfig.from_log(6.0, 6.0)
    opts = dict(solver="sqp-qrqp", warm_start=False, tol=1e-9, max_iter=300)
    mx = PMPC.from_model(model, loss, cfg, PMPCConfig(**opts))
    cc = PMPC.from_model(model, loss, cfg, PMPCConfig(variant="compiled", **opts))
    libs = sorted(cache_dir().glob("*.so"))
    assert len(libs) == 1
    stamp = libs[0].stat().st_mtime_ns
    again = PMPC.from_model(model, loss, cfg, PMPCConfig(variant="compiled", **opts))
    assert sorted(cache_dir().glob("*.so")) == libs and libs[0].stat().st_mtime_ns == stamp
    theta = model.parameters()
    a, b, c = (p.solve(_s0(), REFS, theta) for p in (mx, cc, again))
    assert a.success and b.success
    # same arithmetic up to compiler reordering: identical iterates to ~1e-12
    np.testing.assert_allclose(b.u, a.u, atol=1e-9)
    np.testing.assert_allclose(c.u, b.u, atol=0)


def test_build_variants_solve_the_same_problem(model, loss) -> None:
    cfg = LimitsConfig.from_log(6.0, 6.0)
    theta = model.parameters()
    base = dict(solver="sqp-qrqp", warm_start=False, tol=1e-9, max_iter=300)
    full = PMPC.from_model(model, loss, cfg, PMPCConfig(prune_last_step=False, **base))
    pruned = PMPC.from_model(model, loss, cfg, PMPCConfig(**base))
    sx = PMPC.from_model(model, loss, cfg, PMPCConfig(variant="SX", **base))
    assert pruned.pruned_last_step and not full.pruned_last_step
    a, b, c = (p.solve(_s0(), REFS, theta) for p in (full, pruned, sx))
    assert a.success and b.success and c.success
    # identical maths, different operation order: iterates agree to round-off growth ~1e-9
    np.testing.assert_allclose(b.u, a.u, atol=1e-8)
    np.testing.assert_allclose(c.u, a.u, atol=1e-8)
    assert b.cost == pytest.approx(a.cost, abs=1e-14)  # both evaluated by the full rollout


def test_a_loss_that_reads_variances_keeps_the_full_last_step(model) -> None:
    s, ref = ca.SX.sym("s", 2 * D), ca.SX.sym("ref", 2)
    risky = ca.Function("l", [s, ref], [ca.sumsqr(s[:2] - ref) + ca.sum1(s[D:D + 2])])
    pm = PMPC.from_model(model, risky, LimitsConfig())
    assert not pm.pruned_last_step


def test_codegen_compiles_caches_and_reports_errors(tmp_path, monkeypatch) -> None:
    from csmbrl.control.codegen import compile_function, compile_source

    monkeypatch.setenv("CSMBRL_CACHE", str(tmp_path))
    x = ca.SX.sym("x", 3)
    f = ca.Function("tiny", [x], [ca.sin(x) * ca.sumsqr(x)], ["x"], ["y"])
    g = compile_function(f)
    xv = np.array([0.3, -1.2, 2.0])
    np.testing.assert_allclose(np.asarray(g(xv)).ravel(), np.asarray(f(xv)).ravel(), rtol=1e-15)
    lib = sorted(tmp_path.glob("tiny_*.so"))
    assert len(lib) == 1
    compile_function(f)  # cache hit: no second library
    assert sorted(tmp_path.glob("tiny_*.so")) == lib
    with pytest.raises(RuntimeError, match="compilation"):
        compile_source("this is not C", "broken")
    with pytest.raises(ValueError, match="identifier"):
        compile_source("int x;", "bad name")


def test_four_joint_arm() -> None:
    lay = StateLayout(4)
    m4 = DynamicsModel(lay, n_features=4, seed=1)  # its f_d graph, with a hand-set theta
    theta = _known_theta(lay, 4)  # sin_j += 0.5 sin(u_j) per step (closed form, no fit)
    s, ref = ca.SX.sym("s", 2 * lay.D), ca.SX.sym("ref", 4)
    l4 = ca.Function("l4", [s, ref], [ca.sumsqr(s[:4] - ref)])
    cfg = LimitsConfig.from_log(6.0, 6.0, u_min=(-0.2, -0.2, -0.1, -0.1), u_max=0.2)
    pm = PMPC.from_model(m4, l4, cfg, PMPCConfig(solver="sqp-qrqp"))
    s0 = np.concatenate([lay.from_angles(np.full(4, 0.3), np.full(4, 0.2)), np.full(12, 1e-3)])
    # the references are the sin entries along u_ref's path, in closed form: sin_j moves by
    # 0.5 sin(u_j) per step, so u_ref is the one plan of cost 0 (|u| <= 0.2 < pi / 2), and it
    # keeps every limit of its own path with a margin, so no limit is active at the optimum
    u_ref = np.array([[0.04, -0.06, 0.03, -0.04], [0.02, 0.04, -0.05, 0.02],
                      [-0.03, 0.05, 0.04, -0.05]])
    refs = np.sin(0.3) + 0.5 * np.cumsum(np.sin(u_ref), axis=0)
    x = s0
    for k in range(3):
        lim_k = pm.limits_at(x)
        assert np.all(u_ref[k] > lim_k.u_min + 0.02) and np.all(u_ref[k] < lim_k.u_max - 0.02)
        x = pm.predict(x, u_ref[k], theta)
    res = pm.solve(s0, refs, theta)
    assert res.success and res.u.shape == (3, 4) and res.states.shape == (4, 24)
    # the known optimum, to the solver's KKT tolerance 1e-6: the cost's Hessian there, 2 J'J,
    # has its smallest eigenvalue at 0.15, so u is within ~1e-5 of u_ref and the cost ~1e-11
    # (measured: 4e-6 and 4e-12, the same under casadi 3.6.7, 3.7.2 and 3.8.2)
    np.testing.assert_allclose(res.u, u_ref, atol=1e-4)
    assert res.cost < 1e-9
    lim = control_limits(lay, cfg, s0)
    assert lim.contains(res.u0) and lim.u_min[2] > -0.1  # per-joint base limits, scaled


def test_global_mode_uses_one_over_n_and_untrained_model_is_solvable(model, loss) -> None:
    cfg = LimitsConfig.from_log(6.0, 6.0, mode="global")
    pm = PMPC.from_model(model, loss, cfg)
    res = pm.solve(_s0(var=0.5), REFS, model.parameters(), n_inv=1 / 300)
    # Ks of every step depends on 1/N only, not on the (large) predicted variances
    np.testing.assert_allclose(res.Ks, 0.7 * math.exp(-math.exp(6) / 300) + 0.3, rtol=1e-12)
    assert res.success
    prior = DynamicsModel(LAYOUT, n_features=M, seed=0)  # untrained: f_d predicts no change
    res = PMPC.from_model(prior, loss, LimitsConfig()).solve(_s0(), REFS, prior.parameters())
    assert res.success and control_limits(LAYOUT, LimitsConfig(), _s0()).contains(res.u0)


def _reachable_refs(model, loss) -> np.ndarray:
    """References the arm reaches: the tip positions of a plan rolled out through the model."""
    s, refs = _s0(v=(0.1, -0.1), var=1e-4), []
    for u in ([0.05, -0.03], [0.02, 0.04], [-0.03, 0.01]):
        s = np.asarray(model.fd_function()(s, u, model.parameters())).ravel()
        q = np.arctan2(s[0:2], s[2:4])
        refs.append([L1 * np.cos(q[0]) + L2 * np.cos(q[0] + q[1]),
                     L1 * np.sin(q[0]) + L2 * np.sin(q[0] + q[1])])
    return np.array(refs)


@pytest.mark.parametrize("solver", ["sqp-gn", "ipopt-gn"])
def test_gauss_newton_solvers_reach_ipopts_point_on_a_reachable_reference(model, loss,
                                                                           solver: str) -> None:
    cfg = LimitsConfig.from_log(6.0, 6.0)
    refs = _reachable_refs(model, loss)
    s0 = _s0(v=(0.1, -0.1), var=1e-4)
    ref = PMPC.from_model(model, loss, cfg, PMPCConfig(solver="ipopt", tol=1e-10,
                                                       warm_start=False))
    gn = PMPC.from_model(model, loss, cfg, PMPCConfig(solver=solver, tol=1e-10,
                                                      warm_start=False, max_evaluations=None))
    a, b = ref.solve(s0, refs, model.parameters()), gn.solve(s0, refs, model.parameters())
    assert a.success and b.success, (a.status, b.status)
    # the references are a rollout of the model, so the optimal cost is 0 (closed form): both
    # get there to ~1e-10 m^2 of squared tip distance (1e-5 m). The plans need not agree: the
    # tip positions depend weakly (dt^2 order) on the controls of their own step, so the
    # zero-cost plans lie in a nearly flat valley, and each solver ends at another point of it
    assert a.cost < 1e-9 and b.cost < 1e-9


def test_failed_solve_brakes_within_the_limits_in_force(model, loss) -> None:
    cfg = LimitsConfig.from_log(6.0, 6.0)
    pm = PMPC.from_model(model, loss, cfg, PMPCConfig(max_iter=1, tol=1e-12, brake_dt=1.0,
                                                      accept_iterate=False))
    s0 = _s0(theta=(-0.5, 1.2), v=(0.15, -0.05), var=5e-4)
    lim = control_limits(LAYOUT, cfg, s0)
    res = pm.solve(s0, REFS, model.parameters())
    assert not res.success and res.fallback == "brake"
    # the default fallback: u0 = clip(-v / dt, limits at s0), here inside them: v -> 0
    np.testing.assert_allclose(res.u0, lim.clip(np.array([-0.15, 0.05])), rtol=1e-14)
    assert lim.contains(res.u0) and np.all(np.sign(res.u0) == -np.sign([0.15, -0.05]))
    # the whole plan brakes to rest: v + sum(u) = 0 once the limits allow it
    np.testing.assert_allclose(np.array([0.15, -0.05]) + res.u.sum(axis=0), 0.0, atol=1e-15)


@pytest.mark.parametrize("solver", ["sqp-gn", "ipopt"])
def test_a_solve_past_its_deadline_falls_back_and_says_so(model, loss, solver: str) -> None:
    cfg = LimitsConfig.from_log(6.0, 6.0)
    # a budget no evaluation fits in: the solve must stop, not overrun its iterations
    pm = PMPC.from_model(model, loss, cfg, PMPCConfig(solver=solver, time_budget_s=1e-7,
                                                      brake_dt=1.0))
    s0 = _s0(theta=(-0.5, 1.2), v=(0.15, -0.05), var=5e-4)
    res = pm.solve(s0, REFS, model.parameters())
    assert not res.success and res.fallback == "brake"
    assert "deadline" in res.status.lower() or "wall" in res.status.lower(), res.status
    assert control_limits(LAYOUT, cfg, s0).contains(res.u0)
    with pytest.raises(ValueError, match="time_budget_s"):
        PMPCConfig(time_budget_s=0.0)
    with pytest.raises(ValueError, match="fallback"):
        PMPCConfig(fallback="coast")


def _plan_cost(pm: PMPC, loss, s0: np.ndarray, u: np.ndarray, theta: np.ndarray,
               refs: np.ndarray = REFS) -> float:
    """sum_k l(s_hat_{k+1}, ref_k) of plan u (H, U) rolled out with pm.predict (Eq. 10)."""
    s, cost = s0, 0.0
    for k in range(u.shape[0]):
        s = pm.predict(s, u[k], theta)
        cost += float(loss(s, refs[k]))
    return cost


def _tip_path(pm: PMPC, s0: np.ndarray, u: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """(H, 2) tip positions of the planar arm at s_hat_2..s_hat_{H+1} along plan u (H, U)."""
    s, tips = s0, []
    for k in range(u.shape[0]):
        s = pm.predict(s, u[k], theta)
        q = np.arctan2(s[0:2], s[2:4])
        tips.append([L1 * np.cos(q[0]) + L2 * np.cos(q[0] + q[1]),
                     L1 * np.sin(q[0]) + L2 * np.sin(q[0] + q[1])])
    return np.array(tips)


#: a plan well inside the limits along its own path (the budget tests' optimum)
U_REF = np.array([[0.08, -0.06], [0.05, 0.04], [-0.03, 0.07]])


# "ipopt-gn" with an iteration cap: the real-time iteration of benchmarks/closed_loop.py's
# ipopt-gn-rti, its iterate checked from the callback's own evaluations
@pytest.mark.parametrize("solver", ["sqp-gn", "ipopt", "ipopt-gn"])
def test_a_solve_stopped_by_its_budget_uses_an_improved_iterate(known_model, loss,
                                                                solver) -> None:
    cfg = LimitsConfig.from_log(6.0, 6.0)
    theta = _known_theta(LAYOUT, M)  # hand-set: the same problem under every dependency version
    s0 = _s0(theta=(-0.5, 1.2), v=(0.15, -0.05), var=5e-4)
    lim = control_limits(LAYOUT, cfg, s0)
    probe = PMPC.from_model(known_model, loss, cfg)
    # the references are the tip path of U_REF, which keeps every limit with a margin: the
    # optimum is U_REF itself, at cost 0, with no limit active (no iterate near one)
    refs = _tip_path(probe, s0, U_REF, theta)
    # the start is U_REF mirrored (every control on the other side of 0), also within every
    # limit: its tips end 3-6 cm off the references, cost 7e-3, far above the optimum's 0
    u_start = -U_REF
    assert _plan_violation(probe, s0, U_REF, theta) == 0.0
    assert _plan_violation(probe, s0, u_start, theta) == 0.0
    c_start = _plan_cost(probe, loss, s0, u_start, theta, refs)
    full = PMPC.from_model(known_model, loss, cfg, PMPCConfig(solver=solver,
                                                              max_evaluations=None, tol=1e-9))
    best = full.solve(s0, refs, theta, u_init=u_start)
    assert best.converged and best.cost < c_start - 1e-3  # the start is far from optimal
    assert best.cost < 1e-6  # the known optimum, cost 0
    # a budget that cannot finish: sqp-gn's second evaluation is its trial's f and g only (no
    # convergence test there); Ipopt and ipopt-gn converge in 5 iterations from this start
    # (the same count under casadi 3.6.7, 3.7.2 and 3.8.2)
    budget = {"max_evaluations": 2} if solver == "sqp-gn" else {"max_iter": 2}
    pm = PMPC.from_model(known_model, loss, cfg, PMPCConfig(solver=solver, **budget))
    res = pm.solve(s0, refs, theta, u_init=u_start)
    assert res.success and not res.converged and res.fallback is None, res.status
    assert res.status == ("Evaluation_Limit" if solver == "sqp-gn"
                          else "Maximum_Iterations_Exceeded")
    # used because it is better than where the solver started, within the limits in force
    assert best.cost - 1e-9 <= res.cost <= c_start
    assert res.cost == pytest.approx(_plan_cost(pm, loss, s0, res.u, theta, refs), rel=1e-12)
    assert lim.contains(res.u0)
    assert np.all(res.u >= res.u_min - 1e-5) and np.all(res.u <= res.u_max + 1e-5)
    # without accept_iterate the same solve gets the fallback
    off = PMPC.from_model(known_model, loss, cfg, PMPCConfig(solver=solver,
                                                             accept_iterate=False, **budget))
    res_off = off.solve(s0, refs, theta, u_init=u_start)
    assert not res_off.success and res_off.fallback == "brake"
    with pytest.raises(ValueError, match="max_evaluations"):
        PMPCConfig(max_evaluations=0)
    with pytest.raises(TypeError, match="accept_iterate"):
        PMPCConfig(accept_iterate=1)


def test_filter_acceptance_of_a_stopped_iterate() -> None:
    """(violation, cost) against the start's, the filter test with Ipopt's margins."""
    # Ipopt's wall-time stops at 900 particles: violation 0 reached from an infeasible warm
    # start at a slightly higher cost (from benchmarks/closed_loop.py problems)
    assert filter_acceptable(0.0, 0.32992, 2.82e-3, 0.32978)
    assert filter_acceptable(0.0, 0.22865, 1.68e-2, 0.22408)
    # neither more feasible nor cheaper: dominated
    assert not filter_acceptable(2.82e-3, 0.32992, 2.82e-3, 0.32978)
    # from a feasible start only the cost counts (no margin to gain on violation 0)
    assert filter_acceptable(0.0, 0.3, 0.0, 0.3)
    assert not filter_acceptable(0.0, 0.3 + 1e-12, 0.0, 0.3)
    # the margins: gamma_theta of the start's violation, gamma_phi of it in cost
    v0, c0 = 1e-2, 1.0
    assert filter_acceptable(v0 * (1 - 1.5e-5), 2.0, v0, c0)
    assert not filter_acceptable(v0 * (1 - 0.5e-5), 2.0, v0, c0)
    assert filter_acceptable(v0, c0 - 1e-8 * v0, v0, c0)
    assert not filter_acceptable(v0, c0 - 0.5e-8 * v0, v0, c0)


def _ipopt_optimum(model, loss) -> tuple[LimitsConfig, np.ndarray, np.ndarray, Any, Any]:
    """(limits config, theta, s0, limits at s0, Ipopt's converged plan) of a tight-limit state
    (var 5e-3) of the test arm: the problem the stopped-Ipopt tests start from."""
    cfg = LimitsConfig.from_log(6.0, 6.0)
    theta = model.parameters()
    s0 = _s0(theta=(0.2, 0.5), v=(0.1, -0.2), var=5e-3)
    lim = control_limits(LAYOUT, cfg, s0)
    best = PMPC.from_model(model, loss, cfg, PMPCConfig(solver="ipopt", tol=1e-9)).solve(
        s0, REFS, theta)
    assert best.converged
    return cfg, theta, s0, lim, best


def test_ipopt_stopped_iterate_more_feasible_than_its_start_is_used(known_model, loss) -> None:
    """A warm start that violates the planned limits of steps 2..H (the optimum's plan scaled
    by 1.2, step 1 projected): Ipopt stopped after 3 iterations is more feasible but costlier
    than it, and is used; after 1 iteration it is less feasible, and the solve brakes."""
    cfg = LimitsConfig.from_log(6.0, 6.0)
    theta = _known_theta(LAYOUT, M)  # hand-set: the same problem under every dependency version
    # tight limits (var 5e-3), and limits that shrink as |u| grows (the variance of sin_j grows
    # by 0.02 sin(u_j)^2 per step); REFS is out of reach in the direction both joints turn, so
    # the optimum has every control on its upper limit and the cost falls beyond them
    s0 = _s0(theta=(0.2, 0.5), v=(0.1, -0.2), var=5e-3)
    lim = control_limits(LAYOUT, cfg, s0)
    best = PMPC.from_model(known_model, loss, cfg, PMPCConfig(solver="ipopt", tol=1e-9)).solve(
        s0, REFS, theta)
    assert best.converged
    np.testing.assert_allclose(best.u, best.u_max, atol=1e-8)
    u_start = np.clip(1.2 * best.u, -0.2, 0.2)
    u_start[0] = lim.clip(u_start[0])

    def planned_violation(u: np.ndarray) -> float:
        return float(np.max(np.maximum(u[1:] - best.u_max[1:], best.u_min[1:] - u[1:])))

    assert planned_violation(u_start) > 1e-2
    # Ipopt's own initialisation (warm_start=False: slacks pushed 1e-2 inside their bounds,
    # mu_init 0.1, whose barrier weighs the limits in): its first step already restores them;
    # 3 iterations do not converge (6 do, under casadi 3.6.7, 3.7.2 and 3.8.2 alike)
    pm = PMPC.from_model(known_model, loss, cfg, PMPCConfig(solver="ipopt", max_iter=3,
                                                            warm_start=False))
    c_start = _plan_cost(pm, loss, s0, u_start, theta)
    assert c_start < best.cost  # beyond the limits: cheaper than the optimum
    res = pm.solve(s0, REFS, theta, u_init=u_start)
    assert res.status == "Maximum_Iterations_Exceeded" and res.fallback is None
    # a cost test alone would brake here: the iterate costs more than the start
    assert res.cost > c_start
    assert planned_violation(res.u) < 0.5 * planned_violation(u_start)
    assert lim.contains(res.u0)
    # the pMPC's warm-start options with u_init (no multipliers: pushed to 1e-9, and the
    # adaptive mu follows to 1e-9): the limits carry no weight in Ipopt's first direction, the
    # cost's own Newton step toward REFS beyond them; the slacks absorb it and the fraction-to-
    # the-boundary rule there lets ~2 % of it through: cheaper, but less feasible than the start
    one = PMPC.from_model(known_model, loss, cfg, PMPCConfig(
        solver="ipopt", max_iter=1, extra_solver_runs=0)).solve(s0, REFS, theta, u_init=u_start)
    assert one.status == "Maximum_Iterations_Exceeded" and one.fallback == "brake"


# from that start with a hard budget (extra_solver_runs 0): "ipopt" braked after 1 and after 2
# iterations, "ipopt-gn" after 1 (casadi 3.7.2; 3 and 2 are used)
@pytest.mark.parametrize(("solver", "max_iter"), [("ipopt", 2), ("ipopt-gn", 1)])
def test_ipopts_soft_budget_runs_on_from_a_refused_iterate(known_model, loss, solver,
                                                           max_iter) -> None:
    """The start of the test above: a stopped iterate less feasible than the start brakes under
    a hard budget; with the soft one (the default ``extra_solver_runs``) Ipopt runs on from it
    and its multipliers, ``max_iter`` iterations a run, until an iterate is no less feasible
    than the first start, and that is used."""
    cfg = LimitsConfig.from_log(6.0, 6.0)
    theta = _known_theta(LAYOUT, M)
    s0 = _s0(theta=(0.2, 0.5), v=(0.1, -0.2), var=5e-3)
    lim = control_limits(LAYOUT, cfg, s0)
    best = PMPC.from_model(known_model, loss, cfg, PMPCConfig(solver="ipopt", tol=1e-9)).solve(
        s0, REFS, theta)
    u_start = np.clip(1.2 * best.u, -0.2, 0.2)
    u_start[0] = lim.clip(u_start[0])

    def planned_violation(u: np.ndarray) -> float:
        return float(np.max(np.maximum(u[1:] - best.u_max[1:], best.u_min[1:] - u[1:])))

    hard = PMPC.from_model(known_model, loss, cfg, PMPCConfig(
        solver=solver, max_iter=max_iter, extra_solver_runs=0)).solve(s0, REFS, theta,
                                                                      u_init=u_start)
    assert hard.status == "Maximum_Iterations_Exceeded" and hard.fallback == "brake"
    assert hard.iterations == max_iter
    res = PMPC.from_model(known_model, loss, cfg, PMPCConfig(
        solver=solver, max_iter=max_iter)).solve(s0, REFS, theta, u_init=u_start)
    assert res.success and res.fallback is None, res.status
    runs = res.iterations // max_iter - 1
    assert 1 <= runs <= PMPCConfig().extra_solver_runs
    assert res.iterations == (runs + 1) * max_iter
    assert res.status == f"Maximum_Iterations_Exceeded (+{runs} runs)"
    assert planned_violation(res.u) < planned_violation(u_start)
    assert lim.contains(res.u0)
    # the plan is Ipopt's own: none of its rows is the braking plan's
    assert not np.allclose(res.u, hard.u)
    with pytest.raises(ValueError, match="extra_solver_runs"):
        PMPCConfig(extra_solver_runs=-1)


def test_ipopt_stopped_from_a_better_start_keeps_the_start(model, loss) -> None:
    """From the converged plan without its multipliers, Ipopt's first barrier iterate is no
    better: the solve keeps its start (iterate 0), within the limits, instead of braking."""
    cfg, theta, s0, lim, best = _ipopt_optimum(model, loss)
    pm = PMPC.from_model(model, loss, cfg, PMPCConfig(solver="ipopt", max_iter=1))
    res = pm.solve(s0, REFS, theta, u_init=best.u)
    assert res.status == "Maximum_Iterations_Exceeded (start kept)", res.status
    assert res.success and not res.converged and res.fallback is None
    np.testing.assert_array_equal(res.u, best.u)
    assert res.cost == pytest.approx(best.cost, rel=1e-12) and lim.contains(res.u0)
    # the next solve warm-starts from the kept plan, without multipliers
    again = pm.solve(s0, REFS, theta)
    assert again.success and lim.contains(again.u0)
    off = PMPC.from_model(model, loss, cfg, PMPCConfig(solver="ipopt", max_iter=1,
                                                       accept_iterate=False))
    assert off.solve(s0, REFS, theta, u_init=best.u).fallback == "brake"


@pytest.mark.parametrize(("known", "var", "u_start_value"), [
    # the budget's iterate leaves the planned limits: from u = 0, where the slope of the
    # variance growth 0.02 sin(u)^2 is 0, the QP's linearised limits of steps 2..H miss their
    # shrinking; REFS pulls both joints up, the QP puts u_1 on its bounds and u_2 on those
    # linearised limits, and the variance that u_1 adds shrinks the true ones (Ks) below u_2
    ({}, 5e-4, 0.0),
    ({}, 5e-3, 0.0),
    # no step accepted within the budget: sin_j follows gain sin(15 u_j), whose peak is at
    # u_j = pi / 30 = 0.105; at 0.09 the Gauss-Newton model extends the slope there (15 cos
    # 1.35 = 3.3) linearly toward REFS, which asks for more than the peak gives, so its step
    # runs to the limits, past the peak, where sin(15 u) is lower than at the start: the cost
    # rises and the merit rejects the step
    ({"gain": 0.1, "var_growth": 0.0, "frequency": 15.0}, 5e-4, 0.09),
])
def test_the_soft_budget_replaces_fallbacks_by_usable_plans(known_model, loss, known, var,
                                                            u_start_value) -> None:
    cfg = LimitsConfig.from_log(6.0, 6.0)
    theta = _known_theta(LAYOUT, M, **known)  # hand-set: the same problem under every version
    s0 = _s0(theta=(0.2, 0.5), v=(0.1, -0.2), var=var)
    lim = control_limits(LAYOUT, cfg, s0)
    # feasible: every planned limit holds
    u_start = np.tile(lim.clip(np.full(U, u_start_value)), (3, 1))
    opts = dict(max_evaluations=2, tol=1e-12, iterate_violation_tol=0.0)
    hard = PMPC.from_model(known_model, loss, cfg, PMPCConfig(extra_evaluations=0, **opts))
    assert _plan_violation(hard, s0, u_start, theta) == 0.0
    res_hard = hard.solve(s0, REFS, theta, u_init=u_start)
    assert res_hard.fallback == "brake" and res_hard.status.startswith("Evaluation_Limit")
    if u_start_value > 0:
        assert res_hard.status == "Evaluation_Limit_Without_Progress"
    soft = PMPC.from_model(known_model, loss, cfg, PMPCConfig(extra_evaluations=16, **opts))
    res = soft.solve(s0, REFS, theta, u_init=u_start)
    assert res.success and res.fallback is None, res.status
    # within the acceptance's bar (10 tol; the start violates nothing), the limits in force kept
    assert _plan_violation(soft, s0, res.u, theta) <= 1e-11
    assert lim.contains(res.u0)
    with pytest.raises(ValueError, match="extra_evaluations"):
        PMPCConfig(extra_evaluations=-1)


@pytest.fixture(scope="module")
def gn_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One compile cache for both Gauss-Newton solvers: they compile the same lin, so the
    second parametrisation loads the first one's libraries (the cache path, and one gcc run
    fewer)."""
    return tmp_path_factory.mktemp("gn_cache")


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["sqp-gn", "ipopt-gn"])
def test_compiled_gauss_newton_matches_mx(model, loss, solver, gn_cache, monkeypatch) -> None:
    monkeypatch.setenv("CSMBRL_CACHE", str(gn_cache))
    cfg = LimitsConfig.from_log(6.0, 6.0)
    opts = dict(solver=solver, warm_start=False, tol=1e-9, max_evaluations=None)
    mx = PMPC.from_model(model, loss, cfg, PMPCConfig(**opts))
    # -O0 builds these three libraries in 0.9 s against 3.7 s at the default -O2 (measured);
    # neither reorders floating-point operations (no -ffast-math), so this checks the same
    # generated C. The -O2 default is built by test_compiled_variant_matches_mx_and_is_cached.
    cc = PMPC.from_model(model, loss, cfg, PMPCConfig(variant="compiled", compile_flags=("-O0",),
                                                      **opts))
    # the linearisation, and the same in two parts (step 1's per-solve constants); Ipopt keeps
    # its caching callback around them (no compiled NLP)
    libs = sorted(p.name.rsplit("_", 1)[0] for p in cache_dir().glob("*.so"))
    assert libs == ["gn_lin", "gn_lin_prepared", "gn_prepare"] and cc.pruned_last_step
    theta = model.parameters()
    for s0 in (_s0(), _s0(theta=(-0.5, 1.2), v=(0.15, -0.05), var=5e-4)):
        a, b = mx.solve(s0, REFS, theta), cc.solve(s0, REFS, theta)
        assert a.converged and b.converged, (a.status, b.status)
        # the same linearisation in C: the same iterates up to compiler reordering (~1e-12)
        assert b.iterations == a.iterations
        np.testing.assert_allclose(b.u, a.u, atol=1e-9)


def _plan_violation(pm: PMPC, s0: np.ndarray, u: np.ndarray, theta: np.ndarray) -> float:
    """max violation of the limits at s_hat_1..s_hat_H along plan u (H, U) (Eqs. 11-14)."""
    s, worst = s0, 0.0
    for k in range(u.shape[0]):
        lim = pm.limits_at(s)
        worst = max(worst, float(np.max(np.maximum(lim.u_min - u[k], 0.0)
                                        + np.maximum(u[k] - lim.u_max, 0.0))))
        s = pm.predict(s, u[k], theta)
    return worst


def test_a_stopped_iterate_is_used_when_not_less_feasible_than_its_start(model, loss) -> None:
    cfg = LimitsConfig.from_log(6.0, 6.0)
    theta = model.parameters()
    s0 = _s0(theta=(-0.5, 1.2), v=(0.15, -0.05), var=2e-2)
    lim = control_limits(LAYOUT, cfg, s0)
    # a warm start whose later steps leave the limits predicted for them (high variance)
    u_start = np.vstack([lim.clip(np.zeros(U)), [0.2, -0.2], [0.2, -0.2]])
    # a tolerance no 2 evaluations meet: the solve stops at its budget
    pm = PMPC.from_model(model, loss, cfg, PMPCConfig(max_evaluations=2, tol=1e-12,
                                                      iterate_violation_tol=0.0))
    v_start = _plan_violation(pm, s0, u_start, theta)
    assert v_start > 1e-3
    res = pm.solve(s0, REFS, theta, u_init=u_start)
    assert res.status == "Evaluation_Limit" and not res.converged
    assert res.success and res.fallback is None
    v_res = _plan_violation(pm, s0, res.u, theta)
    # not yet feasible (above the 10 tol a converged plan meets), but far less violating
    assert 10 * pm.config.tol < v_res <= v_start
    assert lim.contains(res.u0)  # the control applied is inside the limits in force, always


def test_iterate_violation_tol_is_validated() -> None:
    assert PMPCConfig().iterate_violation_tol == pytest.approx(0.01 * 0.2)  # 1 % of |u| <= 0.2
    assert isinstance(PMPCConfig(iterate_violation_tol=np.float32(0.0)).iterate_violation_tol,
                      float)
    for bad in (-1.0, math.inf, math.nan, "0.1"):
        with pytest.raises(ValueError, match="iterate_violation_tol"):
            PMPCConfig(iterate_violation_tol=bad)


# ------------------------------------------------------------------ measure "prior"

def _prior_limits() -> LimitsConfig:
    # Ks = 0.5 at half the prior's uncertainty, Kt at 95 % of gamma_t mu_v at the prior
    return LimitsConfig(alpha_s=LimitsConfig.alpha_for(0.5, 0.5), alpha_t=3.0, measure="prior")


@pytest.mark.parametrize("solver", ["sqp-gn", "ipopt"])
def test_prior_measure_plans_inside_the_limits_in_force(model, loss, solver: str) -> None:
    cfg = _prior_limits()
    var_ref = model.prior_variance()[LAYOUT.pos]
    pm = PMPC.from_model(model, loss, cfg, PMPCConfig(solver=solver))
    s0 = _s0(v=(0.4, -0.4), var=float(np.min(var_ref)) / 2)
    res = pm.solve(s0, REFS, model.parameters(), var_ref=var_ref)
    assert res.success, res.status
    lim0 = control_limits(LAYOUT, cfg, s0, var_ref=var_ref)
    assert lim0.contains(res.u0) and pm.limits_at(s0, var_ref=var_ref).Ks == lim0.Ks
    assert 0 < lim0.r < 1 and lim0.Ks < 1.0
    for k in range(3):
        lim = control_limits(LAYOUT, cfg, res.states[k], var_ref=var_ref)
        np.testing.assert_allclose(res.u_min[k], lim.u_min, atol=1e-12)
        np.testing.assert_allclose(res.u_max[k], lim.u_max, atol=1e-12)
        assert res.Ks[k] == pytest.approx(lim.Ks, abs=1e-12)
        if res.converged:  # stopped iterates: steps 2..H within a bar (control.acceptance)
            assert np.all(res.u[k] >= lim.u_min - 1e-6) and np.all(res.u[k] <= lim.u_max + 1e-6)
    # a smaller prior makes the same state more uncertain: tighter limits
    tight = pm.solve(s0, REFS, model.parameters(), var_ref=var_ref / 4)
    assert np.all(tight.Ks < res.Ks)
    s_next, ahead = pm.plan_ahead(s0, res.u0, REFS, model.parameters(), var_ref=var_ref)
    assert control_limits(LAYOUT, cfg, s_next, var_ref=var_ref).contains(ahead.u0)


def test_paper_measure_plans_do_not_depend_on_var_ref(model, loss) -> None:
    pm = PMPC.from_model(model, loss, LimitsConfig(), PMPCConfig(warm_start=False))
    theta = model.parameters()
    s0 = _s0(v=(0.4, -0.4), var=2e-3)
    base = pm.solve(s0, REFS, theta)
    for var_ref in (np.ones(4), model.prior_variance()[LAYOUT.pos], np.full(4, 1e-8)):
        res = pm.solve(s0, REFS, theta, var_ref=var_ref)
        np.testing.assert_array_equal(res.u, base.u)
        np.testing.assert_array_equal(res.states, base.states)
        assert (res.iterations, res.status) == (base.iterations, base.status)


def test_bad_var_ref_raises_or_brakes(model, loss) -> None:
    cfg = _prior_limits()
    pm = PMPC.from_model(model, loss, cfg, PMPCConfig(brake_dt=0.1))
    theta = model.parameters()
    var_ref = model.prior_variance()[LAYOUT.pos]
    with pytest.raises(ValueError, match="needs var_ref"):
        pm.solve(_s0(), REFS, theta)
    with pytest.raises(ValueError, match="needs var_ref"):
        pm.plan_ahead(_s0(), np.zeros(2), REFS, theta)
    for bad, match in ((var_ref[:3], "shape"), (np.r_[var_ref[:3], 0.0], "> 0"),
                       (-var_ref, "> 0")):
        with pytest.raises(ValueError, match=match):
            pm.solve(_s0(), REFS, theta, var_ref=bad)
    with pytest.raises(ValueError, match="shape"):  # checked under the paper's measure too
        PMPC.from_model(model, loss).solve(_s0(), REFS, theta, var_ref=np.ones(3))
    # non-finite: the braking fallback, within beta_s times the base limits (as for n_inv)
    res = pm.solve(_s0(v=(0.01, -1.0)), REFS, theta, var_ref=np.r_[var_ref[:3], np.nan])
    assert res.fallback == "brake" and not res.success and "var_ref" in res.status
    np.testing.assert_allclose(res.u0, [-0.06, 0.06], rtol=1e-15)
