"""`nbsdmpc convergence`: how and how fast NBS-DMPC's bargaining converges (issue 7, seed 003).

One closed-loop NBS-DMPC run per configuration, the configurations run in parallel worker processes:
  - scaling: the scenario's own settings at every N of `agents`, once per bargaining rule of `rules`
    (the nash rule and seed 003's);
  - sensitivity: at N = `sensitivity_agents`, one setting at a time changed (sigma, tolerance epsilon,
    P_max, Jacobi / Gauss-Seidel). Without `sensitivity_agents` the scaling runs go first and the
    sensitivity runs use the smallest N whose scaling run had a conflict step (there is nothing to
    bargain, so nothing to vary, elsewhere); the smallest N if none had one. The ablation
    "seed rule with sigma_update = fixed" (relaxed Jacobi without any bargaining rule) runs there too.
From each run's bargaining log it measures the iterations per step, G(U^p) = sum_i Jhat_i^p against p
(monotone or not, and by how much it rises), the Nash log-product of the bargaining players against p,
individual rationality and sigma_i^p; safety comes from the continuous-time checker (`rundir.write`).
For N <= `optimality_max_agents` it solves, at sampled steps with a conflict, the centralized NBS
(`nbsdmpc.planners.nash`) and the centralized MPC (`baselines.centralized`) from the same state, and compares
their Nash products and sum_i J_i with the distributed result: the gap in Nash log-product, whether the
centralized NBS Pareto-dominates the distributed outcome, and per configuration the median and p90 gap.

A "conflict" step is one in which some drone has a positive penalty P_i at the disagreement point;
only there is there anything to bargain about (elsewhere every drone flies its own optimum and the
bargaining stops after one iteration).
"""

from __future__ import annotations

import csv
import hashlib
import io
import multiprocessing as mp
import os
import pickle
import signal
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from nbsdmpc.io import rundir
from nbsdmpc.io.files import atomic_open
from nbsdmpc.ocp.local import OCPShape
from nbsdmpc.ocp.parallel import single_threaded_blas
from nbsdmpc.planners import nash
from nbsdmpc.io.bargaining_log import COLUMNS
from nbsdmpc.planners.base import StepInfo
from nbsdmpc.planners.nbs import NBSDMPC, StepProfiles
from nbsdmpc.problem import scenario as scenario_mod
from nbsdmpc.problem.reference import build as build_reference
from nbsdmpc.sim.checkpoint import Checkpointing, code_fingerprint, tidy
from nbsdmpc.sim.closed_loop import simulate

C = {name: i for i, name in enumerate(COLUMNS)}
SEED_ITERATIONS = (5, 10)  # seed 003: "convergence occurred within 5-10 iterations per time step" (N = 100)
REL_TOL = 1e-9  # rounding tolerance of "non-increasing" (as bargaining_log.summarize)
BARGAIN_REL = 1e-3  # a conflict step is compared when some player gains > this x max |d| at the central NBS


@dataclass(frozen=True)
class Config:
    """One closed-loop run of the study."""

    group: str  # "scaling", "sigma", "tolerance", "max_iterations" or "mode"
    n_agents: int
    sigma: float
    tolerance: float
    max_iterations: int
    mode: str
    bargaining: str = "nash"  # the rule (nbs.RULES)
    sigma_update: str = "normalized"  # the seed rule's sigma update

    @property
    def label(self) -> str:
        update = f"_{self.sigma_update}" if self.bargaining == "seed" and self.sigma_update != "normalized" else ""
        return (f"{self.bargaining}{update}_N{self.n_agents}_sigma{self.sigma:g}_eps{self.tolerance:g}_"
                f"P{self.max_iterations}_{self.mode}")

    @property
    def rule(self) -> str:
        """The bargaining as the report names it."""
        return (self.bargaining + (f" ({self.sigma_update} σ)" if self.bargaining == "seed" else "")
                + (" (schwarz blocks)" if self.mode == "schwarz" else ""))


@dataclass(frozen=True)
class Study:
    """What `nbsdmpc convergence` was asked to do."""

    scenario: str  # a built-in name or a file
    agents: tuple[int, ...]
    sigmas: tuple[float, ...]
    tolerances: tuple[float, ...]
    max_iterations: tuple[int, ...]
    modes: tuple[str, ...]
    steps: int | None  # closed-loop steps per run (None: the scenario's duration)
    sensitivity_agents: int | None  # None: the smallest N of `agents` whose scaling run had a conflict step
    samples: int = 5  # sampled steps for the figures
    optimality_max_agents: int = 10
    optimality_samples: int = 20  # sampled conflict steps compared with the centralized NBS (5 are one draw)
    rules: tuple[str, ...] = ("nash", "seed")  # bargaining rules of the scaling runs
    scaling_modes: tuple[str, ...] = ()  # modes of the scaling runs (empty: the scenario's); schwarz: nash only
    modes_max_agents: int | None = None  # largest N of the scaling runs in the modes after the first (None: all)
    seed: int | None = None
    workers: int = 0  # configurations run at once; 0 = one per core
    checkpoint_every_s: float = 300.0  # each flight saves itself to out/checkpoints/ this often (0: never)
    command: str = ""
    scaled: bool = False  # the show grown with N at constant slot spacing (scenario.scaled_table)

    def load(self, n: int):
        """The study's scenario at N = n (scaled when asked)."""
        return scenario_mod.load(self.scenario, n_agents=n, seed=self.seed, scaled=self.scaled)

    def baseline(self, n: int) -> Config:
        """The scenario's own [planner.nbs] settings (defaults where it has none) at N = n."""
        sc = self.load(n)
        planner = NBSDMPC()
        planner.configure(sc)
        return Config("scaling", n, planner.settings.sigma, planner.bargain.tolerance,
                      planner.bargain.max_iterations, planner.bargain.mode, planner.bargain.bargaining,
                      planner.bargain.sigma_update)

    def scaling_configs(self) -> list[Config]:
        """The scenario's own settings at every N of `agents`, once per rule of `rules` and mode of
        `scaling_modes` (the seed rule has no schwarz mode; the modes after the first up to `modes_max_agents`)."""
        out = []
        for rule in self.rules:
            for i, mode in enumerate(self.scaling_modes or (None,)):
                sizes = [n for n in self.agents if i == 0 or self.modes_max_agents is None or n <= self.modes_max_agents]
                out += [replace(self.baseline(n), bargaining=rule, **({} if mode is None else {"mode": mode}))
                        for n in sizes if not (mode == "schwarz" and rule != "nash")]
        return out

    def primary(self, config: Config) -> bool:
        """Whether `config` is a scaling run of the first rule and mode (the figures' and sensitivity's base)."""
        return (config.group == "scaling" and config.bargaining == self.rules[0]
                and (not self.scaling_modes or config.mode == self.scaling_modes[0]))

    def sensitivity_configs(self, n: int) -> list[Config]:
        """The one-at-a-time sensitivity runs at N = n (the baseline only if no scaling run has it)."""
        base = self.baseline(n)
        out = [] if n in self.agents else [base]
        for group, key, values in (("sigma", "sigma", self.sigmas), ("tolerance", "tolerance", self.tolerances),
                                   ("max_iterations", "max_iterations", self.max_iterations),
                                   ("mode", "mode", self.modes)):
            for value in values:
                if value != getattr(base, key):
                    out.append(replace(base, group=group, **{key: value}))
        out.append(replace(base, group="sigma_update", bargaining="seed", sigma_update="fixed"))
        return out


# ---------------------------------------------------------------- one run (in a worker process)

@dataclass(frozen=True)
class StepRecord:
    """What the optimality comparison needs of one conflict step."""

    k: int
    states: np.ndarray
    u_prev: np.ndarray
    problems: list  # LocalProblem per drone (references, obstacles, limits of the step)
    profiles: StepProfiles
    shape: OCPShape  # the fleet's problem structure (what the joint costs are built on)


@dataclass(frozen=True)
class RecordedInfo(StepInfo):
    """A conflict step's StepInfo with its StepRecord: kept with the run's steps, so a run resumed from its
    checkpoint still holds the records of the steps flown before the stop."""

    record: StepRecord | None = None


def records(result) -> list[StepRecord]:
    """The conflict steps a RecordingNBS run recorded, in order."""
    return [i.record for i in result.infos if getattr(i, "record", None) is not None]


class RecordingNBS(NBSDMPC):
    """NBS-DMPC that records the joint profiles of its conflict steps in their StepInfo (`records`)."""

    def __init__(self, record: bool, **overrides):
        super().__init__(**overrides)
        self.record = record

    def step(self, k, states, u_prev):
        inputs, info = super().step(k, states, u_prev)
        log = info.log
        conflict = np.any(log[log[:, C["iteration"]] == 0, C["P"]] > 1e-9)
        if self.record and conflict:
            fleet, last = self.fleet, self.last_step
            sigma_inv = np.full(fleet.n, 1 / self.settings.sigma)
            positions = np.array([s.positions for s in last.final])
            problems = fleet.problems(k, states, u_prev, positions, last.neighbors, sigma_inv, False)
            record = StepRecord(k, states.copy(), u_prev.copy(), problems, last, fleet.shape)
            info = RecordedInfo(**vars(info), record=record)
        return inputs, info


@dataclass(frozen=True)
class RunOutput:
    """Everything one configuration measured (picklable, returned to the parent)."""

    config: Config
    steps: list[dict]  # one row per control step
    iterations: list[dict]  # one row per (sampled step, p)
    sigmas: list[dict]  # one row per (sampled step, player, p)
    optimality: list[dict]  # one row per sampled conflict step (N <= optimality_max_agents)
    summary: dict
    wall_s: float


def run_config(study: Study, config: Config, out: Path) -> RunOutput:
    """One closed-loop run (its run directory goes to out/runs/<label>/) and what it measured; the flight
    keeps a checkpoint in out/checkpoints/ every `checkpoint_every_s` seconds and resumes one it finds."""
    start = time.perf_counter()
    sc = study.load(config.n_agents)
    record = config.group == "scaling" and config.n_agents <= study.optimality_max_agents
    planner = RecordingNBS(record, sigma=config.sigma, tolerance=config.tolerance,
                           max_iterations=config.max_iterations, mode=config.mode, bargaining=config.bargaining,
                           sigma_update=config.sigma_update, workers=1)
    keep = (Checkpointing(checkpoints(out) / f"{config.label}.pkl", study.checkpoint_every_s)
            if study.checkpoint_every_s > 0 else None)
    result = simulate(sc, planner, n_steps=study.steps, progress=False, checkpoint=keep)
    if not result.complete:  # a stop asked in this process: nothing of the flight is reported, its checkpoint resumes it
        raise RuntimeError(f"{config.label}: stopped at step {len(result.infos)} of {study.steps}")
    planner.configure(sc)  # its settings (a resumed flight stepped the checkpoint's copy, not this one)
    values, _ = rundir.write(result, out / "runs" / config.label)
    log = np.vstack([i.log for i in result.infos])
    times = np.array([i.compute_time_s for i in result.infos])
    steps = step_rows(log, times, config, planner.bargain.gain_floor)
    sampled = sample_steps(steps, study.samples)
    recorded = records(result)
    optimality = (compare_optimality(sc, recorded, 1 / planner.settings.sigma, study.optimality_samples,
                                     config.label) if recorded else [])
    summary = summarize(steps, values, config, len(result.infos), optimality,
                        sigma_floor_share(log, planner.bargain.sigma_min))
    return RunOutput(config, steps, iteration_rows(log, sampled, config), sigma_rows(log, sampled, config),
                     optimality, summary, result.earlier_wall_s + time.perf_counter() - start)


def checkpoints(out: Path) -> Path:
    """Where a study keeps its runs' checkpoints and its finished runs' outputs until the report is written."""
    return Path(out) / "checkpoints"


def _step_series(log: np.ndarray, k: int) -> np.ndarray:
    """The log rows of step k as a (iteration p, agent, column) array."""
    rows = log[log[:, C["step"]] == k]
    rows = rows[np.lexsort((rows[:, C["agent"]], rows[:, C["iteration"]]))]
    n = int(rows[:, C["agent"]].max()) + 1
    return rows.reshape(-1, n, len(COLUMNS))


def step_rows(log: np.ndarray, times: np.ndarray, config: Config, gain_floor: float = 1e-3) -> list[dict]:
    """Per control step: iterations, conflict, G trajectory figures, Nash product and rationality, and how much
    the last iteration still moved the players' costs (max |Jhat^P - Jhat^(P-1)| over the gain, floored as
    the nash rule's weights: a fixed-point residual in cost)."""
    out = []
    for k in np.unique(log[:, C["step"]]).astype(int):
        grid = _step_series(log, k)  # (p, agent, column)
        G = grid[:, 0, C["G"]]
        rise = np.diff(G)
        allowed = REL_TOL * np.maximum(1.0, np.abs(G[:-1]))
        bad = rise > allowed
        # a rise splits into the sigma part sum_i P_i^(p-1) (1/sigma_i^p - 1/sigma_i^(p-1)) (the same plans
        # weighed harder) and the plans part (new plans at the new sigma)
        sigma_part = (grid[:-1, :, C["P"]] * (1 / grid[1:, :, C["sigma"]] - 1 / grid[:-1, :, C["sigma"]])).sum(axis=1)
        plans_part = rise - sigma_part
        d, jhat, P0 = grid[0, :, C["d"]], grid[-1, :, C["Jhat"]], grid[0, :, C["P"]]
        B = P0 > 1e-9
        rational = jhat <= d + REL_TOL * np.maximum(1.0, np.abs(d))
        last = (np.abs(grid[-1, :, C["Jhat"]] - grid[-2, :, C["Jhat"]])
                / np.maximum(np.abs(d - grid[-2, :, C["Jhat"]]), gain_floor * np.maximum(1.0, np.abs(d))))
        out.append({
            "config": config.label, "step": k, "iterations": int(grid.shape[0] - 1),
            "conflict": bool(B.any()), "players": int(B.sum()),
            "G_0": float(G[0]), "G_final": float(G[-1]), "G_min": float(G.min()),
            "monotone": bool(not bad.any()), "G_increases": int(bad.sum()),
            "G_rises_from_plans": int((bad & (plans_part > allowed)).sum()),
            "G_rise_sigma_part": float(sigma_part[bad].sum()), "G_rise_plans_part": float(plans_part[bad].sum()),
            "G_max_increase": float(rise.max()) if len(rise) else 0.0,
            "G_max_increase_rel": float((rise / np.maximum(1.0, np.abs(G[:-1]))).max()) if len(rise) else 0.0,
            "rational_share": float(rational.mean()),
            "players_rational_share": float(rational[B].mean()) if B.any() else float("nan"),
            "nash_players_final": _nash(d, jhat, B),
            "last_change_rel": float(last[B].max()) if B.any() and grid.shape[0] > 1 else 0.0,
            "compute_time_s": float(times[k]) if k < len(times) else float("nan"),
        })
    return out


def _nash(d: np.ndarray, jhat: np.ndarray, B: np.ndarray) -> float:
    """sum over the players of log max(d_i - Jhat_i, 1e-3) (the planner's gain floor), nan without players."""
    if not B.any():
        return float("nan")
    return float(np.log(np.maximum(d[B] - jhat[B], 1e-3)).sum())


def sigma_floor_share(log: np.ndarray, sigma_min: float) -> float:
    """Share of the drone-iterations p >= 1 whose sigma_i sits at its floor sigma_min (the seed rule's collapse)."""
    rows = log[log[:, C["iteration"]] >= 1]
    return float(np.mean(rows[:, C["sigma"]] <= sigma_min * (1 + 1e-9))) if len(rows) else float("nan")


def sample_steps(steps: list[dict], samples: int) -> list[int]:
    """Up to `samples` conflict steps, evenly spread (every step if none had a conflict)."""
    pool = [r["step"] for r in steps if r["conflict"]] or [r["step"] for r in steps]
    if len(pool) <= samples:
        return pool
    return [pool[int(i)] for i in np.linspace(0, len(pool) - 1, samples).round()]


def iteration_rows(log: np.ndarray, sampled: list[int], config: Config) -> list[dict]:
    out = []
    for k in sampled:
        grid = _step_series(log, k)
        B = grid[0, :, C["P"]] > 1e-9
        d = grid[0, :, C["d"]]
        for p in range(grid.shape[0]):
            jhat = grid[p, :, C["Jhat"]]
            out.append({"config": config.label, "step": k, "iteration": p, "G": float(grid[p, 0, C["G"]]),
                        "nash_players": _nash(d, jhat, B), "players": int(B.sum()),
                        "rational_share": float(np.mean(jhat <= d + REL_TOL * np.maximum(1.0, np.abs(d))))})
    return out


def sigma_rows(log: np.ndarray, sampled: list[int], config: Config) -> list[dict]:
    out = []
    for k in sampled:
        grid = _step_series(log, k)
        B = np.flatnonzero(grid[0, :, C["P"]] > 1e-9)
        for i in (B if len(B) else [0]):
            for p in range(grid.shape[0]):
                out.append({"config": config.label, "step": k, "agent": int(i), "iteration": p,
                            "sigma": float(grid[p, i, C["sigma"]]), "gain": float(grid[p, i, C["gain"]])})
    return out


def compare_optimality(sc, recorded: list[StepRecord], sigma_inv: float, samples: int, label: str) -> list[dict]:
    """At sampled conflict steps: the distributed result against the centralized NBS and centralized MPC."""
    from nbsdmpc.planners.base import planner_class
    CentralizedMPC = planner_class("central")  # by name: the core does not import baselines
    model = sc.make_model()
    reference = build_reference(sc)
    picks = [recorded[int(i)] for i in np.unique(np.linspace(0, len(recorded) - 1, min(samples, len(recorded))).round())]
    out = []
    for rec in picks:
        prof = rec.profiles
        costs = nash.JointCosts(model, rec.shape, rec.problems, prof.neighbors)
        Jd, Pd = costs(np.array([s.states for s in prof.disagreement]), np.array([s.inputs for s in prof.disagreement]))
        d = Jd + sigma_inv * Pd
        fs, fi = np.array([s.states for s in prof.final]), np.array([s.inputs for s in prof.final])
        Jf, Pf = costs(fs, fi)
        jhat_f = Jf + sigma_inv * Pf
        B = nash.players(Pd)
        central = nash.solve(costs, d, sigma_inv, B, fs, fi)
        mpc = CentralizedMPC()
        mpc.reset(sc, reference, np.random.default_rng(sc.seed))
        t0 = time.perf_counter()
        _, mpc_info = mpc.step(rec.k, rec.states, rec.u_prev)
        mpc_s = time.perf_counter() - t0
        ms = np.array([_rollout(model, x, u) for x, u in zip(rec.states, mpc.plans.inputs)])
        Jm, Pm = costs(ms, mpc.plans.inputs)
        gap = central.log_product - nash.log_product(d, jhat_f, B)
        out.append({
            "config": label, "step": rec.k, "players": len(B), "central_nbs_success": central.success,
            "gap": gap if np.isfinite(central.log_product) else float("nan"),
            "bargain": bool(len(B) and np.max(d[B] - central.Jhat[B]) > BARGAIN_REL * np.max(np.abs(d[B]))),
            "dominated": dominated(central.Jhat[B], jhat_f[B]),
            "central_nbs_status": central.status, "central_nbs_time_s": central.solve_time_s,
            "log_nash_distributed": nash.log_product(d, jhat_f, B),
            "log_nash_central_nbs": central.log_product,
            "log_nash_central_mpc": nash.log_product(d, Jm + sigma_inv * Pm, B),
            "players_gaining_distributed": int(np.sum(d[B] - jhat_f[B] > 0)),
            "central_nbs_max_excess": float(np.max(central.Jhat - d)),
            "sum_J_disagreement": float(Jd.sum()), "sum_J_distributed": float(Jf.sum()),
            "sum_J_central_nbs": float(central.J.sum()), "sum_J_central_mpc": float(Jm.sum()),
            "sum_P_distributed": float(Pf.sum()), "sum_P_central_nbs": float(central.P.sum()),
            "sum_P_central_mpc": float(Pm.sum()), "central_mpc_success": mpc_info.failed_solves == 0,
            "central_mpc_time_s": mpc_s,
        })
    return out


def dominated(central: np.ndarray, distributed: np.ndarray) -> bool:
    """Whether the centralized NBS Pareto-dominates the distributed outcome: no player worse off, one better
    (both to 1e-6 relative)."""
    tol = 1e-6 * np.maximum(1.0, np.abs(distributed))
    return bool(len(central) and np.all(central <= distributed + tol) and np.any(central < distributed - tol))


def _rollout(model, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    states = [np.asarray(x0, float)]
    for u in inputs:
        states.append(model.step(states[-1][None], u[None])[0])
    return np.vstack(states)


def summarize(steps: list[dict], values: dict, config: Config, n_steps: int, optimality: list[dict] = (),
              sigma_floor: float = float("nan")) -> dict:
    """The figures of one configuration for the report's tables."""
    it = np.array([r["iterations"] for r in steps])
    conflict = np.array([r["conflict"] for r in steps])
    mono = np.array([r["monotone"] for r in steps])
    inc = np.array([r["G_max_increase"] for r in steps])
    rel = np.array([r["G_max_increase_rel"] for r in steps])
    ir = np.array([r["rational_share"] for r in steps])
    pir = np.array([r["players_rational_share"] for r in steps])

    def share(x, mask=None):
        x = x if mask is None else x[mask]
        return float(np.mean(x)) if len(x) else float("nan")

    return {
        **asdict(config), "label": config.label, "steps": n_steps, "conflict_steps": int(conflict.sum()),
        "player_steps": int(sum(r["players"] for r in steps)),
        "iterations_mean": share(it), "iterations_median": float(np.median(it)), "iterations_max": int(it.max()),
        "iterations_mean_conflict": share(it, conflict),
        "iterations_median_conflict": float(np.median(it[conflict])) if conflict.any() else float("nan"),
        "at_cap_share_conflict": share(it == config.max_iterations, conflict),
        "monotone_share": share(mono), "monotone_share_conflict": share(mono, conflict),
        "violating_steps": int((~mono).sum()), "G_rises": int(sum(r["G_increases"] for r in steps)),
        "G_rises_from_plans": int(sum(r["G_rises_from_plans"] for r in steps)),
        "G_rise_sigma_part": float(sum(r["G_rise_sigma_part"] for r in steps)),
        "G_rise_plans_part": float(sum(r["G_rise_plans_part"] for r in steps)),
        "max_increase": float(inc.max()) if len(inc) else 0.0,
        "max_increase_rel": float(rel.max()) if len(rel) else 0.0,
        "median_increase_rel_violations": float(np.median(rel[~mono])) if (~mono).any() else float("nan"),
        "rational_share": share(ir), "players_rational_share": float(np.nanmean(pir)) if conflict.any() else float("nan"),
        "sigma_floor_share": sigma_floor, "ir_fallbacks": values.get("ir_fallbacks", 0),
        "last_change_rel_median_conflict": float(np.median([r["last_change_rel"] for r in steps if r["conflict"]]))
        if conflict.any() else float("nan"),
        **optimality_figures(optimality),
        "compute_time_per_step_s": values["compute_time_per_step_s"],
        "min_separation_m": values["min_separation_m"], "collision_rate_pct": values["collision_rate_pct"],
        "safety_violations": values["safety_violations"], "tracking_error_m": values["tracking_error_m"],
        "control_effort_mean": values["control_effort_mean"], "solver_failures": values["solver_failures"],
    }


def optimality_figures(optimality: list[dict]) -> dict:
    """Median and p90 Nash log-product gap to the centralized NBS over the compared steps with something to
    bargain for (inf where a player did not gain), and the share the centralized NBS Pareto-dominates."""
    rows = [o for o in optimality if o["bargain"] and o["central_nbs_success"]]
    gaps = np.array([o["gap"] for o in rows], float)
    return {"nbs_steps_compared": len(rows),
            "nbs_gap_median": float(np.median(gaps)) if len(rows) else float("nan"),
            "nbs_gap_p90": float(np.percentile(gaps, 90, method="higher")) if len(rows) else float("nan"),
            "nbs_dominated_share": float(np.mean([o["dominated"] for o in rows])) if rows else float("nan")}


# ---------------------------------------------------------------- the study (parent process)

def pick_sensitivity_agents(summaries: list[dict]) -> tuple[int, str]:
    """The smallest N whose scaling run had a conflict step (else the smallest N), and why, for the report."""
    by_n = sorted(summaries, key=lambda s: s["n_agents"])
    with_conflict = [s for s in by_n if s["conflict_steps"] > 0]
    if with_conflict:
        s = with_conflict[0]
        return s["n_agents"], (f"N = {s['n_agents']}: the smallest N of --agents whose scaling run had a conflict "
                                f"step ({s['conflict_steps']} of {s['steps']}), chosen after the scaling runs")
    n = by_n[0]["n_agents"]
    return n, (f"N = {n}: no scaling run had a conflict step, so the smallest N; σ, ε, P_max and the mode "
               "cannot change the bargaining there")


def run(study: Study, out: Path, progress: bool | None = None) -> dict:
    """Run every configuration in parallel processes; write the CSVs, figures and convergence.md.

    Two phases of one pool: the scaling runs (and, with an explicit `sensitivity_agents`, the sensitivity
    runs), then, without one, the sensitivity runs at the N that `pick_sensitivity_agents` chooses. A study
    started again after a stop takes the runs it had finished from out/checkpoints/ and resumes the flights
    it was in from their checkpoints; the directory goes once the report is written.
    """
    out = Path(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    started, t0 = time.strftime("%Y-%m-%d %H:%M:%S %Z"), time.perf_counter()
    workers = study.workers or os.cpu_count() or 1
    show = sys.stderr.isatty() if progress is None else progress
    first = study.scaling_configs()
    if study.sensitivity_agents is not None:
        first += study.sensitivity_configs(study.sensitivity_agents)
        why = f"N = {study.sensitivity_agents}, as passed in `sensitivity_agents` (--sensitivity-agents)"
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    # a Pool, not a ProcessPoolExecutor: leaving the block (also on Ctrl-C / SIGTERM) terminates the workers
    with ctx.Pool(workers, initializer=_ignore_signals) as pool, \
            tqdm(total=len(first), desc="convergence", unit="run", disable=not show) as bar:
        kept = set()
        results = _run_all(pool, study, first, out, bar, kept)
        configs = first
        if study.sensitivity_agents is None:
            n, why = pick_sensitivity_agents([results[c].summary for c in first])
            study = replace(study, sensitivity_agents=n)
            second = study.sensitivity_configs(n)
            bar.total += len(second)
            bar.refresh()
            results |= _run_all(pool, study, second, out, bar, kept)
            configs = first + second
    runs = [results[c] for c in configs]
    wall = time.perf_counter() - t0
    write_tables(runs, out)
    figures = make_figures(runs, study, out)
    text = markdown(study, runs, figures, started, wall, why, len(kept))
    with atomic_open(out / "convergence.md") as fh:
        fh.write(text)
    for config in configs:
        (checkpoints(out) / f"{config.label}.done.pkl").unlink(missing_ok=True)
    tidy(checkpoints(out))
    return {"wall_s": wall, "runs": [r.summary for r in runs]}


def _ignore_signals() -> None:
    """Workers leave SIGINT / SIGTERM to the parent, which terminates them. Several run at once: one BLAS
    thread each (parallel.single_threaded_blas)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    single_threaded_blas()


def _run_all(pool, study: Study, configs: list[Config], out: Path, bar, kept: set) -> dict[Config, RunOutput]:
    """Run configs in the pool, the longest (largest N) first; those an earlier start finished go to `kept`."""
    results = {}
    order = sorted(configs, key=lambda c: -c.n_agents)
    for config, output, earlier in pool.imap_unordered(_run_one, [(study, c, out) for c in order]):
        results[config] = output
        if earlier:
            kept.add(config)
        bar.update()
    return results


def _run_one(job: tuple) -> tuple[Config, RunOutput, bool]:
    """A configuration's output: the one an earlier start of the same study finished (True), or flown now
    (and kept for a later start until the report is written, unless checkpoints are off)."""
    study, config, out = job
    if study.checkpoint_every_s <= 0:
        return config, run_config(study, config, out), False
    path, key = checkpoints(out) / f"{config.label}.done.pkl", _finished_key(study, config)
    kept = _finished(path, key)
    if kept is not None:
        return config, kept, True
    output = run_config(study, config, out)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as fh:
        pickle.dump({"key": key, "output": output}, fh)
    return config, output, False


def _finished_key(study: Study, config: Config) -> str:
    """What a finished run's output depends on: the code, the scenario and steps, and the configuration."""
    what = (code_fingerprint(), study.scenario, study.seed, study.scaled, study.steps, study.samples,
            study.optimality_max_agents, study.optimality_samples, config)
    return hashlib.sha256(pickle.dumps(what)).hexdigest()


def _finished(path: Path, key: str) -> RunOutput | None:
    """The output kept at `path` for `key`, or None (none, unreadable, or of other code or settings)."""
    try:
        saved = pickle.loads(path.read_bytes())
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, TypeError):
        return None
    return saved["output"] if isinstance(saved, dict) and saved.get("key") == key else None


def _csv_text(rows: list[dict]) -> str:
    if not rows:
        return ""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def write_tables(runs: list[RunOutput], out: Path) -> None:
    """steps.csv, iterations.csv, sigma.csv, optimality.csv, summary.csv and summary.json."""
    tables = {
        "steps.csv": [r for run in runs for r in run.steps],
        "iterations.csv": [r for run in runs for r in run.iterations],
        "sigma.csv": [r for run in runs for r in run.sigmas],
        "optimality.csv": [r for run in runs for r in run.optimality],
        "summary.csv": [{**run.summary, "wall_s": run.wall_s} for run in runs],
    }
    for name, rows in tables.items():
        with atomic_open(out / name) as fh:
            fh.write(_csv_text(rows))
    rundir.write_json(out / "summary.json", [{**run.summary, "wall_s": run.wall_s} for run in runs])


def make_figures(runs: list[RunOutput], study: Study, out: Path) -> dict[str, str]:
    """The PNG figures; returns name -> file."""
    from nbsdmpc.viz import convergence_plots as plots
    scaling = [r for r in runs if study.primary(r.config) and r.config.n_agents in study.agents]
    sens = sensitivity_runs(runs, study)
    made = {
        "iterations_histogram": plots.iterations_histogram({r.config.n_agents: r.steps for r in scaling},
                                                           out / "iterations_histogram.png"),
        "iterations_vs_n": plots.iterations_vs_n([r.summary for r in scaling], out / "iterations_vs_n.png"),
        "g_vs_iteration": plots.per_iteration([x for r in scaling for x in r.iterations], "G",
                                              "G(U^p) / G(U^0)", out / "g_vs_iteration.png", relative=True),
        "nash_vs_iteration": plots.per_iteration([x for r in scaling for x in r.iterations], "nash_players",
                                                 "Σ_B log max(d_i − Ĵ_i^p, 1e-3)", out / "nash_vs_iteration.png"),
        "sigma": plots.sigma_trajectories([x for r in scaling for x in r.sigmas], out / "sigma.png"),
        "sensitivity": plots.sensitivity([{**r.summary, "setting": setting(r.config, study)} for r in sens],
                                         out / "sensitivity.png"),
    }
    return {k: v.name for k, v in made.items()}


def sensitivity_runs(runs: list[RunOutput], study: Study) -> list[RunOutput]:
    """The baseline at N = sensitivity_agents, then the one-at-a-time changes."""
    n = study.sensitivity_agents
    return ([r for r in runs if study.primary(r.config) and r.config.n_agents == n]
            + [r for r in runs if r.config.group != "scaling"])


def setting(config: Config, study: Study) -> str:
    """What a sensitivity run changed, e.g. "σ = 0.003"."""
    names = {"sigma": ("σ", config.sigma), "tolerance": ("ε", config.tolerance),
             "max_iterations": ("P_max", config.max_iterations), "mode": ("mode", config.mode),
             "sigma_update": ("rule", config.rule)}
    if config.group == "scaling":
        return "baseline"
    name, value = names[config.group]
    return f"{name} = {value:g}" if isinstance(value, float) else f"{name} = {value}"


def _f(value, pattern: str = "{:.3g}") -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "–"
    return pattern.format(value)


def markdown(study: Study, runs: list[RunOutput], figures: dict, started: str, wall: float,
             why: str = "", kept: int = 0) -> str:
    """convergence.md: what was run, then one section per question of issue 7, every number measured."""
    info = rundir.versions()
    scaling = [r for r in runs if r.config.group == "scaling" and r.config.n_agents in study.agents]
    base = scaling[0].config if scaling else runs[0].config
    sc = study.load(base.n_agents)
    lines = [
        f"# Convergence of the NBS-DMPC bargaining: {sc.name}", "",
        "## What was run", "",
        f"- command: `{study.command}`" if study.command else "- command: (library call)",
        f"- scenario `{sc.name}` ({scenario_mod.shown(sc.source)}), model `{sc.model_name}`, seed {sc.seed}, dt = {sc.dt:g} s, "
        f"H = {sc.horizon}, d_safe = {sc.d_safe:g} m"
        + ("; the show grown with N at constant slot spacing (lengths, workspace and leg times x N / the file's count)"
           if study.scaled else ""),
        f"- closed-loop steps per run: {runs[0].summary['steps']} (of {sc.n_steps} in the scenario)",
        f"- baseline NBS settings: σ = {base.sigma:g}, ε = {base.tolerance:g} (relative), "
        f"P_max = {base.max_iterations}, mode {base.mode}; other settings from [planner.nbs] "
        f"{sc.planner_settings('nbs') or '(defaults)'}",
        f"- {len(runs)} runs, {min(study.workers or os.cpu_count() or 1, len(runs))} at a time in worker "
        f"processes (each run serial inside), wall time {wall / 60:.1f} min; started {started}"
        + (f"; {kept} of them finished by earlier, stopped starts of the same study (checkpoints/)" if kept else ""),
        f"- sensitivity runs at {why or f'N = {study.sensitivity_agents}'}",
        f"- machine: {info['platform']}, {info['cpu_count']} cores, shared with other jobs: compute times "
        "are indicative only; versions: nbsdmpc {nbsdmpc}, CasADi {casadi}, NumPy {numpy}".format(**info),
        "- run directories (trajectory.csv, bargaining.csv, safety.json) are in `runs/<config>/`; "
        "`nbsdmpc check runs/<config>` re-checks safety",
        "- a *conflict step* has a drone with a positive penalty P_i at the disagreement point; its "
        "*players* B are those drones. Without a conflict every drone flies its own optimum and the "
        "bargaining stops after p = 1 (nothing changed).", "",
    ]
    lines += _section_reading(scaling, sensitivity_runs(runs, study), study)
    lines += _section_bargain(scaling, study)
    lines += _section_interaction(scaling)
    lines += _section_iterations(scaling, figures)
    lines += _section_monotone(scaling, figures)
    lines += _section_nash(scaling, figures)
    lines += _section_optimality(scaling, study)
    lines += _section_sensitivity(sensitivity_runs(runs, study), study, figures, why)
    return "\n".join(lines) + "\n"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return (["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            + ["| " + " | ".join(r) + " |" for r in rows] + [""])


def _section_bargain(scaling: list[RunOutput], study: Study) -> list[str]:
    """The bargaining measured as bargaining: distance to the centralized NBS, dominance, rationality, σ."""
    rows = [[r.config.rule, str(r.config.n_agents), str(s["conflict_steps"]), str(s["nbs_steps_compared"]),
             _f(s["nbs_gap_median"], "{:.3f}"), _f(s["nbs_gap_p90"], "{:.3f}"),
             _f(100 * s["nbs_dominated_share"], "{:.0f} %"), _f(100 * s["players_rational_share"], "{:.1f} %"),
             str(s["ir_fallbacks"]), _f(100 * s["sigma_floor_share"], "{:.1f} %"),
             _f(s["iterations_median_conflict"], "{:g}"), _f(s["last_change_rel_median_conflict"], "{:.2g}")]
            for r in scaling for s in [r.summary]]
    return ["## The bargaining against the centralized NBS", "",
            "Per run: Nash log-product gap = log NP(centralized NBS) − log NP(distributed) at up to "
            f"{study.optimality_samples} sampled conflict steps (N ≤ {study.optimality_max_agents}) where some "
            "player can gain more than "
            f"{BARGAIN_REL:g} of its disagreement cost (0: the outcome is the NBS; 0.1: its product is 90 % of the "
            "NBS's; ∞: a player did not gain); dominated = the centralized NBS leaves no player worse off and "
            "one better; IR = players with Ĵ_i ≤ d_i at the end (conflict steps); fallbacks = drone-steps that "
            "flew their disagreement plan to stay individually rational (nash rule); σ at floor = "
            "drone-iterations p ≥ 1 at σ_min; last change = median over conflict steps of the players' largest "
            "|Ĵ^P − Ĵ^(P−1)| relative to their gain, how far from a fixed point the bargaining stopped.", ""] + _table(
        ["rule", "N", "conflict steps", "compared", "gap median", "gap p90", "dominated", "IR (players)",
         "fallbacks", "σ at floor", "iterations median (conflict)", "last change"], rows)


def _section_interaction(scaling: list[RunOutput]) -> list[str]:
    rows = [[r.config.rule, str(r.config.n_agents), str(s["steps"]), str(s["conflict_steps"]),
             _f(100 * s["conflict_steps"] / max(s["steps"], 1), "{:.1f} %"), str(s["player_steps"])]
            for r in scaling for s in [r.summary]]
    return ["## How often the drones interact", ""] + _table(
        ["rule", "N", "steps", "conflict steps", "share", "player-steps (Σ |B|)"], rows)


def _section_iterations(scaling: list[RunOutput], figures: dict) -> list[str]:
    rows = [[r.config.rule, str(r.config.n_agents), _f(s["iterations_mean"], "{:.2f}"), _f(s["iterations_median"], "{:g}"),
             str(s["iterations_max"]), _f(s["iterations_mean_conflict"], "{:.2f}"),
             _f(s["iterations_median_conflict"], "{:g}"), _f(100 * s["at_cap_share_conflict"], "{:.1f} %"),
             _f(s["compute_time_per_step_s"], "{:.3f}")]
            for r in scaling for s in [r.summary]]
    lines = ["## Iterations to converge per control step", "",
             "Seed 003: 5–10 iterations per step for 100 drones. Converged means max_i |Ĵ_i^p − Ĵ_i^(p−1)| ≤ ε "
             "max(1, |Ĵ_i^(p−1)|); a step that reaches P_max stops there unconverged (or converged at P_max).", ""]
    lines += _table(["rule", "N", "mean", "median", "max", "mean (conflict)", "median (conflict)",
                     "at P_max (conflict)", "s / step"], rows)
    lines += [f"![iterations]({figures['iterations_histogram']})", "",
              f"![iterations vs N]({figures['iterations_vs_n']})", ""]
    return lines


def _section_monotone(scaling: list[RunOutput], figures: dict) -> list[str]:
    rows = [[r.config.rule, str(r.config.n_agents), _f(100 * s["monotone_share"], "{:.1f} %"),
             _f(100 * s["monotone_share_conflict"], "{:.1f} %"), str(s["violating_steps"]),
             _f(s["max_increase"], "{:.4g}"), _f(100 * s["max_increase_rel"], "{:.3g} %"),
             _f(100 * s["median_increase_rel_violations"], "{:.3g} %"), str(s["G_rises"]),
             str(s["G_rises_from_plans"]), _f(s["G_rise_sigma_part"], "{:.4g}"), _f(s["G_rise_plans_part"], "{:.4g}")]
            for r in scaling for s in [r.summary]]
    lines = ["## Is G(U^p) = Σ_i Ĵ_i^p monotonically non-increasing?", "",
             "Seed 003 claims G(U^(p+1)) ≤ G(U^p) − η Σ_i ‖u_i^(p+1) − u_i^p‖² (Lyapunov argument). Measured "
             "over iterations 0..last of every step, with a rounding tolerance of 1e-9 relative; an increase "
             "is any rise of G from one iteration to the next, its relative size is against max(1, G^(p−1)).", ""]
    lines += _table(["rule", "N", "monotone (all steps)", "monotone (conflict steps)", "steps with an increase",
                     "largest increase", "largest increase (relative)", "median relative increase (violating)",
                     "rises (iterations)", "rises not explained by σ alone", "Σ rise from σ", "Σ rise from plans"],
                    rows)
    lines += ["A rise G^p − G^(p−1) splits into a σ part Σ_i P_i^(p−1) (1/σ_i^p − 1/σ_i^(p−1)) ≥ 0 (the same plans "
              "weighed by the smaller σ) and a plans part (the new plans at the new σ); a rise is 'not explained "
              "by σ alone' when its plans part is positive.", ""]
    lines += [f"![G vs p]({figures['g_vs_iteration']})", "", "G(U^p)/G(U^0) at sampled conflict steps.", ""]
    return lines


def _section_nash(scaling: list[RunOutput], figures: dict) -> list[str]:
    rows = [[r.config.rule, str(r.config.n_agents), _f(100 * s["rational_share"], "{:.2f} %"),
             _f(100 * s["players_rational_share"], "{:.2f} %")] for r in scaling for s in [r.summary]]
    lines = ["## Nash log-product, individual rationality, σ_i", "",
             "Individual rationality: the final Ĵ_i ≤ d_i (up to 1e-9 relative), over all drone-steps and over "
             "the players of conflict steps (mean of per-step shares).", ""]
    lines += _table(["rule", "N", "Ĵ_i ≤ d_i (all drone-steps)", "Ĵ_i ≤ d_i (players, conflict steps)"], rows)
    lines += [f"![Nash product]({figures['nash_vs_iteration']})", "",
              "Nash log-product of the players Σ_{i∈B} log max(d_i − Ĵ_i^p, 1e-3) (the planner's gain floor) "
              "at the sampled steps; at p = 0 every gain is zero.", "",
              f"![sigma]({figures['sigma']})", "", "σ_i^p of the players at the sampled steps.", ""]
    return lines


def _section_optimality(scaling: list[RunOutput], study: Study) -> list[str]:
    lines = ["## Optimality against the centralized NBS and centralized MPC", "",
             "At sampled conflict steps of the runs with N ≤ "
             f"{study.optimality_max_agents}: from the same closed-loop state, (a) the centralized NBS "
             "max Σ_{i∈B} log(d_i − Ĵ_i) over all drones' inputs (one Ipopt NLP, `nbsdmpc/planners/nash.py`: same "
             "dynamics, limits, neighbour sets, penalties and σ; drones outside B may not lose), and (b) "
             "the centralized MPC of `baselines/centralized.py` (hard collision constraints at d_safe·1.05, "
             "cold start). All costs are evaluated by one joint function (neighbours from the profile, no "
             "right-hand shift), so d and Ĵ differ slightly from the planner's log. Nash gap = "
             "log NP(central NBS) − log NP(distributed) (0: the distributed result is the NBS); Pareto gap = "
             "(Σ J_i distributed − Σ J_i centralized MPC) / Σ J_i centralized MPC.", ""]
    rows = [(f"{r.config.rule}, N = {r.config.n_agents}", o) for r in scaling for o in r.optimality]
    if not rows:
        return lines + [_no_optimality(scaling, study), ""]
    table = []
    for n, o in rows:
        gap = o["log_nash_central_nbs"] - o["log_nash_distributed"]
        pareto = _pareto(o)
        table.append([str(n), str(o["step"]), str(o["players"]), f"{o['players_gaining_distributed']}/{o['players']}",
                      _f(o["log_nash_distributed"], "{:.3f}"), _f(o["log_nash_central_nbs"], "{:.3f}"),
                      _f(gap, "{:.3f}"), _f(o["log_nash_central_mpc"], "{:.3f}"),
                      _f(o["sum_J_disagreement"], "{:.1f}"), _f(o["sum_J_distributed"], "{:.1f}"),
                      _f(o["sum_J_central_nbs"], "{:.1f}"), _f(o["sum_J_central_mpc"], "{:.1f}"),
                      _f(100 * pareto, "{:+.2f} %"), o["central_nbs_status"],
                      _f(o["central_nbs_time_s"], "{:.2f}")])
    lines += _table(["run", "step", "|B|", "players gaining (distr.)", "log NP distr.", "log NP central NBS",
                     "Nash gap", "log NP central MPC", "Σ J disagr.", "Σ J distr.", "Σ J central NBS",
                     "Σ J central MPC", "Pareto gap", "central NBS status", "central NBS s"], table)
    finite = [o["log_nash_central_nbs"] - o["log_nash_distributed"] for _, o in rows
              if np.isfinite(o["log_nash_central_nbs"]) and np.isfinite(o["log_nash_distributed"])]
    paretos = [_pareto(o) for _, o in rows]
    lines.append(f"- {len(rows)} sampled steps; Nash gap finite in {len(finite)} (the distributed product is −∞ "
                 "when a player does not gain)" + (f", median {np.median(finite):.3f}, i.e. the distributed "
                                                    f"Nash product is {np.exp(-np.median(finite)):.3g}× the "
                                                    "centralized NBS's" if finite else "") + ".")
    lines.append(f"- Pareto gap of Σ J_i to centralized MPC: median {100 * np.median(paretos):+.2f} %, range "
                 f"{100 * min(paretos):+.2f} % … {100 * max(paretos):+.2f} % (the MPCs differ in their collision "
                 "model: penalty at d_safe·1.2 against hard constraints at d_safe·1.05).")
    return lines + [""]


def _no_optimality(scaling: list[RunOutput], study: Study) -> str:
    """Why the optimality section is empty, plainly, and where it is measured instead."""
    m = study.optimality_max_agents
    small = [r.summary for r in scaling if r.config.n_agents <= m]
    text = (f"Not measured here. The centralized NBS is one NLP over all drones' inputs and is solved only for "
            f"N ≤ {m}; ")
    if not small:
        text += f"--agents has no N ≤ {m}."
    else:
        text += (f"in the runs with N = {', '.join(str(s['n_agents']) for s in small)} no step had a conflict "
                 "(no drone had a positive collision penalty at the disagreement point; closest approach "
                 f"{', '.join(_f(s['min_separation_m'], '{:.1f}') for s in small)} m), so there was no bargaining "
                 "problem to compare, and the distributed result is every drone's own optimum.")
    if Path(str(study.scenario)).stem != "antipodal_circle":
        text += (" The comparison is measured in `reports/convergence_antipodal_circle/`, where every drone meets "
                 "every other one in the middle already at N = 6 and 10.")
    return text


def _section_sensitivity(sens: list[RunOutput], study: Study, figures: dict, why: str = "") -> list[str]:
    rows = [[setting(r.config, study), str(s["conflict_steps"]), _f(s["iterations_mean_conflict"], "{:.2f}"),
             str(s["iterations_max"]), _f(100 * s["at_cap_share_conflict"], "{:.1f} %"),
             _f(100 * s["monotone_share_conflict"], "{:.1f} %"), _f(100 * s["players_rational_share"], "{:.1f} %"),
             _f(s["tracking_error_m"], "{:.3f}"), _f(s["control_effort_mean"], "{:.2f}"),
             _f(s["min_separation_m"], "{:.2f}"), _f(s["collision_rate_pct"], "{:.1f}"), str(s["safety_violations"]),
             str(s["solver_failures"]), _f(s["compute_time_per_step_s"], "{:.3f}")]
            for r in sens for s in [r.summary]]
    lines = [f"## Sensitivity to σ, ε, P_max and Jacobi / Gauss-Seidel (N = {study.sensitivity_agents})", "",
             (f"Sensitivity runs at {why}. " if why else "")
             + "One setting changed at a time from the baseline. Safety (min separation, collision rate, "
             "violations) from the continuous-time checker on each run's trajectory.", ""]
    lines += _table(["setting", "conflict steps", "mean iterations (conflict)", "max iterations",
                     "at P_max (conflict)", "G monotone (conflict)", "players IR", "tracking error (m)",
                     "control effort", "min separation (m)", "collisions (%)", "violations", "solver failures",
                     "s / step"], rows)
    lines += [f"![sensitivity]({figures['sensitivity']})", ""]
    return lines


def _section_reading(scaling: list[RunOutput], sens: list[RunOutput], study: Study) -> list[str]:
    """A few plain sentences computed from the measured numbers."""
    text = ["## Reading", ""]
    for r in scaling:
        s = r.summary
        line = (f"- {r.config.rule}, N = {s['n_agents']}: {s['conflict_steps']} of {s['steps']} steps had a conflict. ")
        if s["conflict_steps"]:
            line += (f"There the bargaining took {s['iterations_mean_conflict']:.2f} iterations on average "
                     f"(max {s['iterations_max']}, {100 * s['at_cap_share_conflict']:.0f} % stopped at "
                     f"P_max = {s['max_iterations']}; seed 003: 5–10 at N = 100); G was non-increasing in "
                     f"{100 * s['monotone_share_conflict']:.1f} % of them, rose in {s['violating_steps']} steps "
                     f"by up to {100 * s['max_increase_rel']:.3g} % (median rise "
                     f"{_f(100 * s['median_increase_rel_violations'], '{:.3g}')} %); "
                     f"{100 * s['players_rational_share']:.1f} % of the players ended with Ĵ_i ≤ d_i.")
        else:
            line += "Every step converged after one iteration with nothing to bargain; G is constant."
        text.append(line)
    violating = sum(r.summary["violating_steps"] for r in scaling)
    conflicts = sum(r.summary["conflict_steps"] for r in scaling)
    rises = sum(r.summary["G_rises"] for r in scaling)
    from_plans = sum(r.summary["G_rises_from_plans"] for r in scaling)
    sig = sum(r.summary["G_rise_sigma_part"] for r in scaling)
    pl = sum(r.summary["G_rise_plans_part"] for r in scaling)
    if conflicts:
        text.append(f"- Seed 003's monotone decrease of G {'does not hold' if violating else 'held'} in these runs: "
                    f"{violating} of {conflicts} conflict steps show a rise. Of the {rises} rises, {from_plans} "
                    "have a positive plans part (the new joint plans cost more even at the new σ: proposals made "
                    "against each other's previous plans), the others come from σ shrinking alone; over all "
                    f"rises the σ part sums to {sig:.4g} and the plans part to {pl:.4g}.")
    opt = [o for r in scaling for o in r.optimality]
    gaps = [o["log_nash_central_nbs"] - o["log_nash_distributed"] for o in opt
            if np.isfinite(o["log_nash_central_nbs"]) and np.isfinite(o["log_nash_distributed"])]
    if gaps:
        text.append(f"- Against the centralized NBS (N ≤ {study.optimality_max_agents}, {len(opt)} sampled steps): "
                    f"median Nash log-gap {np.median(gaps):.3f} (product ratio {np.exp(-np.median(gaps)):.3g}); "
                    f"Pareto gap of Σ J_i to centralized MPC median "
                    f"{100 * np.median([_pareto(o) for o in opt]):+.2f} %.")
    if len(sens) > 1 and sens[0].summary["conflict_steps"]:
        base = sens[0].summary
        for r in sens[1:]:
            s = r.summary
            text.append(f"- {setting(r.config, study)}: mean iterations (conflict) "
                        f"{_f(s['iterations_mean_conflict'], '{:.2f}')} vs {_f(base['iterations_mean_conflict'], '{:.2f}')}, "
                        f"time per step {s['compute_time_per_step_s']:.3f} vs {base['compute_time_per_step_s']:.3f} s, "
                        f"min separation {_f(s['min_separation_m'], '{:.2f}')} m"
                        f"{', UNSAFE (checker)' if s['collision_rate_pct'] > 0 else ''}.")
    elif len(sens) > 1:
        text.append(f"- Sensitivity at N = {study.sensitivity_agents}: no conflict step, so σ, ε, P_max and the "
                    "mode cannot change the bargaining there (see the table).")
    return text + [""]


def _pareto(o: dict) -> float:
    """(sum J distributed - sum J centralized MPC) / sum J centralized MPC."""
    return (o["sum_J_distributed"] - o["sum_J_central_mpc"]) / max(abs(o["sum_J_central_mpc"]), 1e-12)
