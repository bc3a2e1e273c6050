"""Analytic moment matching of LGM-FF outputs under a Gaussian input (paper Eqs. 5-6).

Maths (one output, features phi(z) = M^-1/2 [cos(W z + b); sin(W z + b)], z ~ N(mu, Sigma)):

    m = W mu + b,  S = W Sigma W',  s = diag(S),  e = exp(-s/2),  c = cos m,  sn = sin m
    q = E[phi]      = M^-1/2 [e*c; e*sn]                                        (2M,)
    Q = E[phi phi'] = (1/M) [C+ * v v' + C- * u u'],  v = [c; sn],  u = [sn; -c]   (2M, 2M)
        with Cp = (E+ + E-)/2, Cm = (E+ - E-)/2, C+- = [[Cp, Cp], [Cp, Cp]] / [[Cm..]],
        E+-_ij = exp(+-S_ij - (s_i + s_j)/2)  (<= 1 by Cauchy-Schwarz, so never overflows)
    mean = y_mean + w'q                                                          (Eq. 5)
    var  = <Q, Gamma> - (w'q)^2,  Gamma = y_std^2 (w_bar w_bar' + A^-1)           (Eq. 6)
    cov  = Cov(z, f) = Sigma E[grad f] = Sigma W' (e * (w_s*c - w_c*sn)) / sqrt(M)  (Stein)

Q follows from the product-to-sum identities, as var(w_i'z -+ w_j'z) = s_i + s_j -+ 2 S_ij.

Graph:
    The CasADi version never forms Q: E+- are symmetric, so <Q, Gamma> is a weighted sum over
    the M (M + 1) / 2 pairs i <= j of E+_p and E-_p against the symmetric parts of Gamma's
    blocks, packed in that pair form (``MomentParams.pack``). The numpy twin
    (``csmbrl.model.moments_numpy``) forms q, Q and <Q, Gamma> from the full Gamma: the two
    check each other.

Contract: the parameters of E outputs travel as one flat vector theta (``MomentParams.pack``),
so a retrained model changes numbers, never the CasADi graph.

Equation numbers follow the table in docs/design.md (moment matching: Eqs. 5-6 in both).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import casadi as ca
import numpy as np

__all__ = [
    "MomentParams",
    "build_moment_function",
    "moment_expressions",
    "mean_jacobian_expressions",
    "moment_jacobian_expressions",
    "n_params_per_output",
    "pair_indices",
    "pair_linear_index",
    "param_offsets",
    "ramp_slope",
]

SymKind = Literal["MX", "SX"]
# docs/design.md names an input and an output "var" (input variance, output variance).
_IO_OPTS = {"allow_duplicate_io_names": True}


def pair_indices(M: int) -> tuple[np.ndarray, np.ndarray]:
    """Row/column indices (i <= j) of the upper triangle of an M x M matrix, row-major order."""
    return np.triu_indices(M)


def n_params_per_output(M: int, D: int) -> int:
    """P_1 = M D (W) + M (b) + 2M (w) + 1 (y_mean) + 4 M (M + 1) / 2 (Gamma in pair form)."""
    return M * D + 3 * M + 1 + 2 * M * (M + 1)


def _check_dims(E: int, M: int, D: int) -> None:
    for label, val in (("E (outputs)", E), ("M (frequencies)", M), ("D (inputs)", D)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)):
            raise TypeError(f"{label} must be an int, got {type(val).__name__}")
        if val < 1:
            raise ValueError(f"{label} must be >= 1, got {val}")


@dataclass(frozen=True)
class MomentParams:
    """Numbers of E moment-matched LGM-FF outputs with M frequencies on D inputs.

    Attributes:
        W: (E, M, D) effective frequencies, including 1/lengthscale and 1/input-std.
        b: (E, M) phase offsets (= -W_i x_mean).
        w: (E, 2M) posterior mean weights in output units (y_std * w_bar).
        Gamma: (E, 2M, 2M) = y_std^2 (w_bar w_bar' + A^-1), symmetric PSD (Eq. 6).
        y_mean: (E,) output offsets.
    """

    W: np.ndarray
    b: np.ndarray
    w: np.ndarray
    Gamma: np.ndarray
    y_mean: np.ndarray

    def __post_init__(self) -> None:
        arrays = {}
        for name in ("W", "b", "w", "Gamma", "y_mean"):
            arr = np.array(getattr(self, name), dtype=float)
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"MomentParams.{name} contains NaN or inf")
            arr.setflags(write=False)
            arrays[name] = arr
        W = arrays["W"]
        if W.ndim != 3:
            raise ValueError(f"MomentParams.W must have shape (E, M, D), got {W.shape}")
        E, M, _ = W.shape
        expected = {"b": (E, M), "w": (E, 2 * M), "Gamma": (E, 2 * M, 2 * M), "y_mean": (E,)}
        for name, shape in expected.items():
            if arrays[name].shape != shape:
                raise ValueError(f"MomentParams.{name} must have shape {shape}, got "
                                 f"{arrays[name].shape}")
        G = arrays["Gamma"]
        tol = 1e-12 * max(1.0, float(np.abs(G).max()) if G.size else 1.0)
        if not np.allclose(G, np.swapaxes(G, 1, 2), rtol=1e-10, atol=tol):
            raise ValueError("MomentParams.Gamma must be symmetric")
        for name, arr in arrays.items():
            object.__setattr__(self, name, arr)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(E, M, D)."""
        E, M, D = self.W.shape
        return E, M, D

    @staticmethod
    def n_params(E: int, M: int, D: int) -> int:
        """P = E * P_1, the length of ``pack()``."""
        _check_dims(E, M, D)
        return E * n_params_per_output(M, D)

    def pack(self) -> np.ndarray:
        """theta (P,): per output [vec(W) (M D), b (M), w (2M), y_mean (1), gp, ka, gm, ks], the
        outputs one after another (CasADi reshapes theta to (P_1, E)); vec is column-major.

        Gamma enters in the pair form the CasADi graph contracts with: over the upper triangle
        p = (i <= j) (``numpy.triu_indices``), with weight omega_p = 1 on the diagonal and 2 off it,
        gp = omega Gp, ka = omega Ka, gm = omega Gm, ks = omega Ks, where Gp, Gm = (Gcc +- Gss)/2
        and Ks, Ka = (Gcs +- Gcs')/2 are the (anti)symmetric parts of Gamma's blocks.
        """
        E, M, _ = self.shape
        I, J = pair_indices(M)
        weight = np.where(I == J, 1.0, 2.0)
        parts = []
        for i in range(E):
            G = self.Gamma[i]
            Gcc, Gss, Gcs = G[:M, :M], G[M:, M:], G[:M, M:]
            parts += [
                self.W[i].ravel(order="F"),
                self.b[i],
                self.w[i],
                self.y_mean[i : i + 1],
                weight * ((Gcc + Gss) / 2)[I, J],
                weight * ((Gcs - Gcs.T) / 2)[I, J],
                weight * ((Gcc - Gss) / 2)[I, J],
                weight * ((Gcs + Gcs.T) / 2)[I, J],
            ]
        return np.concatenate(parts)

    @classmethod
    def unpack(cls, theta: np.ndarray, E: int, M: int, D: int) -> MomentParams:
        """Inverse of ``pack`` for theta (P,)."""
        P = cls.n_params(E, M, D)
        theta = np.asarray(theta, dtype=float)
        if theta.shape != (P,):
            raise ValueError(f"theta must have shape ({P},) for E={E}, M={M}, D={D}, got "
                             f"{theta.shape}")
        cols = theta.reshape(E, n_params_per_output(M, D))
        I, J = pair_indices(M)
        weight = np.where(I == J, 1.0, 2.0)
        n_pair = len(I)
        o = param_offsets(M, D)
        Ws, Gs = [], []
        for c in cols:
            blocks = []
            for k in range(4):
                sym = np.zeros((M, M))
                sym[I, J] = c[o["pairs"] + k * n_pair : o["pairs"] + (k + 1) * n_pair] / weight
                sign = -1.0 if k == 1 else 1.0
                sym[J, I] = sign * sym[I, J]
                blocks.append(sym)
            Gp, Ka, Gm, Ks = blocks
            Gcs = Ks + Ka
            Ws.append(c[: o["b"]].reshape(M, D, order="F"))
            Gs.append(np.block([[Gp + Gm, Gcs], [Gcs.T, Gp - Gm]]))
        return cls(W=np.stack(Ws), b=cols[:, o["b"] : o["w"]], w=cols[:, o["w"] : o["y_mean"]],
                   Gamma=np.stack(Gs), y_mean=cols[:, o["y_mean"]])


def param_offsets(M: int, D: int) -> dict[str, int]:
    """Start of each block inside one output's P_1 parameters (see ``MomentParams.pack``)."""
    return {"b": M * D, "w": M * D + M, "y_mean": M * D + 3 * M, "pairs": M * D + 3 * M + 1}


def _sym(kind: SymKind) -> type[ca.SX] | type[ca.MX]:
    if kind == "MX":
        return ca.MX
    if kind == "SX":
        return ca.SX
    raise ValueError(f"kind must be 'MX' or 'SX', got {kind!r}")


class _PairTerms(NamedTuple):
    """Shared intermediate terms of one output's moments (module docstring): the unpacked
    parameters and, over the M (M + 1) / 2 pairs i <= j, E+-_p and the cos/sin products."""

    W: Any
    Wv: Any
    w: Any
    y_mean: Any
    gp: Any
    ka: Any
    gm: Any
    ks: Any
    e: Any
    c: Any
    sn: Any
    E_plus: Any
    E_minus: Any
    cc: Any
    ss: Any
    cs: Any
    sc: Any


def _pair_terms(mu: Any, spread: Any, theta1: Any, M: int, full_cov: bool) -> _PairTerms:
    """m = W mu + b, s = diag(W Sigma W'), e = exp(-s/2), and per pair p = (i, j), i <= j:
    E+-_p = exp(+-S_ij - (s_i + s_j)/2) and the products of cos m, sin m (SX or MX alike)."""
    D = mu.shape[0]
    Dv = spread.shape[0]
    o = param_offsets(M, D)
    I, J = (list(map(int, idx)) for idx in pair_indices(M))
    n_pair = len(I)
    W = ca.reshape(theta1[: o["b"]], M, D)
    b = theta1[o["b"] : o["w"]]
    gp, ka, gm, ks = (theta1[o["pairs"] + k * n_pair : o["pairs"] + (k + 1) * n_pair]
                      for k in range(4))
    Wv = W[:, :Dv]
    m = ca.mtimes(W, mu) + b
    WS = ca.mtimes(Wv, spread) if full_cov else Wv * ca.repmat(spread.T, M, 1)
    s = ca.sum2(WS * Wv)
    c = ca.cos(m)
    sn = ca.sin(m)
    # Only the upper triangle of the symmetric E+- is kept (half the exponentials).
    S = ca.mtimes(WS, Wv.T)[list(map(int, pair_linear_index(M)))]
    h = (s[I] + s[J]) / 2
    cI, cJ, sI, sJ = c[I], c[J], sn[I], sn[J]
    return _PairTerms(W, Wv, theta1[o["w"] : o["y_mean"]], theta1[o["y_mean"]],
                      gp, ka, gm, ks, ca.exp(-s / 2), c, sn, ca.exp(S - h), ca.exp(-S - h),
                      cI * cJ, sI * sJ, cI * sJ, sI * cJ)


def moment_expressions(
    mu: ca.SX | ca.MX, spread: ca.SX | ca.MX, theta1: ca.SX | ca.MX, M: int, full_cov: bool = False
) -> tuple[ca.SX | ca.MX, ca.SX | ca.MX, ca.SX | ca.MX]:
    """Symbolic (mean, var, cov (Dv,)) of ONE output (module docstring), SX or MX alike.

    mu (D,), spread = var (Dv,) or Sigma (Dv, Dv) of the first Dv inputs (the rest are
    deterministic, e.g. the control of f_d), theta1 (P_1,) one output's ``pack`` block.
    """
    t = _pair_terms(mu, spread, theta1, M, full_cov)
    Wv, w, y_mean = t.Wv, t.w, t.y_mean
    gp, ka, gm, ks, e, c, sn = t.gp, t.ka, t.gm, t.ks, t.e, t.c, t.sn
    E_plus, E_minus, cc, ss, cs, sc = t.E_plus, t.E_minus, t.cc, t.ss, t.cs, t.sc
    # <Q, Gamma> = sum_p E+_p [cos(m_i - m_j) gp - sin(m_i - m_j) ka]
    #            + E-_p [cos(m_i + m_j) gm + sin(m_i + m_j) ks]   (all over M)
    quad = (ca.dot(E_plus, (cc + ss) * gp + (cs - sc) * ka)
            + ca.dot(E_minus, (cc - ss) * gm + (cs + sc) * ks)) / M
    wc, ws = w[:M], w[M:]
    f_bar = (ca.dot(wc, e * c) + ca.dot(ws, e * sn)) / np.sqrt(M)
    # Exact value is E_x[var_w f] + Var_x(E_w f) >= 0; the difference of two O(|Gamma|) terms
    # can leave a round-off-level negative only, which fmax removes.
    var_out = ca.fmax(quad - f_bar**2, 0)
    grad_w = ca.mtimes(Wv.T, e * (ws * c - wc * sn)) / np.sqrt(M)
    cov = ca.mtimes(spread, grad_w) if full_cov else spread * grad_w
    return y_mean + f_bar, var_out, cov


def _single_output_function(
    M: int, D: int, n_uncertain: int, full_cov: bool, kind: SymKind
) -> ca.Function:
    """One output: (mu (D,), var (Dv,) | Sigma (Dv, Dv), theta_1 (P_1,)) -> (mean, var, cov (Dv,)).

    Only the first Dv = n_uncertain inputs carry variance (the control of f_d is deterministic),
    which keeps S = W_v Sigma W_v' at M^2 Dv work.
    """
    sym = _sym(kind)
    mu = sym.sym("mu", D)
    spread = sym.sym("Sigma", n_uncertain, n_uncertain) if full_cov else sym.sym("var", n_uncertain)
    p = sym.sym("theta", n_params_per_output(M, D))
    mean, var_out, cov = moment_expressions(mu, spread, p, M, full_cov)
    return ca.Function(
        "moment_match_1",
        [mu, spread, p],
        [mean, var_out, cov],
        ["mu", "Sigma" if full_cov else "var", "theta"],
        ["mean", "var", "cov"],
        _IO_OPTS,
    )


def pair_linear_index(M: int) -> np.ndarray:
    """Column-major linear indices of the upper-triangle pairs (i, j) of an M x M matrix."""
    I, J = pair_indices(M)
    return (I + M * J).astype(int)


def build_moment_function(
    E: int,
    M: int,
    D: int,
    full_cov: bool = False,
    name: str = "moment_match",
    n_uncertain: int | None = None,
    kind: SymKind = "MX",
) -> ca.Function:
    """Moment matching of E outputs as one ``casadi.Function`` (Eqs. 5-6 and Stein's lemma).

    Inputs: ``mu`` (D,), ``var`` (Dv,) (or ``Sigma`` (Dv, Dv) when ``full_cov``), ``theta`` (P,);
    outputs: ``mean`` (E,), ``var`` (E,), ``cov`` (Dv, E) = Cov(z_{:Dv}, f). Dv = n_uncertain
    (default D): the inputs after the first Dv are deterministic. The one-output graph is built
    once and applied to the E parameter columns with ``Function.map``; ``kind="SX"`` gives a
    fully expanded scalar graph (bigger, no virtual-machine call overhead).
    """
    _check_dims(E, M, D)
    Dv = D if n_uncertain is None else n_uncertain
    if isinstance(Dv, bool) or not isinstance(Dv, (int, np.integer)) or not 1 <= Dv <= D:
        raise ValueError(f"n_uncertain must be an int in [1, D={D}], got {n_uncertain!r}")
    sym = _sym(kind)
    one = _single_output_function(M, D, int(Dv), full_cov, kind)
    mapped = one.map(E, "serial")
    mu = sym.sym("mu", D)
    spread = sym.sym("Sigma", Dv, Dv) if full_cov else sym.sym("var", Dv)
    theta = sym.sym("theta", E * n_params_per_output(M, D))
    mean, var, cov = mapped(mu, spread, ca.reshape(theta, n_params_per_output(M, D), E))
    return ca.Function(
        name,
        [mu, spread, theta],
        [mean.T, var.T, cov],
        ["mu", "Sigma" if full_cov else "var", "theta"],
        ["mean", "var", "cov"],
        _IO_OPTS,
    )


def ramp_slope(x: ca.MX) -> ca.MX:
    """d fmax(x, 0) / dx with CasADi's convention (1/2 at x = 0), so hand-written and AD
    derivatives agree everywhere."""
    return (x > 0) + 0.5 * (x == 0)


def moment_jacobian_expressions(
    mu: ca.MX, var: ca.MX, theta1: ca.MX, M: int
) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX, ca.MX, ca.MX]:
    """(mean, var, cov (Dv,)) of ONE output (``moment_expressions``, diagonal input variance)
    and their hand-written Jacobians with respect to x = [mu (D,); var (Dv,)]: (1, D + Dv),
    (1, D + Dv), (Dv, D + Dv); theta1 enters as a constant (no theta derivatives).

    With A_p, B_p the E+ and E- weights of pair p = (i <= j), tau = E+ A + E- B and
    sigma = E+ A - E- B, the chain rule gives for quad = sum(tau) / M
        d quad / d m_i  += (E+ A'_p + E- B'_p) / M,  d quad / d m_j += (E- B'_p - E+ A'_p) / M
        d quad / d s_i, s_j += -tau_p / (2M),        d quad / d S_p = sigma_p / M
    (A'_p = dA_p / dm_i = -dA_p / dm_j, B'_p = dB_p / dm_i = dB_p / dm_j), then m = W mu + b,
    s = (Wv o Wv) var, S_p = sum_k var_k W_ik W_jk. The pair sums are products with the
    lower-triangular pattern that holds the pairs in ``pair_indices`` order, so there is no gather
    (fewer passes over the pairs than reverse-mode AD: docs/model.md).
    """
    Dv = var.shape[0]
    D = mu.shape[0]
    t = _pair_terms(mu, var, theta1, M, False)
    W, Wv, w = t.W, t.Wv, t.w
    gp, ka, gm, ks, e, c, sn = t.gp, t.ka, t.gm, t.ks, t.e, t.c, t.sn
    E_plus, E_minus, cc, ss, cs, sc = t.E_plus, t.E_minus, t.cc, t.ss, t.cs, t.sc
    W2 = Wv * Wv
    cos_d, sin_d, cos_s, sin_s = cc + ss, cs - sc, cc - ss, cs + sc  # of m_j - m_i, m_i + m_j
    EA = E_plus * (cos_d * gp + sin_d * ka)
    EB = E_minus * (cos_s * gm + sin_s * ks)
    u_plus = E_plus * (sin_d * gp - cos_d * ka)  # E+ dA/dm_i
    u_minus = E_minus * (cos_s * ks - sin_s * gm)  # E- dB/dm_i
    lower = ca.Sparsity.lower(M)  # nonzero order (column i, rows j >= i) = pair order

    def row_sums(v: ca.MX) -> ca.MX:  # sum over pairs with first index i -> (M,)
        return ca.sum1(ca.sparsity_cast(v, lower)).T

    def col_sums(v: ca.MX) -> ca.MX:  # sum over pairs with second index j -> (M,)
        return ca.sum2(ca.sparsity_cast(v, lower))

    tau = EA + EB
    quad = ca.sum1(tau) / M
    dq_dm = (row_sums(u_plus + u_minus) + col_sums(u_minus - u_plus)) / M
    dq_ds = -(row_sums(tau) + col_sums(tau)) / (2 * M)
    T = ca.mtimes(ca.sparsity_cast(EA - EB, lower), Wv)  # (M, Dv): sum_j sigma_(i,j) W_jk
    dq_dvar_S = ca.sum1(Wv * T).T / M
    wc, ws = w[:M], w[M:]
    rM = np.sqrt(M)
    f_bar = (ca.dot(wc, e * c) + ca.dot(ws, e * sn)) / rM
    var_out = ca.fmax(quad - f_bar**2, 0)
    g = e * (ws * c - wc * sn) / rM  # d f_bar / d m = Stein's E[grad f] per frequency
    f_s = -e * (wc * c + ws * sn) / (2 * rM)  # d f_bar / d s
    r = ramp_slope(quad - f_bar**2)
    d_mean = ca.horzcat(ca.mtimes(W.T, g).T, ca.mtimes(W2.T, f_s).T)
    dvo_m = r * (dq_dm - 2 * f_bar * g)
    dvo_s = r * (dq_ds - 2 * f_bar * f_s)
    d_var = ca.horzcat(ca.mtimes(W.T, dvo_m).T, (ca.mtimes(W2.T, dvo_s) + r * dq_dvar_S).T)
    grad_w = ca.mtimes(Wv.T, g)
    # d grad_w / d m_m = Wv[m, :]' (2 f_s_m), d grad_w / d s_m = Wv[m, :]' (-g_m / 2)
    d_gw_z = ca.mtimes(Wv.T, W * ca.repmat(2 * f_s, 1, D))
    d_gw_var = ca.mtimes(Wv.T, W2 * ca.repmat(-g / 2, 1, Dv))
    d_cov = (ca.repmat(var, 1, D + Dv) * ca.horzcat(d_gw_z, d_gw_var)
             + ca.horzcat(ca.MX(Dv, D), ca.diag(grad_w)))
    y_mean = t.y_mean
    return y_mean + f_bar, var_out, var * grad_w, d_mean, d_var, d_cov


def mean_jacobian_expressions(
    mu: ca.MX, var: ca.MX, theta1: ca.MX, M: int
) -> tuple[ca.MX, ca.MX]:
    """Mean of ONE output, y_mean + w'q (Eq. 5), and its Jacobian (1, D + Dv) in
    x = [mu (D,); var (Dv,)], without the M (M + 1) / 2 pair terms of the variance:

        f_bar = M^-1/2 (w_c' (e * c) + w_s' (e * sn)),  e = exp(-s/2),  s = (Wv o Wv) var
        d f_bar / d mu = W' g,    g = e * (w_s * c - w_c * sn) / sqrt(M)
        d f_bar / d var = (Wv o Wv)' f_s,   f_s = -e * (w_c * c + w_s * sn) / (2 sqrt(M))

    O(M D) work: the last step of the pMPC horizon, whose variance nothing reads."""
    Dv = var.shape[0]
    D = mu.shape[0]
    o = param_offsets(M, D)
    W = ca.reshape(theta1[: o["b"]], M, D)
    b = theta1[o["b"] : o["w"]]
    w = theta1[o["w"] : o["y_mean"]]
    Wv = W[:, :Dv]
    W2 = Wv * Wv
    m = ca.mtimes(W, mu) + b
    e = ca.exp(-ca.mtimes(W2, var) / 2)
    c, sn = ca.cos(m), ca.sin(m)
    wc, ws = w[:M], w[M:]
    rM = np.sqrt(M)
    f_bar = (ca.dot(wc, e * c) + ca.dot(ws, e * sn)) / rM
    g = e * (ws * c - wc * sn) / rM
    f_s = -e * (wc * c + ws * sn) / (2 * rM)
    d_mean = ca.horzcat(ca.mtimes(W.T, g).T, ca.mtimes(W2.T, f_s).T)
    return theta1[o["y_mean"]] + f_bar, d_mean
