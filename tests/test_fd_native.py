"""The hand-structured C f_d (csmbrl.control.fd_native) against today's CasADi f_d.

References: ``build_fd_function(theta_derivatives=False)`` and ``build_fd_linearization`` (the
same maths through CasADi's graph and libm), central finite differences of the native f_d for
its Jacobian. Tolerances are round-off: the variance is a difference of terms of size
sum_p |tau_p| / M + f_bar^2 (``moments_numpy``'s sum |Q o Gamma|), so its error is relative to
that scale, not to the (much smaller) variance.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from csmbrl.control.fd_native import build_native_fd
from csmbrl.control.fd_native_source import fd_native_source
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.fd import build_fd_function, build_fd_linearization
from csmbrl.model.layout import StateLayout
from csmbrl.model.moments_numpy import feature_moments_numpy

pytestmark = pytest.mark.slow  # C compiler builds

LAYOUT = StateLayout(2)
D, U = LAYOUT.D, LAYOUT.U
#: round-off bar, relative to the scale of the summed terms: 2145 pairs at M = 65 summed in
#: another order (and exp, sin, cos within a few ulp of libm's) stay ~1e-14; 1e-11 leaves margin
#: while any wrong term (a sign, a pair, a quadrant) is O(1) of the scale
RTOL = 1e-11


def _arm_data(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(S, U, S_next) of a damped two-joint arm under random accelerations (a smooth map)."""
    th = rng.uniform(-np.pi, np.pi, (n, 2))
    v = rng.uniform(-1.5, 1.5, (n, 2))
    u = rng.uniform(-0.2, 0.2, (n, 2))
    acc = u - 0.5 * np.sin(th) - 0.2 * np.sin(th[:, ::-1] + th) - 0.1 * v
    v_next = v + 0.1 * acc
    return (LAYOUT.from_angles(th, v), u,
            LAYOUT.from_angles(th + 0.05 * (v + v_next), v_next))


def _trained(M: int, targets: str, include_noise: bool, seed: int = 0) -> DynamicsModel:
    S, Uc, S_next = _arm_data(np.random.default_rng(seed), 300)
    return DynamicsModel(LAYOUT, n_features=M, seed=seed, targets=targets,
                         include_noise=include_noise).fit(S, Uc, S_next)


def _states(rng: np.random.Generator, n: int, var_scale: float = 1e-3,
            speed: float = 1.5) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for _ in range(n):
        th = rng.uniform(-np.pi, np.pi, 2)
        mu = LAYOUT.from_angles(th, rng.uniform(-speed, speed, 2))
        var = var_scale * 10 ** rng.uniform(-3, 0, D)
        out.append((np.concatenate([mu, var]), rng.uniform(-0.2, 0.2, U)))
    return out


def _scales(model: DynamicsModel, s: np.ndarray, u: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """(2D,) size of the terms each entry of s_next sums: 1 + |mean| for the means, and for the
    variances var_i + sum |Q o Gamma_i| + the noise (numpy twin's Q at z = [mu; u])."""
    p = model.moment_params()
    mu = np.concatenate([s[:D], u])
    var = np.concatenate([s[D:], np.zeros(U)])
    scale = np.empty(2 * D)
    for i in range(D):
        q, Q = feature_moments_numpy(p.W[i], p.b[i], mu, var)
        scale[i] = 1 + abs(s[i]) + abs(p.y_mean[i]) + float(np.abs(p.w[i]) @ np.abs(q))
        scale[D + i] = s[D + i] + float(np.sum(np.abs(Q * p.Gamma[i]))) + abs(theta[-D + i])
    return scale


def _check_against_casadi(model: DynamicsModel, states: list, native) -> float:
    """max over states of |native - casadi| / scale for s_next and the Jacobian (a Jacobian
    entry's scale: its size plus the row's scale times the input's chain-rule factor)."""
    cfg = model.config
    ref = build_fd_function(LAYOUT, cfg.n_features, cfg.targets, cfg.include_noise,
                            theta_derivatives=False)
    lin = build_fd_linearization(LAYOUT, cfg.n_features, cfg.targets, cfg.include_noise)
    theta = np.asarray(model.parameters())
    worst = 0.0
    for s, u in states:
        scale = _scales(model, s, u, theta)
        a = np.asarray(ref(s, u, theta)).ravel()
        b = np.asarray(native.f_d(s, u, theta)).ravel()
        worst = max(worst, float(np.max(np.abs(a - b) / scale)))
        ra = [np.asarray(x) for x in lin(s, u, theta)]
        rb = [np.asarray(x) for x in native.f_d_lin(s, u, theta)]
        np.testing.assert_array_equal(rb[0].ravel(), b)  # one kernel: bit-identical values
        # d/dz of a pair term scales with W, d/dvar with W^2 (chain rule through m and S)
        w_max = np.abs(model.moment_params().W).max(axis=(0, 1))  # (D + U,)
        cols = (np.concatenate([w_max[:D], w_max[:D] ** 2]), w_max[D:])
        for ja, jb, col in zip(ra[1:], rb[1:], cols, strict=True):
            bound = np.abs(ja) + scale[:, None] * (1 + col[None, :])
            worst = max(worst, float(np.max(np.abs(ja - jb) / bound)))
    return worst


@pytest.mark.parametrize(("targets", "include_noise"),
                         [("delta", True), ("delta", False), ("absolute", False)])
def test_native_step_matches_casadi_to_round_off(targets, include_noise) -> None:
    model = _trained(16, targets, include_noise)
    native = build_native_fd(LAYOUT, 16, targets, include_noise)
    assert native.native
    rng = np.random.default_rng(1)
    # typical variances, fast joints (phases in every quadrant), zero variance
    states = _states(rng, 8) + _states(rng, 4, speed=40.0) + [
        (np.concatenate([s[:D], np.zeros(D)]), u) for s, u in _states(rng, 2)]
    assert _check_against_casadi(model, states, native) < RTOL


def test_native_step_at_paper_size_on_a_trained_model() -> None:
    """M = 65 (2145 pairs per output), the size the speed target is set for."""
    model = _trained(65, "delta", True, seed=3)
    native = build_native_fd(LAYOUT, 65, "delta", True)
    states = _states(np.random.default_rng(2), 6)
    assert _check_against_casadi(model, states, native) < RTOL


def test_extreme_inputs_take_the_guarded_paths() -> None:
    """Variances so large that exp(-h) underflows (rows with h > 700 take two exponentials)
    and phases beyond 1e5 (the C library's sin/cos): the same numbers as CasADi. (Phases much
    larger are ill-conditioned: m = W z + b summed in another order moves by eps |m|.)"""
    model = _trained(16, "delta", True)
    native = build_native_fd(LAYOUT, 16, "delta", True)
    rng = np.random.default_rng(4)
    huge_var = _states(rng, 3, var_scale=1e4)
    p = model.moment_params()
    s_var = np.einsum("emk,k->em", p.W[:, :, :D] ** 2, huge_var[0][0][D:])
    assert s_var.max() > 1400  # some rows take the two-exponential loop
    fast = [(np.concatenate([s[:2 * LAYOUT.n_joints], [1e3, -1e3], s[D:]]), u)
            for s, u in _states(rng, 2)]
    z = np.concatenate([fast[0][0][:D], fast[0][1]])
    assert np.abs(p.W @ z + p.b).max() > 1e5  # the C library's sin and cos
    assert _check_against_casadi(model, huge_var + fast, native) < RTOL
    # a negative variance (not a state f_d is meant for, but no overflow either): the rows
    # leave the fused exponentials, the same formula as CasADi's
    s, u = _states(rng, 1)[0]
    s[D + 2] = -1e-3
    theta = np.asarray(model.parameters())
    ref = build_fd_function(LAYOUT, 16, "delta", True, theta_derivatives=False)
    np.testing.assert_allclose(np.asarray(native.f_d(s, u, theta)), np.asarray(ref(s, u, theta)),
                               rtol=RTOL, atol=RTOL)
    s, u = _states(rng, 1)[0]
    s[0] = np.nan
    a = np.asarray(build_fd_function(LAYOUT, 16, "delta", True, theta_derivatives=False)(
        s, u, np.asarray(model.parameters()))).ravel()
    b = np.asarray(native.f_d(s, u, np.asarray(model.parameters()))).ravel()
    np.testing.assert_array_equal(np.isnan(b), np.isnan(a))  # NaN in, NaN means out
    assert np.isnan(b[:D]).all()


def test_native_jacobian_matches_central_differences() -> None:
    model = _trained(16, "delta", True)
    native = build_native_fd(LAYOUT, 16, "delta", True)
    theta = np.asarray(model.parameters())
    s, u = _states(np.random.default_rng(5), 1)[0]
    x0 = np.concatenate([s, u])
    _, js, ju = (np.asarray(a) for a in native.f_d_lin(s, u, theta))
    J = np.hstack([js, ju])
    # relative steps: the variances are ~1e-4, the means O(1); error O(h^2) + eps / h
    h = 1e-5 * np.maximum(np.abs(x0), 1e-3)
    fd = np.empty_like(J)
    for k in range(x0.size):
        xp, xm = x0.copy(), x0.copy()
        xp[k] += h[k]
        xm[k] -= h[k]
        fp = np.asarray(native.f_d(xp[:2 * D], xp[2 * D:], theta)).ravel()
        fm = np.asarray(native.f_d(xm[:2 * D], xm[2 * D:], theta)).ravel()
        fd[:, k] = (fp - fm) / (2 * h[k])
    np.testing.assert_allclose(J, fd, rtol=1e-5, atol=1e-8 * np.abs(J).max())


def test_casadi_differentiates_the_external_through_its_jacobian() -> None:
    """``casadi.jacobian`` of the native f_d in (s, u) uses jac_f_d_native: the fused
    linearisation's blocks; its theta block is structurally zero."""
    model = _trained(16, "delta", True)
    native = build_native_fd(LAYOUT, 16, "delta", True)
    theta = np.asarray(model.parameters())
    s, u = _states(np.random.default_rng(6), 1)[0]
    sx, ux, tx = ca.MX.sym("s", 2 * D), ca.MX.sym("u", U), ca.MX.sym("theta", theta.size)
    out = native.f_d(sx, ux, tx)
    J = ca.Function("J", [sx, ux, tx], [ca.jacobian(out, ca.vertcat(sx, ux)),
                                        ca.jacobian(out, tx)])
    j_su, j_theta = J(s, u, theta)
    _, js, ju = native.f_d_lin(s, u, theta)
    np.testing.assert_array_equal(np.asarray(j_su), np.hstack([np.asarray(js), np.asarray(ju)]))
    assert j_theta.nnz() == 0


def test_no_compiler_raises_or_falls_back_to_casadi(monkeypatch) -> None:
    model = _trained(3, "delta", True)
    monkeypatch.setenv("CC", "csmbrl-no-such-compiler")
    with pytest.raises(RuntimeError, match="not found"):
        build_native_fd(LAYOUT, 3, "delta", True)
    fb = build_native_fd(LAYOUT, 3, "delta", True, fallback=True)
    assert not fb.native
    theta = np.asarray(model.parameters())
    s, u = _states(np.random.default_rng(7), 1)[0]
    ref = build_fd_function(LAYOUT, 3, "delta", True, theta_derivatives=False)
    np.testing.assert_array_equal(np.asarray(fb.f_d(s, u, theta)), np.asarray(ref(s, u, theta)))


def test_bad_settings_raise() -> None:
    with pytest.raises(ValueError, match="targets"):
        build_native_fd(LAYOUT, 16, "relative", True)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="include_noise"):
        build_native_fd(LAYOUT, 16, "delta", 1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_features"):
        build_native_fd(LAYOUT, 0, "delta", True)
    with pytest.raises(ValueError, match="M must"):
        fd_native_source(6, 2, 0, True, True)
    with pytest.raises(ValueError, match="C identifier"):
        fd_native_source(6, 2, 4, True, True, name="f-d")


def _planar_loss() -> ca.Function:
    """Squared distance of a planar two-link tip (links 0.35, 0.3 m) from ref (2,)."""
    s, ref = ca.SX.sym("s", 2 * D), ca.SX.sym("ref", 2)
    th = ca.atan2(s[:2], s[2:4])
    tip = ca.vertcat(0.35 * ca.cos(th[0]) + 0.3 * ca.cos(th[0] + th[1]),
                     0.35 * ca.sin(th[0]) + 0.3 * ca.sin(th[0] + th[1]))
    return ca.Function("loss", [s, ref], [ca.sumsqr(tip - ref)])


def test_pmpc_on_the_native_f_d_plans_as_the_default() -> None:
    """``PMPC.from_model(native_fd=True)``: the default solver's plans from the same states
    agree to round-off (the linearisations do, and a Gauss-Newton step is smooth in them)."""
    from csmbrl.control.limits import LimitsConfig
    from csmbrl.control.pmpc import PMPC
    from csmbrl.control.pmpc_config import PMPCConfig

    model = _trained(16, "delta", True)
    cfg = LimitsConfig.from_log(6.0, 6.0)
    ref = PMPC.from_model(model, _planar_loss(), cfg, PMPCConfig())
    nat = PMPC.from_model(model, _planar_loss(), cfg, PMPCConfig(), native_fd=True)
    # the same through the config, as the loop builds it (MBRLConfig's pmpc.native_fd)
    by_config = PMPC.from_model(model, _planar_loss(), cfg, PMPCConfig(native_fd=True))
    theta = model.parameters()
    refs = np.array([[0.45, 0.35]] * ref.config.horizon)
    for s, _ in _states(np.random.default_rng(8), 3):
        a, b, c = (p.solve(s, refs, theta) for p in (ref, nat, by_config))
        assert (a.status, a.iterations, a.fallback) == (b.status, b.iterations, b.fallback)
        np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(c.u, b.u)
    with pytest.raises(ValueError, match="variant 'MX'"):
        PMPC.from_model(model, _planar_loss(), cfg, PMPCConfig(variant="SX"), native_fd=True)
    with pytest.raises(ValueError, match="native_fd needs"):
        PMPCConfig(native_fd=True, variant="compiled")
    with pytest.raises(ValueError, match="native_fd needs"):
        PMPCConfig(native_fd=True, solver="ipopt")
    with pytest.raises(ValueError, match="must be a bool"):
        PMPCConfig(native_fd=1)  # type: ignore[arg-type]


def test_ipopt_real_time_iteration_on_the_native_f_d_plans_as_on_casadis() -> None:
    """Ipopt's real-time iteration (``ipopt-gn``, at most 4 iterations: closed_loop.py's
    ``ipopt-gn-rti-native``) on the native f_d and on CasADi's: the same status and
    iterations, the plans to round-off (4 interior-point steps amplify the linearisations'
    ~1e-15 differences by little)."""
    from csmbrl.control.limits import LimitsConfig
    from csmbrl.control.pmpc import PMPC
    from csmbrl.control.pmpc_config import PMPCConfig

    model = _trained(16, "delta", True)
    cfg = LimitsConfig.from_log(6.0, 6.0)
    pcfg = PMPCConfig(solver="ipopt-gn", max_iter=4)
    ref = PMPC.from_model(model, _planar_loss(), cfg, pcfg)
    nat = PMPC.from_model(model, _planar_loss(), cfg, pcfg, native_fd=True)
    theta = model.parameters()
    refs = np.array([[0.45, 0.35]] * ref.config.horizon)
    for s, _ in _states(np.random.default_rng(9), 3):
        a, b = ref.solve(s, refs, theta), nat.solve(s, refs, theta)
        assert (a.status, a.iterations, a.fallback) == (b.status, b.iterations, b.fallback)
        np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-10)
