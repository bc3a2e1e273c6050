"""csmbrl.provenance: package versions from the installed metadata, the CPU model from
/proc/cpuinfo, a missing package recorded as None, and no package imported on the way."""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from csmbrl.provenance import PACKAGES, cpu_model, environment, package_versions


def test_versions_are_the_installed_distributions() -> None:
    versions = package_versions()
    assert list(versions) == list(PACKAGES)
    assert set(PACKAGES) == {"casadi", "numpy", "scipy", "mujoco", "pin", "gymnasium"}
    for name in PACKAGES:  # every one is a dependency of csmbrl, so installed here
        assert versions[name] == importlib.metadata.version(name)
    import numpy

    assert versions["numpy"] == numpy.__version__


def test_missing_package_is_none() -> None:
    missing = "csmbrl-no-such-distribution-xyz"
    with pytest.raises(importlib.metadata.PackageNotFoundError):
        importlib.metadata.version(missing)
    assert package_versions(["numpy", missing]) == {
        "numpy": importlib.metadata.version("numpy"), missing: None}
    assert environment([missing])["packages"] == {missing: None}


def test_cpu_model_is_the_first_model_name_of_cpuinfo(tmp_path: Path) -> None:
    info = Path("/proc/cpuinfo")
    if info.exists():
        names = [line.split(":", 1)[1].strip() for line in info.read_text().splitlines()
                 if line.split(":", 1)[0].strip() == "model name"]
        assert cpu_model() == (names[0] if names else platform.processor() or None)
    fake = tmp_path / "cpuinfo"
    fake.write_text("processor\t: 0\nvendor_id\t: X\nmodel name\t: Some CPU @ 2.0GHz\n\n"
                    "processor\t: 1\nmodel name\t: Other\n")
    assert cpu_model(fake) == "Some CPU @ 2.0GHz"
    fake.write_text("processor\t: 0\nFeatures\t: fp asimd\n")  # no model name (e.g. arm64)
    assert cpu_model(fake) == (platform.processor() or None)
    assert cpu_model(tmp_path / "absent") == (platform.processor() or None)


def test_environment_record_is_json_and_names_this_machine() -> None:
    env = environment()
    assert json.loads(json.dumps(env)) == env
    assert env["packages"] == package_versions()
    assert env["python"] == platform.python_version()
    assert env["python"] == ".".join(map(str, sys.version_info[:3]))
    assert env["machine"] == platform.machine()
    assert env["cores"] == os.cpu_count()
    assert env["cpu"] == cpu_model()
    assert env["platform"] == platform.platform()


def test_module_imports_only_the_standard_library() -> None:
    # the module file alone in a fresh interpreter (not through csmbrl/__init__, which loads
    # numpy): recording the environment loads none of the packages it names
    path = Path(__file__).resolve().parents[1] / "csmbrl" / "provenance.py"
    code = ("import importlib.util, json, sys\n"
            f"spec = importlib.util.spec_from_file_location('provenance', {str(path)!r})\n"
            "mod = importlib.util.module_from_spec(spec); spec.loader.exec_module(mod)\n"
            "env = mod.environment()\n"
            "loaded = [m for m in ('mujoco', 'casadi', 'numpy', 'scipy', 'pinocchio', "
            "'gymnasium', 'csmbrl') if m in sys.modules]\n"
            "print(json.dumps([loaded, env['packages']]))")
    out = subprocess.run([sys.executable, "-I", "-c", code], capture_output=True, text=True,
                         check=True)
    loaded, packages = json.loads(out.stdout)
    assert loaded == []
    assert packages == package_versions()
