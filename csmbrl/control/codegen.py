"""C code generation of CasADi functions, compiled once and cached on disk by a hash of the source.

Build
-----
``casadi.CodeGenerator`` (or ``nlpsol.generate_dependencies``) writes C; ``gcc -O2 -shared`` turns
it into a shared library; ``casadi.external`` / ``casadi.nlpsol(name, plugin, library)`` load it.
Generated code does not depend on numeric parameter values (the model weights are NLP
parameters), so retraining the model reuses the same library.

Cache
-----
The library is stored as ``<cache>/<name>_<sha256[:16]>.so``, the hash taken over the C source,
the compiler command, the casadi version and the machine type: an unchanged problem is never
recompiled (also across processes) and a changed one never reuses a stale binary. The cache
folder is ``$CSMBRL_CACHE`` if set, else ``~/.cache/csmbrl``.

Integrity
---------
The SHA-256 of each library is recorded at build time in ``<lib>.sha256`` and checked before
every load, so a truncated or corrupted file (full disk, killed copy, bit rot) is rebuilt
instead of loaded (loading one crashes the process: bus error, segfault). A build happens in a
temporary folder and reaches its final names by atomic renames, under an exclusive lock of the
entry (``<lib>.lock``): two processes asking for the same entry both succeed, the second one
waiting for the first one's library instead of building its own.
"""

from __future__ import annotations

import fcntl
import hashlib
import logging
import os
import platform
import re
import shutil
import subprocess
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import casadi as ca

__all__ = ["cache_dir", "compile_source", "compile_function", "compile_nlpsol", "verify_library"]

_log = logging.getLogger(__name__)

DEFAULT_FLAGS: tuple[str, ...] = ("-O2", "-fPIC", "-shared")
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def cache_dir() -> Path:
    """Folder of the compiled libraries: ``$CSMBRL_CACHE`` or ``~/.cache/csmbrl`` (created)."""
    root = os.environ.get("CSMBRL_CACHE")
    path = Path(root).expanduser() if root else Path.home() / ".cache" / "csmbrl"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _compiler() -> str:
    cc = os.environ.get("CC", "gcc")
    if shutil.which(cc) is None:
        raise RuntimeError(f"C compiler {cc!r} not found; install gcc or set CC")
    return cc


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _checksum_path(lib: Path) -> Path:
    return lib.with_name(lib.name + ".sha256")


def verify_library(lib: Path) -> bool:
    """True when ``lib`` exists and its SHA-256 equals the one recorded when it was built."""
    try:
        recorded = _checksum_path(lib).read_text().split()[0]
        return _sha256(lib) == recorded
    except (OSError, IndexError):
        return False


def compile_source(source: str, name: str, flags: Sequence[str] = DEFAULT_FLAGS) -> Path:
    """Shared library built from C ``source``, from the cache when the same source was built before
    and the cached file still has its recorded checksum (else it is rebuilt).

    The build goes to a temporary folder whose files are renamed into place, so concurrent
    processes never load a half-written library.
    """
    if not _NAME_RE.match(name):
        raise ValueError(f"name must be a C identifier, got {name!r}")
    cc = _compiler()
    key = hashlib.sha256()
    # the machine type too: a cache folder shared by hosts must not mix -march builds
    for part in (source, cc, " ".join(flags), ca.__version__, platform.machine()):
        key.update(part.encode())
        key.update(b"\0")
    lib = cache_dir() / f"{name}_{key.hexdigest()[:16]}.so"
    if verify_library(lib):
        _log.debug("codegen cache hit %s", lib)
        return lib
    lock_fd = os.open(lib.with_name(lib.name + ".lock"), os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(lock_fd, fcntl.LOCK_EX)  # waits while another process builds this entry
        if verify_library(lib):  # built by that process meanwhile
            return lib
        if lib.exists():
            _log.warning("cached library %s fails its checksum (damaged): rebuilding it", lib)
        with tempfile.TemporaryDirectory(dir=cache_dir()) as tmp:
            src = Path(tmp) / f"{name}.c"
            src.write_text(source)
            out = Path(tmp) / f"{name}.so"
            cmd = [cc, *flags, str(src), "-o", str(out), "-lm"]
            _log.info("compiling %s (%d kB of C)", name, len(source) // 1024)
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(f"compilation of {name} failed:\n{proc.stderr[-4000:]}")
            checksum = Path(tmp) / "checksum"
            checksum.write_text(f"{_sha256(out)}  {lib.name}\n")
            # checksum first: a reader that sees the new library with the old checksum finds a
            # mismatch and waits for this lock, it never trusts a wrong pair
            os.replace(checksum, _checksum_path(lib))
            os.replace(out, lib)
    finally:
        os.close(lock_fd)  # drops the flock
    return lib


def _generate(write: Any, name: str) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)  # casadi writes the file into the working directory
        try:
            write(f"{name}.c")
            return Path(tmp, f"{name}.c").read_text()
        finally:
            os.chdir(cwd)


def compile_function(
    f: ca.Function, extra: Sequence[ca.Function] = (), flags: Sequence[str] = DEFAULT_FLAGS
) -> ca.Function:
    """``casadi.external`` of ``f`` compiled to C (with ``extra`` functions in the same library,
    e.g. derivative functions named ``fwd1_<name>``/``jac_<name>`` that casadi then uses)."""
    name = f.name()

    def write(fname: str) -> None:
        cg = ca.CodeGenerator(fname, {"with_header": False})
        cg.add(f)
        for g in extra:
            cg.add(g)
        cg.generate()

    lib = compile_source(_generate(write, name), name, flags)
    return ca.external(name, str(lib))


def compile_nlpsol(
    solver: ca.Function,
    plugin: str,
    options: Mapping[str, Any],
    flags: Sequence[str] = DEFAULT_FLAGS,
) -> ca.Function:
    """The same NLP solver with its oracle functions (objective, constraints and the derivatives
    the plugin asks for) compiled to C: ``solver.generate_dependencies`` -> gcc -> ``nlpsol``."""
    name = solver.name()
    lib = compile_source(_generate(solver.generate_dependencies, name), name, flags)
    return ca.nlpsol(name, plugin, str(lib), dict(options))
