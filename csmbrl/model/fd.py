"""The reformulated dynamics f_d (paper Eq. 9) as CasADi Functions, cached per settings.

Maths (one LGM-FF output f_i per state entry, moment matched on z = [x; u] ~
N([mu; u], blkdiag(diag(var), 0)) by csmbrl.model.moments):

    "absolute" targets y = x_{t+1}:         mu'_i = E[f_i],        var'_i = var(f_i)
    "delta"    targets y = x_{t+1} - x_t:   mu'_i = mu_i + E[f_i],
                                            var'_i = var_i + var(f_i) + 2 Cov(x_i, f_i)

plus sigma_n,i^2 with ``include_noise``; Cov(x, f) by Stein's lemma; var' clipped at 0.

Contract:
    f_d: (s (2D,), u (U,), theta (P,)) -> s_next (2D,), s = [mu; diag(Sigma)].
    The covariance stays diagonal, as in the paper; the sin/cos means are not projected onto
    the unit circle (|.| < 1 under uncertainty; kinematics reads the angle by atan2).
    theta = [MomentParams.pack() of the D outputs; sigma_n^2 (D,)] is an input, so one
    Function serves every retrained model. f_d depends on a layout's D and U only.

Equation numbers: the table of docs/design.md; why "delta" targets: docs/model.md.
"""

from __future__ import annotations

import functools
from typing import Literal

import casadi as ca

from csmbrl.model.layout import StateLayout
from csmbrl.model.moments import (
    mean_jacobian_expressions,
    moment_expressions,
    moment_jacobian_expressions,
    n_params_per_output,
    ramp_slope,
)

__all__ = ["Targets", "build_fd_function", "build_fd_linearization"]

#: regression targets of f_d's outputs: x_{t+1} - x_t ("delta") or x_{t+1} ("absolute")
Targets = Literal["delta", "absolute"]


def _output_step_function(layout: StateLayout, n_features: int, targets: Targets,
                          include_noise: bool, kind: str) -> ca.Function:
    """Output i of f_d: (z = [mu; u], var (D,), theta_i (P_1,), sel = e_i (D,), noise_i) ->
    (mu_next_i, var_next_i); mapped over the D outputs with theta reshaped to (P_1, D)."""
    sym = ca.MX if kind == "MX" else ca.SX
    D, U = layout.D, layout.U
    z = sym.sym("z", D + U)
    var = sym.sym("var", D)
    p = sym.sym("theta", n_params_per_output(n_features, D + U))
    sel = sym.sym("sel", D)
    noise = sym.sym("noise")
    mean, out_var, cov = moment_expressions(z, var, p, n_features)
    if targets == "delta":
        mu_next = ca.dot(sel, z[:D]) + mean
        var_next = ca.dot(sel, var) + out_var + 2 * ca.dot(sel, cov)
    else:
        mu_next = mean
        var_next = out_var
    if include_noise:
        var_next = var_next + noise
    # var(x_i + f_i) = E_x[var_w f_i] + var_x(x_i + E_w f_i) >= 0 exactly; only round-off of the
    # sum of signed terms can go below 0.
    var_next = ca.fmax(var_next, 0)
    return ca.Function("f_d_output", [z, var, p, sel, noise], [mu_next, var_next],
                       ["z", "var", "theta", "sel", "noise"], ["mu_next", "var_next"])


def _output_su_linearization(z: ca.MX, var: ca.MX, p: ca.MX, sel: ca.MX, noise: ca.MX,
                             targets: Targets, include_noise: bool,
                             n_features: int) -> tuple[ca.MX, ca.MX, ca.MX]:
    """(mu_next_i, var_next_i, J) with J (2, 2D + U) their Jacobian in (z, var), from the
    hand-written moment Jacobians (``moment_jacobian_expressions``): values and derivatives
    share one pass."""
    D = var.shape[0]
    mean, out_var, cov, d_mean, d_var, d_cov = moment_jacobian_expressions(z, var, p, n_features)
    if targets == "delta":
        eye = ca.horzcat(sel.T, ca.MX(1, z.shape[0] - D))  # d(sel' x)/dz
        mu_next = ca.dot(sel, z[:D]) + mean
        d_mu = ca.horzcat(eye, ca.MX(1, D)) + d_mean
        pre = ca.dot(sel, var) + out_var + 2 * ca.dot(sel, cov)
        d_pre = ca.horzcat(ca.MX(1, z.shape[0]), sel.T) + d_var + 2 * ca.mtimes(sel.T, d_cov)
    else:
        mu_next, d_mu, pre, d_pre = mean, d_mean, out_var, d_var
    if include_noise:
        pre = pre + noise
    jac = ca.densify(ca.vertcat(d_mu, ramp_slope(pre) * d_pre))
    return mu_next, ca.fmax(pre, 0), jac


def _output_su_jacobian(z: ca.MX, var: ca.MX, p: ca.MX, sel: ca.MX, noise: ca.MX,
                        targets: Targets, include_noise: bool, n_features: int) -> ca.MX:
    """(2, 2D + U) Jacobian of (mu_next_i, var_next_i) in (z, var) (see
    ``_output_su_linearization``)."""
    return _output_su_linearization(z, var, p, sel, noise, targets, include_noise, n_features)[2]


def _output_step_jacobian(step: ca.Function, theta_derivatives: bool, targets: Targets,
                          include_noise: bool, n_features: int) -> ca.Function:
    """Jacobian (2, L) of (mu_next_i, var_next_i) with respect to (z, var[, theta_i, noise_i]),
    L = 2D + U [+ P_1 + 1]. With theta derivatives: two reverse sweeps, so f_d's Jacobian costs
    a few evaluations, not one per input. Without: the hand-written Jacobian in (z, var)
    (``_output_su_jacobian``, the faster one: docs/model.md). Dense, so that its column-major
    data is already interleaved row by row."""
    z, var, p, sel, noise = step.mx_in()
    if theta_derivatives:
        mu_next, var_next = step(z, var, p, sel, noise)
        jac = ca.densify(ca.jacobian(ca.vertcat(mu_next, var_next),
                                     ca.vertcat(z, var, p, noise)))
    else:
        jac = _output_su_jacobian(z, var, p, sel, noise, targets, include_noise, n_features)
    return ca.Function("f_d_output_jac", [z, var, p, sel, noise], [jac],
                       ["z", "var", "theta", "sel", "noise"], ["jac"])


def _theta_jacobian_sparsity(D: int, P1: int) -> ca.Sparsity:
    """Pattern of d s_next / d theta (2D, D P_1 + D): theta block i feeds only rows i (mean) and
    D + i (variance); noise entry i only row D + i."""
    rows, colind = [], [0]
    for i in range(D):
        for _ in range(P1):
            rows += [i, D + i]
            colind.append(colind[-1] + 2)
    for i in range(D):
        rows.append(D + i)
        colind.append(colind[-1] + 1)
    return ca.Sparsity(2 * D, D * P1 + D, colind, rows)


def build_fd_function(
    n_joints: int | StateLayout, n_features: int, targets: Targets, include_noise: bool,
    kind: str = "MX", theta_derivatives: bool = True,
) -> ca.Function:
    """f_d: (s (2D,), u (U,), theta (P,)) -> s_next (2D,)  (Eq. 9), cached per settings.

    ``theta`` = [MomentParams.pack() of the D outputs; sigma_n^2 (D,)], the model parameters
    (not joint angles); ``n_joints``: k of a k-joint arm (``StateLayout(k)``) or any
    :class:`StateLayout` (f_d depends on its D and U only).

    Derivatives: the MX version carries a custom Jacobian (blocks (2D, 2D), (2D, U), (2D, P))
    assembled per output and map instance (reverse sweeps; hand-written in (s, u) without theta
    derivatives); CasADi uses it for every derivative of f_d. ``kind="SX"``: no custom
    Jacobian, CasADi's own derivatives (always exact), the flag below has no effect.

    ``theta_derivatives=True`` (default): the Jacobian is exact in s, u and theta.
    ``theta_derivatives=False``: the blocks in s and u are the same exact numbers, but the theta
    block is STRUCTURALLY ZERO (an empty (2D, P) pattern, a constant-zero block to CasADi), so
    every derivative of f_d in theta is silently 0, WRONG for any use that differentiates in
    theta. Only for NLPs in which theta is a parameter (nlpsol with ``calc_lam_p=False``): the
    Jacobian then skips the P = D P_1 + D theta columns (P = 55,782 at k = 2, M = 65). Second
    derivatives in (s, u) (exact Hessians) stay exact.
    """
    if kind not in ("MX", "SX"):
        raise ValueError(f"kind must be 'MX' or 'SX', got {kind!r}")
    if not isinstance(theta_derivatives, bool):
        raise TypeError(f"theta_derivatives must be a bool, got "
                        f"{type(theta_derivatives).__name__}")
    # validated before the cache: lru_cache would take 0 for False; SX: one object either way
    return _cached_fd_function(n_joints, n_features, targets, include_noise, kind,
                               theta_derivatives or kind == "SX")


def _su_blocks(G: ca.MX, D: int, U: int, L: int, rows: int) -> tuple[ca.MX, ca.MX]:
    """(jac_s (rows D, 2D), jac_u (rows D, U)) from the mapped per-output Jacobians G
    (rows, D L), each block ordered [d/dmu (D), d/du (U), d/dvar (D), ...]; rows = 2 stacks
    the mean rows of all outputs over their variance rows."""
    blocks = [G[:, i * L : (i + 1) * L] for i in range(D)]
    A = [ca.vertcat(*[g[r, : 2 * D + U] for g in blocks]) for r in range(rows)]
    jac_s = ca.vertcat(*[ca.horzcat(a[:, :D], a[:, D + U :]) for a in A])
    jac_u = ca.vertcat(*[a[:, D : D + U] for a in A])
    return jac_s, jac_u


def build_fd_linearization(
    n_joints: int | StateLayout, n_features: int, targets: Targets, include_noise: bool,
    mean_only: bool = False,
) -> ca.Function:
    """f_d (Eq. 9) and its Jacobian in (s, u), in one pass, for Gauss-Newton solvers.

    ``mean_only=False``: ``f_d_lin``: (s (2D,), u (U,), theta (P,)) -> s_next (2D,),
    jac_s (2D, 2D) = d s_next / d s, jac_u (2D, U) = d s_next / d u; the same numbers as
    ``build_fd_function`` and its Jacobian, without evaluating the moments twice.
    ``mean_only=True``: ``f_d_mean_lin``: -> mu_next (D,), jac_s (D, 2D), jac_u (D, U) from
    ``mean_jacobian_expressions`` (O(M D) per output, no pair terms): for the last step of a
    horizon, whose variance no loss reads. theta as in ``build_fd_function``; no derivative in
    theta is formed (theta is a parameter of the NLP).
    """
    for name, v in (("mean_only", mean_only), ("include_noise", include_noise)):
        if not isinstance(v, bool):
            raise TypeError(f"{name} must be a bool, got {type(v).__name__}")
    lay = n_joints if isinstance(n_joints, StateLayout) else int(n_joints)  # a general layout
    return _cached_fd_linearization(lay, int(n_features), targets, include_noise, mean_only)


@functools.lru_cache(maxsize=32)
def _cached_fd_linearization(n_joints: int | StateLayout, n_features: int, targets: Targets,
                             include_noise: bool, mean_only: bool) -> ca.Function:
    layout = StateLayout(n_joints)
    D, U = layout.D, layout.U
    P1 = n_params_per_output(n_features, D + U)
    z, var, p = ca.MX.sym("z", D + U), ca.MX.sym("var", D), ca.MX.sym("theta", P1)
    sel, noise = ca.MX.sym("sel", D), ca.MX.sym("noise")
    if mean_only:
        mean, d_mean = mean_jacobian_expressions(z, var, p, n_features)
        if targets == "delta":
            mean = ca.dot(sel, z[:D]) + mean
            d_mean = ca.horzcat(sel.T, ca.MX(1, U + D)) + d_mean
        outs = [mean, ca.densify(d_mean)]
    else:
        outs = list(_output_su_linearization(z, var, p, sel, noise, targets, include_noise,
                                             n_features))
    step = ca.Function("f_d_output_lin", [z, var, p, sel, noise], outs)
    s, u = ca.MX.sym("s", 2 * D), ca.MX.sym("u", U)
    theta = ca.MX.sym("theta", D * P1 + D)
    res = step.map(D, "serial")(ca.vertcat(s[:D], u), s[D:], ca.reshape(theta[: D * P1], P1, D),
                                ca.DM.eye(D), theta[D * P1 :].T)
    rows = 1 if mean_only else 2
    jac_s, jac_u = _su_blocks(res[-1], D, U, 2 * D + U, rows)
    value = res[0].T if mean_only else ca.vertcat(res[0].T, res[1].T)
    name = "f_d_mean_lin" if mean_only else "f_d_lin"
    out_name = "mu_next" if mean_only else "s_next"
    return ca.Function(name, [s, u, theta], [value, jac_s, jac_u],
                       ["s", "u", "theta"], [out_name, "jac_s", "jac_u"])


@functools.lru_cache(maxsize=32)
def _cached_fd_function(n_joints: int | StateLayout, n_features: int, targets: Targets,
                        include_noise: bool, kind: str, theta_derivatives: bool) -> ca.Function:
    """``build_fd_function`` after validation of kind and theta_derivatives."""
    layout = StateLayout(n_joints)
    D, U = layout.D, layout.U
    P1 = n_params_per_output(n_features, D + U)
    sym = ca.MX if kind == "MX" else ca.SX
    step = _output_step_function(layout, n_features, targets, include_noise, kind)
    mapped = step.map(D, "serial")
    s = sym.sym("s", 2 * D)
    u = sym.sym("u", U)
    theta = sym.sym("theta", D * P1 + D)
    args = (ca.vertcat(s[:D], u), s[D:], ca.reshape(theta[: D * P1], P1, D), ca.DM.eye(D),
            theta[D * P1 :].T)
    mu_next, var_next = mapped(*args)
    s_next = ca.vertcat(mu_next.T, var_next.T)
    names = (["s", "u", "theta"], ["s_next"])
    if kind == "SX":
        return ca.Function("f_d", [s, u, theta], [s_next], *names)
    # (2, D L), L per output: [d/dz (D + U), d/dvar (D), (d/dtheta_i (P_1), d/dnoise_i (1))]
    G = _output_step_jacobian(step, theta_derivatives, targets, include_noise,
                              n_features).map(D, "serial")(*args)
    L = 2 * D + U + (P1 + 1 if theta_derivatives else 0)
    blocks = [G[:, i * L : (i + 1) * L] for i in range(D)]
    jac_s, jac_u = _su_blocks(G, D, U, L, 2)
    if theta_derivatives:
        # the theta blocks' column-major data is already in the order of the sparse Jacobian's
        # nonzeros (column j of block i: rows i, D + i), so a sparsity cast assembles it for free
        data = ca.vertcat(*[ca.vec(g[:, 2 * D + U : 2 * D + U + P1]) for g in blocks],
                          *[g[1, L - 1] for g in blocks])
        jac_theta = ca.sparsity_cast(data, _theta_jacobian_sparsity(D, P1))
    else:
        jac_theta = ca.MX(2 * D, D * P1 + D)  # structural zeros: theta is an NLP parameter
    out = sym.sym("out_s_next", 2 * D)
    jac = ca.Function("jac_f_d", [s, u, theta, out], [jac_s, jac_u, jac_theta],
                      ["s", "u", "theta", "out_s_next"],
                      ["jac_s_next_s", "jac_s_next_u", "jac_s_next_theta"])
    return ca.Function("f_d", [s, u, theta], [s_next], *names,
                       {"custom_jacobian": jac, "jac_penalty": 0, "enable_forward": False,
                        "enable_reverse": False})

