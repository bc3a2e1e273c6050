"""Drive an arm with the contact-safe controller at a fixed control rate (the paper's robot setup).

On the real robot (paper Sec. IV-A.4) the controller runs beside the arm's velocity interface
with period dt. At the start of period t the driver sends u_t and, while the arm executes it,
the controller predicts s_hat_{t+1} = f_d(s_t, u_t) (Eq. 9) and plans u_{t+1} from it
(``ContactSafeController.plan_ahead``), so u_{t+1} is ready when the period ends and s_{t+1}
is measured:

    s = measure(); u = controller.act(s, refs(0))
    every dt:  send(u); s_hat, u_next = controller.plan_ahead(s, u, refs(t + 1)); wait()
               s = measure(); u = u_next

The arm here is the simulated 2-DoF mixing arm (``csmbrl/Mixing-v0``) behind
:class:`SimulatedArm`, which offers the calls a robot driver has: ``measure()`` (joint angles and
velocities), ``send(u)`` (start executing a control for one period) and ``wait()`` (block
until the period ends). Replace it by your robot's driver; nothing else changes. The simulation
computes the period's motion inside ``wait()``, after the plan, so the planner never sees
s_{t+1} early; with ``--realtime`` ``wait()`` also sleeps until the period's deadline and the
driver counts the periods whose planning overran (the pMPC's CPU-time limit is then set to
80% of the period, so a late solve ends in the pMPC's safe fallback instead of blocking).

The measured tool force (``info["contact_force"]`` of the simulation; a robot's force-torque
sensor) goes to the controller each period (beyond the paper, off unless
``--force-threshold`` is given): the force measured at s_t enters the plan of u_{t+1}, and the
force measured when the period ends guards u_{t+1} just before it is sent
(``ContactSafeController.guard``): above the threshold the limits shrink and brake.

Two phases, as in Algorithm 1: ``--warmup`` periods with the untrained model (random controls
inside the limits in force), a fit of the model on those samples, then ``--steps`` periods
with the pMPC. Every control sent is within the limits in force at the state it was planned
from (the controller's contract) and is clipped to the actuator's range before it is sent.

Compensation (beyond the paper): ``--task vertical_arm --compensation`` drives the 2-DoF arm
in a vertical plane with torque control (no gravity compensation in the simulation) and centres
the limits on its gravity torque g(theta), the URDF's RNEA at rest
(``ContactSafeController(..., compensation=gravity_compensation(robot, layout))``, which
``for_task`` builds from ``Task.compensation``): while Ks < 1 the limits then still contain the
torque that holds the arm.

    python examples/robot_driver.py --warmup 40 --steps 60 [--realtime] [--force-threshold 60]
    python examples/robot_driver.py --task vertical_arm --compensation --warmup 60 --steps 60
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from csmbrl.loop.config import MBRLConfig, TaskSettings
from csmbrl.loop.controller import ContactSafeController
from csmbrl.loop.tasks import Task
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.layout import StateLayout

logger = logging.getLogger("robot_driver")


class SimulatedArm:
    """A simulated arm with a robot driver's interface (see the module docstring).

    ``send(u)`` takes the control in control units (velocity change per period, rad/s, for
    the mixing arm; torque, N m, for the vertical arm); the simulation's action is
    ``task.action(u)`` clipped to the actuator's range.
    """

    def __init__(self, task: Task, n_periods: int, seed: int, realtime: bool) -> None:
        self.task, self.realtime = task, realtime
        self.env = task.make_env(n_periods)
        task.check_env(self.env)
        self.period = task.dt
        self._obs, _ = self.env.reset(seed=seed)
        self._action: np.ndarray | None = None
        self._deadline = time.monotonic() + self.period
        self.info: dict[str, Any] = {}
        #: sends whose action the actuator's range clipped
        self.n_clipped = 0

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        """(joint angles (k,) rad, joint velocities (k,) rad/s) at the end of the last period."""
        return self.task.observe(self._obs)

    def send(self, u: np.ndarray) -> np.ndarray:
        """Start executing control ``u`` (U,) for one period; returns the control sent (``u``
        unless the actuator's range clipped it)."""
        space = self.env.action_space
        action = self.task.action(u)
        safe = np.clip(action, space.low, space.high)
        if not np.array_equal(safe, action):
            self.n_clipped += 1
            logger.warning("control %s clipped to the actuator's range", u)
        self._action = safe.astype(space.dtype)
        self._deadline = time.monotonic() + self.period
        return np.asarray(safe, dtype=float) / self.task.action_scale

    def wait(self) -> bool:
        """Block until the period ends; True when it ended on time (always when simulated)."""
        if self._action is None:
            raise RuntimeError("wait() before send()")
        self._obs, _, _, _, self.info = self.env.step(self._action)
        self._action = None
        late = time.monotonic() > self._deadline
        if self.realtime and not late:
            time.sleep(max(0.0, self._deadline - time.monotonic()))
        return not (self.realtime and late)

    def reference(self, t: float) -> np.ndarray:
        """ref (R,) of the task's reference path at time t (s) from the start."""
        return self.task.reference(self.env, t)

    def close(self) -> None:
        self.env.close()


def drive(controller: ContactSafeController, arm: SimulatedArm, n_periods: int,
          rng: np.random.Generator, n_samples: int = 0) -> dict[str, Any]:
    """Run ``n_periods`` control periods one step ahead; returns the samples and statistics."""
    H, dt = controller.horizon, arm.period

    def refs(step: int) -> np.ndarray | None:
        # the plan for u_step is scored on the states after u_step .. u_{step+H-1} (Eq. 10)
        if not controller.trained:
            return None
        return np.vstack([arm.reference((step + k + 1) * dt) for k in range(H)])

    controller.reset()
    s = controller.state(*arm.measure())
    force: float | None = None  # the force measured at s (none before the first period)
    step = controller.act(s, refs(0), n_samples=n_samples, rng=rng)
    S, U, S_next, errors, plan_s, missed = [], [], [], [], [], 0
    statuses, inside, factors, forces = [], [], [], []
    for t in range(n_periods):
        u = step.control
        statuses.append(step.solver_status)
        inside.append(bool(np.all(step.u_min <= u) and np.all(u <= step.u_max)))
        factors.append(step.force_factor)
        u = arm.send(u)
        t0 = time.perf_counter()
        if t + 1 < n_periods:  # plan u_{t+1} while u_t runs
            _, step = controller.plan_ahead(s, u, refs(t + 1), n_samples=n_samples + t + 1,
                                            rng=rng, contact_force=force)
        plan_s.append(time.perf_counter() - t0)
        if not arm.wait():
            missed += 1
        s_next = controller.state(*arm.measure())
        force = float(arm.info.get("contact_force", np.nan))
        step = controller.guard(step, force, s_next)  # the newest force, before u_{t+1} is sent
        S.append(s[: controller.layout.D])
        U.append(u)
        S_next.append(s_next[: controller.layout.D])
        errors.append(float(arm.info.get("tracking_error", np.nan)))
        forces.append(force)
        s = s_next
    return {"S": np.array(S), "U": np.array(U), "S_next": np.array(S_next),
            "tracking_error_m": np.array(errors), "plan_time_s": np.array(plan_s),
            "missed_deadlines": missed, "solver_status": statuses, "within_limits": inside,
            "force_factor": np.array(factors), "contact_force_n": np.array(forces)}


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Command-line entry point; returns the two phases' results (used by the tests)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--warmup", type=int, default=40, help="periods with the untrained model")
    p.add_argument("--steps", type=int, default=60, help="periods with the pMPC")
    p.add_argument("--n-particles", type=int, default=100, help="particles in the bowl")
    p.add_argument("--features", type=int, default=30, help="M, Fastfood frequencies")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--realtime", action="store_true", help="hold the period in wall-clock time")
    p.add_argument("--task", default="mixing", choices=("mixing", "vertical_arm"),
                   help="mixing (velocity control) or vertical_arm (torque control)")
    p.add_argument("--compensation", action="store_true",
                   help="centre the limits on the task's compensation (vertical_arm: gravity)")
    p.add_argument("--force-threshold", type=float, metavar="F0_N",
                   help="measured-force factor above F0 newtons (beyond the paper; default off)")
    p.add_argument("--force-gain", type=float, default=0.05, metavar="ALPHA_F",
                   help="rate alpha_F (1/N) of the force factor (default 0.05)")
    args = p.parse_args(argv)
    if args.warmup < 2 or args.steps < 1:
        p.error("need --warmup >= 2 and --steps >= 1")
    n_particles = args.n_particles if args.task == "mixing" else None
    config = MBRLConfig(seed=args.seed, task=TaskSettings(args.task, n_particles)).override(
        {"model.lgmff.n_features": args.features, "compensation": args.compensation,
         "force.threshold_n": args.force_threshold, "force.gain": args.force_gain})
    assert config.task is not None
    task = config.task.make()
    if args.realtime:  # a late solve ends in the pMPC's fallback, not in a missed period
        config = config.override({"pmpc.max_cpu_time": 0.8 * task.dt})
    controller = ContactSafeController.for_task(task, config.override({"task": None}))
    if controller.compensation is not None:  # the limits one step ahead of the start pose
        arm0 = SimulatedArm(task, 1, args.seed, False)
        s0 = controller.state(*arm0.measure())
        arm0.close()
        lim = controller.limits_at(controller.predict(s0, np.zeros(task.n_joints)))
        print(f"untrained model, one step ahead of the start: Ks = {lim.Ks:.2f}, limits "
              f"centred on u_c = {np.round(lim.u_c, 2).tolist()}: "
              f"[{np.round(lim.u_min, 2).tolist()}, {np.round(lim.u_max, 2).tolist()}]")
    rng = np.random.default_rng(args.seed)
    results = {}
    for phase, n in (("warmup", args.warmup), ("pmpc", args.steps)):
        arm = SimulatedArm(task, n, int(rng.integers(2**31 - 1)), args.realtime)
        try:
            results[phase] = drive(controller, arm, n, rng)
        finally:
            arm.close()
        r = results[phase]
        print(f"{phase:>6}: {n} periods of {task.dt} s, mean tracking error "
              f"{100 * np.mean(r['tracking_error_m']):.2f} cm, "
              f"{sum(not x for x in r['within_limits'])} outside the limits, planning "
              f"{1e3 * np.mean(r['plan_time_s']):.1f} ms mean / "
              f"{1e3 * np.max(r['plan_time_s']):.1f} ms max, "
              f"{r['missed_deadlines']} missed deadline(s), {arm.n_clipped} clipped, "
              f"max force {np.nanmax(r['contact_force_n']):.1f} N, "
              f"least force factor {np.min(r['force_factor']):.2f}")
        if phase == "warmup":  # Algorithm 1's trainLGM on the warm-up samples
            w = results["warmup"]
            model = DynamicsModel(StateLayout(task.n_joints), seed=config.seed,
                                  config=config.model)
            model.fit(w["S"], w["U"], w["S_next"])
            controller.set_model(model)
    return results


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    main()
