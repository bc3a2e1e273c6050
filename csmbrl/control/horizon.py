"""The pMPC horizon (paper Eq. 10) rolled out once, as the pieces its solvers need.

Problem
-------
Single shooting over the decisions x = [u_1; ...; u_H] (H U,) with parameters
p = [theta (P,); s_1 (2D,); refs (H R,); n_inv (1,); var_ref (n_pos,)]:

    s_hat_1 = s_1,   s_hat_{k+1} = f_d(s_hat_k, u_k, theta)                         (Eq. 9)
    cost    = sum_{k=1}^{H} l(s_hat_{k+1}, ref_k)                                 (Eq. 10)
    g       = [u_k - u_min(s_hat_k); u_max(s_hat_k) - u_k],  k = 2..H  (>= 0)      (Eqs. 11-14)

The limits of step 1 depend on the parameter s_1 only: the solvers get them as simple bounds.
When the loss reads no variance entry, s_hat_{H+1} only needs its mean (``f_last``: no pair
terms); the logs still get the full last state from the same rollout.

Gauss-Newton linearisation
--------------------------
    dS_{k+1} = A_k dS_k + B_k E_k,   A_k = d s_hat_{k+1} / d s_hat_k,  B_k = d s_hat_{k+1} / d u_k
    grad_f   = sum_k dS_{k+1}' grad_s l_k,     B = sum_k dS_{k+1}' H_k dS_{k+1}

with E_k the selector of u_k and H_k a positive semi-definite curvature model of the loss in s
(the loss's own, e.g. :func:`csmbrl.control.losses.pose_loss_hessian`, or its exact Hessian,
lifted to PSD by the solver). Only first derivatives of f_d enter: one fused value-and-Jacobian
call per step (:func:`csmbrl.model.fd.build_fd_linearization`).

Contract
--------
:func:`build_horizon` gives the NLP (cost, g) and the ``trajectory`` function for results and
logs; :func:`build_gauss_newton` gives ``lin(x, p) -> (f, grad_f, B, g, jac_g)`` for
:class:`csmbrl.control.sqp.GaussNewtonSQP` (and ``B`` for Ipopt's Hessian);
:func:`build_gauss_newton_prepared` gives the same with step 1 from per-solve constants.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import casadi as ca

from csmbrl.model.first_step import FirstStep

__all__ = ["Horizon", "PreparedGaussNewton", "as_sx", "build_horizon", "build_gauss_newton",
           "build_gauss_newton_prepared", "check_function",
           "generic_linearization", "limits_linearization", "loss_linearization", "mean_only",
           "reads_variance"]


def as_sx(f: ca.Function) -> ca.Function:
    """``f`` evaluated on SX symbols: one flat scalar graph (casadi's ``expand`` of a graph with
    ``map`` nodes gives a function whose derivatives fail to build in casadi 3.8.2)."""
    args = [ca.SX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    return ca.Function(f.name(), args, f.call(args), f.name_in(), f.name_out())


def mean_only(f_d: ca.Function, D: int) -> ca.Function | None:
    """mu_next (D,) = the first D outputs of f_d as a pruned SX graph; None if f_d cannot be
    evaluated symbolically (e.g. an external library)."""
    args = [ca.SX.sym(f_d.name_in(i), f_d.sparsity_in(i)) for i in range(3)]
    try:
        out = f_d.call(args)[0]
    except RuntimeError:
        return None
    return ca.Function("f_d_mean", args, [out[:D]], ["s", "u", "theta"], ["mu_next"])


def reads_variance(loss: ca.Function, D: int) -> bool:
    """True when the loss depends structurally on the variance entries s[D:]."""
    return any(c >= D for c in loss.sparsity_jac(0, 0).get_col())


def check_function(f: Any, what: str, n_in: int, n_out: int | None) -> ca.Function:
    """``n_out`` None: at least one output (the first is used)."""
    if not isinstance(f, ca.Function):
        raise TypeError(f"{what} must be a casadi.Function, got {type(f).__name__}")
    if f.n_in() != n_in or (f.n_out() != n_out if n_out else f.n_out() < 1):
        raise ValueError(f"{what} must have {n_in} inputs and {n_out or 'at least 1'} "
                         f"output(s), got {f.n_in()} and {f.n_out()}")
    for i in range(n_in):
        if f.size2_in(i) != 1 and f.size1_in(i) != 1 and f.numel_in(i) > 0:
            raise ValueError(f"{what} input {f.name_in(i)!r} must be a vector")
    return f


class Horizon(NamedTuple):
    """Symbols ``x`` (H U,), ``p``; the unscaled ``cost``; ``g`` (2 U (H - 1),);
    ``trajectory(u, p) -> states (H+1, 2D), cost, Ks (H,), Kt (H, U), u_min, u_max (H, U),
    sigma_p_norm (H,)``; whether the last step was pruned to its mean."""

    x: ca.MX
    p: ca.MX
    cost: ca.MX
    g: ca.MX
    trajectory: ca.Function
    pruned_last_step: bool


def _symbols(H: int, U: int, D: int, R: int, P: int, n_pos: int) -> tuple[ca.MX, ...]:
    x = ca.MX.sym("u", H * U)
    theta = ca.MX.sym("theta", P)
    s0 = ca.MX.sym("s0", 2 * D)
    refs = ca.MX.sym("refs", H * R)
    n_inv = ca.MX.sym("n_inv", 1)
    var_ref = ca.MX.sym("var_ref", n_pos)  # Sigma_p^0 of measure "prior" (limits)
    return x, theta, s0, refs, n_inv, var_ref, ca.vertcat(theta, s0, refs, n_inv, var_ref)


def build_horizon(f: ca.Function, f_full: ca.Function, f_last: ca.Function | None,
                  loss: ca.Function, limits_fn: ca.Function, H: int) -> Horizon:
    """The horizon with ``f`` in the NLP (MX or its SX expansion), ``f_full`` (the f_d as given)
    for the logged states and ``f_last`` (mean of s_hat_{H+1}, or None) for the last cost."""
    U, D, R, P = (int(f_full.numel_in(1)), int(f_full.numel_in(0)) // 2,
                  int(loss.numel_in(1)), int(f_full.numel_in(2)))
    x, theta, s0, refs, n_inv, var_ref, p = _symbols(H, U, D, R, P, limits_fn.numel_in(2))
    s = s0
    states, lims, g = [s0], [], []
    cost = log_cost = 0
    for k in range(H):
        uk = x[k * U:(k + 1) * U]
        lim = limits_fn(s=s, n_inv=n_inv, var_ref=var_ref)
        lims.append(lim)
        if k > 0:  # step 1 limits are simple bounds (the module docstring)
            g += [uk - lim["u_min"], lim["u_max"] - uk]
        ref = refs[k * R:(k + 1) * R]
        s_next = f(s, uk, theta)
        s_log = s_next if f is f_full else f_full(s, uk, theta)
        s_cost = s_next
        if k == H - 1 and f_last is not None:
            s_cost = ca.vertcat(f_last(s, uk, theta), ca.MX.zeros(D))
        cost = cost + loss.call([s_cost, ref])[0]
        log_cost = log_cost + loss.call([s_log, ref])[0]
        states.append(s_log)
        s = s_next
    trajectory = ca.Function(
        "trajectory", [x, p],
        [ca.horzcat(*states).T, log_cost,
         *[ca.horzcat(*[lm[key] for lm in lims]).T
           for key in ("Ks", "Kt", "u_min", "u_max", "sigma_p_norm")]],
        ["u", "p"], ["states", "cost", "Ks", "Kt", "u_min", "u_max", "sigma_p_norm"])
    return Horizon(x, p, cost, ca.vertcat(*g) if g else ca.MX(0, 1), trajectory,
                   f_last is not None)


def generic_linearization(f_d: ca.Function) -> ca.Function:
    """(s, u, theta) -> (s_next, jac_s, jac_u) of any f_d, by its own Jacobian (custom or AD);
    ``build_fd_linearization`` is the fused, faster one of a ``DynamicsModel``."""
    s, u, theta = (ca.MX.sym(f_d.name_in(i), f_d.sparsity_in(i)) for i in range(3))
    out = f_d(s, u, theta)
    return ca.Function("f_d_lin", [s, u, theta],
                       [out, ca.jacobian(out, s), ca.jacobian(out, u)],
                       ["s", "u", "theta"], ["s_next", "jac_s", "jac_u"])


def loss_linearization(loss: ca.Function, loss_hessian: ca.Function | None) -> ca.Function:
    """(s, ref) -> (l, grad_s l (2D,), H (2D, 2D)): H from ``loss_hessian(s, ref)`` when given
    (a PSD curvature model), else the exact Hessian of l in s (the solver lifts it to PSD)."""
    s = ca.SX.sym("s", loss.sparsity_in(0))
    ref = ca.SX.sym("ref", loss.sparsity_in(1))
    l = loss.call([s, ref])[0]
    if loss_hessian is None:
        hess, grad = ca.hessian(l, s)
    else:
        grad = ca.gradient(l, s)
        hess = loss_hessian.call([s, ref])[0]
    return ca.Function("loss_lin", [s, ref], [l, grad, ca.densify(hess)],
                       ["s", "ref"], ["l", "grad_s", "hess_s"])


def limits_linearization(limits_fn: ca.Function) -> ca.Function:
    """(s, n_inv, var_ref) -> (u_min, u_max, d u_min / d s (U, 2D), d u_max / d s (U, 2D))."""
    s = ca.SX.sym("s", limits_fn.sparsity_in(0))
    n_inv = ca.SX.sym("n_inv", limits_fn.sparsity_in(1))
    var_ref = ca.SX.sym("var_ref", limits_fn.sparsity_in(2))
    out = limits_fn(s=s, n_inv=n_inv, var_ref=var_ref)
    lo, hi = out["u_min"], out["u_max"]
    return ca.Function("limits_lin", [s, n_inv, var_ref],
                       [lo, hi, ca.densify(ca.jacobian(lo, s)), ca.densify(ca.jacobian(hi, s))],
                       ["s", "n_inv", "var_ref"], ["u_min", "u_max", "jac_min", "jac_max"])


class PreparedGaussNewton(NamedTuple):
    """``prepare(p) -> consts`` once per solve and ``lin(x, p, *consts) -> (f, grad_f, B, g,
    jac_g)`` per evaluation: :func:`build_gauss_newton` with step 1 from the constants of
    :mod:`csmbrl.model.first_step`."""

    prepare: ca.Function
    lin: ca.Function


def build_gauss_newton(f_lin: ca.Function, f_last_lin: ca.Function | None, loss: ca.Function,
                       loss_hessian: ca.Function | None, limits_fn: ca.Function,
                       H: int) -> ca.Function:
    """``lin(x, p) -> (f, grad_f (n,), B (n, n), g (m,), jac_g (m, n))`` of the horizon (module
    docstring); ``f_last_lin`` (mean of s_hat_{H+1} and its Jacobian) or None for the full
    step; n = H U, m = 2 U (H - 1); f unscaled."""
    x, p, _, outs = _gauss_newton(f_lin, f_last_lin, loss, loss_hessian, limits_fn, H, None)
    return ca.Function("gn_lin", [x, p], outs, ["x", "p"], ["f", "grad_f", "B", "g", "jac_g"])


def build_gauss_newton_prepared(f_lin: ca.Function, f_last_lin: ca.Function | None,
                                loss: ca.Function, loss_hessian: ca.Function | None,
                                limits_fn: ca.Function, H: int,
                                first_step: FirstStep) -> PreparedGaussNewton:
    """:func:`build_gauss_newton` with step 1, s_hat_2 = f_d(s_1, u_1), from ``first_step``
    (a :class:`csmbrl.model.first_step.FirstStep` of the same f_d): its constants depend on p only
    (s_1 and theta) and are computed once per solve by ``prepare``."""
    x, p, consts, outs = _gauss_newton(f_lin, f_last_lin, loss, loss_hessian, limits_fn, H,
                                       first_step)
    P = int(f_lin.numel_in(2))
    D2 = int(f_lin.numel_in(0))
    prepare = ca.Function("gn_prepare", [p], first_step.prepare(p[P:P + D2], p[:P]), ["p"],
                          first_step.prepare.name_out())
    lin = ca.Function("gn_lin_prepared", [x, p, *consts], outs,
                      ["x", "p", *first_step.prepare.name_out()],
                      ["f", "grad_f", "B", "g", "jac_g"])
    return PreparedGaussNewton(prepare, lin)


def _gauss_newton(f_lin: ca.Function, f_last_lin: ca.Function | None, loss: ca.Function,
                  loss_hessian: ca.Function | None, limits_fn: ca.Function, H: int,
                  first_step: FirstStep | None) -> tuple[ca.MX, ca.MX, list[ca.MX], list[ca.MX]]:
    """Symbols x, p, the first step's constants (none without ``first_step``) and the outputs
    (f, grad_f, B, g, jac_g) of the Gauss-Newton linearisation (module docstring)."""
    U, D, R, P = (int(f_lin.numel_in(1)), int(f_lin.numel_in(0)) // 2,
                  int(loss.numel_in(1)), int(f_lin.numel_in(2)))
    n = H * U
    x, theta, s0, refs, n_inv, var_ref, p = _symbols(H, U, D, R, P, limits_fn.numel_in(2))
    consts = [] if first_step is None else [
        ca.MX.sym(first_step.prepare.name_out(i), first_step.prepare.sparsity_out(i))
        for i in range(first_step.prepare.n_out())]
    l_lin = loss_linearization(loss, loss_hessian)
    g_lin = limits_linearization(limits_fn)
    s, dS = s0, ca.MX(2 * D, n)
    f = 0
    grad = ca.MX(n, 1)
    B = ca.MX(n, n)
    g, jac_g = [], []
    for k in range(H):
        uk = x[k * U:(k + 1) * U]
        E = ca.DM(U, n)
        for j in range(U):
            E[j, k * U + j] = 1.0
        if k > 0:
            lo, hi, j_lo, j_hi = g_lin(s, n_inv, var_ref)
            g += [uk - lo, hi - uk]
            jac_g += [E - ca.mtimes(j_lo, dS), ca.mtimes(j_hi, dS) - E]
        if k == H - 1 and f_last_lin is not None:
            mu, A_s, A_u = f_last_lin(s, uk, theta)
            s = ca.vertcat(mu, ca.MX.zeros(D))
            dS = ca.vertcat(ca.mtimes(A_s, dS) + ca.mtimes(A_u, E), ca.MX(D, n))
        elif k == 0 and first_step is not None:  # s_1 is a parameter: no jac_s
            s, A_u = first_step.step(uk, s, theta, *consts)
            dS = ca.mtimes(A_u, E)
        else:
            s, A_s, A_u = f_lin(s, uk, theta)
            dS = ca.mtimes(A_u, E) if k == 0 else ca.mtimes(A_s, dS) + ca.mtimes(A_u, E)
        l, gl, Hl = l_lin(s, refs[k * R:(k + 1) * R])
        f = f + l
        grad = grad + ca.mtimes(dS.T, gl)
        B = B + ca.mtimes(dS.T, ca.mtimes(Hl, dS))
    G = ca.vertcat(*g) if g else ca.MX(0, 1)
    JG = ca.vertcat(*jac_g) if jac_g else ca.MX(0, n)
    return x, p, consts, [f, grad, ca.densify(B), G, ca.densify(JG)]
