"""Studies over settings x seeds: the paper's experiments and their statistics and figures.

Modules
-------
Paired statistics with Student-t 95 % intervals and trial summaries (``study``), settings x seeds
on local processes or a Ray / Dask cluster (``sweep``) and the paper's figures, e.g. Ks per trial
(Fig. 8) and learning curves (Fig. 7) (``plots``).

Layer
-----
Imports the loop and the layers below it.
"""
