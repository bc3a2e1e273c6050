"""MuJoCo scenes of the paper's tasks behind the gymnasium API.

``csmbrl/Mixing-v0`` (:class:`csmbrl.envs.mixing.MixingEnv`) and ``csmbrl/Scooping-v0``
(:class:`csmbrl.envs.scooping.ScoopingEnv`) are registered on ``import csmbrl``. The names below
are imported lazily so that registration never imports MuJoCo.

Modules: ``scene`` (the MjSpec build shared by both scenes: the scene file, the arm attached
from its URDF, bowls, particles, sensors), ``simulation`` (MuJoCo's solver and contact
settings), ``mixing`` and ``scooping`` (the two tasks),
``base`` (the gymnasium env around a scene), ``task_config`` (their frozen settings),
``references`` (the reference trajectories of paper Sec. V), ``torque_arm`` (a torque-controlled
arm from its URDF without gravity compensation, holding a pose), ``rendering`` (offscreen frames),
``export`` (a built scene as MJCF) and ``registration`` (the gymnasium ids).

Headless default: without a display and without ``MUJOCO_GL`` set, ``MUJOCO_GL=egl`` is set
before MuJoCo is first imported, so ``render_mode="rgb_array"`` works offscreen (Mesa's EGL
needs no GPU). It must be chosen before ``import mujoco``; set it yourself to override.
"""

from __future__ import annotations

import importlib
import os
import sys
from typing import Any

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY") and "mujoco" not in sys.modules:
    os.environ["MUJOCO_GL"] = "egl"

_EXPORTS = {
    "MixingEnv": "csmbrl.envs.mixing",
    "MixingConfig": "csmbrl.envs.mixing",
    "ScoopingEnv": "csmbrl.envs.scooping",
    "ScoopingConfig": "csmbrl.envs.scooping",
    "SimulationConfig": "csmbrl.envs.simulation",
    "SimulationUnstableError": "csmbrl.envs.base",
    "save_frames": "csmbrl.envs.rendering",
    "record_run": "csmbrl.envs.rendering",
    "register_envs": "csmbrl.envs.registration",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'csmbrl.envs' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
