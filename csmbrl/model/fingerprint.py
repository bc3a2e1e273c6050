"""Model parameters that know which model configuration produced them.

Contract
--------
theta (P,) of a :class:`csmbrl.model.dynamics.DynamicsModel` is a :class:`ModelParameters`: a
float ndarray that carries the :class:`ModelFingerprint` of the model (layout, M, targets,
seed, noise option). A pMPC built with ``PMPC.from_model`` records its model's fingerprint, and
:func:`check_parameters` refuses a theta of another configuration. A plain array (no
fingerprint) is accepted as it is: its origin cannot be told.

Why
---
Two models of the same size can differ in meaning (delta vs absolute targets, other Fastfood
draws): their thetas are then interchangeable in shape only, and a wrong one would give a
wrong plan with a successful solver status.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["ModelFingerprint", "ModelParameters", "check_parameters"]


@dataclass(frozen=True)
class ModelFingerprint:
    """What makes two models' thetas interchangeable (everything but the fitted values)."""

    #: k, joints of the state layout (D = 3k)
    n_joints: int
    #: M, Fastfood frequencies per output
    n_features: int
    #: regression targets, "delta" | "absolute"
    targets: str
    #: Fastfood seed (int), or "generator <id>" for a model seeded by a Generator object
    seed: int | str
    #: sigma_n^2 added to the predicted variances
    include_noise: bool

    def __str__(self) -> str:
        return (f"k={self.n_joints}, M={self.n_features}, targets={self.targets}, "
                f"seed={self.seed}, noise={self.include_noise}")


class ModelParameters(np.ndarray):
    """theta (P,) float array with the ``fingerprint`` of the model that produced it; views and
    copies keep it, ``np.asarray`` drops it."""

    fingerprint: ModelFingerprint | None

    def __new__(cls, values: Any, fingerprint: ModelFingerprint) -> ModelParameters:
        obj = np.asarray(values, dtype=float).view(cls)
        obj.fingerprint = fingerprint
        return obj

    def __array_finalize__(self, obj: Any) -> None:
        self.fingerprint = getattr(obj, "fingerprint", None)

    def __reduce__(self) -> Any:  # pickles (process pools) keep the fingerprint
        return (ModelParameters, (np.asarray(self), self.fingerprint))


def check_parameters(theta: Any, expected: ModelFingerprint | None) -> None:
    """Raise ValueError when ``theta`` carries a fingerprint other than ``expected``.

    Nothing to compare passes (``expected`` None: a pMPC built from a bare f_d; ``theta`` a
    plain array).
    """
    got = getattr(theta, "fingerprint", None)
    if expected is None or got is None or got == expected:
        return
    raise ValueError(f"theta comes from another model configuration ({got}) than this pMPC's "
                     f"model ({expected}); pass that model's parameters()")
