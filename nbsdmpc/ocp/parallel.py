"""Executors for the agents' local solves: in this process, in persistent worker processes, or in Ray actors.

Ipopt is not thread-safe inside one process, so parallelism is across processes. Each worker (a local
process or a Ray actor, possibly on another node) builds the local OCP once and keeps the warm starts
of the agents it owns (agent i lives in worker i % W), so every executor solves the same problems from
the same warm starts and gives the same results. Ray is optional and imported only when chosen.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing as mp
import os
import pickle
import socket
import traceback
from dataclasses import dataclass
from importlib.util import find_spec
from pathlib import Path

import casadi as ca

from nbsdmpc.errors import InputError, did_you_mean
from nbsdmpc.models import make_model
from nbsdmpc.ocp.gn_sqp import GaussNewtonSQP
from nbsdmpc.ocp.local import LocalOCP, LocalProblem, LocalSolution, OCPShape, WarmStartedOCP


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


def single_threaded_blas() -> None:
    """One BLAS thread in this process, for processes that share the cores with others (study workers).
    CasADi's bundled OpenBLAS, which MUMPS factorizes with inside Ipopt, starts a thread per core and
    spin-waits for it: two centralized-MPC runs at a time on 2 cores took 16–20 % longer a step than with one
    thread each (docs/performance.md). The same results either way."""
    os.environ["OPENBLAS_NUM_THREADS"] = "1"  # for an OpenBLAS loaded after this
    import casadi
    path = Path(casadi.__file__).parent / "libcasadi-tp-openblas.so.0"  # the file MUMPS links to (Linux wheels)
    if path.exists():  # loaded already or now (then under the variable above): set it at run time as well
        ctypes.CDLL(str(path)).openblas_set_num_threads(1)


class SerialExecutor:
    """All local solves in this process, one after another."""

    def __init__(self, spec: SolverSpec):
        self.ocp = spec.build()

    def solve(self, problems: list[LocalProblem]) -> list[LocalSolution]:
        return self.ocp.solve_batch(problems)

    def close(self) -> None:
        pass


EXECUTORS = ("local", "ray")  # where the workers run: processes of this machine, or Ray actors
EXECUTOR_KEYS = ("workers", "executor", "address")  # planner options that only choose the executor


def shard(problems: list, workers: int) -> list[list]:
    """The batch of each worker rank: agent i goes to rank i % workers (its warm starts live there)."""
    return [[p for p in problems if p.agent % workers == rank] for rank in range(workers)]


def gather(problems: list, answers: list[list]) -> list:
    """The workers' solutions in the order of `problems`."""
    by_agent = {s.agent: s for answer in answers for s in answer}
    return [by_agent[p.agent] for p in problems]


SNAPSHOT = "snapshot"  # a worker's message: send back your solver, pickled (a checkpoint, nbsdmpc.sim.checkpoint)


def dumps(obj) -> bytes:
    """`obj` pickled with its CasADi Functions (CasADi's pickle context, which does not nest: never call
    this while pickling something else)."""
    with ca.global_pickle_context():
        return pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)


def loads(data: bytes):
    with ca.global_unpickle_context():
        return pickle.loads(data)


def _worker(spec: SolverSpec, conn, saved: bytes | None = None) -> None:
    solver = loads(saved) if saved is not None else SerialExecutor(spec)
    while True:
        batch = conn.recv()
        if batch is None:
            break
        try:
            conn.send(dumps(solver) if batch == SNAPSHOT else solver.solve(batch))
        except Exception:  # report to the parent, which raises; never hang it
            conn.send(RuntimeError(traceback.format_exc()))
    conn.close()


class ProcessExecutor:
    """`workers` ranks, each owning the agents i with i % workers == rank: rank 0 solves in this process
    while ranks 1.. solve in persistent worker processes (so no core idles while this one waits, and a
    rank's problems and solutions cross no pipe). Pickling it (a checkpoint) gathers the workers' solvers
    with their warm starts; unpickling starts workers from them."""

    def __init__(self, spec: SolverSpec, workers: int):
        self._start(spec, workers, [None] * (workers - 1))
        self.own = SerialExecutor(spec)

    def _start(self, spec: SolverSpec, workers: int, saved: list[bytes | None]) -> None:
        # fork where the OS has it: workers then need no re-import of the user's __main__ (a script
        # without an `if __name__ == "__main__"` guard works); spawn elsewhere. The workers start before
        # this process builds its own solver, so no solver state is shared through the fork.
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        self.spec, self.workers = spec, workers
        self.conns, self.procs = [], []
        for rank in saved:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(spec, child, rank), daemon=True)
            proc.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(proc)

    def __getstate__(self) -> dict:
        for conn in self.conns:
            conn.send(SNAPSHOT)
        ranks = [conn.recv() for conn in self.conns]
        for rank in ranks:
            if isinstance(rank, Exception):
                raise rank
        return {"spec": self.spec, "workers": self.workers, "ranks": ranks, "own": self.own}

    def __setstate__(self, state: dict) -> None:
        self._start(state["spec"], state["workers"], state["ranks"])
        self.own = state["own"]

    def solve(self, problems: list[LocalProblem]) -> list[LocalSolution]:
        batches = shard(problems, self.workers)
        busy = [(conn, batch) for conn, batch in zip(self.conns, batches[1:]) if batch]  # no round trip for nothing
        for conn, batch in busy:
            conn.send(batch)
        own, error = [], None
        try:
            own = self.own.solve(batches[0])
        except Exception as exc:  # collect the workers' answers first, so none is left in a pipe
            error = exc
        answers = [conn.recv() for conn, _ in busy]
        for answer in [error, *answers]:
            if isinstance(answer, Exception):
                raise answer
        return gather(problems, [own, *answers])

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


class RayExecutor:
    """Ray actors (spread over the cluster's nodes), each a SerialExecutor owning the agents i % workers == rank."""

    def __init__(self, spec, workers: int, shutdown: bool = False):
        import ray

        actor = ray.remote(num_cpus=1)(SerialExecutor).options(scheduling_strategy="SPREAD")
        self.actors = [actor.remote(spec) for _ in range(workers)]
        self.shutdown = shutdown  # we started this Ray: shut it down on close

    def __getstate__(self):
        raise TypeError("a run on Ray actors cannot be checkpointed (its warm starts live in the actors); "
                        'use executor = "local"')

    def solve(self, problems: list) -> list:
        """One remote call per actor with its whole batch, then all answers at once."""
        import ray

        calls = [a.solve.remote(b) for a, b in zip(self.actors, shard(problems, len(self.actors)))]
        return gather(problems, ray.get(calls))

    def close(self) -> None:
        import ray

        for a in self.actors:
            ray.kill(a)
        self.actors = []
        if self.shutdown:
            ray.shutdown()
            self.shutdown = False


def import_ray():
    """The ray module, or InputError naming the extra to install."""
    try:
        import ray
    except ImportError:
        raise InputError("--executor ray: Ray is not installed; expected `pip install \"nbsdmpc[ray]\"`") from None
    return ray


def start_ray(address: str | None, num_cpus: int | None) -> bool:
    """Start a local Ray with num_cpus (None: all), or connect to the cluster at `address`, shipping our
    packages as py_modules; True if we did (False: Ray was already initialized in this process)."""
    if address:  # first: a dead address is the user's first problem, whether or not Ray is installed here
        _check_reachable(address)
    ray = import_ray()
    if ray.is_initialized():
        return False
    # shipped by path, found without importing them (the core does not import baselines)
    modules = [str(Path(find_spec(name).origin).parent) for name in ("nbsdmpc", "baselines") if find_spec(name)]
    try:
        # "local": always a new local Ray, never one that `ray start` left on this machine (or RAY_ADDRESS)
        ray.init(address=address or "local", num_cpus=None if address else num_cpus, include_dashboard=False,
                 log_to_driver=False, logging_level=logging.WARNING, runtime_env={"py_modules": modules})
    except (ValueError, ConnectionError, RuntimeError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"--address: cannot start or reach Ray at {address or 'localhost'}: {first}") from None
    return True


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """InputError unless HOST:PORT accepts a TCP connection (ray.init waits minutes on a dead address)."""
    if address == "auto":
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise InputError(f"--address: expected HOST:PORT of a Ray head (e.g. 10.0.0.1:6379), got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise InputError(f"--address: cannot reach Ray at {address}: {exc.strerror or exc}") from None


def make_executor(spec, workers: int, n_agents: int, executor: str = "local", address: str = ""):
    """Local: serial for workers <= 1 or a single agent, else a process pool (workers = 0: one per core).
    Ray: `workers` actors (0: one per CPU of the cluster) on a local Ray or the cluster at `address`."""
    if executor != "ray":
        workers = min(workers or os.cpu_count() or 1, n_agents)
    if (executor == "ray" or workers > 1) and hasattr(spec, "prepare"):
        spec.prepare()  # compiled once here; workers and actors on this machine load it from the cache
    if executor == "ray":
        return _ray_executor(spec, workers, n_agents, address)
    return SerialExecutor(spec) if workers <= 1 else ProcessExecutor(spec, workers)


def _ray_executor(spec, workers: int, n_agents: int, address: str) -> RayExecutor:
    started = start_ray(address, min(workers, n_agents) or None)
    import ray

    cpus = int(ray.cluster_resources().get("CPU", 0))
    actors = min(workers or cpus, n_agents)
    if not 1 <= actors <= cpus:
        if started:
            ray.shutdown()
        raise InputError(f"--workers: {actors} Ray actors need {actors} CPUs; the Ray at "
                         f"{address or 'localhost'} has {cpus}")
    return RayExecutor(spec, actors, shutdown=started)


def check_executor(executor: str, address: str, where: str) -> None:
    """InputError for an unknown executor, or an address without Ray."""
    if executor not in EXECUTORS:
        raise InputError(f"{where}.executor: unknown executor \"{executor}\"{did_you_mean(executor, EXECUTORS)}; "
                         f"expected one of {', '.join(EXECUTORS)}")
    if address and executor != "ray":
        raise InputError(f"{where}.address: only with executor \"ray\"")
