"""The software and machine a result was measured on: package versions, Python, CPU model.

Contract
--------
:func:`environment` is what every benchmark JSON records under ``"environment"`` and what a run
folder's ``environment.json`` appends per session.

Cost
----
Versions come from the installed distributions' metadata (``importlib.metadata``): nothing is
imported, so it is cheap and never loads MuJoCo. Standard library only.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
from collections.abc import Iterable
from typing import Any

#: distributions whose versions a result depends on (PyPI names: Pinocchio ships as ``pin``)
PACKAGES: tuple[str, ...] = ("casadi", "numpy", "scipy", "mujoco", "pin", "gymnasium")

CPUINFO = "/proc/cpuinfo"


def package_versions(packages: Iterable[str] = PACKAGES) -> dict[str, str | None]:
    """Installed version of each distribution by name, None where it is not installed."""
    versions: dict[str, str | None] = {}
    for name in packages:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def cpu_model(cpuinfo: str | os.PathLike[str] = CPUINFO) -> str | None:
    """The CPU's model name: the first ``model name`` line of ``cpuinfo`` (Linux), else
    ``platform.processor()``; None when neither names one."""
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as f:
            for line in f:
                key, sep, value = line.partition(":")
                if sep and key.strip().lower() == "model name" and value.strip():
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or None


def environment(packages: Iterable[str] = PACKAGES) -> dict[str, Any]:
    """JSON-able record of this process's environment: ``packages`` (name -> version or None),
    ``python`` (e.g. "3.11.7"), ``cpu`` (model name or None), ``machine`` (e.g. "x86_64"),
    ``cores`` (``os.cpu_count()``) and ``platform`` (``platform.platform()``)."""
    return {"packages": package_versions(packages), "python": platform.python_version(),
            "cpu": cpu_model(), "machine": platform.machine(), "cores": os.cpu_count(),
            "platform": platform.platform()}
