"""Executors for the agents' local solves: in this process, or in persistent worker processes.

Ipopt is not thread-safe inside one process, so parallelism is across processes. Each worker builds
the local OCP once and keeps the warm starts of the agents it owns (agent i lives in worker i % W), so
the serial and process paths solve the same problems from the same warm starts and give the same
results.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import traceback
from dataclasses import dataclass

from .gn_sqp import GaussNewtonSQP
from .models import make_model
from .ocp import LocalOCP, LocalProblem, LocalSolution, OCPShape, WarmStartedOCP


@dataclass(frozen=True)
class SolverSpec:
    """Picklable recipe of a local OCP: the model by name and the NLP shape."""

    model: str
    dt: float
    limits: dict
    shape: OCPShape

    def build(self) -> WarmStartedOCP:
        """The local solver the shape names: Ipopt (LocalOCP) or Gauss-Newton SQP (gn_sqp)."""
        model = make_model(self.model, self.dt, self.limits)
        return GaussNewtonSQP(model, self.shape) if self.shape.solver == "gn-sqp" else LocalOCP(model, self.shape)

    def prepare(self) -> None:
        """Compile the generated code once (codegen), before worker processes start and load it."""
        if self.shape.codegen:
            self.build()


class SerialExecutor:
    """All local solves in this process, one after another."""

    def __init__(self, spec: SolverSpec):
        self.ocp = spec.build()

    def solve(self, problems: list[LocalProblem]) -> list[LocalSolution]:
        return [self.ocp.solve(p) for p in problems]

    def close(self) -> None:
        pass


def _worker(spec: SolverSpec, conn) -> None:
    ocp = spec.build()
    while True:
        batch = conn.recv()
        if batch is None:
            break
        try:
            conn.send([ocp.solve(p) for p in batch])
        except Exception:  # report to the parent, which raises; never hang it
            conn.send(RuntimeError(traceback.format_exc()))
    conn.close()


class ProcessExecutor:
    """Persistent worker processes, each owning the agents i with i % workers == rank."""

    def __init__(self, spec: SolverSpec, workers: int):
        # fork where the OS has it: workers then need no re-import of the user's __main__ (a script
        # without an `if __name__ == "__main__"` guard works); spawn elsewhere. The parent never runs
        # Ipopt for these solvers, so no solver state is shared through the fork.
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        self.workers = workers
        self.conns, self.procs = [], []
        for _ in range(workers):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(spec, child), daemon=True)
            proc.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(proc)

    def solve(self, problems: list[LocalProblem]) -> list[LocalSolution]:
        batches = [[p for p in problems if p.agent % self.workers == rank] for rank in range(self.workers)]
        for conn, batch in zip(self.conns, batches):
            conn.send(batch)
        by_agent = {}
        for conn in self.conns:
            answer = conn.recv()
            if isinstance(answer, Exception):
                raise answer
            by_agent.update({s.agent: s for s in answer})
        return [by_agent[p.agent] for p in problems]

    def close(self) -> None:
        for conn in self.conns:
            try:
                conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        for proc in self.procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
        self.conns, self.procs = [], []


def make_executor(spec: SolverSpec, workers: int, n_agents: int):
    """Serial for workers <= 1 or a single agent, else a process pool (workers=0 means one per core)."""
    if workers == 0:
        workers = os.cpu_count() or 1
    workers = min(workers, n_agents)
    if workers > 1 and hasattr(spec, "prepare"):
        spec.prepare()
    return SerialExecutor(spec) if workers <= 1 else ProcessExecutor(spec, workers)
