"""csmbrl: contact-safe model-based reinforcement learning on robot arms.

The maths core (features, LGM-FF, moment matching, dynamics, limits, kinematics, pMPC) is
imported lazily so that ``import csmbrl`` stays cheap and never pulls in MuJoCo; importing the
package registers the gymnasium environments ``csmbrl/Mixing-v0`` and ``csmbrl/Scooping-v0``.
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
    "moment_match_numpy": "csmbrl.model.moments",
    "StateLayout": "csmbrl.model.dynamics",
    "DynamicsModel": "csmbrl.model.dynamics",
    "LimitsConfig": "csmbrl.control.limits",
    "limits_function": "csmbrl.control.limits",
    "control_limits": "csmbrl.control.limits",
    "Robot": "csmbrl.kinematics",
    "load_robot": "csmbrl.kinematics",
    "PMPC": "csmbrl.control.pmpc",
    "PMPCConfig": "csmbrl.control.pmpc",
    "PMPCResult": "csmbrl.control.pmpc",
    "MBRLConfig": "csmbrl.mbrl",
    "run_mbrl": "csmbrl.mbrl",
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
