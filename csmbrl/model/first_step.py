"""The first step of the pMPC horizon, s_hat_2 = f_d(s_1, u_1) (paper Eqs. 5-6, 9), from
constants computed once per solve.

Problem
-------
The planning state s_1 = [mu (D,); var (D,)] is a parameter of the NLP; only the control u_1
(U,) is a decision. In one output's moments (:mod:`csmbrl.model.moments`), with z = [mu; u],
m = W z + b, c = cos m, sn = sin m, v = [c; sn] (2M,):

    e    = exp(-(Wv o Wv) var / 2)                     (M,)       depends on s_1 only
    E+-_p = exp(+-S_p - (s_i + s_j) / 2), p = (i <= j)  (M (M+1) / 2,)   s_1 only
    <Q, Gamma> = v' K v,   K = (K0 + K0') / (2M),  K0 = [[A, Dm], [Em, Bm]]   (2M, 2M)

with the upper-triangular A_ij = E+_p gp_p + E-_p gm_p (the c_i c_j terms), Bm_ij = E+_p gp_p -
E-_p gm_p (sn_i sn_j), Dm_ij = E+_p ka_p + E-_p ks_p (c_i sn_j), Em_ij = E-_p ks_p - E+_p ka_p
(sn_i c_j): the product-to-sum terms of ``moment_expressions`` regrouped by the products of
cos m and sin m.

Constants
---------
e and K, all the exponentials and the M (M + 1) / 2 pair terms, are constants of a solve.

Step
----
Each evaluation of step 1 costs one matrix-vector product per output, (2M)^2 multiply-adds:

    d <Q, Gamma> / d m = 2 (y[M:] o c - y[:M] o sn),  y = K v
    d mean / d u = W_u' g,  g = e o (w_s o c - w_c o sn) / sqrt(M)   (W_u = W[:, D:], (M, U))

and the rest as in ``moment_jacobian_expressions`` restricted to the u columns. No Jacobian in
s_1 is formed (s_1 is a parameter).

Check
-----
Same numbers as the first step of the full linearisation
(``csmbrl.model.fd.build_fd_linearization``) to round-off (tests/test_first_step.py).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import casadi as ca
import numpy as np

from csmbrl.model.moments import (
    n_params_per_output,
    pair_indices,
    pair_linear_index,
    param_offsets,
    ramp_slope,
)

__all__ = ["FirstStep", "build_fd_first_step", "first_step_constants", "first_step_expressions"]


def _k_index(M: int) -> np.ndarray:
    """Index of each entry of K (2M, 2M), column-major, into [a; b; d; e; a_ii; b_ii;
    d_ii + e_ii] (4 n_pair + 3M,) scaled as K needs (module docstring: K0 + K0', each pair's
    term once off the diagonal, the diagonal of A + A' and Bm + Bm' twice)."""
    I, J = pair_indices(M)
    n_pair = len(I)
    pos = np.empty((M, M), dtype=int)
    pos[I, J] = pos[J, I] = np.arange(n_pair)  # entries (i, j) and (j, i) read pair (i <= j)
    ii = np.arange(M)
    top_right = np.where(np.triu(np.ones((M, M), dtype=bool)), 2 * n_pair + pos,
                         3 * n_pair + pos)  # Dm_ij (i <= j) or Em_ji (j < i)
    top_right[ii, ii] = 4 * n_pair + 2 * M + ii  # Dm_ii + Em_ii
    index = np.block([[pos, top_right], [top_right.T, n_pair + pos]])
    index[ii, ii] = 4 * n_pair + ii
    index[M + ii, M + ii] = 4 * n_pair + M + ii
    return index.ravel(order="F")


def first_step_constants(var: ca.MX, theta1: ca.MX, M: int, D: int) -> tuple[ca.MX, ca.MX]:
    """e (M,) and vec(K) (4 M^2,), column-major, of ONE output (module docstring) for the input
    variance var (Dv,) of the first Dv inputs and its parameters theta1 (P_1,) on D inputs."""
    Dv = var.shape[0]
    o = param_offsets(M, D)
    I, J = (list(map(int, idx)) for idx in pair_indices(M))
    n_pair = len(I)
    Wv = ca.reshape(theta1[: o["b"]], M, D)[:, :Dv]
    gp, ka, gm, ks = (theta1[o["pairs"] + k * n_pair : o["pairs"] + (k + 1) * n_pair]
                      for k in range(4))
    WS = Wv * ca.repmat(var.T, M, 1)
    s = ca.sum2(WS * Wv)
    S = ca.mtimes(WS, Wv.T)[list(map(int, pair_linear_index(M)))]
    h = (s[I] + s[J]) / 2
    E_plus, E_minus = ca.exp(S - h), ca.exp(-S - h)
    Ep, Em = E_plus / (2 * M), E_minus / (2 * M)  # K's scale 1 / (2M), on the pairs
    a, b = Ep * gp + Em * gm, Ep * gp - Em * gm
    d, e = Ep * ka + Em * ks, Em * ks - Ep * ka
    diag = [int(p) for p in np.flatnonzero(np.asarray(I) == np.asarray(J))]  # pairs (i, i)
    coef = ca.vertcat(a, b, d, e, 2 * a[diag], 2 * b[diag], d[diag] + e[diag])
    return ca.exp(-s / 2), coef[[int(k) for k in _k_index(M)]]


def first_step_expressions(
    z: ca.MX, var: ca.MX, theta1: ca.MX, e: ca.MX, K: ca.MX, M: int
) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX, ca.MX, ca.MX]:
    """(mean, var_out, cov (Dv,)) of ONE output and their Jacobians in the deterministic inputs
    z[Dv:] (U = len(z) - Dv): (1, U), (1, U), (Dv, U), from (e, vec K) =
    ``first_step_constants(var, theta1, M, len(z))`` (module docstring)."""
    Dv, D = var.shape[0], z.shape[0]
    o = param_offsets(M, D)
    W = ca.reshape(theta1[: o["b"]], M, D)
    b, w = theta1[o["b"] : o["w"]], theta1[o["w"] : o["y_mean"]]
    Wv, Wu = W[:, :Dv], W[:, Dv:]
    m = ca.mtimes(W, z) + b
    c, sn = ca.cos(m), ca.sin(m)
    v = ca.vertcat(c, sn)
    y = ca.mtimes(ca.reshape(K, 2 * M, 2 * M), v)  # K symmetric
    quad = ca.dot(v, y)
    dq_dm = 2 * (y[M:] * c - y[:M] * sn)
    wc, ws = w[:M], w[M:]
    rM = np.sqrt(M)
    f_bar = (ca.dot(wc, e * c) + ca.dot(ws, e * sn)) / rM
    g = e * (ws * c - wc * sn) / rM  # d f_bar / d m
    two_f_s = -e * (wc * c + ws * sn) / rM  # d g / d m
    r = ramp_slope(quad - f_bar**2)
    d_mean = ca.mtimes(Wu.T, g).T
    d_var = (r * ca.mtimes(Wu.T, dq_dm - 2 * f_bar * g)).T
    grad_w = ca.mtimes(Wv.T, g)
    d_cov = ca.repmat(var, 1, D - Dv) * ca.mtimes(Wv.T, Wu * ca.repmat(two_f_s, 1, D - Dv))
    return (theta1[o["y_mean"]] + f_bar, ca.fmax(quad - f_bar**2, 0), var * grad_w,
            d_mean, d_var, d_cov)


class FirstStep(NamedTuple):
    """``prepare(s (2D,), theta (P,)) -> e (M, D), K (4 M^2, D)`` once per solve (column i:
    output i); ``step(u (U,), s, theta, e, K) -> s_next (2D,), jac_u (2D, U)`` per point."""

    prepare: ca.Function
    step: ca.Function


def build_fd_first_step(D: int, U: int, n_features: int, targets: str,
                        include_noise: bool) -> FirstStep:
    """The first horizon step of the f_d of ``csmbrl.model.dynamics`` (D outputs on D + U inputs,
    targets "delta" or "absolute", optional noise; theta as ``build_fd_function``'s)."""
    if targets not in ("delta", "absolute"):
        raise ValueError(f"targets must be 'delta' or 'absolute', got {targets!r}")
    if not isinstance(include_noise, bool):
        raise TypeError(f"include_noise must be a bool, got {type(include_noise).__name__}")
    return _cached_first_step(int(D), int(U), int(n_features), targets, include_noise)


@functools.lru_cache(maxsize=32)
def _cached_first_step(D: int, U: int, M: int, targets: str, include_noise: bool) -> FirstStep:
    P1 = n_params_per_output(M, D + U)
    var, p = ca.MX.sym("var", D), ca.MX.sym("theta", P1)
    prep1 = ca.Function("first_step_consts", [var, p], list(first_step_constants(var, p, M,
                                                                                   D + U)))
    z, sel, noise = ca.MX.sym("z", D + U), ca.MX.sym("sel", D), ca.MX.sym("noise")
    e1, K1 = ca.MX.sym("e", M), ca.MX.sym("K", 4 * M * M)
    mean, out_var, cov, d_mean, d_var, d_cov = first_step_expressions(z, var, p, e1, K1, M)
    if targets == "delta":  # s_next = s + f: the state part has no u derivative
        mu_next = ca.dot(sel, z[:D]) + mean
        pre = ca.dot(sel, var) + out_var + 2 * ca.dot(sel, cov)
        d_pre = d_var + 2 * ca.mtimes(sel.T, d_cov)
    else:
        mu_next, pre, d_pre = mean, out_var, d_var
    if include_noise:
        pre = pre + noise
    step1 = ca.Function("first_step_output", [z, var, p, sel, noise, e1, K1],
                        [mu_next, ca.fmax(pre, 0), ca.densify(ramp_slope(pre) * d_pre),
                         ca.densify(d_mean)])
    s, u, theta = ca.MX.sym("s", 2 * D), ca.MX.sym("u", U), ca.MX.sym("theta", D * P1 + D)
    thetas = ca.reshape(theta[: D * P1], P1, D)
    e_all, K_all = prep1.map(D, "serial")(s[D:], thetas)
    prepare = ca.Function("first_step_prepare", [s, theta], [e_all, K_all],
                          ["s", "theta"], ["e", "K"])
    e, K = ca.MX.sym("e", M, D), ca.MX.sym("K", 4 * M * M, D)
    mu, vr, jv, jm = step1.map(D, "serial")(ca.vertcat(s[:D], u), s[D:], thetas, ca.DM.eye(D),
                                             theta[D * P1 :].T, e, K)
    # jm, jv (1, D U): output i's row in columns i U .. (i + 1) U
    jac_u = ca.vertcat(ca.reshape(jm, U, D).T, ca.reshape(jv, U, D).T)
    step = ca.Function("first_step", [u, s, theta, e, K], [ca.vertcat(mu.T, vr.T), jac_u],
                       ["u", "s", "theta", "e", "K"], ["s_next", "jac_u"])
    return FirstStep(prepare, step)
