"""examples/robot_driver.py: the contact-safe controller driven one step ahead at a fixed rate
against the simulated mixing arm, a few periods of each phase (simulated time, no sleeping)."""

from __future__ import annotations

import runpy
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.mujoco

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "robot_driver.py"


def test_robot_driver_runs_both_phases_within_the_limits(capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    main = runpy.run_path(str(EXAMPLE))["main"]
    res = main(["--warmup", "5", "--steps", "3", "--n-particles", "20", "--features", "6"])
    warm, pmpc = res["warmup"], res["pmpc"]
    assert warm["U"].shape == (5, 2) and pmpc["U"].shape == (3, 2)
    # untrained model: random controls; after the fit on the warm-up samples: the pMPC plans
    assert set(warm["solver_status"]) == {"random"}
    assert "random" not in set(pmpc["solver_status"])
    for r in (warm, pmpc):
        assert all(r["within_limits"])  # each control inside the limits it was planned under
        assert np.all(np.isfinite(r["S_next"])) and np.all(np.isfinite(r["tracking_error_m"]))
        assert r["missed_deadlines"] == 0  # simulated time: a period never ends late
        # the samples chain: s_{t+1} of one period is s_t of the next
        np.testing.assert_array_equal(r["S"][1:], r["S_next"][:-1])
    out = capsys.readouterr().out
    assert "warmup: 5 periods" in out and "pmpc: 3 periods" in out


def test_robot_driver_centres_the_limits_on_gravity(capsys: pytest.CaptureFixture[str]) -> None:
    main = runpy.run_path(str(EXAMPLE))["main"]
    res = main(["--task", "vertical_arm", "--compensation", "--warmup", "5", "--steps", "2",
                "--features", "6"])
    for r in res.values():
        assert all(r["within_limits"])
    out = capsys.readouterr().out
    assert "limits centred on u_c = [4.45, 1.18]" in out  # g(0, 0) of the horizontal arm


def test_robot_driver_feeds_the_measured_force_to_the_limits() -> None:
    """With a threshold of 0 N every contact lowers kappa = exp(-alpha_F F) (Eq. F1): the
    factor of each period's control is the smaller of the plan's (force at s_t) and the one of
    the force measured when the previous period ended."""
    main = runpy.run_path(str(EXAMPLE))["main"]
    gain = 0.5
    res = main(["--warmup", "8", "--steps", "4", "--n-particles", "100", "--features", "6",
                "--force-threshold", "0", "--force-gain", str(gain)])
    for r in res.values():
        assert all(r["within_limits"])
        f, k = r["contact_force_n"], r["force_factor"]
        assert k[0] == 1.0  # nothing measured before the first period
        # period t + 1's control was guarded with the force measured at the end of period t
        assert np.all(k[1:] <= np.exp(-gain * f[:-1]) * (1 + 1e-12))
    assert np.min(np.concatenate([r["force_factor"] for r in res.values()])) < 1.0
