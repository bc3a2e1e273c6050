"""Task references: tool poses over time that the arm can reach exactly (paper Sec. V).

Both references are defined through joint angles and mapped to the tool frame's pose by the
forward kinematics of the robot's own URDF (a robot-only MuJoCo model compiled from it), so a
reference position and rotation are always jointly reachable:

- ``CircleReference`` (mixing): the tool tip on a horizontal circle of diameter d around the
  bowl centre, period T: p(t) = c + (d/2) [cos(2 pi t / T), sin(2 pi t / T), 0], at the tip's
  height. Joint angles from the closed-form 2-link inverse kinematics of p(t) in the arm's plane
  with a fixed elbow branch (``elbow = +1``: theta_2 > 0, the elbow to the right of the
  base-to-tip line when seen from above; the circle never crosses the singular fully stretched
  or folded arm, so the branch is continuous). The rotation is the tool frame's rotation there.
- ``JointPathReference`` (scooping): knots (t_i, q_i) joined by quintic smoothstep
  q(t) = q_i + (q_{i+1} - q_i) s(tau), s = 10 tau^3 - 15 tau^4 + 6 tau^5, tau in [0, 1]
  (zero joint velocity and acceleration at every knot: C^2); held at the last knot after it.
"""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np

from csmbrl.envs.scene import load_urdf_spec

__all__ = ["FrameKinematics", "CircleReference", "JointPathReference"]


class FrameKinematics:
    """Forward kinematics of one frame of a URDF: q (k,) -> (position (3,), rotation (3, 3))."""

    def __init__(self, urdf_path: str | Path, joints: list[str], frame_name: str) -> None:
        self.model = load_urdf_spec(urdf_path).compile()
        self.data = mujoco.MjData(self.model)
        self.joints = list(joints)
        ids = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in joints]
        if min(ids) < 0:
            raise ValueError(f"URDF {urdf_path} lacks one of the joints {joints}")
        self.joint_ids = np.array(ids)
        self.qadr = self.model.jnt_qposadr[self.joint_ids]
        self.body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, frame_name)
        if self.body < 0:
            raise ValueError(f"URDF {urdf_path} has no frame {frame_name!r}")

    def __call__(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.data.qpos[:] = self.model.qpos0
        self.data.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        return (self.data.xpos[self.body].copy(),
                self.data.xmat[self.body].reshape(3, 3).copy())

    def joint_anchor(self, index: int, q: np.ndarray | None = None) -> np.ndarray:
        """(3,) world position of joint ``index``'s axis point at q (default q = 0)."""
        self(np.zeros(len(self.joints)) if q is None else q)
        return self.data.xanchor[self.joint_ids[index]].copy()

    def joint_axis(self, index: int) -> np.ndarray:
        """(3,) world axis of joint ``index`` at q = 0."""
        self(np.zeros(len(self.joints)))
        return self.data.xaxis[self.joint_ids[index]].copy()


class CircleReference:
    """Circle of diameter ``diameter`` (m), period ``period`` (s), around ``center`` (3,).

    The 2 joints must turn about parallel vertical axes (a planar arm seen from above).
    """

    def __init__(self, kinematics: FrameKinematics, center: np.ndarray, diameter: float,
                 period: float, elbow: int = 1) -> None:
        if len(kinematics.joints) != 2:
            raise ValueError("CircleReference needs a 2-joint planar arm")
        if not (math.isfinite(diameter) and diameter >= 0 and math.isfinite(period)
                and period > 0):
            raise ValueError(f"need diameter >= 0 and period > 0, got {diameter}, {period}")
        if elbow not in (-1, 1):
            raise ValueError(f"elbow must be +1 or -1, got {elbow!r}")
        for i in range(2):
            axis = kinematics.joint_axis(i)
            if abs(abs(axis[2]) - 1) > 1e-9:
                raise ValueError(f"joint {kinematics.joints[i]} axis {axis} is not vertical")
        self.kin = kinematics
        self.center = np.asarray(center, dtype=float).reshape(3)
        self.radius = diameter / 2
        self.period = float(period)
        self.elbow = elbow
        self._sign = np.array([np.sign(kinematics.joint_axis(i)[2]) for i in range(2)])
        a1 = kinematics.joint_anchor(0)[:2]
        a2 = kinematics.joint_anchor(1)[:2]
        tip = kinematics(np.zeros(2))[0][:2]
        self._base = a1
        self.l1 = float(np.linalg.norm(a2 - a1))
        self.l2 = float(np.linalg.norm(tip - a2))
        self._beta1 = math.atan2(*(a2 - a1)[::-1])  # link directions at q = 0
        self._beta2 = math.atan2(*(tip - a2)[::-1])
        for t in np.linspace(0, self.period, 73):
            r = np.linalg.norm(self._point(t)[:2] - self._base)
            if not abs(self.l1 - self.l2) + 1e-6 < r < self.l1 + self.l2 - 1e-6:
                raise ValueError(f"circle point at distance {r:.3f} m from the base is out of "
                                 f"the arm's reach ({abs(self.l1 - self.l2):.3f}, "
                                 f"{self.l1 + self.l2:.3f}) m")

    def _point(self, t: float) -> np.ndarray:
        phase = 2 * math.pi * t / self.period
        return self.center + self.radius * np.array([math.cos(phase), math.sin(phase), 0.0])

    def joint_positions(self, t: float) -> np.ndarray:
        """(2,) closed-form IK: cos g = (r^2 - l1^2 - l2^2) / (2 l1 l2), g = elbow * acos."""
        p = self._point(t)[:2] - self._base
        c = (p @ p - self.l1 ** 2 - self.l2 ** 2) / (2 * self.l1 * self.l2)
        g = self.elbow * math.acos(min(1.0, max(-1.0, c)))
        a1 = math.atan2(p[1], p[0]) - math.atan2(self.l2 * math.sin(g),
                                                 self.l1 + self.l2 * math.cos(g))
        q1 = a1 - self._beta1
        q2 = g - (self._beta2 - self._beta1)
        q = np.array([q1, q2]) * self._sign
        return (q + math.pi) % (2 * math.pi) - math.pi

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), rotation (3, 3)) of the tool frame at the IK of the circle point."""
        return self.kin(self.joint_positions(t))


class JointPathReference:
    """C^2 joint path through knots (times (K,), joint angles (K, k)); pose = FK."""

    def __init__(self, kinematics: FrameKinematics, times: np.ndarray,
                 joint_knots: np.ndarray) -> None:
        times = np.asarray(times, dtype=float)
        knots = np.asarray(joint_knots, dtype=float)
        if times.ndim != 1 or len(times) < 2 or np.any(np.diff(times) <= 0) or times[0] != 0:
            raise ValueError("knot times must start at 0 and increase strictly")
        if knots.shape != (len(times), len(kinematics.joints)):
            raise ValueError(f"joint knots must have shape ({len(times)}, "
                             f"{len(kinematics.joints)}), got {knots.shape}")
        if not np.all(np.isfinite(knots)):
            raise ValueError("joint knots must be finite")
        self.kin = kinematics
        self.times = times
        self.knots = knots

    @property
    def duration(self) -> float:
        """Time of the last knot (s)."""
        return float(self.times[-1])

    def joint_positions(self, t: float) -> np.ndarray:
        """(k,) q(t) by quintic smoothstep between the enclosing knots."""
        if t <= 0:
            return self.knots[0].copy()
        if t >= self.times[-1]:
            return self.knots[-1].copy()
        i = int(np.searchsorted(self.times, t, side="right")) - 1
        tau = (t - self.times[i]) / (self.times[i + 1] - self.times[i])
        s = tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)
        return self.knots[i] + (self.knots[i + 1] - self.knots[i]) * s

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), rotation (3, 3)) of the tool frame at q(t)."""
        return self.kin(self.joint_positions(t))
