"""Package data of csmbrl: the robots' URDFs and the scene assets, read with importlib.resources.

This module is the one place that resolves them, so a wheel install (files under
``site-packages/csmbrl/``), an editable install and a zipped install all find the same data:

    csmbrl/robots/<name>.urdf   the 2-DoF mixing arm and the 4-DoF scooping arm (single source of
                                the robots' geometry for Pinocchio and MuJoCo)
    csmbrl/models/              scene assets (the scenes themselves are built in code)

Pinocchio and MuJoCo need a real file; an installed package already is one, and a zipped one is
extracted once to a temporary file that lives until the interpreter exits.
"""

from __future__ import annotations

import atexit
import contextlib
import importlib.resources
from pathlib import Path

__all__ = ["PROJECT_ROBOTS", "data_path", "robot_urdf"]

#: robots whose URDF ships with csmbrl (csmbrl/robots/<name>.urdf)
PROJECT_ROBOTS = ("mixing_arm", "scooping_arm")

_EXTRACTED = contextlib.ExitStack()
atexit.register(_EXTRACTED.close)


def data_path(*parts: str) -> Path:
    """File-system path of the package data file ``csmbrl/<parts...>``.

    Raises FileNotFoundError when the installation lacks it (a wheel built without its data).
    """
    res = importlib.resources.files("csmbrl")
    for part in parts:
        res = res / part
    where = "/".join(("csmbrl", *parts))
    if not res.is_file():
        raise FileNotFoundError(
            f"package data {where} is missing from this csmbrl installation "
            f"({importlib.resources.files('csmbrl')}); reinstall csmbrl"
        )
    if isinstance(res, Path):
        return res.resolve()
    return Path(_EXTRACTED.enter_context(importlib.resources.as_file(res)))


def robot_urdf(name: str) -> Path:
    """Path of the shipped URDF ``csmbrl/robots/<name>.urdf`` (name in :data:`PROJECT_ROBOTS`)."""
    if name not in PROJECT_ROBOTS:
        raise ValueError(f"csmbrl ships no robot {name!r}; known: {', '.join(PROJECT_ROBOTS)}")
    return data_path("robots", f"{name}.urdf")
