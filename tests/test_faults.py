"""Fault injection: what must keep holding when runs are killed, files damaged, caches corrupted
or inputs out of range (issue 12). Each test injects the fault and checks the documented
outcome: a clear error naming what to do, a safe fallback, or an untouched result."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from csmbrl.dynamics import DynamicsModel, StateLayout
from csmbrl.fingerprint import ModelParameters
from csmbrl.limits import LimitsConfig
from csmbrl.pmpc import PMPC, PMPCConfig

LAYOUT = StateLayout(2)
D = LAYOUT.D


def _transitions(seed: int, n: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A damped double integrator per joint at dt = 0.1 s."""
    rng = np.random.default_rng(seed)
    th, v = rng.uniform(-1, 1, (n, 2)), rng.uniform(-0.5, 0.5, (n, 2))
    u = rng.uniform(-0.2, 0.2, (n, 2))
    v1 = 0.95 * v + 0.1 * u
    return LAYOUT.from_angles(th, v), u, LAYOUT.from_angles(th + 0.1 * v1, v1)


def _loss() -> ca.Function:
    s, ref = ca.SX.sym("s", 2 * D), ca.SX.sym("ref", 2)
    return ca.Function("l", [s, ref], [ca.sumsqr(s[:2] - ref)], ["s", "ref"], ["l"])


# ---------------------------------------------------------------- model fingerprint (item 7)
def test_theta_of_another_model_configuration_is_refused_by_solve() -> None:
    data = _transitions(0)
    delta = DynamicsModel(LAYOUT, n_features=4, seed=0, targets="delta").fit(*data)
    absolute = DynamicsModel(LAYOUT, n_features=4, seed=0, targets="absolute").fit(*data)
    other_seed = DynamicsModel(LAYOUT, n_features=4, seed=1, targets="delta").fit(*data)
    assert delta.parameters().shape == absolute.parameters().shape  # same size, other meaning
    pm = PMPC.from_model(delta, _loss(), LimitsConfig(), PMPCConfig(horizon=2))
    s0 = np.concatenate([LAYOUT.from_angles(np.array([0.2, 0.5]), np.zeros(2)), np.zeros(D)])
    refs = np.full((2, 2), 0.3)
    for wrong, what in ((absolute, "targets=absolute"), (other_seed, "seed=1")):
        with pytest.raises(ValueError, match=f"another model configuration .*{what}"):
            pm.solve(s0, refs, wrong.parameters())
    # a refit of the same configuration (fresh object, more data) is the same model
    refit = DynamicsModel(LAYOUT, n_features=4, seed=0, targets="delta").fit(*_transitions(1))
    assert pm.solve(s0, refs, refit.parameters()).success
    # a plain array carries no fingerprint: accepted as it is (documented)
    assert pm.solve(s0, refs, np.asarray(delta.parameters())).success
    theta = delta.parameters()
    assert isinstance(theta, ModelParameters) and theta.copy().fingerprint == delta.fingerprint
