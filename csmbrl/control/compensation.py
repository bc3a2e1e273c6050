"""Compensations u_c(mu) (U,) that centre the control limits (csmbrl.control.limits).

Maths:

    gravity:       u_c(mu) = k_u g(theta),  theta = atan2(mu_sin, mu_cos)  (k,) [control units]
    feed-forward:  u_c(mu) = f(mu), any CasADi expression of the state mean the user gives

with g the generalized gravity of the robot's URDF (RNEA at rest, :mod:`csmbrl.gravity`) and
k_u the control units per N m (1 for a torque-controlled arm). Each is a casadi.Function
``compensation(mu (D,)) -> u_c (U,)``: the limits evaluate it at every predicted mean, so it is
part of the NLP's constraints of steps 2..H and of step 1's bounds, like the rest of Eqs. 11-14.

Contract: u_c is a function of the state mean only (a feed-forward that depends on time is a
state of its own); the limits clip it into the actuator box, so a huge u_c cannot move them out.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import casadi as ca

from csmbrl.checks import is_real
from csmbrl.gravity import gravity_function
from csmbrl.kinematics import Robot

__all__ = ["gravity_compensation", "feedforward_compensation"]


def _check_arm(layout: Any, n: int) -> None:
    if not getattr(layout, "is_arm", False) or int(layout.U) != n:
        raise ValueError(f"gravity compensation needs the arm layout StateLayout({n}) (mu = "
                         f"[sin theta; cos theta; theta_dot]), got {layout!r}")


def gravity_compensation(robot: Robot, layout: Any, scale: float = 1.0,
                         gravity: Sequence[float] | None = None) -> ca.Function:
    """``u_c (k,) = scale * g(atan2(mu_sin, mu_cos))`` for the arm layout of ``robot`` (k = nv
    joints), ``scale`` k_u in control units per N m (1: torque control), ``gravity`` g0 (3,)
    m/s^2 (None: the URDF model's, csmbrl.gravity)."""
    _check_arm(layout, robot.nv)
    if not (is_real(scale) and math.isfinite(scale)):
        raise ValueError(f"scale must be a finite number (control units per N m), got {scale!r}")
    g = gravity_function(robot, gravity)
    mu = ca.SX.sym("mu", int(layout.D))
    u_c = float(scale) * g(layout.angles(mu))
    return ca.Function("gravity_compensation", [mu], [u_c], ["mu"], ["u_c"])


def feedforward_compensation(layout: Any, feedforward: Callable[[ca.SX], Any],
                             name: str = "feedforward") -> ca.Function:
    """``u_c (U,) = feedforward(mu)`` for a callable building a CasADi expression of the state
    mean mu (D,) SX (e.g. Pendulum-v1's holding torque ``-m g l / 2 * mu[0]``, sin theta)."""
    D, U = int(layout.D), int(layout.U)
    mu = ca.SX.sym("mu", D)
    u_c = ca.SX(feedforward(mu))
    if u_c.numel() != U:
        raise ValueError(f"feedforward must give u_c with {U} entries, got shape {u_c.shape}")
    try:
        return ca.Function(name, [mu], [ca.reshape(u_c, U, 1)], ["mu"], ["u_c"])
    except RuntimeError as err:  # free symbols: the expression reads more than mu
        raise ValueError(f"feedforward must be an expression of mu only: {err}") from None
