"""Stage loss of Eq. 15 against Pinocchio's forward kinematics, and its gradient against central
finite differences."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from csmbrl.control.losses import PoseLossConfig, pose_loss, pose_loss_hessian, reference_vector
from csmbrl.kinematics import load_robot

ARMS = [("mixing_arm", "stick_tip"), ("scooping_arm", "spoon_bowl")]


def _state(theta: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    k = theta.size
    return np.concatenate([np.sin(theta), np.cos(theta), rng.normal(size=k),
                           rng.uniform(0, 0.1, size=3 * k)])


@pytest.mark.parametrize(("robot", "frame"), ARMS)
def test_loss_equals_pinocchio_pose_error(robot: str, frame: str) -> None:
    rob = load_robot(robot)
    k = rob.nv
    cfg = PoseLossConfig(k_s=1.3, k_o=0.7, eps=1e-4)
    loss = pose_loss(rob.fk_from_sincos(frame), k, cfg)
    rng = np.random.default_rng(0)
    for _ in range(5):
        theta = rng.uniform(-1.5, 1.5, k)
        theta_ref = theta + rng.normal(0, 0.3, k)
        p, R = rob.forward_kinematics(frame, rob.configuration(theta))
        p_ref, R_ref = rob.forward_kinematics(frame, rob.configuration(theta_ref))
        e_p = np.linalg.norm(p_ref - p)
        e_o = np.linalg.norm(R - R_ref)  # chordal distance, Frobenius
        expected = cfg.k_s * (np.hypot(e_p, cfg.eps) - cfg.eps) \
            + cfg.k_o * (np.hypot(e_o, cfg.eps) - cfg.eps)
        l_val = loss(_state(theta, rng), reference_vector(p_ref, R_ref))
        # FK of the same angles through two code paths (CasADi SX vs Pinocchio): round-off only
        assert float(l_val) == pytest.approx(expected, rel=1e-9, abs=1e-12)
        # at the reference pose itself the loss vanishes exactly (sqrt(eps^2) - eps = 0)
        l0 = loss(_state(theta_ref, rng), reference_vector(p_ref, R_ref))
        assert abs(float(l0)) < 1e-12


@pytest.mark.parametrize(("robot", "frame"), ARMS)
def test_loss_gradient_matches_central_differences(robot: str, frame: str) -> None:
    rob = load_robot(robot)
    k = rob.nv
    loss = pose_loss(rob.fk_from_sincos(frame), k)
    s = ca.SX.sym("s", 6 * k)
    ref = ca.SX.sym("ref", 12)
    grad = ca.Function("g", [s, ref], [ca.gradient(loss(s, ref), s)])
    rng = np.random.default_rng(1)
    theta = rng.uniform(-1, 1, k)
    p_ref, R_ref = rob.forward_kinematics(frame, rob.configuration(theta + 0.4))
    r = reference_vector(p_ref, R_ref)
    s0 = _state(theta, rng)
    g = np.asarray(grad(s0, r)).ravel()
    h = 1e-5
    fd = np.array([(float(loss(s0 + h * e, r)) - float(loss(s0 - h * e, r))) / (2 * h)
                   for e in np.eye(6 * k)])
    # central differences: truncation h^2 |l'''| / 6 ~ 1e-10 and round-off 1e-16 / h ~ 1e-11
    # for |l'''| = O(1) away from the reference; 1e-7 leaves three orders of margin
    np.testing.assert_allclose(g, fd, atol=1e-7)
    assert np.all(g[3 * k:] == 0.0)  # the loss is of the mean only (Eq. 15)


@pytest.mark.parametrize(("robot", "frame"), ARMS)
def test_gauss_newton_hessian_is_psd_and_exact_at_the_reference(robot: str, frame: str) -> None:
    rob = load_robot(robot)
    k = rob.nv
    cfg = PoseLossConfig(k_s=1.3, k_o=0.7, eps=1e-3)
    fk = rob.fk_from_sincos(frame)
    loss, hess = pose_loss(fk, k, cfg), pose_loss_hessian(fk, k, cfg)
    s, ref = ca.SX.sym("s", 6 * k), ca.SX.sym("ref", 12)
    exact = ca.Function("h", [s, ref], [ca.hessian(loss(s, ref), s)[0]])
    rng = np.random.default_rng(2)
    theta = rng.uniform(-1, 1, k)
    # 1e-7 rad off the reference: ||r|| ~ 1e-7 << eps, where the smoothed norm is
    # (k / 2 eps) ||r(s)||^2 up to relative O(||r|| / eps) = 1e-4 terms (residual curvature,
    # r r' / rho^2): the model equals the exact Hessian (~k / eps ~ 1e3 entries) to that order.
    # (Exactly at R = R_ref the guarded chordal error has a zero AD Hessian, not the limit.)
    near = _state(theta + 1e-7, rng)
    p_ref, R_ref = rob.forward_kinematics(frame, rob.configuration(theta))
    r = reference_vector(p_ref, R_ref)
    H0, E0 = np.array(hess(near, r)), np.array(exact(near, r))
    np.testing.assert_allclose(H0, E0, rtol=0, atol=1e-3 * np.abs(E0).max())
    for _ in range(5):
        s0 = _state(theta + rng.normal(0, 0.3, k), rng)
        H = np.array(hess(s0, r))
        np.testing.assert_allclose(H, H.T, atol=1e-12)
        assert np.linalg.eigvalsh(H)[0] >= -1e-10 * np.abs(H).max()
        assert np.all(H[3 * k:] == 0.0) and np.all(H[:, 3 * k:] == 0.0)  # mean only


def test_bad_loss_inputs_raise() -> None:
    rob = load_robot("mixing_arm")
    fk = rob.fk_from_sincos("stick_tip")
    with pytest.raises(ValueError, match="need \\[sin; cos\\] of 3 joints"):
        pose_loss(fk, 3)
    with pytest.raises(TypeError, match="casadi.Function"):
        pose_loss(lambda x: x, 2)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="k_s"):
        PoseLossConfig(k_s=-1.0)
    with pytest.raises(ValueError, match="eps"):
        PoseLossConfig(eps=0.0)
    with pytest.raises(ValueError, match="NaN"):
        reference_vector(np.array([np.nan, 0, 0]), np.eye(3))
    with pytest.raises(ValueError, match="rotation"):
        reference_vector(np.zeros(3), np.eye(2))
