"""The state layout of the reformulated dynamics (paper Eq. 8).

Layout:
    x = the observed coordinates (n_x,), each an "angle", a "position" or a "velocity";
    mu = [sin(angles) (a); cos(angles) (a); positions (p); velocities (n_v)],  D = 2a + p + n_v;
    s = [mu; diag(Sigma)] (2D,);  u (U,), one control per actuated velocity.

The paper's arm: ``StateLayout(k)``, x = [theta (k); theta_dot (k)], mu = [sin theta; cos theta;
theta_dot], D = 3k, U = k.

Contract: f_d depends on a layout's D and U only; the limits read its index sets ``pos``
(||Sigma_p||, Eq. 13) and ``vel`` (mu_v, Eq. 14); kinematics reads the angles by atan2.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["StateLayout"]


#: kinds of the observed coordinates x (StateLayout): an angle is embedded as (sin, cos)
KINDS = ("angle", "position", "velocity")


def _int_tuple(values: Sequence[int], name: str) -> tuple[int, ...]:
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise TypeError(f"{name} entries must be ints, got {v!r}")
        out.append(int(v))
    return tuple(out)


def _index(idx: Sequence[int]) -> slice | list[int]:
    """A slice when ``idx`` is a contiguous increasing run (as the arms' index sets are), else
    the list; both index numpy arrays and CasADi vectors alike."""
    idx = list(idx)
    if idx and idx == list(range(idx[0], idx[0] + len(idx))):
        return slice(idx[0], idx[0] + len(idx))
    return idx


class StateLayout:
    """Index sets of the state mean mu (D,) built from observed coordinates x (n_x,) (Eq. 8).

    Each coordinate of x is declared an ``"angle"`` (rad, embedded as sin and cos),
    a ``"position"`` (any plain coordinate: prismatic joint, cart position, in its own unit) or a
    ``"velocity"`` (its unit per s); ``actuated`` names, for each control entry in control order,
    the x index of the velocity that control drives. The mean is ordered

        mu = [sin(angles) (a); cos(angles) (a); positions (p); velocities (n_v)],  D = 2a + p + n_v

    (angles, positions and velocities each in their order in x), s = [mu; diag(Sigma)] (2D,).
    Index sets (slices or index lists into mu): ``sin``, ``cos`` (a,), ``position`` (p,),
    ``pos`` (2a + p,): every position-like entry, whose variances give ||Sigma_p|| (Eq. 13),
    ``velocities`` (n_v,), ``vel`` (U,): the actuated velocities, mu_v of Kt (Eq. 14) and of the
    braking fallback; U = len(actuated).

    ``StateLayout(k)`` is the k-joint arm of the paper: x = [theta (k); theta_dot (k)], every
    joint an actuated angle, so mu = [sin theta; cos theta; theta_dot], D = 3k, U = k, and it
    equals ``StateLayout(kinds=("angle",) * k + ("velocity",) * k, actuated=range(k, 2k))``.
    """

    def __init__(
        self,
        n_joints: int | StateLayout | None = None,
        *,
        kinds: Sequence[str] | None = None,
        actuated: Sequence[int] | None = None,
    ) -> None:
        if isinstance(n_joints, StateLayout):  # copy (f_d builders take a layout or a k)
            if kinds is not None or actuated is not None:
                raise TypeError("give a StateLayout or kinds/actuated, not both")
            kinds, actuated = n_joints.kinds, n_joints.actuated
        elif n_joints is not None:
            if kinds is not None or actuated is not None:
                raise TypeError("give n_joints or kinds/actuated, not both")
            if isinstance(n_joints, bool) or not isinstance(n_joints, (int, np.integer)):
                raise TypeError(f"n_joints must be an int, got {type(n_joints).__name__}")
            if n_joints < 1:
                raise ValueError(f"n_joints must be >= 1, got {n_joints}")
            k = int(n_joints)
            kinds, actuated = ("angle",) * k + ("velocity",) * k, range(k, 2 * k)
        elif kinds is None or actuated is None:
            raise TypeError("StateLayout needs n_joints, or both kinds and actuated")
        kinds = tuple(kinds)
        if not kinds or any(kd not in KINDS for kd in kinds):
            raise ValueError(f"kinds must be a non-empty sequence of {KINDS}, got {kinds}")
        actuated = _int_tuple(actuated, "actuated")
        if not actuated:
            raise ValueError("actuated must name at least one velocity entry")
        if len(set(actuated)) != len(actuated):
            raise ValueError(f"actuated entries must be distinct, got {actuated}")
        for i in actuated:
            if not 0 <= i < len(kinds) or kinds[i] != "velocity":
                raise ValueError(f"actuated entry {i} is not a velocity of kinds {kinds}")
        self.kinds: tuple[str, ...] = kinds
        self.actuated: tuple[int, ...] = actuated
        ang = [i for i, kd in enumerate(kinds) if kd == "angle"]
        plain = [i for i, kd in enumerate(kinds) if kd == "position"]
        vels = [i for i, kd in enumerate(kinds) if kd == "velocity"]
        a, p, nv = len(ang), len(plain), len(vels)
        self._x_angle, self._x_position, self._x_velocity = ang, plain, vels
        #: number of observed coordinates x
        self.n_x = len(kinds)
        self.n_angles, self.n_positions, self.n_velocities = a, p, nv
        self.D = 2 * a + p + nv
        self.U = len(actuated)
        self.sin = slice(0, a)
        self.cos = slice(a, 2 * a)
        self.position = slice(2 * a, 2 * a + p)
        self.pos = slice(0, 2 * a + p)
        self.velocities = slice(2 * a + p, self.D)
        self.vel = _index([2 * a + p + vels.index(i) for i in actuated])
        self._arm = (a == nv == self.U and p == 0 and kinds == ("angle",) * a + ("velocity",) * a
                     and actuated == tuple(range(a, 2 * a)))

    @property
    def is_arm(self) -> bool:
        """True for the paper's layout of a fully actuated revolute arm (``StateLayout(k)``)."""
        return self._arm

    @property
    def n_joints(self) -> int:
        """k of an arm layout; a general layout has none (use D, U or the layout itself)."""
        if not self._arm:
            raise AttributeError("a general StateLayout has no n_joints: use .D, .U, .kinds")
        return self.U

    def __repr__(self) -> str:
        if self._arm:
            return f"StateLayout(n_joints={self.U})"
        return f"StateLayout(kinds={self.kinds!r}, actuated={self.actuated!r})"

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, StateLayout) and other.kinds == self.kinds
                and other.actuated == self.actuated)

    def __hash__(self) -> int:
        return hash(("StateLayout", self.kinds, self.actuated))

    def embed(self, x: np.ndarray) -> np.ndarray:
        """mu (..., D) of observed coordinates x (..., n_x) (angles in rad)."""
        x = np.asarray(x, dtype=float)
        if x.shape[-1:] != (self.n_x,):
            raise ValueError(f"x must have shape (..., {self.n_x}) for kinds {self.kinds}, "
                             f"got {x.shape}")
        th = x[..., self._x_angle]
        return np.concatenate([np.sin(th), np.cos(th), x[..., self._x_position],
                               x[..., self._x_velocity]], axis=-1)

    def coordinates(self, mu: np.ndarray) -> np.ndarray:
        """x (..., n_x) of a mean mu (..., D): the inverse of :meth:`embed` (angles by atan2)."""
        mu = np.asarray(mu, dtype=float)
        if mu.shape[-1:] != (self.D,):
            raise ValueError(f"mu must have shape (..., {self.D}), got {mu.shape}")
        x = np.empty(mu.shape[:-1] + (self.n_x,))
        x[..., self._x_angle] = np.arctan2(mu[..., self.sin], mu[..., self.cos])
        x[..., self._x_position] = mu[..., self.position]
        x[..., self._x_velocity] = mu[..., self.velocities]
        return x

    def from_angles(self, theta: np.ndarray, theta_dot: np.ndarray) -> np.ndarray:
        """mu (..., D) = embed([theta, theta_dot]): for an arm [sin theta, cos theta, theta_dot]
        from theta, theta_dot (..., k); in general x split into its first and last entries."""
        theta = np.asarray(theta, dtype=float)
        theta_dot = np.asarray(theta_dot, dtype=float)
        if self._arm and (theta.shape[-1:] != (self.U,) or theta_dot.shape != theta.shape):
            raise ValueError(f"theta and theta_dot must have the same shape (..., "
                             f"{self.U}), got {theta.shape} and {theta_dot.shape}")
        return self.embed(np.concatenate([theta, theta_dot], axis=-1))

    def angles(self, mu: Any) -> Any:
        """theta (a,) = atan2(mu_sin, mu_cos) from mu (..., D) numpy, or (D,) CasADi."""
        if isinstance(mu, (ca.SX, ca.MX, ca.DM)):
            if mu.shape != (self.D, 1):
                raise ValueError(f"mu must have shape ({self.D}, 1), got {mu.shape}")
            return ca.atan2(mu[self.sin], mu[self.cos])
        mu = np.asarray(mu, dtype=float)
        if mu.shape[-1:] != (self.D,):
            raise ValueError(f"mu must have shape (..., {self.D}), got {mu.shape}")
        return np.arctan2(mu[..., self.sin], mu[..., self.cos])

