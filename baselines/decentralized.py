"""Decentralized MPC (seed 003's baseline): each drone solves its local NLP once per step against its
neighbours' shifted previous plans, with no negotiation. Its joint solution is also NBS-DMPC's
disagreement point."""

from __future__ import annotations

import time

import numpy as np

from nbsdmpc.planners.base import StepInfo
from nbsdmpc.planners.fleet import Fleet, FleetPlanner, LocalSettings
from nbsdmpc.problem.reference import Reference
from nbsdmpc.problem.scenario import Scenario


class DecentralizedMPC(FleetPlanner):
    name = "decentral"
    settings_tables = (LocalSettings,)

    @staticmethod
    def read_settings(table: dict, where: str) -> LocalSettings:
        """The settings of a [planner.decentral] table, checked."""
        return LocalSettings.from_table(table, where)[0]

    def reset(self, scenario: Scenario, reference: Reference, rng: np.random.Generator) -> None:
        table = {**scenario.planner_settings(self.name), **self.overrides}
        settings = self.read_settings(table, f"{scenario.source}: planner.{self.name}")
        self.close()
        self.fleet = Fleet(scenario, reference, settings)
        self.sigma_inv = np.full(scenario.n_agents, 1.0 / settings.sigma)

    def step(self, k: int, states: np.ndarray, u_prev: np.ndarray) -> tuple[np.ndarray, StepInfo]:
        fleet = self.fleet
        start = time.perf_counter()
        predictions, neighbors = fleet.begin_step(k, states)
        problems = fleet.problems(k, states, u_prev, predictions, neighbors, self.sigma_inv, new_step=True)
        solutions = fleet.solve(problems)
        inputs, failures, rejected = fleet.accept(states, solutions)
        elapsed = time.perf_counter() - start
        solve_s = np.array([s.solve_time_s for s in solutions])
        return inputs, StepInfo(elapsed, solve_s, failures, fleet.plans.positions.copy(),
                                failed_solves=failures - rejected, detours=fleet.detouring(k),
                                info_age=fleet.info_age(), infeasible=fleet.slack[0], slack_m=fleet.slack[1],
                                rejected=rejected)
