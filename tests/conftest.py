"""Suite-wide settings of the tests.

- BLAS on one thread. The suite's matrices are small (at most a few hundred columns), where
  a multi-threaded OpenBLAS gains little; on a loaded machine its threads spin-wait for each
  other: the hyperparameter search of a 300-sample LGM-FF fit took
  9.8 s with OpenBLAS's default (2 threads on 2 cores at load 5) and 0.18 s with one thread,
  and `pytest -m "not mujoco"` went from 204 s to 74 s. Set before numpy loads (conftest.py
  is imported before any test module); an explicit OPENBLAS_NUM_THREADS / OMP_NUM_THREADS /
  MKL_NUM_THREADS in the environment wins. Subprocesses of the tests inherit it.
"""

from __future__ import annotations

import os
import sys

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
if "numpy" in sys.modules:  # a plugin loaded numpy first: limit the BLAS it loaded
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        pass
    else:
        threadpool_limits(int(os.environ["OPENBLAS_NUM_THREADS"]), user_api="blas")
