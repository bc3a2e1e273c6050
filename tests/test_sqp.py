"""csmbrl's Gauss-Newton SQP (csmbrl.control.sqp) and Ipopt on its Gauss-Newton model against Ipopt
on small constrained problems."""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np
import pytest

from csmbrl.control.backends import NLPParameters, make_backend
from csmbrl.control.solvers import IPOPT_HARD_DEADLINE, SOLVERS
from csmbrl.control.sqp import GaussNewtonSQP, positive_definite, structured_secant


def _problem(a: float) -> tuple[ca.Function, dict]:
    """min ||r(x)||^2 / 2, r = [10 (x1 - x0^2); 1 - x0; a sin(x2)], s.t. x0 + x1 + x2 >= c,
    x0^2 + x2^2 <= 2 (a Rosenbrock valley with a nonlinear constraint), with its Gauss-Newton
    linearisation: B = J_r' J_r (the residual curvature left out)."""
    x, p = ca.SX.sym("x", 3), ca.SX.sym("p", 1)
    r = ca.vertcat(10 * (x[1] - x[0] ** 2), 1 - x[0], a * ca.sin(x[2]))
    f = ca.sumsqr(r) / 2
    g = ca.vertcat(x[0] + x[1] + x[2] - p, 2 - x[0] ** 2 - x[2] ** 2)
    J = ca.jacobian(r, x)
    lin = ca.Function("lin", [x, p], [f, ca.gradient(f, x), ca.mtimes(J.T, J), g,
                                      ca.jacobian(g, x)])
    return lin, {"x": x, "p": p, "f": f, "g": g}


def _reference(a: float, c: float) -> tuple[ca.Function, dict, np.ndarray, np.ndarray,
                                            np.ndarray]:
    """(lin, Ipopt's exact-Hessian solution at tol 1e-12, lbx, ubx, x0) of ``_problem(a)``."""
    lin, nlp = _problem(a)
    ref = ca.nlpsol("ref", "ipopt", nlp, {"print_time": False,
                                          "ipopt": {"print_level": 0, "sb": "yes",
                                                    "tol": 1e-12}})
    lbx, ubx = np.array([-2.0, -1.0, -1.0]), np.array([2.0, 3.0, 1.0])
    x0 = np.array([-1.2, 1.0, 0.5])
    sol = ref(x0=x0, p=c, lbx=lbx, ubx=ubx, lbg=0, ubg=np.inf)
    assert ref.stats()["success"]
    return lin, sol, lbx, ubx, x0


@pytest.mark.parametrize(("a", "c"), [(1.0, 1.5), (3.0, 2.5), (0.5, -5.0)])
def test_sqp_reaches_ipopts_kkt_point(a: float, c: float) -> None:
    lin, sol, lbx, ubx, x0 = _reference(a, c)
    sqp = GaussNewtonSQP(lin, tol=1e-10, max_iter=200)
    res = sqp.solve(x0, c, lbx, ubx, np.zeros(2), np.full(2, np.inf))
    assert res.success, res.status
    # the same KKT point (the structured secant update makes the large-residual cases converge).
    # Ipopt ends 1e-8 inside its relaxed bounds (g ~ -1e-8, so its f is lower by ~lam 1e-8,
    # lam ~ 1e2), the SQP on them: x agrees to ~1e-7, f to ~1e-6
    np.testing.assert_allclose(res.x, np.asarray(sol["x"]).ravel(), atol=1e-6)
    assert res.f == pytest.approx(float(sol["f"]), rel=1e-7)
    np.testing.assert_allclose(res.lam_g, np.asarray(sol["lam_g"]).ravel(), rtol=1e-4, atol=1e-6)
    assert np.all(np.asarray(lin(res.x, c)[3]).ravel() >= -1e-12)  # feasible, not relaxed
    assert np.all(res.x >= lbx) and np.all(res.x <= ubx)


def test_sqp_stops_at_its_deadline_and_iteration_limit() -> None:
    lin, _ = _problem(1.0)
    args = (np.array([-1.2, 1.0, 0.5]), 1.5, -np.full(3, 2.0), np.full(3, 3.0), np.zeros(2),
            np.full(2, np.inf))
    full = GaussNewtonSQP(lin, tol=1e-10, max_iter=200).solve(*args)
    f0 = float(lin(args[0], args[1])[0])
    sqp = GaussNewtonSQP(lin, tol=1e-10, max_iter=1)
    res = sqp.solve(*args)
    assert not res.success and res.status == "Maximum_Iterations_Exceeded" and res.iterations == 1
    assert res.steps == 1 and float(lin(res.x, args[1])[0]) < f0  # an improved iterate
    # a deadline already passed: one evaluation (the start), no step
    res = GaussNewtonSQP(lin, tol=1e-10).solve(*args, deadline=0.0)
    assert not res.success and res.status == "Deadline_Without_Progress"
    assert res.evaluations == 1 and res.steps == 0
    np.testing.assert_array_equal(res.x, args[0])
    # the deterministic budget: exactly that many evaluations, the last accepted iterate
    for budget in (2, 3):
        res = GaussNewtonSQP(lin, tol=1e-10, max_iter=200, max_evaluations=budget).solve(*args)
        assert not res.success and res.status == "Evaluation_Limit"
        assert res.evaluations == budget and res.steps == budget - 1
        assert full.f <= float(lin(res.x, args[1])[0]) < f0
    res = GaussNewtonSQP(lin, tol=1e-10, max_evaluations=1).solve(*args)
    assert res.status == "Evaluation_Limit_Without_Progress" and res.steps == 0
    with pytest.raises(ValueError, match="max_evaluations"):
        GaussNewtonSQP(lin, max_evaluations=0)


def test_soft_budget_goes_on_until_the_iterate_is_feasible_enough() -> None:
    # from a feasible start the iterates of this problem leave the curved constraint
    # x0^2 + x2^2 <= 2 for a few steps; a hard budget returns such an iterate, the soft budget
    # goes on to the first budget whose iterate violates g by <= the target, or its cap
    lin, _ = _problem(3.0)
    args = (np.array([0.5, 2.5, 0.9]), 2.5, -np.full(3, 2.0), np.full(3, 3.0), np.zeros(2),
            np.full(2, np.inf))
    target = 1e-3

    def viol(x: np.ndarray) -> float:
        return max(0.0, -float(np.asarray(lin(x, args[1])[3]).min()))

    assert viol(args[0]) == 0.0
    hard = {b: GaussNewtonSQP(lin, tol=1e-10, max_iter=200, max_evaluations=b).solve(*args)
            for b in range(2, 19)}
    assert viol(hard[2].x) > target  # the hard budget's iterate is infeasible
    first = next(b for b in range(2, 19) if viol(hard[b].x) <= target)
    assert first > 3
    for extra, expect in ((16, first), (first - 3, first - 1)):
        res = GaussNewtonSQP(lin, tol=1e-10, max_iter=200, max_evaluations=2,
                             extra_evaluations=extra, feasibility_target=target).solve(*args)
        # deterministic: the same iterate as a hard budget of that many evaluations
        assert res.status == "Evaluation_Limit" and res.evaluations == expect
        np.testing.assert_array_equal(res.x, hard[expect].x)
    assert viol(hard[first - 1].x) > target  # the capped one stopped still infeasible
    # a feasible iterate at the budget: the soft budget changes nothing
    res = GaussNewtonSQP(lin, tol=1e-10, max_iter=200, max_evaluations=first,
                         extra_evaluations=16, feasibility_target=target).solve(*args)
    assert res.evaluations == first
    np.testing.assert_array_equal(res.x, hard[first].x)
    with pytest.raises(ValueError, match="extra_evaluations"):
        GaussNewtonSQP(lin, extra_evaluations=-1)
    with pytest.raises(ValueError, match="feasibility_target"):
        GaussNewtonSQP(lin, feasibility_target=-1.0)


def test_the_reported_violations_are_those_of_g_at_the_returned_point_and_the_start() -> None:
    # csmbrl.control.pmpc accepts a stopped iterate by these numbers instead of rolling the horizon
    # out twice more: they must be g's violation where lin evaluated it, NaN where it did not
    lin, _ = _problem(3.0)
    lbx, ubx, lbg, ubg = -np.full(3, 2.0), np.full(3, 3.0), np.zeros(2), np.full(2, np.inf)

    def viol(x: np.ndarray, c: float) -> float:
        return max(0.0, -float(np.asarray(lin(x, c)[3]).min()))

    # a feasible start, and one outside the bounds whose clipped point violates g (3.96)
    for x0, c in ((np.array([0.5, 2.5, 0.9]), 2.5), (np.array([-2.5, 1.0, 1.4]), 2.5)):
        x_start = np.clip(x0, lbx, ubx)
        assert (viol(x_start, c) > 1.0) == (x0[0] < -2)
        seen = set()
        for budget in range(1, 12):
            res = GaussNewtonSQP(lin, tol=1e-10, max_iter=200, max_evaluations=budget).solve(
                x0, c, lbx, ubx, lbg, ubg)
            assert res.start_violation == viol(x_start, c)
            if res.success:
                assert np.isnan(res.violation)  # x + d, the final step, is not evaluated
                continue
            assert res.violation == pytest.approx(viol(res.x, c), rel=1e-12, abs=1e-15)
            seen.add(res.violation > 0)
        # the feasible start's iterates leave g >= 0 and come back; the other's stay outside
        assert seen == ({True} if x0[0] < -2 else {True, False})
    res = GaussNewtonSQP(lin, tol=1e-10, max_iter=1).solve(
        np.array([0.5, 2.5, 0.9]), 2.5, lbx, ubx, lbg, ubg)
    assert res.status == "Maximum_Iterations_Exceeded"
    assert res.violation == pytest.approx(viol(res.x, 2.5), rel=1e-12, abs=1e-15)


def test_an_infeasible_qp_is_solved_in_its_elastic_form() -> None:
    # min (x - 1/2)^2 s.t. x^2 >= 1: at x0 = 0 the linearised constraint reads 0 d >= 1, an
    # infeasible QP; the elastic QP relaxes it, steps towards the cost's minimum, and from
    # there the plain QPs reach the KKT point x = 1 (multiplier lam = 1/2: 2 (x - 1/2) = 2 lam x)
    x, p = ca.SX.sym("x"), ca.SX.sym("p")
    f, g = (x - 0.5) ** 2, x**2 - 1
    lin = ca.Function("lin", [x, p], [f, ca.gradient(f, x), ca.SX(2.0), g, ca.jacobian(g, x)])
    args = (np.zeros(1), 0.0, np.full(1, -2.0), np.full(1, 2.0), np.zeros(1), np.full(1, np.inf))
    res = GaussNewtonSQP(lin, tol=1e-10, max_iter=50).solve(*args)
    assert res.success, res.status
    np.testing.assert_allclose(res.x, [1.0], atol=1e-9)
    np.testing.assert_allclose(np.abs(res.lam_g), [0.5], rtol=1e-6)
    ref = ca.nlpsol("ref", "ipopt", {"x": x, "p": p, "f": f, "g": g},
                    {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes",
                                                    "tol": 1e-12}})
    sol = ref(x0=0.1, p=0.0, lbx=-2.0, ubx=2.0, lbg=0.0, ubg=np.inf)
    np.testing.assert_allclose(res.x, np.asarray(sol["x"]).ravel(), atol=1e-7)


def test_sqp_rejects_bad_settings_and_reports_nan() -> None:
    lin, _ = _problem(1.0)
    with pytest.raises(ValueError, match="tol"):
        GaussNewtonSQP(lin, tol=0.0)
    with pytest.raises(ValueError, match="max_iter"):
        GaussNewtonSQP(lin, max_iter=0)
    x, p = ca.SX.sym("x", 1), ca.SX.sym("p", 1)
    bad = ca.Function("lin", [x, p], [ca.log(-1 - x**2), x, ca.SX.eye(1), x, ca.SX.eye(1)])
    res = GaussNewtonSQP(bad).solve(np.zeros(1), 0.0, -np.ones(1), np.ones(1), np.zeros(1),
                                    np.ones(1))
    assert not res.success and res.status == "Non_Finite_Evaluation"


def test_the_budgets_last_trial_without_derivatives_changes_no_iterate() -> None:
    # with ``merit`` the trial that reaches the budget is evaluated by f and g alone: the same
    # iterates, statuses and evaluation counts as with lin, one QP fewer (none is solved at a
    # point the budget ends at); the soft budget goes on from such a trial as before
    lin, nlp = _problem(3.0)
    merit = ca.Function("merit", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]])
    lbx, ubx, lbg, ubg = -np.full(3, 2.0), np.full(3, 3.0), np.zeros(2), np.full(2, np.inf)
    for x0, c in ((np.array([-1.2, 1.0, 0.5]), 1.5), (np.array([0.5, 2.5, 0.9]), 2.5)):
        for budget, extra in ((2, 0), (3, 0), (5, 0), (2, 16), (4, 3)):
            opts = dict(tol=1e-10, max_iter=200, max_evaluations=budget,
                        extra_evaluations=extra, feasibility_target=1e-3)
            ref = GaussNewtonSQP(lin, **opts).solve(x0, c, lbx, ubx, lbg, ubg)
            res = GaussNewtonSQP(lin, merit=merit, **opts).solve(x0, c, lbx, ubx, lbg, ubg)
            assert res.status == ref.status == "Evaluation_Limit"
            assert (res.evaluations, res.steps) == (ref.evaluations, ref.steps)
            np.testing.assert_array_equal(res.x, ref.x)
            assert res.f == ref.f and res.violation == ref.violation
            # the merit evaluates the trials at the budget and at its soft cap only; a soft
            # budget that went on and stopped between them ended at a full evaluation
            merit_last = res.evaluations in (budget, budget + extra)
            assert res.iterations == ref.iterations - (1 if merit_last else 0)
    with pytest.raises(ValueError, match="merit"):
        GaussNewtonSQP(lin, merit=lin)


def test_structured_secant_meets_the_secant_equation_and_stays_symmetric() -> None:
    rng = np.random.default_rng(3)
    n = 5
    A = rng.normal(size=(n, n))
    B, S = A @ A.T, np.zeros((n, n))
    for _ in range(4):
        s, y = rng.normal(size=n), rng.normal(size=n)
        S = structured_secant(S, B, s, y)
        np.testing.assert_allclose((B + S) @ s, y, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(S, S.T, atol=1e-13)
    # the smallest change: directions orthogonal to the step keep their curvature
    s, y = np.eye(n)[0], rng.normal(size=n)
    S1 = structured_secant(S, B, s, y)
    w = np.eye(n)[1:]
    np.testing.assert_allclose(w @ (S1 - S) @ w.T, 0.0, atol=1e-13)
    assert structured_secant(S, B, np.zeros(n), y) is S  # no step, no change


def test_positive_definite_flips_and_floors_the_eigenvalues() -> None:
    rng = np.random.default_rng(5)
    Q = np.linalg.qr(rng.normal(size=(4, 4)))[0]
    lam = np.array([-2.0, -1e-14, 0.5, 3.0])
    B = (Q * lam) @ Q.T
    P = positive_definite(B + 1e-3 * np.triu(B, 1), 1e-9)  # an asymmetric part is dropped
    sym = (Q * lam) @ Q.T + 1e-3 * (np.triu(B, 1) + np.triu(B, 1).T) / 2
    w, V = np.linalg.eigh(sym)
    expected = (V * np.maximum(np.abs(w), 1e-9 * np.abs(w).max())) @ V.T
    np.testing.assert_allclose(P, expected, atol=1e-13)
    np.testing.assert_allclose(P, P.T, atol=0)
    assert np.linalg.eigvalsh(P)[0] >= 1e-9 * 3.0 * (1 - 1e-6)
    # a matrix above the floor comes back as it is (symmetrised)
    A = (Q * np.array([0.1, 0.5, 1.0, 2.0])) @ Q.T
    np.testing.assert_array_equal(positive_definite(A, 1e-9), (A + A.T) / 2)


def _ipopt_gn(lin: ca.Function, secant_after: int | None, time_budget_s: float | None = None,
              ipopt: dict[str, Any] | None = None) -> Any:
    x, p = ca.MX.sym("x", 3), ca.MX.sym("p", 1)
    nlp = {"x": x, "p": p, "f": lin(x, p)[0], "g": lin(x, p)[3]}
    return make_backend(SOLVERS["ipopt-gn"], nlp=nlp, gauss_newton=lin, cost_scale=1.0,
                        max_iter=3000, max_cpu_time=30.0, tol=1e-9, time_budget_s=time_budget_s,
                        warm_start=False,
                        user_options={"secant_after": secant_after, "ipopt": ipopt or {}},
                        compile_fn=None)


def test_a_stopped_ipopt_gn_solve_reports_cost_and_violation_at_its_iterate_and_start() -> None:
    # the pMPC's check of a stopped iterate reads them instead of rolling the horizon out twice
    lin, _, lbx, ubx, x0 = _reference(3.0, 2.5)
    params = NLPParameters(ca.DM(2.5), np.array([2.5]))
    out = _ipopt_gn(lin, None, None, {"max_iter": 3}).run(x0, None, None, params, lbx, ubx, None)
    assert out.status == "Maximum_Iterations_Exceeded" and not out.success
    for x, cost, violation in ((out.u, out.cost, out.violation),
                               (x0, out.start_cost, out.start_violation)):
        f, _, _, g, _ = lin(x, 2.5)
        assert cost == float(f)
        assert violation == float(np.max(-np.asarray(g).ravel(), initial=0.0))
    assert out.start_violation > 0  # x0 violates x0 + x1 + x2 >= 2.5: the value is not trivial
    converged = _ipopt_gn(lin, 1).run(x0, None, None, params, lbx, ubx, None)
    assert converged.success and np.isnan(converged.cost)  # not needed, not reported


@pytest.mark.slow  # a 1 s solve without the deadline, and two reference runs per stop
def test_ipopt_gn_stops_at_its_hard_deadline_at_an_iterate_of_its_own_path() -> None:
    # the Gauss-Newton model alone stalls on this problem (3000 iterations, ~1 s), and Ipopt's
    # own max_wall_time is put out of reach: only the callbacks' hard deadline (0.8 of the
    # budget, csmbrl.control.solvers) can stop the solve
    lin, _, lbx, ubx, x0 = _reference(3.0, 2.5)
    params = NLPParameters(ca.DM(2.5), np.array([2.5]))
    budget = 0.15
    backend = _ipopt_gn(lin, None, budget, {"max_wall_time": 1e3})
    for _ in range(2):  # a second solve starts with a fresh deadline
        t0 = time.perf_counter()
        out = backend.run(x0, None, None, params, lbx, ubx, t0 + budget)
        took = time.perf_counter() - t0
        assert out.status == IPOPT_HARD_DEADLINE and not out.success, out.status
        assert 0.8 * budget <= took < budget, took
        # the point returned is an iterate of Ipopt's own path (Ipopt is deterministic): the
        # one a run limited to out.iterations iterations returns (stopped between iterations)
        # or to one less (stopped inside an iteration, on a refused point)
        refs = [_ipopt_gn(lin, None, None, {"max_iter": k}).run(
            x0, None, None, params, lbx, ubx, None).u for k in (out.iterations - 1,
                                                                out.iterations)]
        assert any(np.array_equal(out.u, r) for r in refs), (out.u, refs)
        assert np.all(out.u >= lbx) and np.all(out.u <= ubx)
        # Ipopt's multipliers where it stopped at the iterate itself, none otherwise (the next
        # warm start then has no duals, as after a kept start)
        assert out.lam_x is None or np.all(np.isfinite(out.lam_x))
    # without a deadline the same backend runs on to its iteration limit, far past the budget
    t0 = time.perf_counter()
    free = backend.run(x0, None, None, params, lbx, ubx, None)
    assert free.iterations == 3000 and time.perf_counter() - t0 > 2 * budget, free.status


@pytest.mark.parametrize(("a", "c", "faster"), [(3.0, 2.5, True), (1.0, 1.5, True),
                                                (0.5, -5.0, False)])
def test_ipopts_gauss_newton_hessian_with_the_secant_reaches_the_kkt_point(
        a: float, c: float, faster: bool) -> None:
    # Ipopt on the Gauss-Newton model alone stalls (a = 3: 3000 iterations without meeting its
    # tolerance, here cut at 200) or converges linearly (a = 1: 25 iterations) on these
    # residual problems; with the structured secant correction it reaches the exact-Hessian
    # Ipopt's KKT point in 15 and 17 (the same fixed points: only the curvature model
    # differs). At the zero-residual
    # optimum (a = 0.5, c = -5: x = (1, 1, 0)) Gauss-Newton alone is exact and faster (16
    # against 44 from the 5th point): the reason the pMPC starts the correction late
    lin, sol, lbx, ubx, x0 = _reference(a, c)
    params = NLPParameters(ca.DM(c), np.array([c]))
    after = 1 if faster else 5
    plain = _ipopt_gn(lin, None, None, {"max_iter": 200}).run(x0, None, None, params, lbx, ubx,
                                                              None)
    secant = _ipopt_gn(lin, after).run(x0, None, None, params, lbx, ubx, None)
    assert secant.success, secant.status
    np.testing.assert_allclose(secant.u, np.asarray(sol["x"]).ravel(), atol=1e-6)
    if faster:
        assert secant.iterations < plain.iterations or not plain.success
    else:  # both reach it
        assert plain.success
        np.testing.assert_allclose(plain.u, secant.u, atol=1e-6)
    # a second solve starts its correction again: the same iterates
    again = _ipopt_gn(lin, after)
    first = again.run(x0, None, None, params, lbx, ubx, None)
    second = again.run(x0, None, None, params, lbx, ubx, None)
    assert first.iterations == second.iterations == secant.iterations
    np.testing.assert_array_equal(first.u, second.u)


def test_the_secant_option_is_checked() -> None:
    lin, _ = _problem(1.0)
    for bad in (0, True, 2.5, "5"):
        with pytest.raises(ValueError, match="secant_after"):
            _ipopt_gn(lin, bad)  # type: ignore[arg-type]
    x, p = ca.MX.sym("x", 3), ca.MX.sym("p", 1)
    nlp = {"x": x, "p": p, "f": lin(x, p)[0], "g": lin(x, p)[3]}
    with pytest.raises(ValueError, match="secant_after"):  # exact-Hessian Ipopt has no model
        make_backend(SOLVERS["ipopt"], nlp=nlp, gauss_newton=None, cost_scale=1.0, max_iter=10,
                     max_cpu_time=1.0, tol=1e-6, time_budget_s=None, warm_start=False,
                     user_options={"secant_after": 3}, compile_fn=None)


def test_qpoases_license_notice_goes_to_the_log_not_stdout(
        capfd: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture) -> None:
    # qpOASES prints its notice per instance, before printLevel applies; a user's first screen
    # must show csmbrl's own output, so it is logged at DEBUG instead
    lin, nlp = _problem(1.0)
    with caplog.at_level("DEBUG", logger="csmbrl.control.sqp"):
        sqp = GaussNewtonSQP(lin, tol=1e-8, max_iter=50, qpsol="qpoases")
        res = sqp.solve(np.array([-1.2, 1.0, 0.5]), 1.5, np.array([-2.0, -1.0, -1.0]),
                        np.array([2.0, 3.0, 1.0]), np.zeros(2), np.full(2, np.inf))
        make_backend(SOLVERS["sqp-qpoases"], nlp=nlp, gauss_newton=None, cost_scale=1.0,
                     max_iter=10, max_cpu_time=1.0, tol=1e-6, time_budget_s=None,
                     warm_start=False, user_options=None, compile_fn=None)
    assert res.success, res.status
    out = capfd.readouterr().out
    assert "qpOASES" not in out
    assert any("qpOASES" in r.getMessage() for r in caplog.records)
