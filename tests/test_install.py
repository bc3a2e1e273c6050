"""Package data: the robots' URDFs and scene assets ship inside csmbrl and resolve through
csmbrl.resources (the wheel build + fresh-venv smoke test lives in .ci/run)."""

from __future__ import annotations

import fnmatch
import sys
from pathlib import Path

import pytest

import csmbrl
from csmbrl.envs.base import robot_urdf_path
from csmbrl.kinematics import load_robot
from csmbrl.resources import PROJECT_ROBOTS, data_path, robot_urdf

pytestmark = pytest.mark.mujoco

PACKAGE = Path(csmbrl.__file__).resolve().parent


def test_project_urdfs_resolve_inside_the_package() -> None:
    for name in PROJECT_ROBOTS:
        path = robot_urdf(name)
        assert path.is_file() and path.parent == PACKAGE / "robots"
        # the envs and the kinematics resolve through the same place
        assert robot_urdf_path(name) == path
        assert load_robot(name).urdf_path == path


def test_unknown_robot_and_missing_data_are_clear_errors() -> None:
    with pytest.raises(ValueError, match="ships no robot 'no_arm'.*mixing_arm"):
        robot_urdf("no_arm")
    with pytest.raises(FileNotFoundError, match="csmbrl/robots/nothing.urdf is missing"):
        data_path("robots", "nothing.urdf")


@pytest.mark.skipif(sys.version_info < (3, 11), reason="tomllib is Python >= 3.11")
def test_every_data_file_is_declared_package_data() -> None:
    import tomllib

    pyproject = tomllib.loads((PACKAGE.parent / "pyproject.toml").read_text())
    globs = pyproject["tool"]["setuptools"]["package-data"]["csmbrl"]
    for folder in ("robots", "models"):
        files = [p for p in (PACKAGE / folder).iterdir() if p.is_file()]
        assert files, folder
        for p in files:
            rel = p.relative_to(PACKAGE).as_posix()
            assert any(fnmatch.fnmatch(rel, g) for g in globs), f"{rel} would miss the wheel"
