"""The callbacks through which Ipopt works on the pMPC's Gauss-Newton model ("ipopt-gn",
:mod:`csmbrl.control.solvers`).

Linearisation
-------------
:class:`MemoLinearization` evaluates the horizon's fused linearisation ``lin(x, p) -> (f,
grad_f, B, g, jac_g)`` once per point x and answers all of Ipopt's oracle calls there from it.

Hard deadline
-------------
Ipopt looks at its clock (``max_wall_time``) once per iteration only. Past a solve's hard
deadline the memo refuses new points (a failed evaluation): Ipopt cuts its step without
evaluating, and :class:`DeadlineStop`, its iteration callback, ends the solve at the next
iteration; the backend returns the iterate.

Hessian
-------
:class:`GaussNewtonHessian`: W = PD(lam_f c B + S), the Gauss-Newton model with "sqp-gn"'s
structured secant correction S, made positive definite, and the last accepted iterate. PD takes
the place of Ipopt's inertia correction delta I, which shortens every direction.

Measurements behind these choices: docs/design.md, "Design notes and measurements".
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from csmbrl.control.fastcall import BufferedLinearization
from csmbrl.control.sqp import positive_definite, structured_secant

__all__ = ["DeadlineStop", "GaussNewtonHessian", "MemoLinearization"]


class MemoLinearization(ca.Callback):
    """``lin(x, p)`` evaluated once per point x, as a callback of x alone: Ipopt asks for f, g,
    grad_f, jac_g and the Hessian at one point in separate calls, and each would roll the
    horizon out again; the trial points of its line search then also come with their
    derivatives, as in ``sqp-gn``. p is fixed within a solve and bound by :meth:`forget` before
    each (by reference, through casadi's buffers: a callback input p would be copied into a new
    DM at each oracle call). With ``prepared`` (a
    :class:`csmbrl.control.horizon.PreparedGaussNewton` of the same horizon) the points after
    the first ``prepare_after`` of a solve are evaluated by its ``lin`` on the constants its
    ``prepare`` computes once.

    A solve may carry a hard deadline (:meth:`forget`): past it a new point is not evaluated and
    the call reports failure, which Ipopt meets by cutting its step at once (no evaluation);
    :attr:`expired` then says so."""

    def __init__(self, lin: ca.Function,
                 prepared: tuple[ca.Function, ca.Function] | None = None,
                 prepare_after: int = 0) -> None:
        ca.Callback.__init__(self)
        self.lin = lin
        self._buffered = BufferedLinearization(lin, prepared)
        self._prepare_after = prepare_after
        self._prepared = False
        self._n_eval = 0
        self._key: bytes | None = None
        self._out: list[np.ndarray] = []
        #: solves begun (forget calls): GaussNewtonHessian restarts its correction at each
        self.solves = 0
        #: the current solve met its hard deadline (a point was refused)
        self.expired = False
        self._deadline: float | None = None
        # (f, max violation of g >= 0) at each point of the current solve, by x's bytes
        self._seen: dict[bytes, tuple[float, float]] = {}
        # row-major flat positions of each output's nonzeros, for dense() (index arrays made
        # once: a (rows, cols) pair of lists is converted at every call)
        self._shapes = [lin.sparsity_out(i).shape for i in range(5)]
        self._flat = [np.ravel_multi_index(lin.sparsity_out(i).get_triplet(), self._shapes[i])
                      for i in range(5)]
        self.construct("gn_lin_memo", {})

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return 5

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return self.lin.sparsity_in(0)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return self.lin.sparsity_out(i)

    def get_name_in(self, i: int) -> str:
        return self.lin.name_in(0)

    def get_name_out(self, i: int) -> str:
        return self.lin.name_out(i)

    def past_deadline(self) -> bool:
        """The solve refused a point, or its hard deadline has passed."""
        return self.expired or (self._deadline is not None and
                                time.perf_counter() > self._deadline)

    @property
    def evaluations(self) -> int:
        """Points of the current solve at which lin was evaluated."""
        return self._n_eval

    def forget(self, p: np.ndarray, deadline: float | None = None) -> None:
        """A new solve, with parameters ``p`` (read in place until the next forget), and its
        hard ``deadline`` (``time.perf_counter`` seconds; None: none)."""
        self._buffered.bind(p)
        self._deadline = deadline
        self.expired = False
        self._seen = {}
        self._key = None
        self._prepared = False
        self._n_eval = 0
        self.solves += 1

    def has_reverse(self, nadj: int) -> bool:
        return True

    def get_reverse(self, nadj: int, name: str, inames: list[str], onames: list[str],
                    opts: dict[str, Any]) -> ca.Function:
        """Adjoints of f and g in x from the outputs themselves (grad_f' a_f + jac_g' a_g);
        casadi builds Ipopt's nlp_grad (f, g and their adjoints) from it. Adjoints of the
        derivative outputs (second derivatives) are not available: NaN, never a silent 0; p is
        no input (no theta derivatives, as ``fd_function(theta_derivatives=False)``). The
        pMPC's Ipopt never asks for them (no lam_p)."""
        lin = self.lin
        ins = [ca.MX.sym("i0", lin.sparsity_in(0))]
        outs = [ca.MX.sym(f"o{i}", lin.sparsity_out(i)) for i in range(5)]
        seeds = [ca.MX.sym(f"a{i}", lin.size1_out(i), nadj * lin.size2_out(i))
                 for i in range(5)]
        _, grad, _, _, jac = outs
        a_f, a_grad, a_B, a_g, a_J = seeds
        other = ca.sum1(ca.sum2(ca.fabs(a_grad))) + ca.sum1(ca.sum2(ca.fabs(a_B))) + \
            ca.sum1(ca.sum2(ca.fabs(a_J)))
        poison = ca.if_else(other > 0, np.nan, 0.0)
        adj_x = ca.mtimes(grad, a_f) + ca.mtimes(jac.T, a_g) + poison
        return ca.Function(name, ins + outs + seeds, [adj_x], inames, onames, opts)

    def has_eval_buffer(self) -> bool:
        return True

    def eval_buffer(self, arg: list[memoryview], res: list[memoryview | None]) -> int:
        """Copy-free evaluation: casadi's buffers hold x and the outputs' nonzeros in lin's
        sparsity, so no DM is made per output and call; outputs not asked for are None."""
        # a null input is casadi's encoding of x = 0
        x = np.zeros(self.lin.nnz_in(0)) if arg[0] is None else np.frombuffer(arg[0],
                                                                              dtype=np.float64)
        if not self._evaluate(x):
            return 1  # past the deadline: a failed evaluation for Ipopt
        for r, value in zip(res, self._out, strict=True):
            if r is not None:
                np.frombuffer(r, dtype=np.float64)[:] = value
        return 0

    def _evaluate(self, x: np.ndarray, force: bool = False) -> bool:
        """lin's nonzeros at x into ``_out`` (kept for the next call at the same x); False when
        x is a new point past the solve's deadline (not evaluated) and not ``force``."""
        key = x.tobytes()
        if key != self._key:
            if not force and self._deadline is not None and \
                    time.perf_counter() > self._deadline:
                self.expired = True
                return False
            self._key = None  # the buffers change below: a failed evaluation leaves no cache
            use_prepared = self._buffered.has_prepared and self._n_eval >= self._prepare_after
            if use_prepared and not self._prepared:
                self._buffered.prepare()
                self._prepared = True
            self._out = self._buffered.nonzeros(x, use_prepared)
            self._key = key
            self._n_eval += 1
            self._seen[key] = (float(self._out[0][0]), float(np.max(-self._out[3], initial=0.0)))
        return True

    def evaluated(self, x: np.ndarray) -> tuple[float, float] | None:
        """(f, max violation of g >= 0) at x where the current solve evaluated lin there
        (bit-identical x), else None: the pMPC's check of a stopped iterate then needs no
        roll-out of its own."""
        return self._seen.get(np.ascontiguousarray(x, dtype=np.float64).tobytes())

    def dense(self, x: np.ndarray) -> tuple[np.ndarray, ...]:
        """(grad_f (n,), B (n, n), jac_g (m, n)) of lin at x, dense, also past the deadline:
        the cached point's when Ipopt asked for it already (as it does before its Hessian)."""
        self._evaluate(np.ascontiguousarray(x, dtype=np.float64), force=True)
        out = []
        for i in (1, 2, 4):
            a = np.zeros(self._shapes[i])
            a.ravel()[self._flat[i]] = self._out[i]
            out.append(a)
        return out[0].ravel(), out[1], out[2]


class GaussNewtonHessian(ca.Callback):
    """Ipopt's Hessian of the Lagrangian for the Gauss-Newton model ("ipopt-gn"), upper
    triangle (n, n):

        W_k = PD(lam_f c B(x_k) + S_k),   S_k = structured_secant(S_{k-1}, lam_f c B(x_k), s, y)
        s = x_k - x_{k-1},   y = lam_f c (grad_f(x_k) - grad_f(x_{k-1})) + (J_k - J_{k-1})' lam_g

    S (``csmbrl.control.sqp.structured_secant``, the correction of "sqp-gn"): the Gauss-Newton model
    alone leaves out the dynamics' second derivatives times the pose loss's gradient, which does
    not vanish at the optimum of a norm; Ipopt's line search then backtracks and its iterations
    stall (docs/pmpc.md). S restarts at each solve and is updated from the ``secant_after``-th
    point of a solve on (None: S = 0).

    PD (``csmbrl.control.sqp.positive_definite`` with ``regularization``; None: W as it is) flips
    and floors the eigenvalues, as "sqp-gn" does for its QP: the PSB correction need not keep W
    positive definite, and Ipopt's own inertia correction adds delta I and so shortens every
    direction, not the negative ones.

    x_k are the points Ipopt asks the Hessian at with lam_f > 0, its accepted iterates: the last
    one of a solve is :attr:`iterate`. lam_f = 0 (Ipopt's restoration phase): W = 0."""

    def __init__(self, memo: MemoLinearization, cost_scale: float, secant_after: int | None,
                 regularization: float | None) -> None:
        ca.Callback.__init__(self)
        self._memo = memo
        self._c = float(cost_scale)
        self._after = secant_after
        self._reg = regularization
        self._n = memo.lin.size1_in(0)
        self._m = memo.lin.size1_out(3)
        self._solve = -1
        self._S = np.zeros((self._n, self._n))
        self._prev: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._points = 0
        #: the last point of the current solve W was asked at with lam_f > 0 (None: none yet)
        self.iterate: np.ndarray | None = None
        self._sparsity = ca.Sparsity.upper(self._n)
        # row-major flat positions of its nonzeros, in casadi's order
        self._upper = np.ravel_multi_index(self._sparsity.get_triplet(), (self._n, self._n))
        self.construct("gn_hessian", {})

    def get_n_in(self) -> int:
        return 3

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense((self._n, 1, self._m)[i], 1)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return self._sparsity

    def get_name_in(self, i: int) -> str:
        return ("x", "lam_f", "lam_g")[i]

    def get_name_out(self, i: int) -> str:
        return "hess_gamma_x_x"

    def has_eval_buffer(self) -> bool:
        return True

    def eval_buffer(self, arg: list[memoryview | None], res: list[memoryview | None]) -> int:
        """Through casadi's buffers, as the linearisation's callback (no DM per call)."""
        sizes = (self._n, 1, self._m)
        x, lam_f, lam_g = (np.zeros(k) if a is None else np.frombuffer(a, dtype=np.float64)
                           for a, k in zip(arg, sizes, strict=True))  # None: casadi's 0
        if res[0] is not None:
            np.frombuffer(res[0], dtype=np.float64)[:] = self._hessian(
                x.copy(), float(lam_f[0]), lam_g.copy()).ravel()[self._upper]
        return 0

    def eval(self, arg: list[ca.DM]) -> list[ca.DM]:
        W = self._hessian(np.asarray(arg[0], dtype=float).ravel(), float(arg[1]),
                          np.asarray(arg[2], dtype=float).ravel())
        return [ca.DM(self._sparsity, W.ravel()[self._upper])]

    def _hessian(self, x: np.ndarray, lam_f: float, lam_g: np.ndarray) -> np.ndarray:
        """W (n, n) at x (class docstring); updates the correction."""
        if self._memo.solves != self._solve:  # a new solve: the correction starts again
            self._solve = self._memo.solves
            self._S[:] = 0.0
            self._prev = None
            self._points = 0
            self.iterate = None
        grad, B, J = self._memo.dense(x)
        W = lam_f * self._c * B
        if lam_f > 0:
            if self._after is not None:
                if self._prev is not None and self._points >= self._after:
                    xp, gp, Jp = self._prev
                    y = lam_f * self._c * (grad - gp) + (J - Jp).T @ lam_g
                    self._S = structured_secant(self._S, W, x - xp, y)
                W = W + self._S
                self._prev = (x, grad, J)
                self._points += 1
            if self._reg is not None:
                W = positive_definite(W, self._reg)
            self.iterate = x
        return W


class DeadlineStop(ca.Callback):
    """Ipopt's iteration callback (casadi's ``iteration_callback``): asks Ipopt to stop (status
    "User_Requested_Stop") at the first iteration, of the solve or of its restoration phase,
    after ``memo`` refused a point or its hard deadline passed. Refused points alone end an
    iteration, not the solve: Ipopt would go on to its iteration limit on refused trial points
    (tests/test_sqp.py). The inputs (nlpsol's outputs at the iterate) are not read."""

    def __init__(self, memo: MemoLinearization, nx: int, ng: int, n_p: int) -> None:
        ca.Callback.__init__(self)
        self._memo = memo
        self._sizes = (nx, 1, ng, nx, ng, n_p)
        self.construct("gn_deadline_stop", {})

    def get_n_in(self) -> int:
        return 6

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self._sizes[i], 1)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(1, 1)

    def has_eval_buffer(self) -> bool:
        return True

    def eval_buffer(self, arg: list[memoryview | None], res: list[memoryview | None]) -> int:
        if res[0] is not None:
            np.frombuffer(res[0], dtype=np.float64)[0] = float(self._memo.past_deadline())
        return 0

    def eval(self, arg: list[ca.DM]) -> list[ca.DM]:
        return [ca.DM(float(self._memo.past_deadline()))]
