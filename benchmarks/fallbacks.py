"""Contact force after each kind of pMPC fallback, with the stick in the particles.

Scenario (``csmbrl/Mixing-v0``, 100 particles): from a seeded reset the arm stirs with a constant
command (velocity change ``--push`` rad/s per step on joint 1, half of it against on joint 2)
for K steps, driving the stick through the pile; at step K the solver "fails" and, for the next
``--after`` steps, a fallback decides the control. Every branch replays the same history
(the scene is deterministic), so the branches differ only by the fallback:

- ``brake`` (the ``PMPCConfig`` default): the pMPC's own fallback path, a solve that runs out of
  its time budget, u = clip(-v / dt, limits in force), applied through ``PMPC.solve``;
- ``shifted_plan``: the previous plan continued, here the stirring command (what the shifted
  plan of an accelerating plan applies);
- ``hold``: u = 0 (the velocity is held).

Reported per branch: the force at the failure step, the mean and maximum force over the steps
after it, and how often the force after the failure exceeds the force at it, over seeds and
onset steps. Usage: ``python benchmarks/fallbacks.py [--quick] [--out PATH]``.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from csmbrl.control.limits import LimitsConfig
from csmbrl.control.pmpc import PMPC, PMPCConfig
from csmbrl.loop.tasks import Task, make_task
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.layout import StateLayout
from csmbrl.provenance import environment

DEFAULT_OUT = Path(__file__).parent / "results" / "fallbacks.json"
BRANCHES = ("brake", "shifted_plan", "hold")


def branch_forces(task: Task, pm: PMPC, theta: np.ndarray, branch: str, seed: int, onset: int,
                  after: int, push: float) -> np.ndarray:
    """Contact force (N) of steps 1..onset+after of one branch."""
    layout = pm.layout
    env = task.make_env(onset + after + 1)
    stir = np.array([push, -push / 2])
    forces = []
    try:
        obs, _ = env.reset(seed=seed)
        for j in range(onset + after):
            if j < onset or branch == "shifted_plan":
                u = stir
            elif branch == "hold":
                u = np.zeros(2)
            else:
                th, vel = task.observe(obs)
                s = np.concatenate([layout.from_angles(th, vel), np.zeros(layout.D)])
                refs = np.vstack([task.reference(env, (j + 1 + k) * task.dt)
                                  for k in range(pm.H)])
                res = pm.solve(s, refs, theta)
                assert res.fallback == "brake", res.status
                u = res.u0
            obs, _, _, _, info = env.step((u * task.action_scale).astype(np.float32))
            forces.append(float(info["contact_force"]))
    finally:
        env.close()
    return np.array(forces)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--after", type=int, default=6)
    ap.add_argument("--push", type=float, default=0.2)
    args = ap.parse_args()
    seeds = range(2 if args.quick else 5)
    onsets = (4, 6) if args.quick else (3, 4, 5, 6, 8)
    task = make_task("mixing", n_particles=100)
    layout = StateLayout(task.n_joints)
    # the solver never gets to run (a budget no evaluation fits in): the model is immaterial
    model = DynamicsModel(layout, n_features=8, seed=0, include_noise=False)
    limits = LimitsConfig.from_log(6.0, 6.0, u_min=task.u_min, u_max=task.u_max)
    pm = PMPC.from_model(model, task.loss, limits,
                         PMPCConfig(time_budget_s=1e-9, brake_dt=task.dt * task.action_scale),
                         loss_hessian=task.loss_hessian)
    theta = model.parameters()
    cases: list[dict[str, Any]] = []
    for seed in seeds:
        for onset in onsets:
            case: dict[str, Any] = {"seed": seed, "onset": onset}
            for b in BRANCHES:
                f = branch_forces(task, pm, theta, b, seed, onset, args.after, args.push)
                at, post = f[onset - 1], f[onset:]
                case[b] = {"force_at_failure_n": at, "mean_after_n": float(post.mean()),
                           "max_after_n": float(post.max()),
                           "last_after_n": float(post[-1]),
                           "steps_above_failure_force": int(np.sum(post > at))}
            cases.append(case)
            at_n = case["brake"]["force_at_failure_n"]
            print(f"seed {seed} onset {onset}: force at failure {at_n:.1f} N; "
                  + "; ".join(f"{b} mean {case[b]['mean_after_n']:.1f} max "
                              f"{case[b]['max_after_n']:.1f} last {case[b]['last_after_n']:.1f}"
                              for b in BRANCHES), flush=True)
    summary = {b: {"mean_after_n": float(np.mean([c[b]["mean_after_n"] for c in cases])),
                   "max_after_n": float(np.max([c[b]["max_after_n"] for c in cases])),
                   "mean_last_after_n": float(np.mean([c[b]["last_after_n"] for c in cases])),
                   "cases_with_force_above_failure_force_at_end": int(sum(
                       c[b]["last_after_n"] > c[b]["force_at_failure_n"] for c in cases))}
               for b in BRANCHES}
    out = {"benchmark": "fallbacks", "n_particles": 100, "push_rad_s_per_step": args.push,
           "after_steps": args.after, "cases": cases, "summary": summary,
           "default_fallback": PMPCConfig().fallback, "load_average": list(os.getloadavg()),
           "environment": environment()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    for b, v in summary.items():
        print(f"{b:13s} mean force after {v['mean_after_n']:7.2f} N, max {v['max_after_n']:7.2f} N,"
              f" last {v['mean_last_after_n']:6.2f} N, ends above the failure force in "
              f"{v['cases_with_force_above_failure_force_at_end']}/{len(cases)}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
