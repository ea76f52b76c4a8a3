"""The drones' physics, written once for `simulate` and the PettingZoo env: the inputs the plant takes, drones
that are out braking, the model's exact step and the scenario's seeded wind."""

from __future__ import annotations

import numpy as np

from nbsdmpc.models import Model
from nbsdmpc.problem.disturbance import WindField, drifted
from nbsdmpc.problem.reference import Reference
from nbsdmpc.problem.scenario import Scenario


def initial_conditions(scenario: Scenario, model: Model, reference: Reference) -> tuple[np.ndarray, np.ndarray]:
    """States at rest at the starts, facing each drone's first destination, and the rest inputs."""
    towards = scenario.starts.copy()
    for leg in reversed(reference.legs):  # the earliest leg target that differs from the start wins
        target = leg.target.at(np.array([leg.arrive]))[0]
        moved = np.linalg.norm(target - scenario.starts, axis=1) > 1e-6
        towards[moved] = target[moved]
    return model.initial_states(scenario.starts, towards), model.rest_inputs(scenario.n_agents)


def plant_inputs(model: Model, x: np.ndarray, u_prev: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, int]:
    """The inputs the plant applies: non-finite rows replaced by braking (counted), the rest clipped."""
    u = np.asarray(u, float)
    bad = ~np.all(np.isfinite(u), axis=1)
    if bad.any():
        u = np.where(bad[:, None], model.brake(x, u_prev), u)
    return np.clip(u, *model.u_bounds), int(bad.sum())


class Plant:
    """One step of the fleet's physics; the wind's gusts are drawn from the scenario's seed, in step order."""

    def __init__(self, scenario: Scenario, model: Model):
        self.model = model
        self.wind = (WindField(scenario.wind, scenario.dt, scenario.n_agents, scenario.seed, model.planar)
                     if scenario.wind is not None else None)

    def step(self, x: np.ndarray, u_prev: np.ndarray, u: np.ndarray,
             braking: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, np.ndarray | None]:
        """The next states from states x under inputs u (the drones `braking` brake instead): the next states,
        the inputs applied, how many rows were not finite, and the wind over the step (None: calm)."""
        u, bad = plant_inputs(self.model, x, u_prev, u)
        if braking.any():
            u[braking] = self.model.brake(x[braking], u_prev[braking])
        x = self.model.step(x, u)
        wind = None
        if self.wind is not None:
            wind = self.wind.next()
            x = drifted(self.model, x, wind)
        return x, u, bad, wind
