"""Gauss-Newton SQP with a wall-clock deadline, for the pMPC's small dense NLP (paper Eq. 10).

Problem
-------
    min_x f(x)  s.t.  lbx <= x <= ubx,  lbg <= g(x) <= ubg,        x (n,), g (m,)

One function is evaluated per point: ``lin(x, p) -> (f, grad_f (n,), B (n, n), g (m,),
jac_g (m, n))``. B is a positive semi-definite curvature model of f; for the pMPC it is the
generalised Gauss-Newton matrix sum_k J_k' H_k J_k of the stage losses (first derivatives of
f_d only). grad_f and jac_g are exact, so the fixed points are the NLP's KKT points; B only
decides how fast they are reached.

Step
----
    min_d  1/2 d' Bk d + grad_f' d
    s.t.   lbx - x <= d <= ubx - x,   lbg - g <= jac_g d <= ubg - g

with Bk = PD(B + S) (:func:`positive_definite`) and S the structured secant correction
(:func:`structured_secant`), which learns the curvature the Gauss-Newton model leaves out when
the optimum keeps a residual. A dense active-set solver (casadi ``conic``, qpOASES by default)
solves it. An infeasible QP (linearised constraints that cannot all hold; only at an infeasible
x) is replaced by its elastic form (S-l1-QP, Fletcher 1985): each linearised constraint gets a
slack t >= 0 charged nu_e sum(t), and the step stays a descent direction of the l1 merit.

Globalisation
-------------
Backtracking on the l1 merit phi(x) = f(x) + nu sum viol(x), nu above the QP's largest
multiplier (Armijo; step fractions 1, 1/2, 1/8, 1/32). Trial points are evaluated with ``lin``,
so an accepted step's derivatives come for free. When no fraction is accepted, the QP is solved
again at the same point with Levenberg-Marquardt damping Bk + mu diag(Bk) (mu x10 per failure,
/10 per full step) and inside the max-norm trust box |d|_inf <= r (r = 1/64 of the failed step,
/8 per further failure, x4 after a full step at the box, dropped after a full step well inside
it): a model trusted in no direction still gives a descent step. x stays in [lbx, ubx].

Convergence
-----------
At an x with max viol(x) <= tol, x + d is returned when the dual residual
||grad_f + jac_g' lam_g + lam_x||_inf = ||Bk d||_inf <= tol (the QP's multipliers), or when the
estimated error of x + d is <= step_tol. The estimate is ||d||_inf, or after a full step (no
damping, no backtracking) theta ||d||_inf with theta = min(1, ||d||_inf / ||d_prev||_inf): the
error left after a linearly converging step (Deuflhard 2004, Sec. 2.1).

Two-part linearisation
----------------------
With ``prepared`` = (prepare, lin_p): ``prepare(p) -> consts`` once per solve, then
``lin_p(x, p, *consts)`` per point (the pMPC's step 1, :mod:`csmbrl.model.first_step`).
Evaluations 1 .. ``prepare_after`` use lin and the later ones lin_p, so a solve that ends early
(a converged warm start) never pays for the constants. ``evaluations`` counts both.

Deadline
--------
``deadline`` (``time.perf_counter()`` s): before each evaluation the solver predicts its end
from the slowest evaluation so far and stops with status ``"Deadline"`` (success False) when it
would pass the deadline. An answer found after the deadline is never a success.

Evaluation budget
-----------------
``max_evaluations``: at most that many evaluations per solve (status ``"Evaluation_Limit"``),
the deterministic counterpart of the deadline. With ``extra_evaluations`` E > 0 the budget is
soft: at the limit the solve goes on, for at most E more evaluations, while no step has been
accepted or max viol(x) > max(``feasibility_target``, max viol(x0)) (x0 the clipped start).
Stopped by either limit (or by ``max_iter``), the solve returns its last accepted iterate; with
the caller's acceptance (``csmbrl.control.pmpc``) this is a real-time iteration scheme, as
acados' SQP-RTI with an evaluation budget instead of one iteration.

``merit`` = (x, p) -> (f, g) evaluates the trial point that reaches the budget (or its soft
cap) by f and g alone, since the solve ends there if it is accepted (if the soft budget goes
on, lin evaluates it too, as the same evaluation). Iterates, statuses and counts are those
without ``merit``; only the final point's QP is skipped, so that iterate is not "converged".

Calls
-----
Through casadi's zero-copy buffers (:mod:`csmbrl.control.fastcall`), p bound by reference for
the solve. Measurements behind these choices: docs/design.md, "Design notes and measurements".
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from csmbrl.control.fastcall import BufferedFunction, BufferedLinearization

__all__ = ["GaussNewtonSQP", "SQPResult", "positive_definite", "structured_secant"]


def structured_secant(S: np.ndarray, B_new: np.ndarray, step: np.ndarray,
                      y: np.ndarray) -> np.ndarray:
    """Structured PSB update (n, n): the smallest symmetric change of S such that
    (B_new + S_new) step = y, y the change of the Lagrangian's gradient along the step,

        r = y - (B_new + S) s,   S_new = S + (r s' + s r') / s's - (r's) s s' / (s's)^2.

    It learns what the Gauss-Newton model B leaves out (second derivatives of the dynamics
    times the loss gradient, constraint curvature), which decides the convergence on problems
    whose optimum keeps a residual (an unreachable reference, active limits). Used by
    :class:`GaussNewtonSQP` and by Ipopt's Gauss-Newton Hessian (``csmbrl.control.solvers``)."""
    ss = float(step @ step)
    if ss <= 1e-30:
        return S
    r = y - (B_new + S) @ step
    return S + (np.outer(r, step) + np.outer(step, r)) / ss \
        - float(r @ step) * np.outer(step, step) / ss**2


def positive_definite(B: np.ndarray, regularization: float) -> np.ndarray:
    """B (n, n) symmetrised, each eigenvalue replaced by max(|lambda|, rho max(1, |lambda|_max)),
    rho = ``regularization``: positive definite, and a direction of negative curvature keeps
    its curvature's size, so the step along it is as long as the model is trustworthy (not the
    whole bound box). B itself (symmetrised) when its eigenvalues are all above that floor.
    Used by :class:`GaussNewtonSQP` for its QP and by Ipopt's Gauss-Newton Hessian."""
    B = (B + B.T) / 2
    lam, V = np.linalg.eigh(B)
    floor = regularization * max(1.0, float(np.abs(lam).max(initial=0.0)))
    if lam[0] >= floor:
        return B
    return (V * np.maximum(np.abs(lam), floor)) @ V.T


_LOG = logging.getLogger(__name__)


@contextlib.contextmanager
def solver_output_logged(what: str) -> Iterator[None]:
    """Send what CasADi's solvers print while ``what`` is built to the log (DEBUG), not stdout.

    qpOASES prints its license notice when an instance is constructed, before its ``printLevel``
    option applies; CasADi writes it through ``sys.stdout``, so it is captured here.
    """
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            yield
    finally:
        if buf.getvalue().strip():
            _LOG.debug("%s printed while built:\n%s", what, buf.getvalue().rstrip())


_QP_OPTIONS: dict[str, dict[str, Any]] = {
    "qpoases": {"printLevel": "none", "error_on_fail": False, "sparse": False},
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False,
             "error_on_fail": False},
}
_ARMIJO = 1e-4  # sufficient-decrease fraction of the merit's directional derivative
# fractions of the QP step tried (module docstring); beyond them the damping shortens the step
_STEP_FRACTIONS = (1.0, 0.5, 0.125, 0.03125)
_MU_MIN, _MU_MAX = 1e-3, 1e8  # Levenberg-Marquardt damping range (relative to diag(B))
_ROUNDOFF = 1e-14  # relative round-off of f (sums of ~1e2 terms in double precision)
_STALLED = 3  # accepted steps in a row that change the merit by round-off only: converged


@dataclass(frozen=True)
class SQPResult:
    """Outcome of :meth:`GaussNewtonSQP.solve`: ``x`` (n,), multipliers ``lam_x`` (n,), ``lam_g``
    (m,) (casadi signs), ``f`` at the last evaluated point (on convergence the point before the
    final step of size <= tol), ``status``, ``success``, ``iterations`` (QPs solved),
    ``evaluations`` (calls of ``lin``), ``steps`` (accepted steps). Stopped by the iteration limit
    or the deadline, ``x`` is the last accepted iterate (status "Maximum_Iterations_Exceeded" /
    "Deadline", success False; it lowered the l1 merit from the clipped x0), or the clipped x0
    itself when no step was accepted (status ending in "_Without_Progress")."""

    x: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    f: float
    status: str
    success: bool
    iterations: int
    evaluations: int
    #: accepted steps (each lowered the merit function)
    steps: int = 0
    #: max_i of the constraint violation (lbg - g)+ + (g - ubg)+ at the returned ``x`` where it
    #: was evaluated (NaN where it was not: after the converged final step, a non-finite point)
    violation: float = math.nan
    #: the same at the clipped x0 (NaN before the first evaluation)
    start_violation: float = math.nan


class GaussNewtonSQP:
    """SQP on ``lin``: inputs ``x`` (n,), ``p``; outputs f, grad_f, B, g, jac_g (module doc).

    ``tol``: dual residual, step and feasibility tolerance (units of grad_f, x, g);
    ``max_iter``: QPs per solve; ``max_evaluations``: evaluations per solve (None: no limit);
    ``qpsol``: casadi conic plugin; ``regularization``: rho relative to max(1, ||B||);
    ``step_tol``: the step tolerance in units of x (default ``tol``); ``extra_evaluations``,
    ``feasibility_target``: the soft evaluation budget (target in units of g); ``prepared``,
    ``prepare_after``: the two-part linearisation; ``merit``: (x, p) -> (f, g), the budget's
    last trial; ``secant_after``: the first iteration whose step updates the secant correction
    S of B (1: always; None: never).

    Where B is a majorizer of f's curvature on purpose (the pMPC's pose loss,
    :func:`csmbrl.control.losses.pose_loss_hessian`), the pMPC starts S at iteration 3: earlier,
    S would pull B back to the norm's flat radial curvature; later, it learns what Gauss-Newton
    leaves out on large-residual solves (early, unreachable references)."""

    def __init__(self, lin: ca.Function, *, tol: float = 1e-6, max_iter: int = 20,
                 qpsol: str = "qpoases", regularization: float = 1e-9,
                 qp_options: dict[str, Any] | None = None, secant_after: int | None = 1,
                 step_tol: float | None = None, max_evaluations: int | None = None,
                 extra_evaluations: int = 0, feasibility_target: float = 0.0,
                 prepared: tuple[ca.Function, ca.Function] | None = None,
                 prepare_after: int = 0, merit: ca.Function | None = None) -> None:
        if lin.n_in() != 2 or lin.n_out() != 5:
            raise ValueError(f"lin must map (x, p) to (f, grad_f, B, g, jac_g), got "
                             f"{lin.n_in()} inputs and {lin.n_out()} outputs")
        if prepared is not None:
            prepare, lin_p = prepared
            if not isinstance(prepare, ca.Function) or prepare.n_in() != 1:
                raise ValueError("prepared[0] (prepare) must be a casadi.Function of p alone")
            if not isinstance(lin_p, ca.Function) or lin_p.n_in() != 2 + prepare.n_out() or \
                    lin_p.n_out() != 5:
                raise ValueError("prepared[1] must map (x, p, *prepare(p)) to (f, grad_f, B, g, "
                                 "jac_g)")
        if isinstance(prepare_after, bool) or not isinstance(prepare_after, int) or \
                prepare_after < 0:
            raise ValueError(f"prepare_after must be an int >= 0, got {prepare_after!r}")
        self.prepared, self.prepare_after = prepared, prepare_after
        if merit is not None and (not isinstance(merit, ca.Function) or merit.n_in() != 2 or
                                  merit.n_out() != 2):
            raise ValueError("merit must be a casadi.Function mapping (x, p) to (f, g)")
        self.merit = merit
        if not (0 < tol < 1):
            raise ValueError(f"tol must lie in (0, 1), got {tol!r}")
        if not isinstance(max_iter, int) or max_iter < 1:
            raise ValueError(f"max_iter must be an int >= 1, got {max_iter!r}")
        if max_evaluations is not None and (isinstance(max_evaluations, bool) or
                                            not isinstance(max_evaluations, int) or
                                            max_evaluations < 1):
            raise ValueError(f"max_evaluations must be None or an int >= 1, got "
                             f"{max_evaluations!r}")
        self.max_evaluations = max_evaluations
        if isinstance(extra_evaluations, bool) or not isinstance(extra_evaluations, int) or \
                extra_evaluations < 0:
            raise ValueError(f"extra_evaluations must be an int >= 0, got {extra_evaluations!r}")
        if not (isinstance(feasibility_target, (int, float)) and feasibility_target >= 0):
            raise ValueError(f"feasibility_target must be a number >= 0, got "
                             f"{feasibility_target!r}")
        self.extra_evaluations = extra_evaluations
        self.feasibility_target = float(feasibility_target)
        self.lin = lin
        if secant_after is not None and (isinstance(secant_after, bool) or
                                         not isinstance(secant_after, int) or secant_after < 1):
            raise ValueError(f"secant_after must be None or an int >= 1, got {secant_after!r}")
        self.secant_after = secant_after
        self.n = int(lin.numel_in(0))
        self.m = int(lin.numel_out(3))
        self.tol, self.max_iter, self.regularization = float(tol), max_iter, float(regularization)
        self.step_tol = self.tol if step_tol is None else float(step_tol)
        if not self.step_tol > 0:
            raise ValueError(f"step_tol must be > 0, got {step_tol!r}")
        opts = dict(_QP_OPTIONS.get(qpsol, {}))
        opts.update(qp_options or {})
        # each qpOASES instance (conic and buffer memory) prints its license notice when made
        with solver_output_logged(f"conic {qpsol}"):
            self.qp = ca.conic("gn_qp", qpsol, {"h": ca.Sparsity.dense(self.n, self.n),
                                                "a": ca.Sparsity.dense(self.m, self.n)}, opts)
            # zero-copy calls (csmbrl.control.fastcall): no numpy <-> DM conversion per call
            self._qp_b = BufferedFunction(self.qp)
            # the elastic QP (module docstring), in (d, t): J d + t >= lbg - g, J d - t <= ubg - g
            self.qp_elastic = None if self.m == 0 else ca.conic(
                "gn_qp_elastic", qpsol,
                {"h": ca.Sparsity.dense(self.n + self.m, self.n + self.m),
                 "a": ca.Sparsity.dense(2 * self.m, self.n + self.m)}, opts)
        self._lin_b = BufferedLinearization(lin, prepared)
        self._qp_out = [self.qp.index_out(k) for k in ("x", "lam_x", "lam_a")]
        self._merit_b = None if merit is None else BufferedFunction(merit)

    def _eval(self, x: np.ndarray, prepared: bool) -> tuple[
            float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(f, grad_f, B, g, jac_g) at x, by lin (or lin_p on the solve's constants), on the
        p that :meth:`solve` bound to the buffers."""
        f, grad, B, g, J = self._lin_b(x, prepared)
        return float(f[0, 0]), grad.ravel(), B, g.ravel(), J

    def _qp_solve(self, Bk: np.ndarray, grad: np.ndarray, J: np.ndarray, lba: np.ndarray,
                  uba: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[
            np.ndarray, np.ndarray, np.ndarray] | str:
        """(d, lam_x, lam_a) of the QP, or its solver's status when it failed (the failure is
        re-solved by the plain call, whose stats name it)."""
        if self._qp_b(Bk, grad, J, lba, uba, lo, hi) == 0:
            ix, ilx, ila = self._qp_out
            out = self._qp_b.out
            return out[ix].copy(), out[ilx].copy(), out[ila].copy()
        qp = self.qp(h=Bk, g=grad, a=J, lba=lba, uba=uba, lbx=lo, ubx=hi)
        if self.qp.stats().get("success", False):
            return tuple(np.asarray(qp[k]).ravel() for k in ("x", "lam_x", "lam_a"))
        return str(self.qp.stats().get("return_status", ""))

    @staticmethod
    def _violation(g: np.ndarray, lbg: np.ndarray, ubg: np.ndarray) -> np.ndarray:
        return np.maximum(lbg - g, 0.0) + np.maximum(g - ubg, 0.0)

    def _psd(self, B: np.ndarray) -> np.ndarray:
        return positive_definite(B, self.regularization)

    def _elastic_qp(self, Bk: np.ndarray, grad: np.ndarray, J: np.ndarray, g: np.ndarray,
                    lbg: np.ndarray, ubg: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                    nu: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
        """(d, lam_x, lam_g, sum t) of the elastic QP, or None when it fails too:

            min  1/2 d' Bk d + grad' d + nu_e sum(t)   s.t.  lbg - g - t <= J d <= ubg - g + t,
                 lo <= d <= hi,  t >= 0,   nu_e = max(10 nu, 1e3 (1 + ||grad||_inf))

        always feasible (d = 0, t = the violation at x); t carries a tiny curvature so that the
        QP is strictly convex. lam_g of a row is the multiplier of whichever side is active."""
        if self.qp_elastic is None:
            return None
        n, m = self.n, self.m
        nu_e = max(10.0 * nu, 1e3 * (1.0 + float(np.abs(grad).max(initial=0.0))))
        H = np.zeros((n + m, n + m))
        H[:n, :n] = Bk
        H[n:, n:] = np.eye(m) * self.regularization * max(1.0, float(np.abs(Bk).max()))
        eye = np.eye(m)
        A = np.block([[J, eye], [J, -eye]])
        inf = np.full(m, np.inf)
        sol = self.qp_elastic(h=H, g=np.concatenate([grad, np.full(m, nu_e)]), a=A,
                              lba=np.concatenate([lbg - g, -inf]),
                              uba=np.concatenate([inf, ubg - g]),
                              lbx=np.concatenate([lo, np.zeros(m)]),
                              ubx=np.concatenate([hi, inf]))
        if not self.qp_elastic.stats().get("success", False):
            return None
        z = np.asarray(sol["x"]).ravel()
        lam_a = np.asarray(sol["lam_a"]).ravel()
        return (z[:n], np.asarray(sol["lam_x"]).ravel()[:n], lam_a[:m] + lam_a[m:],
                float(np.maximum(z[n:], 0.0).sum()))

    def solve(self, x0: np.ndarray, p: Any, lbx: np.ndarray, ubx: np.ndarray, lbg: np.ndarray,
              ubg: np.ndarray, deadline: float | None = None) -> SQPResult:
        """Solve from ``x0`` (clipped into the bounds) for parameters ``p`` (DM or array)."""
        x = np.clip(np.asarray(x0, dtype=float), lbx, ubx)
        # p bound to the buffers by reference (a DM is converted here: slow for large p)
        p = np.ascontiguousarray(np.asarray(p, dtype=float).ravel(order="F"))
        self._lin_b.bind(p)
        if self._merit_b is not None:
            self._merit_b.bind(1, p)
        lbg = np.broadcast_to(np.asarray(lbg, float), (self.m,))
        ubg = np.broadcast_to(np.asarray(ubg, float), (self.m,))
        lam_x, lam_g = np.zeros(self.n), np.zeros(self.m)
        slowest = 0.0
        prepared = False  # prepare's constants computed (NaN in them shows in lin_p)
        n_eval = 0

        def timed_eval(xx: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray,
                                                np.ndarray]:
            nonlocal slowest, prepared
            t = time.perf_counter()
            if self._lin_b.has_prepared and not prepared and n_eval >= self.prepare_after:
                self._lin_b.prepare()
                prepared = True
            out = self._eval(xx, prepared)
            slowest = max(slowest, time.perf_counter() - t)
            return out

        def timed_merit(xx: np.ndarray) -> tuple[float, None, None, np.ndarray, None]:
            # the budget's last trial: f and g only (no derivatives: nothing would use them)
            nonlocal slowest
            t = time.perf_counter()
            assert self._merit_b is not None
            if self._merit_b(xx) != 0:
                raise RuntimeError(f"evaluation of {self._merit_b.f.name()} failed")
            slowest = max(slowest, time.perf_counter() - t)
            return (float(self._merit_b.dense(0)[0, 0]), None, None,
                    self._merit_b.dense(1).ravel(), None)

        def out_of_time(ahead: float = 0.0) -> bool:
            return deadline is not None and time.perf_counter() + ahead > deadline

        f, grad, B, g, J = timed_eval(x)
        n_eval, nu = 1, 0.0
        v0 = v_x = float(self._violation(g, lbg, ubg).max(initial=0.0))

        def result(x_r: np.ndarray, status: str, success: bool, it: int,
                   steps_r: int = 0, at_x: bool = True) -> SQPResult:
            # at_x: x_r is the current iterate, whose g was evaluated (v_x)
            return SQPResult(x_r, lam_x, lam_g, f, status, success, it, n_eval, steps_r,
                             v_x if at_x else math.nan, v0)

        if not (np.isfinite(f) and np.all(np.isfinite(grad)) and np.all(np.isfinite(g))):
            return result(x, "Non_Finite_Evaluation", False, 0, at_x=False)
        if out_of_time():  # an answer after the deadline is not used, even a converged one
            return result(x, "Deadline_Without_Progress", False, 0)
        # the soft budget's feasibility bar: the target, or the start's own violation
        feasible_enough = max(self.feasibility_target, v0)
        S = np.zeros((self.n, self.n))  # secant correction of B (module docstring)
        stalled = steps = 0
        prev_step: float | None = None  # ||d||_inf of the last step if it was a full step
        mu = 0.0  # Levenberg-Marquardt damping (module docstring)
        radius: float | None = None  # trust box |d|_inf <= radius after a failed search
        for it in range(1, self.max_iter + 1):
            Bk = self._psd(B + S)
            if mu > 0.0:
                Bk = Bk + mu * np.diag(np.maximum(np.diag(Bk), self.regularization
                                                  * max(1.0, float(np.abs(Bk).max()))))
            lo, hi = lbx - x, ubx - x
            if radius is not None:
                lo, hi = np.maximum(lo, -radius), np.minimum(hi, radius)
            qp = self._qp_solve(Bk, grad, J, lbg - g, ubg - g, lo, hi)
            slack = 0.0  # sum of the elastic QP's relaxations of the linearised constraints
            if not isinstance(qp, str):
                d, lam_x, lam_g = qp
            else:
                status = qp
                elastic = self._elastic_qp(Bk, grad, J, g, lbg, ubg, lo, hi, nu)
                if elastic is None:
                    return result(x, "QP_Failed: " + status, False, it)
                d, lam_x, lam_g, slack = elastic
            viol = self._violation(g, lbg, ubg)
            # stationarity of the Lagrangian with the QP's multipliers: grad_f + jac_g' lam_g
            # + lam_x = -Bk d exactly (the QP's optimality), the NLP's dual residual at x
            dual = float(np.abs(Bk @ d).max())
            # converged: that residual (as Ipopt's tol), or the step, within tol; or steps that
            # change the merit by round-off only (3 in a row: nothing can be verified any more)
            step = float(np.abs(d).max())
            # error of x + d: the step, or after a full step the contraction estimate (Convergence)
            err = step if prev_step is None else step * min(1.0, step / max(prev_step, 1e-300))
            small = dual <= self.tol or err <= self.step_tol or stalled >= _STALLED
            # a step held by the trust box says nothing about stationarity
            boxed = radius is not None and step >= radius * (1 - 1e-9)
            if small and not boxed and viol.max(initial=0.0) <= self.tol:
                return result(np.clip(x + d, lbx, ubx), "Solve_Succeeded", True, it,
                              steps + 1, at_x=False)
            # l1 merit: nu above the multipliers makes the QP step a descent direction of phi
            nu = max(nu, 1.1 * float(np.abs(lam_g).max(initial=0.0)), 1e-12)
            phi = f + nu * viol.sum()
            # the linearised violation goes from sum(viol) to at most the elastic slack
            dphi = float(grad @ d) - nu * (viol.sum() - slack)
            accepted = False
            for alpha in _STEP_FRACTIONS:
                if out_of_time(slowest):  # the next evaluation would end past it
                    return result(x, "Deadline" if steps else "Deadline_Without_Progress",
                                  False, it, steps)
                if self.max_evaluations is not None and n_eval >= self.max_evaluations and (
                        n_eval >= self.max_evaluations + self.extra_evaluations
                        or (steps > 0 and viol.max(initial=0.0) <= feasible_enough)):
                    return result(x, "Evaluation_Limit" if steps else
                                  "Evaluation_Limit_Without_Progress", False, it, steps)
                x_t = np.clip(x + alpha * d, lbx, ubx)
                # the trial that reaches the budget (or its soft extension) is evaluated
                # without derivatives: the solve ends there unless the soft budget goes on
                last = self._merit_b is not None and self.max_evaluations is not None and (
                    n_eval + 1 == self.max_evaluations or
                    n_eval + 1 >= self.max_evaluations + self.extra_evaluations)
                trial: tuple[Any, ...] = timed_merit(x_t) if last else timed_eval(x_t)
                n_eval += 1
                f_t, g_t = trial[0], trial[3]
                if np.isfinite(f_t) and np.all(np.isfinite(g_t)):
                    phi_t = f_t + nu * self._violation(g_t, lbg, ubg).sum()
                    slack = _ROUNDOFF * (1.0 + abs(phi))
                    if phi_t <= phi + _ARMIJO * alpha * min(dphi, 0.0) + slack:
                        accepted = True
                        break
            if not accepted:
                # the model is not trusted this far: damp it and retry from the same point within
                # a box below the smallest fraction tried (every direction, also those of tiny
                # curvature that the damping relative to diag(B) leaves long)
                mu, prev_step = max(10.0 * mu, _MU_MIN), None
                radius = (_STEP_FRACTIONS[-1] * step / 2 if radius is None else radius / 8)
                if mu > _MU_MAX or radius <= 1e-14 * (1.0 + float(np.abs(x).max())):
                    return result(x, "Line_Search_Failed", False, it)
                continue
            prev_step = step if alpha == 1.0 and mu == 0.0 and radius is None else None
            if radius is not None and alpha == 1.0:  # the model held: widen the box, or drop it
                radius = None if step < radius / 2 else 4 * radius
            mu = mu / 10.0 if alpha == 1.0 and mu > _MU_MIN else (0.0 if alpha == 1.0 else mu)
            if trial[1] is None:  # a last trial without derivatives, accepted
                v_t = float(self._violation(trial[3], lbg, ubg).max(initial=0.0))
                assert self.max_evaluations is not None
                if n_eval >= self.max_evaluations + self.extra_evaluations or \
                        v_t <= feasible_enough:  # the budget stops here (the check above)
                    x, f, g, v_x = x_t, trial[0], trial[3], v_t
                    return result(x, "Evaluation_Limit", False, it, steps + 1)
                if out_of_time(slowest):
                    x, f, g, v_x = x_t, trial[0], trial[3], v_t
                    return result(x, "Deadline", False, it, steps + 1)
                # the soft budget goes on: derivatives at x_t, counted as the same evaluation
                # (the budget counts points evaluated, as without the merit function)
                trial = timed_eval(x_t)
            f_n, grad_n, B_n, g_n, J_n = trial
            if not (np.all(np.isfinite(grad_n)) and np.all(np.isfinite(J_n))):
                return SQPResult(x_t, lam_x, lam_g, f_n, "Non_Finite_Evaluation", False, it,
                                 n_eval, start_violation=v0)
            steps += 1
            stalled = stalled + 1 if abs(phi_t - phi) <= slack else 0
            if self.secant_after is not None and it >= self.secant_after:
                S = structured_secant(S, B_n, x_t - x, grad_n + J_n.T @ lam_g - grad - J.T @ lam_g)
            x, f, grad, B, g, J = x_t, f_n, grad_n, B_n, g_n, J_n
            v_x = float(self._violation(g, lbg, ubg).max(initial=0.0))
        return result(x, "Maximum_Iterations_Exceeded" if steps else
                      "Maximum_Iterations_Without_Progress", False, self.max_iter, steps)
