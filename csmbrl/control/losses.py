"""The stage loss of the pMPC, paper Eq. 15, as a casadi.Function of the state and the reference.

Loss
----
    l(s, ref) = k_s ||p_ref - p_ee(theta)||_2 + k_o ||vec(R_ref) - vec(R_ee(theta))||_2   (Eq. 15)

with theta = atan2(mu_sin, mu_cos) the joint angles of the state mean (the paper's
Re[-i (mu_cos + i mu_sin)] form of the same angle), p_ee, R_ee the forward kinematics of the tool
frame; the orientation term is the chordal error e = ||R_ee - R_ref||_F of
:func:`csmbrl.kinematics.orientation_error` (0 iff R_ee = R_ref).

Reference
---------
``ref = [p_ref (3); vec(R_ref) (9)]`` with vec column-major (CasADi's ``vec``,
``R.ravel(order="F")`` in numpy), R = 12 entries.

Smoothing
---------
Both norms are smoothed as ``sqrt(||x||^2 + eps^2) - eps``: exact at 0 and within eps of the norm
elsewhere, but differentiable at 0, where the plain norm's gradient is undefined and Ipopt's
line search stalls on the reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from csmbrl.kinematics import orientation_error

REF_SIZE = 12  # [p_ref (3); vec(R_ref) (9)]


@dataclass(frozen=True)
class PoseLossConfig:
    """Weights of Eq. 15 (paper Sec. V: k_s = k_o = 1.0)."""

    #: k_s >= 0, weight of the position error (1/m), Eq. 15
    k_s: float = 1.0
    #: k_o >= 0, weight of the chordal orientation error (dimensionless), Eq. 15
    k_o: float = 1.0
    #: eps > 0, smoothing of both norms at zero (m, resp. dimensionless); biases each term by < eps
    eps: float = 1e-4

    def __post_init__(self) -> None:
        for name in ("k_s", "k_o"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not isinstance(self.eps, (int, float)) or not math.isfinite(self.eps) or self.eps <= 0:
            raise ValueError(f"eps must be a finite number > 0, got {self.eps!r}")


def reference_vector(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """ref (12,) = [p_ref (3); vec(R_ref) (9), column-major] from a pose."""
    p = np.asarray(position, dtype=float)
    R = np.asarray(rotation, dtype=float)
    if p.shape != (3,) or R.shape != (3, 3):
        raise ValueError(f"need position (3,) and rotation (3, 3), got {p.shape}, {R.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(R))):
        raise ValueError("reference pose contains NaN or inf")
    return np.concatenate([p, R.ravel(order="F")])


def pose_loss(fk_sincos: ca.Function, n_joints: int, config: PoseLossConfig | None = None,
              name: str = "stage_loss") -> ca.Function:
    """Eq. 15 as casadi.Function ``name``: inputs ``s`` (6k,) = [mu (3k); diag Sigma (3k)],
    ``ref`` (12,); output ``l`` (1,).

    ``fk_sincos`` maps [sin theta; cos theta] (2k,) to the tool frame's ``position`` (3,) and
    ``rotation`` (3, 3) (``Robot.fk_from_sincos(frame)``).
    """
    cfg = config or PoseLossConfig()
    if not isinstance(fk_sincos, ca.Function):
        raise TypeError(f"fk_sincos must be a casadi.Function, got {type(fk_sincos).__name__}")
    if not isinstance(n_joints, int) or n_joints < 1:
        raise ValueError(f"n_joints must be a positive int, got {n_joints!r}")
    if fk_sincos.numel_in(0) != 2 * n_joints:
        raise ValueError(f"fk_sincos takes {fk_sincos.numel_in(0)} entries, "
                         f"need [sin; cos] of {n_joints} joints = {2 * n_joints}")
    k = n_joints
    s = ca.SX.sym("s", 6 * k)
    ref = ca.SX.sym("ref", REF_SIZE)
    p, R = fk_sincos(s[: 2 * k])[:2]
    p_ref = ref[:3]
    R_ref = ca.reshape(ref[3:], 3, 3)
    dp = p_ref - p
    e_ori = orientation_error(R, R_ref)
    eps = cfg.eps
    l_pos = ca.sqrt(ca.sumsqr(dp) + eps**2) - eps
    l_ori = ca.sqrt(e_ori**2 + eps**2) - eps
    loss = cfg.k_s * l_pos + cfg.k_o * l_ori
    return ca.Function(name, [s, ref], [loss], ["s", "ref"], ["l"])


def pose_loss_hessian(fk_sincos: ca.Function, n_joints: int,
                      config: PoseLossConfig | None = None,
                      name: str = "stage_loss_hessian") -> ca.Function:
    """Curvature model of :func:`pose_loss` in s for Gauss-Newton solvers: ``hess_s``
    (6k, 6k), positive semi-definite,

        H = k_s / rho_p J_p' J_p + k_o / rho_o J_o' J_o,   rho = sqrt(||r||^2 + eps^2)

    with r_p = p_ref - p_ee (3,), r_o = vec(R_ee - R_ref) (9,) (||r_o|| is the chordal error) and
    J = d r / d s. Each term is the Hessian of the quadratic k / (2 rho) ||r||^2 that touches
    k (sqrt(||r||^2 + eps^2) - eps) at r and lies above it everywhere (the iteratively
    reweighted least-squares majorizer of a norm): a Gauss-Newton step on it moves a norm's
    residual to zero in one step where the linearisation holds, where the norm's own Hessian has
    no curvature along r and would send the step to the bounds. Inputs as ``pose_loss``.
    """
    cfg = config or PoseLossConfig()
    k = n_joints
    s = ca.SX.sym("s", 6 * k)
    ref = ca.SX.sym("ref", REF_SIZE)
    p, R = fk_sincos(s[: 2 * k])[:2]
    r_p = ref[:3] - p
    r_o = ca.vec(R) - ref[3:]
    hess = ca.SX(6 * k, 6 * k)
    for weight, r in ((cfg.k_s, r_p), (cfg.k_o, r_o)):
        J = ca.jacobian(r, s)
        hess += weight / ca.sqrt(ca.sumsqr(r) + cfg.eps**2) * ca.mtimes(J.T, J)
    return ca.Function(name, [s, ref], [hess], ["s", "ref"], ["hess_s"])
