"""The control the pMPC hands to the robot never leaves the actuator's box (issue 11, item 1).

Property test over random states, velocities (far beyond what gamma_t's rule assumes), model
weights and limit settings, for a velocity-controlled 2-DoF arm (box +-0.2 rad/s per step) and a
torque-controlled cart-pole (box +-3, the layout of InvertedPendulum-v5): ``u0`` of every solve,
converged, fallen back or braking, lies in the limits in force at the planning state, and those
lie in the box.
"""

from __future__ import annotations

import functools
import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csmbrl.control.limits import LimitsConfig, control_limits
from csmbrl.control.pmpc import PMPC, PMPCConfig
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.layout import StateLayout

ARM = StateLayout(2)
CARTPOLE = StateLayout(kinds=("position", "angle", "velocity", "velocity"), actuated=(2,))
BOX = {ARM: 0.2, CARTPOLE: 3.0}
M = 4  # few features: the same graph as M = 65, cheap to build and solve
#: (ln alpha_s, ln alpha_t, gamma_t, mode): the paper's setting, an over-translating one
#: (gamma_t 10x the rule's), baseline-1 and baseline-2
SETTINGS = ((6.0, 6.0, 1.0, "model"), (10.0, 10.0, 10.0, "model"), (None, None, 1.0, "unsafe"),
            (6.0, 6.0, 1.0, "global"))


def _transitions(layout: StateLayout, seed: int, n: int = 60):
    """Random smooth transitions (a damped double integrator per coordinate)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, layout.n_x))
    u = rng.uniform(-BOX[layout], BOX[layout], (n, layout.U))
    x1 = x.copy()
    vel = [i for i, kd in enumerate(layout.kinds) if kd == "velocity"]
    pos = [i for i, kd in enumerate(layout.kinds) if kd != "velocity"]
    x1[:, vel] = 0.9 * x[:, vel]
    x1[:, list(layout.actuated)] += 0.1 * u
    x1[:, pos] += 0.05 * x1[:, vel]
    return layout.embed(x), u, layout.embed(x1)


@functools.cache
def _models(layout: StateLayout) -> tuple[np.ndarray, ...]:
    """theta of the untrained prior and of two models fit on different data."""
    thetas = [DynamicsModel(layout, n_features=M, seed=0).parameters()]
    for seed in (1, 2):
        thetas.append(DynamicsModel(layout, n_features=M, seed=0)
                      .fit(*_transitions(layout, seed)).parameters())
    return tuple(thetas)


def _loss(layout: StateLayout) -> ca.Function:
    """Squared distance of mu's positions to a reference (R = D)."""
    s, ref = ca.SX.sym("s", 2 * layout.D), ca.SX.sym("ref", layout.D)
    return ca.Function("l", [s, ref], [ca.sumsqr(s[: layout.D] - ref)], ["s", "ref"], ["l"])


@functools.cache
def _pmpc(layout: StateLayout, setting: int) -> PMPC:
    la_s, la_t, g, mode = SETTINGS[setting]
    b = BOX[layout]
    kwargs = {"u_min": -b, "u_max": b, "gamma_t": g * b, "beta_s": 0.3}
    cfg = (LimitsConfig.unsafe(**kwargs) if mode == "unsafe"
           else LimitsConfig.from_log(la_s, la_t, mode=mode, **kwargs))
    model = DynamicsModel(layout, n_features=M, seed=0)
    # few iterations: failed solves exercise the fallbacks as well
    return PMPC.from_model(model, _loss(layout), cfg, PMPCConfig(max_iter=15, brake_dt=1.0))


@st.composite
def cases(draw: st.DrawFn):
    layout = draw(st.sampled_from([ARM, CARTPOLE]))
    x = np.array(draw(st.lists(st.floats(-math.pi, math.pi), min_size=layout.n_x,
                               max_size=layout.n_x)))
    speed = draw(st.floats(0.0, 30.0))  # up to 30x the velocity bound of gamma_t's rule
    vel = [i for i, kd in enumerate(layout.kinds) if kd == "velocity"]
    x[vel] *= speed / math.pi
    var = 10.0 ** np.array(draw(st.lists(st.floats(-10.0, 1.0), min_size=layout.D,
                                         max_size=layout.D)))
    s = np.concatenate([layout.embed(x), var])
    if draw(st.booleans()) and draw(st.booleans()):  # a quarter: a non-finite state
        s[draw(st.integers(0, 2 * layout.D - 1))] = math.nan
    refs = np.array(draw(st.lists(st.floats(-1.0, 1.0), min_size=3 * layout.D,
                                  max_size=3 * layout.D))).reshape(3, layout.D)
    return (layout, draw(st.integers(0, len(SETTINGS) - 1)), draw(st.integers(0, 2)), s, refs,
            draw(st.floats(0.0, 1.0)))


@pytest.mark.slow  # 40 property cases, each a pMPC build and solve
@settings(max_examples=40, deadline=None)
@given(case=cases())
def test_applied_control_stays_in_the_box(case) -> None:
    layout, setting, model, s0, refs, n_inv = case
    pm = _pmpc(layout, setting)
    b = BOX[layout]
    res = pm.solve(s0, refs, _models(layout)[model], n_inv=n_inv)
    assert np.all(np.isfinite(res.u0))
    assert np.all(np.abs(res.u0) <= b * (1 + 1e-12)), (res.u0, res.fallback)
    if np.all(np.isfinite(s0)):
        lim = control_limits(layout, pm.limits_config, s0, n_inv)
        assert np.all(-b <= lim.u_min) and np.all(lim.u_max <= b)
        assert lim.contains(res.u0, tol=1e-12), (res.u0, lim, res.fallback)
    else:
        assert res.fallback == "brake"
