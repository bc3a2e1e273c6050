"""Robots from URDF and their symbolic forward kinematics in CasADi (paper Eq. 15).

Maths (the recursion of ``pinocchio.forwardKinematics`` / ``updateFramePlacements``):

    oMi[j] = oMi[parent(j)] * jointPlacements[j] * X_j(q_j),      oMf = oMi[parentJoint] * placement

with ``X_j`` a rotation about the joint axis (revolute: angle q_j; continuous: ``q_j = (cos, sin)``,
Pinocchio's nq = 2 representation) or a translation along it (prismatic).

Contract: the pMPC loss (Eq. 15) compares the end-effector pose ``(p, R)`` at the joint angles
``theta = atan2(mu_sin, mu_cos)`` with a reference. Pinocchio reads the URDF (the PyPI ``pin``
wheel has no ``pinocchio.casadi``, hence the chain rebuilt here); fixed URDF joints are
Pinocchio frames, joints in ``locked_joints`` are folded into the placements by
``pinocchio.buildReducedModel``.
"""

from __future__ import annotations

import difflib
import functools
import importlib.metadata
import logging
import math
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pinocchio as pin

from csmbrl.resources import PROJECT_ROBOTS, robot_urdf

__all__ = ["Robot", "load_robot", "orientation_error"]

log = logging.getLogger(__name__)


# example-robot-data: every URDF is known by its file stem ("panda", "kinova", "double_pendulum",
# "ur5_joint_limited_robot", ...); these usual short names override or add to the stems.
_EXAMPLE_ROBOT_DATA = {
    **{f"ur{n}": f"ur_description/urdf/ur{n}_robot.urdf" for n in (3, 5, 10)},
    **{f"ur{n}_limited": f"ur_description/urdf/ur{n}_joint_limited_robot.urdf" for n in (3, 5, 10)},
    "talos_arm": "talos_data/robots/talos_left_arm.urdf",
    "talos": "talos_data/robots/talos_reduced.urdf",
    "anymal": "anymal_b_simple_description/robots/anymal.urdf",
    "anymal_c": "anymal_c_simple_description/urdf/anymal.urdf",
    "asr_twodof": "asr_twodof_description/urdf/TwoDofs.urdf",
}

# Pinocchio joint models the symbolic chain implements -> (kind, fixed axis or None).
_UNIT = np.eye(3)
_JOINT_KINDS: dict[str, tuple[str, np.ndarray | None]] = {
    **{f"JointModelR{a}": ("revolute", _UNIT[i]) for i, a in enumerate("XYZ")},
    **{f"JointModelRUB{a}": ("continuous", _UNIT[i]) for i, a in enumerate("XYZ")},
    **{f"JointModelP{a}": ("prismatic", _UNIT[i]) for i, a in enumerate("XYZ")},
    "JointModelRevoluteUnaligned": ("revolute", None),
    "JointModelRevoluteUnboundedUnaligned": ("continuous", None),
    "JointModelPrismaticUnaligned": ("prismatic", None),
}


@functools.lru_cache(maxsize=1)
def _example_robot_data_share() -> Path:
    """``.../share`` directory of the installed example-robot-data wheel (cmeel prefix)."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as err:
        raise FileNotFoundError(
            "example-robot-data is not installed; `pip install example-robot-data`"
        ) from err
    for entry in dist.files or ():
        parts = entry.parts
        if "example-robot-data" in parts and parts[-1].endswith(".urdf"):
            share_index = parts.index("example-robot-data")
            share = Path(dist.locate_file(Path(*parts[:share_index])))
            if (share / "example-robot-data" / "robots").is_dir():
                return share
    raise FileNotFoundError("the installed example-robot-data package holds no robots/ folder")


def _example_robot_data_urdfs() -> dict[str, Path]:
    """All URDFs of example-robot-data by short name, then by file stem."""
    robots = _example_robot_data_share() / "example-robot-data" / "robots"
    found = {p.stem: p for p in sorted(robots.glob("*/*/*.urdf"))}
    found.update({name: robots / rel for name, rel in _EXAMPLE_ROBOT_DATA.items()})
    return found


def _resolve_urdf(name_or_urdf_path: str | os.PathLike[str]) -> tuple[Path, str]:
    """Map a project name, an example-robot-data name or a path to (URDF path, robot name)."""
    if not isinstance(name_or_urdf_path, str | os.PathLike):
        raise TypeError(f"name_or_urdf_path must be a robot name or a URDF path, got "
                        f"{type(name_or_urdf_path).__name__}")
    text = os.fspath(name_or_urdf_path)
    looks_like_path = (isinstance(name_or_urdf_path, os.PathLike) or text.lower().endswith(".urdf")
                       or os.sep in text or "/" in text)
    if looks_like_path:
        path = Path(text).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"URDF file not found: {path}")
        return path.resolve(), path.stem
    if text in PROJECT_ROBOTS:
        return robot_urdf(text), text
    urdfs = _example_robot_data_urdfs()
    if text in urdfs:
        return urdfs[text], text
    known = sorted(set(PROJECT_ROBOTS) | set(urdfs))
    raise ValueError(_unknown(f"unknown robot {text!r}: not a file and not a known name", text,
                              known))


def _unknown(message: str, name: str, known: list[str]) -> str:
    """Error text with close matches and the list of valid names."""
    hint = difflib.get_close_matches(name, known, n=3)
    return (message + (f" (did you mean {', '.join(hint)}?)" if hint else "")
            + (f"; valid: {', '.join(known)}"))


def _check_urdf_text(path: Path) -> None:
    """Reject files that are not a URDF before Pinocchio prints a parser trace."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise ValueError(f"malformed URDF {path}: not valid XML ({err})") from err
    if root.tag != "robot":
        raise ValueError(f"malformed URDF {path}: root element is <{root.tag}>, not <robot>")
    if not root.get("name"):
        raise ValueError(f"malformed URDF {path}: <robot> has no name attribute")
    if root.find("link") is None:
        raise ValueError(f"malformed URDF {path}: it has no <link>")


def _rotation(kind: str, axis: np.ndarray, q: ca.SX, idx: int) -> ca.SX:
    """R = c I + s [a]x + (1 - c) a a' (Rodrigues), with (c, s) = (cos q, sin q) or q itself."""
    if kind == "continuous":
        c, s = q[idx], q[idx + 1]  # Pinocchio's unbounded revolute: q_j = (cos, sin)
    else:
        c, s = ca.cos(q[idx]), ca.sin(q[idx])
    aligned = np.flatnonzero(np.abs(axis) == 1.0)
    if aligned.size == 1 and np.count_nonzero(axis) == 1:
        # explicit entries for x/y/z axes: no 1 - (1 - c) rounding, smaller graph
        i = int(aligned[0])
        j, k = (i + 1) % 3, (i + 2) % 3
        sgn = float(axis[i])
        R = ca.SX.eye(3)
        R[j, j], R[k, k], R[j, k], R[k, j] = c, c, -sgn * s, sgn * s
        return R
    skew = ca.DM([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return c * ca.SX.eye(3) + s * skew + (1 - c) * ca.DM(np.outer(axis, axis))


class Robot:
    """A Pinocchio model of a fixed-base arm with CasADi forward kinematics (paper Eq. 15).

    Build it with :func:`load_robot`. ``q`` is Pinocchio's configuration (``nq``,), the joint
    coordinates ``theta`` (``nv``,) are one angle (rad) or displacement (m) per joint; they differ
    only for continuous joints, whose ``q`` entries are ``(cos theta, sin theta)``.
    """

    def __init__(
        self,
        model: pin.Model,
        urdf_path: Path,
        name: str,
        locked_joints: Mapping[str, float],
        package_dirs: list[Path],
    ) -> None:
        self.model = model
        self.urdf_path = urdf_path
        self.name = name
        self.locked_joints = dict(locked_joints)
        self.package_dirs = list(package_dirs)
        # per active joint: (kind, unit axis, index in q, index in theta)
        self._joints: list[tuple[str, np.ndarray, int, int]] = []
        for j in range(1, model.njoints):
            joint = model.joints[j]
            kind, axis = _JOINT_KINDS.get(joint.shortname(), (None, None))
            if kind is None:
                raise ValueError(f"{name}: joint {model.names[j]!r} has Pinocchio type "
                                 f"{joint.shortname()}, which the symbolic kinematics does not "
                                 f"implement (supported: {', '.join(sorted(_JOINT_KINDS))})")
            if axis is None:  # unaligned: the axis is the joint's motion subspace S (6, 1)
                jdata = joint.createData()
                joint.calc(jdata, np.array([1.0, 0.0] if kind == "continuous" else [0.0]))
                S = np.asarray(jdata.S, dtype=float).ravel()
                axis = S[:3] if kind == "prismatic" else S[3:]
            iq, iv = int(model.idx_qs[j]), int(model.idx_vs[j])
            self._joints.append((kind, axis / np.linalg.norm(axis), iq, iv))
        self._fk_cache: dict[tuple[str, str], ca.Function] = {}

    # ----------------------------------------------------------------- names and sizes
    @property
    def nq(self) -> int:
        """Size of Pinocchio's configuration q (continuous joints count 2)."""
        return int(self.model.nq)

    @property
    def nv(self) -> int:
        """Number of joint coordinates theta (one per joint): the paper's k."""
        return int(self.model.nv)

    @property
    def joint_names(self) -> list[str]:
        """Names of the active (not locked) joints in the order of theta."""
        return list(self.model.names)[1:]

    @property
    def joint_types(self) -> list[str]:
        """``"revolute"``, ``"continuous"`` or ``"prismatic"`` per active joint."""
        return [kind for kind, *_ in self._joints]

    @property
    def frame_names(self) -> list[str]:
        """Names of all Pinocchio frames (links, joints, fixed joints, locked joints)."""
        return [frame.name for frame in self.model.frames]

    @property
    def position_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower (nv,), upper (nv,)) of theta from the URDF; +-inf for continuous joints."""
        lo, hi = np.full(self.nv, -np.inf), np.full(self.nv, np.inf)
        for kind, _, iq, iv in self._joints:
            if kind != "continuous":
                lo[iv], hi[iv] = (self.model.lowerPositionLimit[iq],
                                  self.model.upperPositionLimit[iq])
        return lo, hi

    def frame_id(self, frame_name: str) -> int:
        """Pinocchio index of a frame; ValueError naming close matches if it does not exist."""
        if not isinstance(frame_name, str):
            raise TypeError(f"frame_name must be a str, got {type(frame_name).__name__}")
        if not self.model.existFrame(frame_name):
            msg = f"{self.name} has no frame {frame_name!r}"
            raise ValueError(_unknown(msg, frame_name, self.frame_names))
        return int(self.model.getFrameId(frame_name))

    # ----------------------------------------------------------------- coordinates
    def configuration(self, theta: np.ndarray) -> np.ndarray:
        """q (nq,) from joint coordinates theta (nv,): continuous joints -> (cos, sin)."""
        theta = self._check_vector(theta, self.nv, "theta")
        return np.asarray(self._symbolic_configuration(ca.DM(theta)), dtype=float).ravel()

    def angles(self, q: np.ndarray) -> np.ndarray:
        """theta (nv,) from q (nq,): atan2(sin, cos) for continuous joints."""
        q = self._check_vector(q, self.nq, "q")
        theta = np.empty(self.nv)
        for kind, _, iq, iv in self._joints:
            theta[iv] = math.atan2(q[iq + 1], q[iq]) if kind == "continuous" else q[iq]
        return theta

    # ----------------------------------------------------------------- kinematics
    def _frame_pose(self, frame_id: int, q: ca.SX) -> tuple[ca.SX, ca.SX]:
        """oMf = prod_j (jointPlacements[j] X_j(q)) * placement along the frame's chain."""
        frame = self.model.frames[frame_id]
        chain = []
        j = int(frame.parentJoint)
        while j > 0:
            chain.append(j)
            j = int(self.model.parents[j])
        R: ca.SX = ca.SX.eye(3)
        p: ca.SX = ca.SX.zeros(3)
        for j in reversed(chain):
            placement = self.model.jointPlacements[j]
            kind, axis, iq, _ = self._joints[j - 1]
            p = p + ca.mtimes(R, ca.DM(placement.translation))
            R = ca.mtimes(R, ca.DM(placement.rotation))
            if kind == "prismatic":
                p = p + ca.mtimes(R, ca.DM(axis)) * q[iq]
            else:
                R = ca.mtimes(R, _rotation(kind, axis, q, iq))
        p = p + ca.mtimes(R, ca.DM(frame.placement.translation))
        R = ca.mtimes(R, ca.DM(frame.placement.rotation))
        return p, R

    def _cached(self, kind: str, frame_name: str, build: Any) -> ca.Function:
        """One casadi.Function per (input kind, frame), built on first use."""
        key = (kind, frame_name)
        if key not in self._fk_cache:
            x, (p, R) = build()
            # CasADi names: letters, digits and single underscores only
            fname = re.sub(r"_+", "_", f"fk_{kind}_{re.sub(r'[^0-9A-Za-z]', '_', frame_name)}")
            self._fk_cache[key] = ca.Function(fname.rstrip("_"), [x], [p, R], [kind],
                                              ["position", "rotation"])
        return self._fk_cache[key]

    def fk_function(self, frame_name: str) -> ca.Function:
        """``(position (3,), rotation (3, 3)) = fk(q (nq,))``: world pose oMf of a frame.

        Equals ``pinocchio.forwardKinematics`` + ``updateFramePlacements`` (``data.oMf``).
        """
        fid = self.frame_id(frame_name)

        def build() -> tuple[ca.SX, tuple[ca.SX, ca.SX]]:
            q = ca.SX.sym("q", self.nq)
            return q, self._frame_pose(fid, q)

        return self._cached("q", frame_name, build)

    def fk_from_angles(self, frame_name: str) -> ca.Function:
        """``(position (3,), rotation (3, 3)) = fk(theta (nv,))``, continuous joints mapped to
        q = (cos theta, sin theta); d/dtheta of it is Pinocchio's frame Jacobian in
        LOCAL_WORLD_ALIGNED (linear: dp/dtheta, angular: vee(dR/dtheta R'))."""
        fk = self.fk_function(frame_name)

        def build() -> tuple[ca.SX, tuple[ca.SX, ca.SX]]:
            theta = ca.SX.sym("theta", self.nv)
            return theta, fk(self._symbolic_configuration(theta))

        return self._cached("theta", frame_name, build)

    def fk_from_sincos(self, frame_name: str) -> ca.Function:
        """``(position, rotation) = fk(theta)`` with ``theta = atan2(sincos[:n], sincos[n:])``.

        Input ``sincos`` (2 n,) = [sin(theta); cos(theta)], n = nv joints: the position part p of
        the paper's state mean (Eq. 9, Sec. V); Re(-i log(mu_cos + i mu_sin)) = atan2 (Eq. 15).
        Needs every active joint to be rotational (revolute or continuous).
        """
        kinds = zip(self.joint_names, self.joint_types, strict=True)
        prismatic = [n for n, k in kinds if k == "prismatic"]
        if prismatic:
            raise ValueError(
                f"{self.name}: fk_from_sincos needs rotational joints only, but {prismatic} "
                "are prismatic; lock them with locked_joints or use fk_from_angles"
            )
        fk = self.fk_from_angles(frame_name)

        def build() -> tuple[ca.SX, tuple[ca.SX, ca.SX]]:
            sincos = ca.SX.sym("sincos", 2 * self.nv)
            return sincos, fk(ca.atan2(sincos[: self.nv], sincos[self.nv :]))

        return self._cached("sincos", frame_name, build)

    def forward_kinematics(self, frame_name: str, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Numeric ``(position (3,), rotation (3, 3))`` of a frame at configuration q (nq,)."""
        q = self._check_vector(q, self.nq, "q")
        p, R = self.fk_function(frame_name)(q)
        return np.asarray(p, dtype=float).reshape(3), np.asarray(R, dtype=float)

    def _symbolic_configuration(self, theta: Any) -> Any:
        """q (nq,) from theta (nv,), SX or DM: continuous joints -> (cos, sin)."""
        entries: list[Any] = [None] * self.nq
        for kind, _, iq, iv in self._joints:
            if kind == "continuous":
                entries[iq], entries[iq + 1] = ca.cos(theta[iv]), ca.sin(theta[iv])
            else:
                entries[iq] = theta[iv]
        return ca.vertcat(*entries)

    # ----------------------------------------------------------------- meshes
    def resolve_uri(self, uri: str) -> Path:
        """File path of a URDF mesh URI: ``package://pkg/rel`` is looked up as ``dir/pkg/rel`` in
        :attr:`package_dirs`; plain paths are taken relative to the URDF's folder."""
        if uri.startswith("package://"):
            rel = uri[len("package://") :]
            for base in self.package_dirs:
                if (base / rel).is_file():
                    return base / rel
            raise FileNotFoundError(f"{uri} not found in package_dirs "
                                    f"{[str(d) for d in self.package_dirs]}")
        path = Path(uri[len("file://") :] if uri.startswith("file://") else uri)
        path = path if path.is_absolute() else self.urdf_path.parent / path
        if not path.is_file():
            raise FileNotFoundError(f"mesh {uri} of {self.urdf_path} not found ({path})")
        return path

    def mesh_paths(self) -> dict[str, Path]:
        """Every ``<mesh filename>`` of the URDF resolved to a file (FileNotFoundError if not)."""
        root = ET.parse(self.urdf_path).getroot()
        uris = sorted({m.get("filename", "") for m in root.iter("mesh")} - {""})
        return {uri: self.resolve_uri(uri) for uri in uris}

    # ----------------------------------------------------------------- helpers
    @staticmethod
    def _check_vector(x: Any, n: int, what: str) -> np.ndarray:
        arr = np.asarray(x, dtype=float)
        if arr.shape != (n,):
            raise ValueError(f"{what} must have shape ({n},), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{what} contains NaN or inf: {arr}")
        return arr

    def __repr__(self) -> str:
        return (f"Robot({self.name!r}, nq={self.nq}, nv={self.nv}, joints={self.joint_names}, "
                f"locked={sorted(self.locked_joints)})")


def load_robot(
    name_or_urdf_path: str | os.PathLike[str],
    locked_joints: Mapping[str, float] | None = None,
    package_dirs: list[str | os.PathLike[str]] | None = None,
) -> Robot:
    """Load a fixed-base robot from a URDF path or a name; optionally lock joints (reduced model).

    Names: ``"mixing_arm"`` and ``"scooping_arm"`` (``robots/``, shipped as package data
    ``csmbrl/robots/``), short names of example-robot-data (``"ur5"``, ``"panda"``,
    ``"double_pendulum"``, ``"talos_arm"``, ...) or the file stem of any of its URDFs, found through
    the installed package's metadata.
    ``locked_joints`` maps joint names to the joint coordinate they are fixed at (rad or m; an
    angle also for continuous joints); ``pinocchio.buildReducedModel`` folds them into the
    placements. ``package_dirs`` are searched for ``package://`` URIs (after the URDF's own
    package root and example-robot-data's ``share`` folder).

    Raises FileNotFoundError (missing file), ValueError (malformed URDF, unknown name or joint,
    value out of the joint's limits, a lock list that leaves no joint) and TypeError.
    """
    path, name = _resolve_urdf(name_or_urdf_path)
    _check_urdf_text(path)
    try:
        full = pin.buildModelFromUrdf(str(path))
    except (ValueError, RuntimeError) as err:
        raise ValueError(f"malformed URDF {path}: Pinocchio cannot build it ({err})") from err
    if full.nv == 0:
        raise ValueError(f"URDF {path} has no movable joint")

    locked = {} if locked_joints is None else locked_joints
    if not isinstance(locked, Mapping):
        raise TypeError(f"locked_joints must map joint names to values, got "
                        f"{type(locked).__name__}")
    q_ref = pin.neutral(full)
    lock_ids = []
    for joint_name, value in locked.items():
        if not isinstance(joint_name, str) or not full.existJointName(joint_name):
            msg = f"{name} has no joint {joint_name!r} to lock"
            raise ValueError(_unknown(msg, str(joint_name), list(full.names)[1:]))
        if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
            raise TypeError(f"locked value of {joint_name!r} must be a real number, got {value!r}")
        if not math.isfinite(float(value)):
            raise ValueError(f"locked value of {joint_name!r} is not finite: {value}")
        jid = int(full.getJointId(joint_name))
        iq, nq = full.idx_qs[jid], full.nqs[jid]
        if nq == 2:  # continuous joint: lock the angle through (cos, sin)
            q_ref[iq], q_ref[iq + 1] = math.cos(value), math.sin(value)
        else:
            lo, hi = full.lowerPositionLimit[iq], full.upperPositionLimit[iq]
            if not lo <= value <= hi:
                raise ValueError(f"locked value {value} of {joint_name!r} is outside its limits "
                                 f"[{lo}, {hi}]")
            q_ref[iq] = float(value)
        lock_ids.append(jid)
    if len(lock_ids) == full.njoints - 1:
        raise ValueError(f"locking {sorted(locked)} leaves {name} with no joint to move")
    model = pin.buildReducedModel(full, sorted(lock_ids), q_ref) if lock_ids else full

    dirs = [Path(d) for d in (package_dirs or [])]
    dirs += _default_package_dirs(path)
    log.debug("loaded %s from %s: nq=%d, locked %s", name, path, model.nq, sorted(locked))
    return Robot(model, path, name, {k: float(v) for k, v in locked.items()}, dirs)


def _default_package_dirs(path: Path) -> list[Path]:
    """Folders in which ``package://pkg/...`` may live: the URDF's ancestors, example-robot-data."""
    dirs = list(path.parents)[:4]
    try:
        share = _example_robot_data_share()
    except FileNotFoundError:
        return dirs
    return dirs + [share, share / "example-robot-data" / "robots"]


def orientation_error(R: Any, R_ref: Any) -> Any:
    """Chordal orientation error e = ||R - R_ref||_F = 2 sqrt(2) |sin(phi / 2)| (paper Eq. 15).

    R, R_ref: (3, 3) rotation matrices (numpy -> float; CasADi SX/MX/DM -> scalar expression).
    phi is the angle of R_ref' R, so e is a metric on SO(3), 0 iff R = R_ref, monotone in phi on
    [0, pi] with e(pi) = 2 sqrt(2). It is the paper's ||o_ref - o|| with o = vec(R). Like any
    norm it has a kink at e = 0; the expression is guarded so that its derivative there is 0 (a
    subgradient) instead of 0 * inf = NaN, and it is smooth everywhere else. e^2 = 4 (1 - cos phi)
    is smooth everywhere if a solver prefers it.
    """
    numeric = True
    mats = []
    for what, M in (("R", R), ("R_ref", R_ref)):
        if isinstance(M, np.ndarray | list):
            M = np.asarray(M, dtype=float)
            if M.shape == (3, 3) and not np.all(np.isfinite(M)):
                raise ValueError(f"{what} contains NaN or inf")
            M = ca.DM(M) if M.ndim == 2 else M
        numeric = numeric and isinstance(M, ca.DM)
        if not isinstance(M, ca.SX | ca.MX | ca.DM) or tuple(M.shape) != (3, 3):
            raise ValueError(f"{what} must be a (3, 3) matrix, got {getattr(M, 'shape', M)!r}")
        mats.append(M)
    d2 = ca.sumsqr(mats[0] - mats[1])
    positive = d2 > 0
    e = ca.if_else(positive, ca.sqrt(ca.if_else(positive, d2, 1.0)), 0.0)
    return float(e) if numeric else e
