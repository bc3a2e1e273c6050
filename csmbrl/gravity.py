"""Generalized gravity g(theta) of a fixed-base robot as a CasADi function (RNEA at rest).

Maths: with zero velocity and acceleration the recursive Newton-Euler algorithm returns
``pinocchio.computeGeneralizedGravity``, the gradient of the potential energy

    V(theta) = -sum_j m_j g0 . c_j(theta),     g(theta) = dV/dtheta (nv,)   [N m or N]

with m_j the mass of the body of joint j (Pinocchio's ``model.inertias[j]``, fixed links folded
in), c_j = oMi[j] * lever_j its world centre of mass and g0 (3,) the gravity vector (m/s^2,
Pinocchio's ``model.gravity.linear``, (0, 0, -9.81) by default). The torque that holds the robot
at rest is tau = g(theta) (Pinocchio's sign: M ddq + C dq + g = tau).

Contract: built from the same Pinocchio model as :class:`csmbrl.kinematics.Robot` (the PyPI
``pin`` wheel has no ``pinocchio.casadi``); oMi[j] is the world pose of joint j's Pinocchio
frame, so the chain is that of ``Robot.fk_from_angles``; exact derivatives come from CasADi.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np
import pinocchio as pin

from csmbrl.kinematics import Robot

__all__ = ["gravity_function"]


def _joint_frame(robot: Robot, joint: int) -> str:
    """Name of the Pinocchio JOINT frame of ``joint`` (placement identity: its pose is oMi)."""
    for frame in robot.model.frames:
        if int(frame.parentJoint) == joint and frame.type == pin.FrameType.JOINT:
            return str(frame.name)
    raise ValueError(f"{robot.name}: joint {robot.model.names[joint]!r} has no JOINT frame")


def gravity_function(robot: Robot, gravity: Sequence[float] | None = None,
                     name: str = "gravity") -> ca.Function:
    """``tau_g (nv,) = g(theta (nv,))``, the generalized gravity (module docstring) as a
    casadi.Function with input ``theta`` and output ``tau_g``.

    ``gravity``: g0 (3,) in m/s^2; None: the Pinocchio model's (``model.gravity.linear``).
    """
    if not isinstance(robot, Robot):
        raise TypeError(f"robot must be a csmbrl.kinematics.Robot, got {type(robot).__name__}")
    g0 = np.asarray(robot.model.gravity.linear if gravity is None else gravity, dtype=float)
    if g0.shape != (3,) or not np.all(np.isfinite(g0)):
        raise ValueError(f"gravity must be a finite (3,) vector in m/s^2, got {gravity!r}")
    theta = ca.SX.sym("theta", robot.nv)
    V = ca.SX(0.0)
    for j in range(1, robot.model.njoints):
        inertia = robot.model.inertias[j]
        if inertia.mass == 0.0:
            continue
        p, R = robot.fk_from_angles(_joint_frame(robot, j))(theta)
        com = p + ca.mtimes(R, ca.DM(np.asarray(inertia.lever, dtype=float)))
        V -= float(inertia.mass) * ca.dot(ca.DM(g0), com)
    tau = ca.gradient(V, theta)
    return ca.Function(name, [theta], [tau], ["theta"], ["tau_g"])
