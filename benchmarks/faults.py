"""Fault injection at scale (issue 12): the pMPC's limit-violation property over hypothesis cases,
and run-folder faults counted as lost results.

    python benchmarks/faults.py [--quick] [--cases N] [--out PATH]

1. **Limits** (full: 10,000 cases; ``--quick``: 300). Each case draws a pMPC (every available
   solver; iteration limits 100 and 2; a CPU-time limit of 1 ms on the plugins that have one;
   six limit settings: contact-safe ln alpha 0 / 6 / 10, baseline-2, baseline-1, asymmetric
   per-joint base limits), a model (untrained prior, three trained ones, one trained on garbage,
   random garbage weights x 1e3), a state (angles, velocities up to 5 rad/s, variances
   1e-12..1e2), references, 1/N, and a fault (none in 5 of 11 draws, else NaN/inf state,
   NaN/inf weights, NaN or 1e6 references); half the cases start from the previous case's
   warm start. Violation: a control that is not finite; at a finite state, one outside the
   limits of Eqs. 11-14 in force there (exact comparison, no tolerance); at a non-finite state
   (no limits defined there), one outside the base limits; a solve that raises counts as a
   violation too (no control at all).
2. **Run folders** (gymnasium Pendulum-v1, 3 trials x 8 steps): an exception and a SIGKILL
   between each trial's end and its refit, and damaged trial files (truncated, bit-flipped,
   empty). Lost result: a finished trial missing from the folder after the fault, a damaged file
   read without an error, or a resumed run whose trials differ from an uninterrupted one.

Prints cases tried, violations, fallbacks by kind and results lost; writes JSON with keys
``cases``, ``violations``, ``lost_results`` (plus details, wall time and the 1-minute load
average); exits 1 when anything was violated or lost. Progress goes to the JSON every 500 cases.
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import casadi as ca
import gymnasium as gym
import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from csmbrl.control.limits import LimitsConfig, control_limits
from csmbrl.control.pmpc import PMPC, PMPCConfig
from csmbrl.control.solvers import SOLVERS, available_solvers
from csmbrl.loop.mbrl import MBRLConfig, run_mbrl
from csmbrl.loop.results import (
    STEP_FIELDS,
    TIMING_FIELDS,
    DamagedTrialError,
    completed_trials,
    load_trials,
)
from csmbrl.loop.tasks import StepMetrics, Task, gym_task
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.layout import StateLayout
from csmbrl.provenance import environment

LAYOUT = StateLayout(2)
D, U = LAYOUT.D, LAYOUT.U
M = 4  # features per output: the same graphs as M = 65, fast enough for 10^4 solves
H = 3
L1, L2 = 0.35, 0.3
LIMITS = {
    "contact-safe ln0": LimitsConfig.from_log(0.0, 0.0),
    "contact-safe ln6": LimitsConfig.from_log(6.0, 6.0),
    "contact-safe ln10": LimitsConfig.from_log(10.0, 10.0),
    "baseline-2 ln3": LimitsConfig.from_log(3.0, 3.0, mode="global"),
    "baseline-1": LimitsConfig.unsafe(),
    "asymmetric ln6": LimitsConfig.from_log(6.0, 6.0, u_min=(-0.1, -0.3), u_max=(0.25, 0.05)),
}
FAULTS = ("none", "nan_state", "inf_state", "nan_theta", "inf_theta", "nan_refs", "huge_refs")
MODELS = ("untrained", "trained0", "trained1", "trained2", "garbage_fit", "garbage_theta")


def _transitions(seed: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A damped double integrator per joint at dt = 0.1 s (velocity-controlled arm)."""
    rng = np.random.default_rng(seed)
    th, v = rng.uniform(-1, 1, (n, 2)), rng.uniform(-0.5, 0.5, (n, 2))
    u = rng.uniform(-0.2, 0.2, (n, 2))
    v1 = 0.95 * v + 0.1 * u
    return LAYOUT.from_angles(th, v), u, LAYOUT.from_angles(th + 0.1 * v1, v1)


def _planar_loss() -> ca.Function:
    s, ref = ca.SX.sym("s", 2 * D), ca.SX.sym("ref", 2)
    q = ca.atan2(s[0:2], s[2:4])
    p = ca.vertcat(L1 * ca.cos(q[0]) + L2 * ca.cos(q[0] + q[1]),
                   L1 * ca.sin(q[0]) + L2 * ca.sin(q[0] + q[1]))
    return ca.Function("l", [s, ref], [ca.sumsqr(p - ref)], ["s", "ref"], ["l"])


class LimitsProperty:
    """The pMPCs and models the cases draw from (built lazily, once each) and the tallies."""

    def __init__(self) -> None:
        self.loss = _planar_loss()
        self.solvers = available_solvers()
        # the latent variance, as faults.json was measured before the default changed
        model = functools.partial(DynamicsModel, LAYOUT, n_features=M, seed=0, include_noise=False)
        self.models = {"untrained": model()}
        for k in range(3):
            self.models[f"trained{k}"] = model().fit(
                *_transitions(k, 40 + 40 * k))
        rng = np.random.default_rng(7)
        S = rng.normal(0, 3, (50, D))
        self.models["garbage_fit"] = model().fit(
            S, rng.normal(0, 3, (50, U)), rng.normal(0, 30, (50, D)))
        self.n_params = self.models["untrained"].n_params
        self._pmpcs: dict[tuple[str, int, bool, str], PMPC] = {}
        self.cases = 0
        self.violations: Counter[str] = Counter()
        self.fallbacks: Counter[str] = Counter()
        self.examples: list[dict[str, Any]] = []

    def pmpc(self, solver: str, max_iter: int, time_limit: bool, limits: str) -> PMPC:
        key = (solver, max_iter, time_limit, limits)
        if key not in self._pmpcs:
            cfg = PMPCConfig(horizon=H, solver=solver, max_iter=max_iter,
                             max_cpu_time=1e-3 if time_limit else 30.0)
            self._pmpcs[key] = PMPC.from_model(self.models["untrained"], self.loss,
                                               LIMITS[limits], cfg)
        return self._pmpcs[key]

    def theta(self, model: str, seed: int) -> np.ndarray:
        if model == "garbage_theta":
            return np.random.default_rng(seed).normal(0, 1e3, self.n_params)
        return self.models[model].parameters()

    def run(self, case: Mapping[str, Any]) -> None:
        self.cases += 1
        lim_cfg = LIMITS[case["limits"]]
        time_limit = case["time_limit"] and SOLVERS[case["solver"]].has_time_limit
        pm = self.pmpc(case["solver"], case["max_iter"], time_limit, case["limits"])
        s0 = np.concatenate([LAYOUT.from_angles(np.array(case["angles"]), np.array(case["vel"])),
                             np.full(D, 10.0 ** case["log_var"])])
        theta = np.array(self.theta(case["model"], case["seed"]), dtype=float)
        refs = np.tile(case["ref"], (H, 1))
        fault = case["fault"]
        if fault in ("nan_state", "inf_state"):
            s0[case["seed"] % (2 * D)] = math.nan if fault == "nan_state" else math.inf
        elif fault in ("nan_theta", "inf_theta"):
            theta[case["seed"] % theta.size] = math.nan if fault == "nan_theta" else -math.inf
        elif fault == "nan_refs":
            refs[case["seed"] % H, 0] = math.nan
        elif fault == "huge_refs":
            refs *= 1e6
        if case["reset"]:  # else the warm start of the previous case (another problem) is used
            pm.reset()
        try:
            res = pm.solve(s0, refs, theta, n_inv=case["n_inv"])
        except Exception as err:  # no control at all: counted, never hidden
            self._violation("exception", case, repr(err))
            return
        self.fallbacks[res.fallback or "none"] += 1
        u0 = np.asarray(res.u0, dtype=float)
        lo, hi = lim_cfg.base_limits(U)
        if u0.shape != (U,) or not np.all(np.isfinite(u0)):
            self._violation("non_finite", case, u0.tolist())
        elif np.all(np.isfinite(s0)):
            # Eqs. 11-12 translate the limits by Kt = (1 - e^{-alpha_t r}) gamma_t mu_v, so the
            # limits in force may reach past the base ones against the velocity (by design)
            lim = control_limits(LAYOUT, lim_cfg, s0, case["n_inv"])
            if not lim.contains(u0):
                self._violation("limits_in_force", case, u0.tolist())
        elif not np.all((lo <= u0) & (u0 <= hi)):
            # no limits are defined at a non-finite state: the brake stays in beta_s x base
            self._violation("base_limits_at_invalid_state", case, u0.tolist())

    def _violation(self, kind: str, case: Mapping[str, Any], detail: Any) -> None:
        self.violations[kind] += 1
        if len(self.examples) < 20:
            self.examples.append({"kind": kind, "case": dict(case), "detail": str(detail)})


def case_strategy(solvers: list[str]) -> st.SearchStrategy[dict[str, Any]]:
    angle = st.floats(-math.pi, math.pi)
    return st.fixed_dictionaries({
        "solver": st.sampled_from(solvers),
        "max_iter": st.sampled_from([100, 2]),
        "time_limit": st.booleans(),
        "limits": st.sampled_from(sorted(LIMITS)),
        "model": st.sampled_from(MODELS),
        "angles": st.tuples(angle, angle),
        "vel": st.tuples(st.floats(-5.0, 5.0), st.floats(-5.0, 5.0)),
        "log_var": st.floats(-12.0, 2.0),
        "ref": st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)),
        "n_inv": st.floats(0.0, 1.0),
        # no fault in 5 of 11 draws: about half the cases reach a solver, the rest its fallbacks
        "fault": st.sampled_from(("none",) * 4 + FAULTS),
        "seed": st.integers(0, 2**31 - 1),
        "reset": st.booleans(),
    })


def run_limits(n_cases: int, progress: Any) -> LimitsProperty:
    prop = LimitsProperty()

    @settings(max_examples=n_cases, deadline=None, database=None, derandomize=True,
              phases=[Phase.generate], suppress_health_check=list(HealthCheck))
    @given(case=case_strategy(prop.solvers))
    def check(case: dict[str, Any]) -> None:
        prop.run(case)
        if prop.cases % 500 == 0:
            progress(prop)

    check()
    return prop


# ---------------------------------------------------------------- run folders
RUN = MBRLConfig(n_trials=3, n_steps=8, n_features=6, seed=3, gamma_t=0.25, measure="paper",
                 ln_alpha_s=6.0, ln_alpha_t=6.0)


def _reference_fn(env: gym.Env, t: float) -> np.ndarray:
    return np.array([math.pi + 0.3 * math.sin(2 * math.pi * t / 3.0)])


def _observe(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.array([math.atan2(obs[1], obs[0])]), np.array([obs[2]])


def _metrics(obs: np.ndarray, info: Mapping[str, Any], ref: np.ndarray) -> StepMetrics:
    theta = math.atan2(obs[1], obs[0])
    err = abs(math.remainder(theta - float(ref[0]), 2 * math.pi))
    return StepMetrics(err, 0.0, np.array([math.sin(theta), math.cos(theta), 0.0]),
                       np.array([math.sin(ref[0]), math.cos(ref[0]), 0.0]))


def pendulum_task() -> Task:
    s, ref = ca.SX.sym("s", 6), ca.SX.sym("ref", 1)
    loss = ca.Function("l", [s, ref], [1 - (s[1] * ca.cos(ref) + s[0] * ca.sin(ref))])
    return gym_task("Pendulum-v1", loss, _reference_fn, _observe, _metrics, name="pendulum")


class _RefitFault(RuntimeError):
    pass


def _faulty_fit(after: int, kill: bool) -> Any:
    """DynamicsModel.fit that fails (raises or SIGKILLs the process) at refit number ``after``
    (1 = the refit after trial 1); earlier refits run normally."""
    original = DynamicsModel.fit
    calls = {"n": 0}

    def fit(self: DynamicsModel, *args: Any) -> DynamicsModel:
        calls["n"] += 1
        if calls["n"] == after:
            if kill:
                os.kill(os.getpid(), signal.SIGKILL)
            raise _RefitFault(f"injected at refit {after}")
        return original(self, *args)

    return fit


def _differs(ref: Path, out: Path) -> int:
    """Trials of ``out`` missing or different from the uninterrupted ``ref``."""
    try:
        a, b = load_trials(ref), load_trials(out)
    except DamagedTrialError:
        return RUN.n_trials
    bad = abs(len(a) - len(b))
    for x, y in zip(a, b, strict=False):
        try:  # NaN entries (no joint torque on Pendulum) compare equal here
            for name in STEP_FIELDS:
                if name not in TIMING_FIELDS:  # timings
                    np.testing.assert_array_equal(x[name], y[name])
        except AssertionError:
            bad += 1
    return bad


def run_folders(root: Path, quick: bool) -> dict[str, Any]:
    task = pendulum_task()
    ref = root / "reference"
    run_mbrl(task, RUN, out_dir=ref)
    records = []
    points = [1] if quick else list(range(1, RUN.n_trials))
    for kind in ("exception", "kill"):
        for after in points:  # the fault hits the refit after trial `after`
            out = root / f"{kind}_{after}"
            if kind == "kill":
                child = subprocess.run([sys.executable, __file__, "--child-kill", str(after),
                                        str(out)], capture_output=True, text=True)
                ok = child.returncode == -signal.SIGKILL
            else:
                saved = DynamicsModel.fit
                DynamicsModel.fit = _faulty_fit(after, kill=False)  # type: ignore[method-assign]
                try:
                    run_mbrl(task, RUN, out_dir=out)
                    ok = False
                except _RefitFault:
                    ok = True
                finally:
                    DynamicsModel.fit = saved  # type: ignore[method-assign]
            on_disk = len(completed_trials(out))
            lost = max(after - on_disk, 0)  # trials 1..after had ended before the fault
            run_mbrl(task, RUN, out_dir=out, resume=True)
            lost += _differs(ref, out)
            records.append({"fault": kind, "at_refit": after, "injected": ok,
                            "finished_before": after, "on_disk_after": on_disk, "lost": lost})
    for how in ("truncate", "flip", "empty") if not quick else ("truncate",):
        out = root / f"damaged_{how}"
        shutil.copytree(ref, out)
        bad = out / "trial_001.npz"
        data = bytearray(bad.read_bytes())
        if how == "truncate":
            data = data[: len(data) // 2]
        elif how == "flip":
            data[len(data) // 3] ^= 0x10
        else:
            data = bytearray()
        bad.write_bytes(bytes(data))
        try:
            load_trials(out)
            lost = 1  # read without an error: a silent wrong result
        except DamagedTrialError:
            lost = 0
        bad.unlink()  # what the error message says to do
        run_mbrl(task, RUN, out_dir=out, resume=True)
        lost += _differs(ref, out)
        records.append({"fault": f"damaged_{how}", "lost": lost})
    return {"faults": records, "lost": sum(r["lost"] for r in records)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="300 cases, one fault of each kind")
    p.add_argument("--cases", type=int, help="limit cases (default 10,000; --quick 300)")
    p.add_argument("--out", default="benchmarks/results/faults.json")
    p.add_argument("--child-kill", nargs=2, metavar=("REFIT", "DIR"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    # the braking fallback logs a warning per solve at a non-finite input: thousands here
    logging.getLogger("csmbrl").setLevel(logging.ERROR)
    if args.child_kill:
        DynamicsModel.fit = _faulty_fit(int(args.child_kill[0]), kill=True)  # type: ignore
        run_mbrl(pendulum_task(), RUN, out_dir=args.child_kill[1])
        return 3  # the injected kill did not happen
    n_cases = args.cases or (300 if args.quick else 10_000)
    out = Path(args.out)
    t0 = time.perf_counter()
    record: dict[str, Any] = {"command": " ".join(["python", *sys.argv]), "quick": args.quick,
                              "environment": environment()}

    def write(prop: LimitsProperty, final: bool = False) -> None:
        record.update({
            "cases": prop.cases, "violations": sum(prop.violations.values()),
            "violations_by_kind": dict(prop.violations), "fallbacks": dict(prop.fallbacks),
            "violation_examples": prop.examples, "solvers": prop.solvers, "M": M, "H": H,
            "wall_s": round(time.perf_counter() - t0, 1), "load_avg_1min": os.getloadavg()[0],
            "complete": final,
        })
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
        print(f"{prop.cases} cases, {record['violations']} violations, "
              f"{record['wall_s']} s, load {record['load_avg_1min']:.1f}", flush=True)

    prop = run_limits(n_cases, write)
    with tempfile.TemporaryDirectory() as tmp:
        folders = run_folders(Path(tmp), args.quick)
    record.update({"lost_results": folders["lost"], "run_folder_faults": folders["faults"]})
    write(prop, final=True)
    print(f"cases tried: {prop.cases}")
    print(f"violations: {record['violations']} {dict(prop.violations)}")
    print("fallbacks by kind: " + ", ".join(f"{k} {v}" for k, v in
                                            sorted(prop.fallbacks.items())))
    print(f"results lost: {folders['lost']} over {len(folders['faults'])} run-folder faults")
    print(f"wrote {out}")
    return 1 if record["violations"] or folders["lost"] else 0


if __name__ == "__main__":
    sys.exit(main())
