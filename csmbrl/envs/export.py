"""Write a built task scene as a standalone MJCF file, e.g. to open it in MuJoCo's viewer.

A scene is built from its file (``models/<task>.xml``) with the robot attached from its URDF,
and the bowls and particles made to the config (see scene.py); an exported file is a snapshot
of that build with everything in it (arm, particles, servos, sensors), regenerated on demand
rather than kept in the repository, so it can never drift from the URDF. Usage::

    python -m csmbrl.envs.export mixing /tmp/mixing_scene.xml --n-particles 900
    python -m mujoco.viewer --mjcf=/tmp/mixing_scene.xml
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from csmbrl.envs.mixing import MixingConfig
from csmbrl.envs.scooping import ScoopingConfig

__all__ = ["export_scene", "main"]

logger = logging.getLogger(__name__)


def export_scene(task: str, path: str | Path, n_particles: int | None = None,
                 seed: int = 0) -> Path:
    """Write the MJCF of task ``"mixing"`` or ``"scooping"`` (unsettled particles of seed)."""
    kwargs = {} if n_particles is None else {"n_particles": n_particles}
    configs = {"mixing": MixingConfig, "scooping": ScoopingConfig}
    if task not in configs:
        raise ValueError(f"unknown task {task!r}: use 'mixing' or 'scooping'")
    spec = configs[task](**kwargs).build(seed).spec
    spec.compile()  # to_xml needs a compiled spec; also validates the scene
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(spec.to_xml())
    logger.info("wrote %s", path)
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="export a csmbrl scene as MJCF")
    parser.add_argument("task", choices=["mixing", "scooping"])
    parser.add_argument("path", type=Path)
    parser.add_argument("--n-particles", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    export_scene(args.task, args.path, args.n_particles, args.seed)


if __name__ == "__main__":
    main()
