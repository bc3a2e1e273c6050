"""One solve of the pMPC (paper Eq. 10): the plan, how it was found, and its predicted trajectory.

Plan
----
    u (H, U) = u_1..u_H,   u0 = u_1 in [u_min(s_hat_1), u_max(s_hat_1)]       (Eqs. 11-14)
    states (H+1, 2D) = s_hat_1..s_hat_{H+1} under u,  s_hat_{k+1} = f_d(s_hat_k, u_k)   (Eq. 9)

Lazy trajectory
---------------
The trajectory (``states``, ``cost``, ``Ks``, ``Kt``, ``u_min``, ``u_max``, ``sigma_p_norm``) is
evaluated on first access, not inside ``PMPC.solve``: it is H full f_d evaluations (the variance
pair sums of every step), about as long as one SQP iteration, and a robot driver needs ``u0``
first (logs can wait until the command is sent). ``solve_time_s`` is therefore the time until
``u0`` was decided: checks, warm start, parameters, the solver, acceptance and fallback.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["PMPCResult"]


@dataclass(frozen=True)
class PMPCResult:
    """One solve. Shapes: ``u``, ``Kt``, ``u_min``, ``u_max`` (H, U); ``Ks``, ``sigma_p_norm``
    (H,); ``states`` (H+1, 2D) = s_hat_1..s_hat_{H+1} under ``u``; ``u0`` (U,) = the control to
    apply, always within ``[u_min[0], u_max[0]]``. ``converged``: the solver met its tolerance
    (``success`` is also True for an accepted plan that did not, e.g. the last iterate of a
    real-time iteration limit; ``status`` says which)."""

    u: np.ndarray
    u0: np.ndarray
    status: str
    success: bool
    fallback: str | None
    iterations: int
    #: wall time of ``PMPC.solve`` until ``u0`` was decided (s)
    solve_time_s: float
    solver: str
    #: CPU time of the same on the calling thread (s): its own work, whatever the load
    solve_cpu_s: float = 0.0
    #: the solver's convergence test passed (tolerance met); see the class docstring
    converged: bool = True
    #: () -> mapping with "states", "cost", "Ks", "Kt", "u_min", "u_max", "sigma_p_norm"
    trajectory_fn: Callable[[], Mapping[str, Any]] | None = field(
        default=None, repr=False, compare=False)

    @functools.cached_property
    def _trajectory(self) -> dict[str, np.ndarray]:
        if self.trajectory_fn is None:
            raise ValueError("this PMPCResult was made without its trajectory")
        tr = self.trajectory_fn()
        H, U = self.u.shape
        return {"states": np.asarray(tr["states"], dtype=float),
                "cost": np.asarray(tr["cost"], dtype=float).reshape(()),
                "Ks": np.asarray(tr["Ks"], dtype=float).reshape(H),
                "Kt": np.asarray(tr["Kt"], dtype=float).reshape(H, U),
                "u_min": np.asarray(tr["u_min"], dtype=float).reshape(H, U),
                "u_max": np.asarray(tr["u_max"], dtype=float).reshape(H, U),
                "sigma_p_norm": np.asarray(tr["sigma_p_norm"], dtype=float).reshape(H)}

    @property
    def cost(self) -> float:
        """sum_k l(s_hat_{k+1}, ref_k) of the plan (unscaled), the logged full-variance states."""
        return float(self._trajectory["cost"])

    @property
    def states(self) -> np.ndarray:
        """(H+1, 2D) s_hat_1..s_hat_{H+1} under ``u``."""
        return self._trajectory["states"]

    @property
    def Ks(self) -> np.ndarray:
        """(H,) scaling factor of the limits at s_hat_1..s_hat_H (Eq. 13)."""
        return self._trajectory["Ks"]

    @property
    def Kt(self) -> np.ndarray:
        """(H, U) translation of the limits (Eq. 14)."""
        return self._trajectory["Kt"]

    @property
    def u_min(self) -> np.ndarray:
        """(H, U) lower limits at s_hat_1..s_hat_H."""
        return self._trajectory["u_min"]

    @property
    def u_max(self) -> np.ndarray:
        """(H, U) upper limits at s_hat_1..s_hat_H."""
        return self._trajectory["u_max"]

    @property
    def sigma_p_norm(self) -> np.ndarray:
        """(H,) ||Sigma_p|| of s_hat_1..s_hat_H, the uncertainty the limits react to."""
        return self._trajectory["sigma_p_norm"]
