"""csmbrl.control.fastcall's buffered calls against casadi's plain calls."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from csmbrl.control.fastcall import BufferedFunction


def test_dense_and_sparse_inputs_and_outputs_match_the_plain_call() -> None:
    x, A = ca.SX.sym("x", 3), ca.SX.sym("A", ca.Sparsity.lower(3))  # a sparse input
    f = ca.Function("f", [x, A], [ca.mtimes(A, x), ca.diag(x) + A, ca.sumsqr(x) * A[0, 0]])
    bf = BufferedFunction(f)
    rng = np.random.default_rng(0)
    for _ in range(5):
        xv, Av = rng.normal(size=3), np.tril(rng.normal(size=(3, 3)))
        assert bf(xv, Av) == 0
        ref = f(xv, Av)
        for i in range(f.n_out()):
            np.testing.assert_array_equal(bf.dense(i), np.asarray(ref[i]))
    # the upper triangle of a lower-triangular input is not read (its structural zeros)
    bf(xv, Av + np.triu(np.ones((3, 3)), 1))
    np.testing.assert_array_equal(bf.dense(0), np.asarray(f(xv, Av)[0]))
    with pytest.raises(ValueError, match="takes 2 inputs"):
        bf(xv, Av, xv)


def test_a_bound_input_is_read_in_place() -> None:
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p", 4)
    f = ca.Function("f", [x, p], [ca.dot(x, p[:2]) + p[3]])
    bf = BufferedFunction(f)
    p_arr = np.array([1.0, 2.0, 0.0, 3.0])
    bf.bind(1, p_arr)
    bf(np.array([1.0, 1.0]))
    assert bf.dense(0)[0, 0] == 6.0
    p_arr[3] = -3.0  # a change of the bound array shows in the next call, with no copy
    bf(np.array([1.0, 1.0]))
    assert bf.dense(0)[0, 0] == 0.0
    for bad in (np.zeros(3), np.zeros(4, dtype=np.float32), np.zeros((4, 2))[:, 0]):
        with pytest.raises(ValueError, match="C-contiguous float64"):
            bf.bind(1, bad)


def test_a_buffered_qp_fails_exactly_where_the_plain_one_does() -> None:
    # csmbrl.control.sqp reads a QP's success from the buffer's return flag (stats() describes only
    # the plain calls): over feasible and infeasible random QPs the flag is 0 exactly when the
    # plain call's stats say success, and the solutions are the same numbers
    n, m = 4, 5
    opts = {"printLevel": "none", "error_on_fail": False, "sparse": False}
    qp = ca.conic("q", "qpoases", {"h": ca.Sparsity.dense(n, n),
                                   "a": ca.Sparsity.dense(m, n)}, opts)
    bq = BufferedFunction(qp)
    rng = np.random.default_rng(1)
    outcomes = set()
    for _ in range(200):
        L = rng.normal(size=(n, n))
        H, g, A = L @ L.T + 1e-6 * np.eye(n), rng.normal(size=n), rng.normal(size=(m, n))
        lba = rng.normal(size=m) * rng.choice([0.1, 10.0])  # 10: often infeasible in the box
        uba, lbx, ubx = np.full(m, np.inf), -np.ones(n), np.ones(n)
        flag = bq(H, g, A, lba, uba, lbx, ubx)
        sol = qp(h=H, g=g, a=A, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        success = bool(qp.stats()["success"])
        outcomes.add(success)
        assert (flag == 0) == success
        if success:
            np.testing.assert_array_equal(bq.out[qp.index_out("x")], np.asarray(sol["x"]).ravel())
    assert outcomes == {True, False}
