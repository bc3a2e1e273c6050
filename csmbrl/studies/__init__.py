"""Studies over settings x seeds: the paper's experiments and their statistics and figures.

Modules
-------
Paired statistics with Student-t 95 % intervals and trial summaries (``study``), settings x seeds
on local processes or a Ray / Dask cluster (``sweep``), the paper's figures, e.g. Ks per trial
(Fig. 8) and learning curves (Fig. 7) (``plots``), choosing alpha against baseline-1 under a
force cap (``tune``, :func:`tune_alpha`) and the contact-safety figures (``safety_plots``).

Layer
-----
Imports the loop and the layers below it.
"""

from __future__ import annotations

import importlib
from typing import Any

#: public name -> module that defines it (imported on first use: the loop stays unloaded)
_EXPORTS = {"tune_alpha": "csmbrl.studies.tune"}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'csmbrl.studies' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
