"""CasADi Functions called through their zero-copy buffers, for the hot loops of the local solvers."""

from __future__ import annotations

import casadi as ca
import numpy as np


class Buffered:
    """A CasADi Function called through its zero-copy buffer: inputs and outputs are fixed numpy arrays
    (nonzeros, column-major), which saves the ~0.1 ms of a Python call per evaluation."""

    def __init__(self, function: ca.Function):
        self.function = function
        self.buffer, self.trigger = function.buffer()
        self.args = {n: np.zeros(function.nnz_in(i)) for i, n in enumerate(function.name_in())}
        self.res = {n: np.zeros(function.nnz_out(i)) for i, n in enumerate(function.name_out())}
        for i, a in enumerate(self.args.values()):
            self.buffer.set_arg(i, memoryview(a))
        for i, a in enumerate(self.res.values()):
            self.buffer.set_res(i, memoryview(a))

    def __getstate__(self) -> dict:  # the buffer is a C++ object: a checkpoint keeps the Function only
        return {"function": self.function}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["function"])

    def __call__(self, **args: np.ndarray) -> dict[str, np.ndarray]:
        for name, value in args.items():
            self.args[name][:] = value
        self.trigger()
        return self.res

    def stats(self) -> dict:
        return self.buffer.stats()
