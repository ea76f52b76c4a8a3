"""Planners as policies for `FormationEnv`: a callable from observations to the joint action dict.

    policy = NBSPolicy(env)
    observations, infos = env.reset(seed=0)
    while env.agents:
        actions = policy(observations)
        observations, rewards, terminations, truncations, infos = env.step(actions)

The policy plans for the whole fleet from `env` (its states and last inputs: what a drone's radio would
share) and returns actions for the drones in `env.agents`; overwrite some entries to fly a mixed fleet
(those drones then follow another policy, and the planner sees them where they really are).
"""

from __future__ import annotations

import numpy as np

from nbsdmpc.planners.base import make_planner
from nbsdmpc.sim.env import FormationEnv


class PlannerPolicy:
    """Any registered planner (`nbs`, `decentral`, `central`, ...) driving a FormationEnv."""

    def __init__(self, env: FormationEnv, planner: str = "nbs", **options):
        self.env, self.name, self.options = env, planner, options
        self.planner = None
        self._episode = None

    def __call__(self, observations: dict | None = None) -> dict:
        env = self.env
        if self.planner is None or self._episode is not env.reference:  # env.reset() builds a new reference
            self._start()
        inputs, self.last_info = self.planner.step(env.k, env.x, env.u_prev)
        return {a: inputs[env.agent_index[a]] for a in env.agents}

    def _start(self) -> None:
        self.close()
        self.planner = make_planner(self.name, **self.options)
        self.planner.reset(self.env.scenario, self.env.reference, np.random.default_rng(self.env.scenario.seed))
        self._episode = self.env.reference

    def close(self) -> None:
        if self.planner is not None:
            self.planner.close()
            self.planner = None


class NBSPolicy(PlannerPolicy):
    """NBS-DMPC for every drone of the env."""

    def __init__(self, env: FormationEnv, **options):
        super().__init__(env, "nbs", **options)


class DecentralizedPolicy(PlannerPolicy):
    def __init__(self, env: FormationEnv, **options):
        super().__init__(env, "decentral", **options)


class CentralizedPolicy(PlannerPolicy):
    def __init__(self, env: FormationEnv, **options):
        super().__init__(env, "central", **options)
