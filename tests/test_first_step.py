"""Step 1 of the pMPC horizon from per-solve constants (csmbrl.model.first_step) against the full
linearisation, the numpy twin of the moments, central differences, and in the solvers."""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np
import pytest

from csmbrl.control.horizon import (
    PreparedGaussNewton,
    build_gauss_newton,
    build_gauss_newton_prepared,
)
from csmbrl.control.limits import LimitsConfig, limits_function, n_positions
from csmbrl.control.pmpc import PMPC, PMPCConfig
from csmbrl.control.sqp import GaussNewtonSQP
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.first_step import build_fd_first_step, first_step_constants
from csmbrl.model.layout import StateLayout
from csmbrl.model.moments import MomentParams, n_params_per_output
from csmbrl.model.moments_numpy import feature_moments_numpy

EPS = np.finfo(float).eps
LAYOUT = StateLayout(2)


def _transitions(seed: int, n: int = 200) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(S, U, S_next) of a damped pendulum pair in the paper's state layout."""
    rng = np.random.default_rng(seed)
    th, v = rng.uniform(-np.pi, np.pi, (n, 2)), rng.uniform(-1.0, 1.0, (n, 2))
    u = rng.uniform(-0.2, 0.2, (n, 2))
    v_next = v + 0.1 * (u - 0.5 * np.sin(th) - 0.1 * v)
    return (LAYOUT.from_angles(th, v), u,
            LAYOUT.from_angles(th + 0.05 * (v + v_next), v_next))


@functools.lru_cache(maxsize=4)
def trained(targets: str = "delta", include_noise: bool = False) -> DynamicsModel:
    S, U, S_next = _transitions(0)
    return DynamicsModel(LAYOUT, n_features=12, seed=0, targets=targets,
                         include_noise=include_noise, max_iter=30).fit(S, U, S_next)


def _state(var: float = 0.02) -> np.ndarray:
    rng = np.random.default_rng(3)
    mu = LAYOUT.from_angles(np.array([0.6, -1.2]), np.array([0.3, -0.4]))
    return np.concatenate([mu, var * rng.uniform(0.2, 1.0, LAYOUT.D)])


@pytest.mark.parametrize(("targets", "noise"), [("delta", False), ("absolute", False),
                                                ("delta", True)])
def test_first_step_equals_the_full_linearisation(targets: str, noise: bool) -> None:
    model = trained(targets, noise)
    theta, s = model.parameters(), _state()
    fs = model.fd_first_step()
    consts = fs.prepare(s, theta)
    for u in (np.array([0.15, -0.05]), np.array([-0.2, 0.2])):
        value, _, jac_u = (np.array(a) for a in model.fd_linearization()(s, u, theta))
        v1, j1 = (np.array(a) for a in fs.step(u, s, theta, *consts))
        # the same sums in another order: equal to round-off of the O(1) terms
        np.testing.assert_allclose(v1, value, rtol=0, atol=1e3 * EPS)
        np.testing.assert_allclose(j1, jac_u, rtol=0,
                                   atol=1e3 * EPS * max(1.0, np.abs(jac_u).max()))


def test_first_step_jacobian_matches_central_differences() -> None:
    model = trained()
    theta, s = model.parameters(), _state()
    fs = model.fd_first_step()
    consts = fs.prepare(s, theta)
    u0, h = np.array([0.07, -0.11]), 1e-6
    J = np.array(fs.step(u0, s, theta, *consts)[1])
    fd = np.column_stack([
        (np.array(fs.step(u0 + d, s, theta, *consts)[0]) -
         np.array(fs.step(u0 - d, s, theta, *consts)[0])).ravel() / (2 * h)
        for d in h * np.eye(2)])
    # truncation h^2 |f'''| / 6 ~ 1e-12, round-off eps / h ~ 2e-10
    np.testing.assert_allclose(J, fd, rtol=0, atol=1e-8 * max(1.0, np.abs(J).max()))


def test_the_quadratic_form_is_the_numpy_twins_second_moment() -> None:
    """v' K v = <E[phi phi'], Gamma> of one output for z ~ N(mu, diag(var, 0)), with E[phi phi']
    built explicitly by ``feature_moments_numpy`` from the full Gamma (the module docstring)."""
    rng = np.random.default_rng(7)
    M, D, Dv = 6, 4, 3
    A = rng.normal(size=(2 * M, 2 * M))
    params = MomentParams(W=rng.normal(size=(1, M, D)), b=rng.uniform(0, 6, (1, M)),
                          w=rng.normal(size=(1, 2 * M)), Gamma=(A @ A.T)[None],
                          y_mean=np.zeros(1))
    var, z = rng.uniform(0.05, 0.3, Dv), rng.normal(size=D)
    vs, ps = ca.MX.sym("var", Dv), ca.MX.sym("theta", n_params_per_output(M, D))
    e, K = (np.array(a).ravel() for a in ca.Function(
        "c", [vs, ps], list(first_step_constants(vs, ps, M, D)))(var, params.pack()))
    m = params.W[0] @ z + params.b[0]
    v = np.concatenate([np.cos(m), np.sin(m)])
    _, Q = feature_moments_numpy(params.W[0], params.b[0], z, np.diag(np.r_[var, 0.0]))
    K = K.reshape(2 * M, 2 * M, order="F")
    np.testing.assert_allclose(K, K.T, rtol=0, atol=0)
    np.testing.assert_allclose(v @ K @ v, np.sum(Q * params.Gamma[0]), rtol=1e-12)
    np.testing.assert_allclose(e, np.exp(-(params.W[0, :, :Dv] ** 2) @ var / 2), rtol=1e-14)


def _loss() -> ca.Function:
    """Squared chordal error of the joint angles (a test-only loss): ref (2,) angles."""
    s, ref = ca.SX.sym("s", 2 * LAYOUT.D), ca.SX.sym("ref", 2)
    return ca.Function("l", [s, ref], [ca.sumsqr(s[0:2] - ca.sin(ref))
                                       + ca.sumsqr(s[2:4] - ca.cos(ref))], ["s", "ref"], ["l"])


def _horizon_lins(refs: list[float]) -> tuple[ca.Function, PreparedGaussNewton, np.ndarray]:
    """The plain and the prepared Gauss-Newton linearisation of one horizon (H = 3), and p."""
    model = trained()
    pieces = (model.fd_linearization(), model.fd_linearization(True), _loss(), None,
              limits_function(LAYOUT, LimitsConfig()), 3)
    # p = [theta; s_1; refs; n_inv; var_ref] (csmbrl.control.horizon)
    p = np.concatenate([model.parameters(), _state(), np.tile(refs, 3), [0.01],
                        np.ones(n_positions(LAYOUT))])
    return (build_gauss_newton(*pieces),
            build_gauss_newton_prepared(*pieces, model.fd_first_step()), p)


def test_prepared_gauss_newton_equals_the_plain_one() -> None:
    lin, prep, p = _horizon_lins([0.5, -1.0])
    x = np.array([0.1, -0.05, 0.2, 0.0, -0.1, 0.15])
    consts = prep.prepare(p)
    for a, b in zip(lin(x, p), prep.lin(x, p, *consts), strict=True):
        a, b = np.array(a), np.array(b)
        np.testing.assert_allclose(b, a, rtol=0, atol=1e3 * EPS * max(1.0, np.abs(a).max()))
    with pytest.raises(ValueError, match="got 4 inputs"):
        GaussNewtonSQP(prep.lin)  # lin of (x, p, consts) in place of lin (x, p)
    with pytest.raises(ValueError, match="p alone"):
        GaussNewtonSQP(lin, prepared=(prep.lin, prep.lin))
    with pytest.raises(ValueError, match="prepared"):
        GaussNewtonSQP(lin, prepared=(prep.prepare, lin))
    with pytest.raises(ValueError, match="prepare_after"):
        GaussNewtonSQP(lin, prepared=prep, prepare_after=-1)


class _Counting(ca.Callback):
    """prepare of a PreparedGaussNewton that counts its calls."""

    def __init__(self, f: ca.Function) -> None:
        ca.Callback.__init__(self)
        self.f, self.calls = f, 0
        self.construct("counting_prepare", {})

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return self.f.n_out()

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return self.f.sparsity_in(i)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return self.f.sparsity_out(i)

    def eval(self, arg: list[ca.DM]) -> list[ca.DM]:
        self.calls += 1
        return self.f.call(arg)


def test_the_constants_are_computed_once_and_only_after_prepare_after_evaluations() -> None:
    lin, prep, p = _horizon_lins([0.9, -0.6])
    lb, ub = np.full(6, -0.2), np.full(6, 0.2)
    plain = GaussNewtonSQP(lin, tol=1e-9, max_iter=50).solve(np.zeros(6), p, lb, ub, 0, np.inf)
    assert plain.success and plain.evaluations >= 3
    for after in (0, 2, plain.evaluations):
        counter = _Counting(prep.prepare)
        res = GaussNewtonSQP(lin, tol=1e-9, max_iter=50, prepared=(counter, prep.lin),
                             prepare_after=after).solve(np.zeros(6), p, lb, ub, 0, np.inf)
        assert res.success
        # once per solve, and not at all by a solve that ends within `after` evaluations
        assert counter.calls == (0 if res.evaluations <= after else 1)
        np.testing.assert_allclose(res.x, plain.x, rtol=0, atol=1e-8)


@pytest.mark.parametrize("solver", ["sqp-gn", "ipopt-gn"])
def test_pmpc_plans_the_same_with_and_without_the_constants(solver: str) -> None:
    """sqp-gn to convergence; Ipopt (which needs 100+ iterations here) along its first 8
    iterations: the same iterates to round-off."""
    model, loss = trained(), _loss()
    refs = np.tile([0.9, -0.6], (3, 1))
    plans = []
    for after in (0, None):
        cfg = PMPCConfig(solver=solver, first_step_constants_after=after, tol=1e-7,
                         max_evaluations=None,
                         max_iter=8 if solver == "ipopt-gn" else 100)
        res = PMPC.from_model(model, loss, LimitsConfig(), cfg).solve(
            _state(0.005), refs, model.parameters(), n_inv=0.01)
        assert res.fallback is None and res.converged == (solver == "sqp-gn")
        plans.append(res.u)
    np.testing.assert_allclose(plans[0], plans[1], rtol=0, atol=1e-8)


def test_untrained_model_and_invalid_arguments() -> None:
    model = DynamicsModel(LAYOUT, n_features=12, seed=0)
    fs = model.fd_first_step()
    s, theta = _state(), model.parameters()
    value, _, jac_u = (np.array(a) for a in model.fd_linearization()(s, np.zeros(2), theta))
    v1, j1 = (np.array(a) for a in fs.step(np.zeros(2), s, theta, *fs.prepare(s, theta)))
    np.testing.assert_allclose(v1, value, rtol=0, atol=1e3 * EPS)
    np.testing.assert_allclose(j1, jac_u, rtol=0, atol=1e3 * EPS)
    with pytest.raises(ValueError, match="targets"):
        build_fd_first_step(6, 2, 12, "relative", False)
    with pytest.raises(TypeError, match="include_noise"):
        build_fd_first_step(6, 2, 12, "delta", 1)  # type: ignore[arg-type]
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="first_step_constants_after"):
            PMPCConfig(first_step_constants_after=bad)  # type: ignore[arg-type]
