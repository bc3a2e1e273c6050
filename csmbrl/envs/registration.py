"""Register the csmbrl environments with gymnasium (``import csmbrl`` calls this).

Entry points are strings, so registering imports neither MuJoCo nor the scene code; calling
:func:`register_envs` again is a no-op.
"""

from __future__ import annotations

import gymnasium as gym

__all__ = ["ENV_IDS", "register_envs"]

# id -> (entry point, default episode length in steps: paper Sec. V-A / V-B)
ENV_IDS: dict[str, tuple[str, int]] = {
    "csmbrl/Mixing-v0": ("csmbrl.envs.mixing:MixingEnv", 100),
    "csmbrl/Scooping-v0": ("csmbrl.envs.scooping:ScoopingEnv", 65),
}


def register_envs() -> None:
    """Register ``csmbrl/Mixing-v0`` and ``csmbrl/Scooping-v0`` (idempotent)."""
    for env_id, (entry_point, steps) in ENV_IDS.items():
        if env_id in gym.registry:
            continue
        gym.register(id=env_id, entry_point=entry_point, max_episode_steps=steps)
