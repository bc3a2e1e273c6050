"""Data files of csmbrl: the robots' URDFs and the MuJoCo scene files, found through one place.

In the repository they are the top-level folders ``robots/`` and ``models/``; a built wheel
ships them as ``csmbrl/robots/`` and ``csmbrl/models/`` inside the installed package
(pyproject.toml maps the two folders into the wheel), read with importlib.resources:

    robots/<name>.urdf   the 2-DoF mixing arm and the 4-DoF scooping arm (single source of
                         the robots' geometry for Pinocchio and MuJoCo)
    models/<name>.xml    the MJCF scenes of the tasks, without the arm (csmbrl.envs.scene
                         attaches it from its URDF when it builds a scene)

Run from the repository (a checkout, an editable install) csmbrl reads the top-level folders;
installed from a wheel, its own copies. Pinocchio and MuJoCo need a real file; an installed
package already is one, and a zipped one is extracted once to a temporary file that lives until
the interpreter exits.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import importlib.resources
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable

__all__ = ["DATA_FOLDERS", "PROJECT_ROBOTS", "PROJECT_SCENES", "data_folder", "data_path",
           "robot_urdf", "scene_mjcf"]

#: robots whose URDF ships with csmbrl (robots/<name>.urdf)
PROJECT_ROBOTS = ("mixing_arm", "scooping_arm")
#: task scenes whose MJCF ships with csmbrl (models/<name>.xml)
PROJECT_SCENES = ("mixing", "scooping")
#: the data folders: top-level in the repository, csmbrl/<folder>/ in an installed wheel
DATA_FOLDERS = ("robots", "models")

_SOURCE_ROOT = Path(__file__).resolve().parent.parent
_EXTRACTED = contextlib.ExitStack()
atexit.register(_EXTRACTED.close)


def data_folder(folder: str) -> Traversable:
    """The data folder ``folder`` (one of :data:`DATA_FOLDERS`): ``<repository>/<folder>`` when
    csmbrl runs from its source tree (a checkout, an editable install), else ``csmbrl/<folder>``
    of the installed package.

    Raises FileNotFoundError when neither exists (a wheel built without its data).
    """
    if folder not in DATA_FOLDERS:
        raise ValueError(f"csmbrl has no data folder {folder!r}; known: {', '.join(DATA_FOLDERS)}")
    source = _SOURCE_ROOT / folder
    if _in_source_tree() and source.is_dir():
        return source
    installed = importlib.resources.files("csmbrl") / folder
    if installed.is_dir():
        return installed
    raise FileNotFoundError(
        f"package data {folder}/ is missing from this csmbrl installation "
        f"({importlib.resources.files('csmbrl')}); reinstall csmbrl")


@functools.cache
def _in_source_tree() -> bool:
    """Whether csmbrl runs from its repository (pyproject.toml of csmbrl beside csmbrl/)."""
    pyproject = _SOURCE_ROOT / "pyproject.toml"
    return pyproject.is_file() and 'name = "csmbrl"' in pyproject.read_text(errors="replace")


def data_path(folder: str, *parts: str) -> Path:
    """File-system path of the data file ``<folder>/<parts...>`` (see :func:`data_folder`).

    Raises FileNotFoundError when the installation lacks it.
    """
    res = data_folder(folder)
    for part in parts:
        res = res / part
    if not res.is_file():
        where = "/".join((folder, *parts))
        raise FileNotFoundError(
            f"package data {where} is missing from this csmbrl installation "
            f"({data_folder(folder)}); reinstall csmbrl")
    if isinstance(res, Path):
        return res.resolve()
    return Path(_EXTRACTED.enter_context(importlib.resources.as_file(res)))


def robot_urdf(name: str) -> Path:
    """Path of the shipped URDF ``robots/<name>.urdf`` (name in :data:`PROJECT_ROBOTS`)."""
    if name not in PROJECT_ROBOTS:
        raise ValueError(f"csmbrl ships no robot {name!r}; known: {', '.join(PROJECT_ROBOTS)}")
    return data_path("robots", f"{name}.urdf")


def scene_mjcf(name: str) -> Path:
    """Path of the shipped MJCF scene ``models/<name>.xml`` (name in :data:`PROJECT_SCENES`)."""
    if name not in PROJECT_SCENES:
        raise ValueError(f"csmbrl ships no scene {name!r}; known: {', '.join(PROJECT_SCENES)}")
    return data_path("models", f"{name}.xml")
