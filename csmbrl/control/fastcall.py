"""Zero-copy calls of a casadi Function from numpy, through ``casadi.Function.buffer``.

Contract
--------
A plain call ``f.call([x, p])`` converts each numpy input to a DM and each DM output back. A
:class:`BufferedFunction` binds numpy arrays once: inputs are copied into its own arrays, or
bound by reference (:meth:`BufferedFunction.bind`, no copy at all), and outputs are written
into arrays it owns. Data are the nonzeros in casadi's column-major order.

Caveat
------
The buffer evaluates with its own memory of ``f``: ``f.stats()`` does not describe a buffered
call (a conic's success shows in the return flag of :meth:`BufferedFunction.__call__`).

The conversion costs that make this worth it: docs/design.md, "Design notes and measurements".
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

__all__ = ["BufferedFunction", "BufferedLinearization"]


class BufferedFunction:
    """``f`` evaluated on numpy arrays without conversions (module docstring).

    ``self(*args)`` copies each arg that is not None into input i (a dense value of input i's
    shape, or of its numel as a flat array; its structural nonzeros are taken), evaluates, and
    returns the return flag (0: success); the outputs are then in :attr:`out` (flat arrays of
    nnz_out(i) in column-major order, overwritten by the next call: copy what is kept), or as
    dense matrices by :meth:`dense`."""

    def __init__(self, f: ca.Function) -> None:
        self.f = f
        self._buf, self._eval = f.buffer()
        self._in = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self.out = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        # column-major positions of the structural nonzeros of the sparse inputs and outputs
        self._nz_in = [self._positions(f.sparsity_in(i)) for i in range(f.n_in())]
        self._nz_out = [self._positions(f.sparsity_out(i)) for i in range(f.n_out())]
        self._shape_out = [(f.size1_out(i), f.size2_out(i)) for i in range(f.n_out())]
        for i, a in enumerate(self._in):
            self._buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self.out):
            self._buf.set_res(i, memoryview(a))

    @staticmethod
    def _positions(sp: ca.Sparsity) -> np.ndarray | None:
        if sp.is_dense():
            return None
        return np.asarray(sp.find(), dtype=int)

    def dense(self, i: int) -> np.ndarray:
        """Output i as a new dense (rows, cols) array."""
        shape = self._shape_out[i]
        pos = self._nz_out[i]
        if pos is None:
            return self.out[i].reshape(shape, order="F").copy()
        full = np.zeros(shape[0] * shape[1])
        full[pos] = self.out[i]
        return full.reshape(shape, order="F")

    def output_nonzeros(self, i: int, dense: np.ndarray) -> np.ndarray:
        """The entries of a dense (rows, cols) ``dense`` at output i's structural nonzeros, in
        their column-major order (the layout of :attr:`out`)."""
        flat = np.asarray(dense, dtype=float).ravel(order="F")
        pos = self._nz_out[i]
        return flat.copy() if pos is None else flat[pos]

    def bind(self, i: int, array: np.ndarray) -> None:
        """Input i reads ``array`` itself from now on (no copy per call). ``array``: float64,
        C-contiguous, nnz_in(i) entries; it is kept referenced here, so it stays alive, and
        changes to it show in the next call. None of ``self(...)``'s args may then be given
        for input i."""
        if not (isinstance(array, np.ndarray) and array.dtype == np.float64 and
                array.flags.c_contiguous and array.size == self.f.nnz_in(i)):
            raise ValueError(f"input {i} of {self.f.name()} needs a C-contiguous float64 array "
                             f"of {self.f.nnz_in(i)} entries")
        self._in[i] = array
        self._buf.set_arg(i, memoryview(array))

    def __call__(self, *args: Any) -> int:
        if len(args) > len(self._in):
            raise ValueError(f"{self.f.name()} takes {len(self._in)} inputs, got {len(args)}")
        for i, (dst, value) in enumerate(zip(self._in, args, strict=False)):
            if value is not None:
                v = np.asarray(value, dtype=float)
                v = v.ravel(order="F") if v.ndim > 1 else v
                pos = self._nz_in[i]
                dst[:] = v if pos is None else v[pos]
        self._eval()
        return int(self._buf.ret())


class BufferedLinearization:
    """``lin(x, p)`` and, optionally, the same in two parts, ``prepare(p) -> consts`` and
    ``lin_p(x, p, *consts)`` (:class:`csmbrl.control.horizon.PreparedGaussNewton`), through
    buffers: :meth:`bind` p once per solve (by reference), :meth:`prepare` computes the
    constants into arrays that lin_p reads in place, :meth:`__call__` returns the dense outputs
    at x (new arrays). Used by csmbrl.control.sqp and by Ipopt's Gauss-Newton callback."""

    def __init__(self, lin: ca.Function,
                 prepared: tuple[ca.Function, ca.Function] | None = None) -> None:
        self.lin = BufferedFunction(lin)
        self._prep = self._lin_p = None
        self._same_sparsity: list[bool] = []
        if prepared is not None:
            self._prep, self._lin_p = BufferedFunction(prepared[0]), BufferedFunction(prepared[1])
            for k, arr in enumerate(self._prep.out):
                self._lin_p.bind(2 + k, arr)
            self._same_sparsity = [prepared[1].sparsity_out(i) == lin.sparsity_out(i)
                                   for i in range(lin.n_out())]

    @property
    def has_prepared(self) -> bool:
        return self._prep is not None

    def bind(self, p: np.ndarray) -> None:
        """The parameters of the next calls (a C-contiguous float64 array, read in place)."""
        self.lin.bind(1, p)
        if self._prep is not None and self._lin_p is not None:
            self._prep.bind(0, p)
            self._lin_p.bind(1, p)

    def prepare(self) -> None:
        """The per-solve constants of the bound p (raises on a failed evaluation)."""
        assert self._prep is not None
        if self._prep() != 0:
            raise RuntimeError(f"evaluation of {self._prep.f.name()} failed")

    def nonzeros(self, x: np.ndarray, prepared: bool = False) -> list[np.ndarray]:
        """lin's outputs at x as their nonzeros in the sparsity of ``lin`` (column-major; the
        arrays are the buffers themselves, overwritten by the next call: copy what is kept).
        ``prepared`` as in :meth:`__call__`; raises on a failed evaluation."""
        fn = self._evaluate(x, prepared)
        if fn is self.lin:
            return fn.out
        return [out if same else self.lin.output_nonzeros(i, fn.dense(i))
                for i, (out, same) in enumerate(zip(fn.out, self._same_sparsity, strict=True))]

    def __call__(self, x: np.ndarray, prepared: bool = False) -> list[np.ndarray]:
        """lin's outputs at x as dense arrays; ``prepared``: by lin_p on the constants of the
        last :meth:`prepare` (raises, as casadi's plain call, on a failed evaluation)."""
        fn = self._evaluate(x, prepared)
        return [fn.dense(i) for i in range(fn.f.n_out())]

    def _evaluate(self, x: np.ndarray, prepared: bool) -> BufferedFunction:
        """lin (or lin_p) evaluated at x into its buffers; raises on a failed evaluation."""
        fn = self._lin_p if prepared else self.lin
        assert fn is not None
        if fn(x) != 0:
            raise RuntimeError(f"evaluation of {fn.f.name()} failed")
        return fn
