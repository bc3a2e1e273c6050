"""f_d (paper Eq. 9) and its (s, u) Jacobian as compiled, hand-structured C (``casadi.external``).

Build
-----
``csmbrl.control.fd_native_source`` writes C that keeps the structure of the moment matching
(per output one dense loop over the M (M + 1) / 2 pairs of each row, the symmetric half only,
a branch-free vectorisable exp); ``csmbrl.control.codegen.compile_source`` compiles it once
(``-O3``, the same compiler detection and checksummed cache as every compiled path) and
``casadi.external`` loads it. On x86-64 the pair loops are also built for x86-64-v3 (AVX2,
FMA) and the CPU picks the variant when the library loads, so the cache never holds a binary
that only some hosts of the same machine type can run.

Contract
--------
``f_d``: (s (2D,), u (U,), theta (P,)) -> s_next (2D,), the values of
``build_fd_function(..., theta_derivatives=False)`` to round-off, and its Jacobian
(``casadi.jacobian`` in s and u) those of the hand-written one; d s_next / d theta is
structurally zero (theta is an NLP parameter) and there are no second derivatives.
``f_d_lin``: (s, u, theta) -> (s_next, jac_s (2D, 2D), jac_u (2D, U)) as
``build_fd_linearization``. No C compiler: :func:`build_native_fd` raises, or with
``fallback=True`` returns today's CasADi functions (logged). Measurements: docs/model.md.
"""

from __future__ import annotations

import functools
import logging
import os
from collections.abc import Sequence
from typing import Any, NamedTuple

import casadi as ca

from csmbrl.control.codegen import compile_source
from csmbrl.control.fd_native_source import fd_native_source
from csmbrl.model.fd import Targets, build_fd_function, build_fd_linearization
from csmbrl.model.layout import StateLayout

__all__ = ["NATIVE_FLAGS", "NativeFd", "build_native_fd"]

_log = logging.getLogger(__name__)

#: gcc flags of the library: -O3 vectorises the pair loops, -fopenmp-simd honours their
#: ``omp simd`` reductions, -fno-trapping-math lets the clamps of exp be if-converted (no
#: -ffast-math: IEEE arithmetic otherwise, NaN propagate)
NATIVE_FLAGS: tuple[str, ...] = ("-O3", "-fopenmp-simd", "-fno-trapping-math", "-fPIC",
                                 "-shared")


class NativeFd(NamedTuple):
    """f_d and its fused linearisation (module docstring); ``native`` False when they are
    today's CasADi functions (the fallback)."""

    f_d: ca.Function
    f_d_lin: ca.Function
    native: bool


def build_native_fd(
    n_joints: int | StateLayout, n_features: int, targets: Targets, include_noise: bool,
    flags: Sequence[str] = NATIVE_FLAGS, fallback: bool = False,
) -> NativeFd:
    """(f_d, f_d_lin) compiled from ``fd_native_source`` for the layout's D and U and
    M = ``n_features`` (cached per settings, the library on disk by its source's hash).

    Raises RuntimeError when no C compiler is found (``$CC`` or gcc) or the build fails,
    unless ``fallback``: then ``build_fd_function(..., theta_derivatives=False)`` and
    ``build_fd_linearization`` (the same numbers, slower) with ``native=False``."""
    if targets not in ("delta", "absolute"):
        raise ValueError(f"targets must be 'delta' or 'absolute', got {targets!r}")
    for label, v in (("include_noise", include_noise), ("fallback", fallback)):
        if not isinstance(v, bool):
            raise TypeError(f"{label} must be a bool, got {type(v).__name__}")
    if isinstance(n_features, bool) or not isinstance(n_features, int) or n_features < 1:
        raise ValueError(f"n_features must be an int >= 1, got {n_features!r}")
    lay = n_joints if isinstance(n_joints, StateLayout) else int(n_joints)
    try:
        # the compiler is part of the key: a process that changes $CC rebuilds (or falls back)
        return _cached_native(lay, n_features, targets, include_noise, tuple(flags),
                              os.environ.get("CC", "gcc"))
    except RuntimeError as err:
        if not fallback:
            raise
        _log.warning("native f_d unavailable (%s): using the CasADi f_d", err)
        return NativeFd(build_fd_function(lay, n_features, targets, include_noise,
                                          theta_derivatives=False),
                        build_fd_linearization(lay, n_features, targets, include_noise), False)


@functools.lru_cache(maxsize=16)
def _cached_native(lay: int | StateLayout, n_features: int, targets: Targets,
                   include_noise: bool, flags: tuple[str, ...], compiler: str) -> NativeFd:
    layout = StateLayout(lay)
    name = "f_d_native"
    src = fd_native_source(layout.D, layout.U, n_features, targets == "delta", include_noise,
                           name)
    lib = str(compile_source(src, name, flags))
    return NativeFd(ca.external(name, lib), ca.external(f"{name}_lin", lib), True)


def model_fd(model: Any, native: bool, variant: str) -> tuple[ca.Function, ca.Function]:
    """(f_d, f_d_lin) of a ``DynamicsModel`` for the pMPC: its own CasADi functions
    (``fd_function(theta_derivatives=False)``, ``fd_linearization()``) or, with ``native``,
    :func:`build_native_fd`'s (falling back to CasADi's, logged, without a C compiler); native
    needs ``variant`` "MX" (an external has no SX expansion nor generated NLP code)."""
    if not isinstance(native, bool):
        raise TypeError(f"native_fd must be a bool, got {type(native).__name__}")
    if not native:
        return model.fd_function(theta_derivatives=False), model.fd_linearization()
    if variant != "MX":
        raise ValueError(f"native_fd needs variant 'MX', got {variant!r}")
    built = build_native_fd(model.layout, model.config.n_features, model.config.targets,
                            model.config.include_noise, fallback=True)
    return built.f_d, built.f_d_lin
