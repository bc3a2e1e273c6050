"""Package data: the robots' URDFs (robots/) and the MuJoCo scenes (models/) resolve through
csmbrl.resources, and pyproject.toml ships both folders and every code package in the wheel
(the wheel build + fresh-venv smoke test lives in .ci/run and .ci/smoke_installed.py)."""

from __future__ import annotations

import fnmatch
import sys
from pathlib import Path

import pytest

import csmbrl
import csmbrl.resources as resources
from csmbrl.envs.base import robot_urdf_path
from csmbrl.kinematics import load_robot
from csmbrl.resources import (
    DATA_FOLDERS,
    PROJECT_ROBOTS,
    PROJECT_SCENES,
    data_folder,
    data_path,
    robot_urdf,
    scene_mjcf,
)

pytestmark = pytest.mark.mujoco

PACKAGE = Path(csmbrl.__file__).resolve().parent
REPO = PACKAGE.parent


def test_project_urdfs_resolve_to_the_top_level_robots_folder() -> None:
    for name in PROJECT_ROBOTS:
        path = robot_urdf(name)
        assert path.is_file() and path.parent == REPO / "robots"
        # the envs and the kinematics resolve through the same place
        assert robot_urdf_path(name) == path
        assert load_robot(name).urdf_path == path


def test_project_scenes_resolve_to_the_top_level_models_folder() -> None:
    for name in PROJECT_SCENES:
        path = scene_mjcf(name)
        assert path.is_file() and path == REPO / "models" / f"{name}.xml"
    # nothing of either folder is left inside the package
    assert not (PACKAGE / "robots").exists() and not (PACKAGE / "models").exists()


def test_unknown_names_and_missing_data_are_clear_errors() -> None:
    with pytest.raises(ValueError, match="ships no robot 'no_arm'.*mixing_arm"):
        robot_urdf("no_arm")
    with pytest.raises(ValueError, match="ships no scene 'stirring'.*mixing"):
        scene_mjcf("stirring")
    with pytest.raises(ValueError, match="no data folder 'meshes'"):
        data_folder("meshes")
    with pytest.raises(FileNotFoundError, match="robots/nothing.urdf is missing"):
        data_path("robots", "nothing.urdf")


def test_installed_package_reads_its_own_copies(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """Outside its source tree csmbrl reads csmbrl/<folder>/ of the installed package."""
    (tmp_path / "robots").mkdir()
    (tmp_path / "robots" / "mixing_arm.urdf").write_text("<robot name='mixing_arm'/>")
    monkeypatch.setattr(resources, "_in_source_tree", lambda: False)
    monkeypatch.setattr(resources.importlib.resources, "files", lambda package: tmp_path)
    assert robot_urdf("mixing_arm") == (tmp_path / "robots" / "mixing_arm.urdf").resolve()
    with pytest.raises(FileNotFoundError, match="models/ is missing from this csmbrl"):
        scene_mjcf("mixing")


def _setuptools() -> dict:
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # the test extra installs tomli there (pyproject.toml)
        import tomli as tomllib

    return tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_data_file_is_declared_package_data() -> None:
    config = _setuptools()
    for folder in DATA_FOLDERS:
        package = f"csmbrl.{folder}"
        assert package in config["packages"]
        assert config["package-dir"][package] == folder
        globs = config["package-data"][package]
        files = [p for p in (REPO / folder).rglob("*") if p.is_file()]
        assert files, folder
        for p in files:
            rel = p.relative_to(REPO / folder).as_posix()
            assert any(fnmatch.fnmatch(rel, g) for g in globs), \
                f"{folder}/{rel} would miss the wheel"


def test_every_code_package_is_listed() -> None:
    """pyproject.toml lists the packages (a find cannot map the data folders): a new csmbrl/
    package must be added there or it misses the wheel."""
    listed = set(_setuptools()["packages"])
    found = {".".join(p.parent.relative_to(REPO).parts) for p in PACKAGE.rglob("__init__.py")}
    assert found, PACKAGE
    assert found <= listed, f"add {sorted(found - listed)} to [tool.setuptools] packages"
    assert listed - found == {f"csmbrl.{folder}" for folder in DATA_FOLDERS}
