"""csmbrl: contact-safe model-based reinforcement learning on robot arms.

Layers, each importing only those below it:

- :mod:`csmbrl.model`: Fastfood features, LGM-FF, moment matching, f_d (paper Eqs. 1-9);
- :mod:`csmbrl.control`: losses, the Ks / Kt limits and the pMPC (Eqs. 10-15);
- :mod:`csmbrl.loop`: tasks, the contact-safe controller and the MBRL loop (Algorithm 1);
- :mod:`csmbrl.studies`: settings x seeds, the paper's statistics and figures;
- :mod:`csmbrl.envs` (MuJoCo scenes) and :mod:`csmbrl.kinematics` (URDF -> CasADi) below the
  loop, and :mod:`csmbrl.cli` on top.

The public names below are imported lazily, so ``import csmbrl`` stays cheap and never pulls in
MuJoCo; importing the package registers ``csmbrl/Mixing-v0`` and ``csmbrl/Scooping-v0``.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# public name -> module that defines it
_EXPORTS = {
    "FastfoodFeatures": "csmbrl.model.features",
    "LGMFF": "csmbrl.model.lgmff",
    "MomentParams": "csmbrl.model.moments",
    "build_moment_function": "csmbrl.model.moments",
    "moment_match_numpy": "csmbrl.model.moments_numpy",
    "StateLayout": "csmbrl.model.layout",
    "DynamicsModel": "csmbrl.model.dynamics",
    "LimitsConfig": "csmbrl.control.limits",
    "limits_function": "csmbrl.control.limits",
    "control_limits": "csmbrl.control.limits",
    "Robot": "csmbrl.kinematics",
    "load_robot": "csmbrl.kinematics",
    "PMPC": "csmbrl.control.pmpc",
    "PMPCConfig": "csmbrl.control.pmpc_config",
    "PMPCResult": "csmbrl.control.plan",
    "MBRLConfig": "csmbrl.loop.mbrl",
    "run_mbrl": "csmbrl.loop.mbrl",
    "DynamicsConfig": "csmbrl.model.dynamics",
    "LGMFFConfig": "csmbrl.model.lgmff",
    "ContactSafeController": "csmbrl.loop.controller",
    "Task": "csmbrl.loop.tasks",
    "make_task": "csmbrl.loop.tasks",
    "tune_alpha": "csmbrl.studies.tune",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'csmbrl' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__


def _register_envs() -> None:
    try:
        from csmbrl.envs.registration import register_envs
    except ImportError:  # gymnasium missing: the maths core still works
        return
    register_envs()


_register_envs()
