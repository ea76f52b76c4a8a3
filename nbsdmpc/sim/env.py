"""PettingZoo environment: the drones of a scenario in a standard multi-agent agent loop.

`FormationEnv` is a `ParallelEnv` over any scenario (path, built-in name or Scenario) and its model.

- agents `drone_0 ... drone_{N-1}`; action = the model's input, a float32 Box with the model's bounds
  (float64 actions are taken as they are, so a planner's inputs reproduce `nbsdmpc run` exactly);
- observation (float32 Box, fixed shape): own state (nx), own velocity (3), own reference slot relative
  to the drone (3), the k nearest other drones' relative positions (3k) and velocities (3k) with a presence
  mask (k), the nearest obstacles' relative centres and radii (4 k_obs) with a mask (k_obs);
- reward = -(q ||p_ref - p||^2 + ||u||_R^2) dt (the MPC's stage cost) - collision_penalty if the drone
  came closer than d_safe (ellipsoidal) to another drone or entered an obstacle this step;
- a drone terminates on a collision and on leaving the workspace (each switchable); a terminated drone
  leaves `env.agents` and hovers where it is (it stays in the others' observations and the state);
  every drone is truncated after `max_cycles` steps (default: the scenario's duration);
- the scenario's `[wind]` moves the drones like in `nbsdmpc run` (same seeded gusts; observed velocities are
  ground velocities over the last step), and a drone of `[faults]` dropouts terminates at its dropout time and hovers on as an
  obstacle; with `reassign = true` the others' reference slots (observations, rewards, infos) are re-assigned at
  each dropout as in `nbsdmpc run` (`closed_loop.reassigned`); communication loss concerns what planners tell
  each other, not what the env observes, so the env ignores it;
- episodes are drawn from the seed, as in MPE: `reset(seed=s)` reloads the scenario with seed s (new random
  patterns) and moves every start by a random offset of at most `start_jitter` x d_safe (horizontal for the
  unicycle), capped at half the room the starts leave above d_safe and kept in the workspace, so the starts
  stay valid; `reset()` without a seed draws the next episode of the same stream. `randomize=False` replays
  the scenario exactly (as `nbsdmpc run` flies it);
- infos: `t`, `min_distance` (ellipsoidal, to the nearest other drone), `reference` (3,);
- `state()`: every drone's state and velocity (float32); `render_mode` "human" or "rgb_array".

Module level, following PettingZoo/MPE2: `parallel_env(**kw)`, `env(**kw)` (AEC via parallel_to_aec),
`raw_env`. With no arguments the env flies 4 drones of `antipodal_circle`.
"""

from __future__ import annotations

import functools
from dataclasses import replace
from pathlib import Path

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv
from pettingzoo.utils import parallel_to_aec
from scipy.spatial import cKDTree

from nbsdmpc.errors import InputError
from nbsdmpc.problem import reference as reference_mod
from nbsdmpc.problem import scenario as scenario_mod
from nbsdmpc.problem.scenario import Scenario
from nbsdmpc.sim.closed_loop import reassigned
from nbsdmpc.sim.plant import Plant, initial_conditions

DEFAULT_SCENARIO, DEFAULT_AGENTS = "antipodal_circle", 4
RENDER_MODES = ("human", "rgb_array")


class FormationEnv(ParallelEnv):
    metadata = {"render_modes": list(RENDER_MODES), "name": "nbsdmpc_formation_v0", "is_parallelizable": True,
                "render_fps": 10}

    def __init__(self, scenario: str | Path | Scenario = DEFAULT_SCENARIO, n_agents: int | None = None,
                 seed: int | None = None, max_cycles: int | None = None, k_neighbors: int = 4,
                 k_obstacles: int = 2, collision_penalty: float = 100.0, terminate_on_collision: bool = True,
                 terminate_on_exit: bool = True, render_mode: str | None = None, randomize: bool = True,
                 start_jitter: float = 0.1):
        if scenario == DEFAULT_SCENARIO and n_agents is None:
            n_agents = DEFAULT_AGENTS
        _check_args(n_agents, seed, max_cycles, k_neighbors, k_obstacles, collision_penalty, render_mode)
        _check_kinds(scenario, terminate_on_collision=terminate_on_collision, terminate_on_exit=terminate_on_exit,
                     randomize=randomize)
        if isinstance(start_jitter, bool) or not isinstance(start_jitter, (int, float)) or not 0 <= start_jitter < 1e3:
            raise InputError(f"FormationEnv: start_jitter: expected a number >= 0 (x d_safe), got {start_jitter!r}")
        self._source, self._n_override = scenario, n_agents
        self.randomize, self.start_jitter = randomize, float(start_jitter)
        self.scenario = self._loaded = self._load(seed)
        self._episodes = np.random.default_rng(self.scenario.seed)
        self.model = self.scenario.make_model()
        self.max_cycles = max_cycles if max_cycles is not None else self.scenario.n_steps
        self.k_neighbors = min(k_neighbors, self.scenario.n_agents - 1)
        self.k_obstacles = k_obstacles
        self.collision_penalty = float(collision_penalty)
        self.terminate_on_collision, self.terminate_on_exit = terminate_on_collision, terminate_on_exit
        self.render_mode = render_mode
        self.possible_agents = [f"drone_{i}" for i in range(self.scenario.n_agents)]
        self.agent_index = {a: i for i, a in enumerate(self.possible_agents)}
        lb, ub = self.model.u_bounds
        self._action_space = gymnasium.spaces.Box(lb.astype(np.float32), ub.astype(np.float32), dtype=np.float32)
        size = self.model.nx + 6 + 7 * self.k_neighbors + 5 * self.k_obstacles
        self._observation_space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)
        n = self.scenario.n_agents
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(n * (self.model.nx + 3),), dtype=np.float32)
        self.agents: list[str] = []
        self._figure = None

    # ---- spaces (the same objects on every call)
    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        return self._observation_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        return self._action_space

    # ---- episode
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._loaded = self._load(seed)
            self._episodes = np.random.default_rng(seed)
        self.scenario = self._jittered(self._loaded) if self.randomize else self._loaded
        self.np_random = np.random.default_rng(self.scenario.seed)
        self.reference = reference_mod.build(self.scenario)
        self.x, self.u_prev = initial_conditions(self.scenario, self.model, self.reference)
        self.altitude = self.scenario.starts[:, 2].copy()
        self.k = 0
        self.active = np.ones(self.scenario.n_agents, bool)
        self.plant = Plant(self.scenario, self.model)
        self.wind = np.zeros((self.scenario.n_agents, 3))  # over the last step
        self.agents = list(self.possible_agents)
        self.out, self.hover = np.zeros(self.scenario.n_agents, bool), np.zeros((self.scenario.n_agents, 3))
        self._reassign()
        observations = self._observations()
        return observations, self._infos()

    def _reassign(self) -> None:
        """`[faults] reassign`: the reference after this step's dropouts, as simulate re-assigns it."""
        if self.scenario.faults.reassign and self.scenario.faults.dropouts:
            self.reference, self.out = reassigned(self.scenario, self.model, self.reference, self.k, self.x,
                                                  self.u_prev, self.out, self.hover)

    def step(self, actions: dict):
        u = self.u_prev.copy()  # the drones out of the episode brake (Plant.step)
        for agent, action in actions.items():
            if agent not in self.agent_index:
                raise InputError(f"FormationEnv.step: unknown agent {agent!r}; expected one of env.agents")
            i = self.agent_index[agent]
            if self.active[i]:
                u[i] = np.asarray(action, dtype=float).reshape(self.model.nu)
        for i in np.flatnonzero(self.active):
            if self.possible_agents[i] not in actions:
                raise InputError(f"FormationEnv.step: no action for {self.possible_agents[i]}; expected one for "
                                 "every agent in env.agents")
        previous = self.positions()
        self.x, u, _, wind = self.plant.step(self.x, self.u_prev, u, ~self.active)
        if wind is not None:
            self.wind = wind
        self.u_prev = u
        self.k += 1
        self._reassign()
        ref = self.reference.positions(self.k * self.scenario.dt)[0]
        here = self.positions()
        collided = self._collided(previous, here)
        outside = np.any((here < self.scenario.workspace_min) | (here > self.scenario.workspace_max), axis=1)
        stage = self.scenario.q * np.sum((ref - here) ** 2, axis=1) + np.sum(np.array(self.scenario.r) * u**2, axis=1)
        reward = -stage * self.scenario.dt - self.collision_penalty * collided
        dropped = self.scenario.faults.dropped(self.k * self.scenario.dt, self.scenario.n_agents)
        terminate = (collided & self.terminate_on_collision) | (outside & self.terminate_on_exit) | dropped
        truncate = self.k >= self.max_cycles
        observations = self._observations()
        infos = self._infos()
        live = [a for a in self.agents]
        rewards = {a: float(reward[self.agent_index[a]]) for a in live}
        terminations = {a: bool(terminate[self.agent_index[a]]) for a in live}
        truncations = {a: bool(truncate) for a in live}
        for a in live:
            if terminations[a] or truncations[a]:
                self.active[self.agent_index[a]] = False
        self.agents = [a for a in live if not (terminations[a] or truncations[a])]
        if self.render_mode == "human":
            self.render()
        return ({a: observations[a] for a in live}, rewards, terminations, truncations,
                {a: infos[a] for a in live})

    # ---- views
    def positions(self) -> np.ndarray:
        return self.model.positions(self.x, self.altitude)

    def velocities(self) -> np.ndarray:
        """Ground velocities: the model's plus the wind's (as in the run's trajectory.csv)."""
        return self.model.velocities(self.x, self.u_prev) + self.wind

    def state(self) -> np.ndarray:
        return np.hstack([self.x, self.velocities()]).astype(np.float32).ravel()

    def _collided(self, before: np.ndarray, after: np.ndarray) -> np.ndarray:
        """Drones closer than d_safe (ellipsoidal) to another drone, or inside an obstacle, after the step."""
        s = self.scenario
        scaled = after / np.array([1.0, 1.0, s.downwash])
        hit = np.zeros(len(after), bool)
        for i, j in cKDTree(scaled).query_pairs(s.d_safe):
            hit[i] = hit[j] = True
        t = self.k * s.dt
        for o in s.obstacles:
            rel = after - o.at(t)[0]
            if o.shape == "cylinder":
                rel[:, 2] = 0.0
            hit |= np.linalg.norm(rel, axis=1) < o.radius
        return hit

    def _observations(self) -> dict:
        s, k_nb, k_ob = self.scenario, self.k_neighbors, self.k_obstacles
        p, v = self.positions(), self.velocities()
        ref = self.reference.positions(self.k * s.dt)[0]
        n = len(p)
        nb_rel = np.zeros((n, k_nb, 3))
        nb_vel = np.zeros((n, k_nb, 3))
        nb_mask = np.zeros((n, k_nb))
        if k_nb > 0:
            _, idx = cKDTree(p).query(p, k=k_nb + 1)
            idx = idx[:, 1:]
            nb_rel = p[idx] - p[:, None]
            nb_vel = v[idx] - v[:, None]
            nb_mask = np.ones((n, k_nb))
        ob = np.zeros((n, k_ob, 4))
        ob_mask = np.zeros((n, k_ob))
        if s.obstacles and k_ob > 0:
            t = self.k * s.dt
            centers = np.array([o.at(t)[0] for o in s.obstacles])
            radius = np.array([o.radius for o in s.obstacles])
            rel = centers[None] - p[:, None]
            order = np.argsort(np.linalg.norm(rel, axis=2), axis=1)[:, :k_ob]
            m = order.shape[1]
            ob[:, :m, :3] = np.take_along_axis(rel, order[..., None], axis=1)
            ob[:, :m, 3] = radius[order]
            ob_mask[:, :m] = 1.0
        flat = np.hstack([self.x, v, ref - p, nb_rel.reshape(n, -1), nb_vel.reshape(n, -1), nb_mask,
                          ob.reshape(n, -1), ob_mask]).astype(np.float32)
        return {a: flat[i] for i, a in enumerate(self.possible_agents) if a in self.agents}

    def _infos(self) -> dict:
        s = self.scenario
        p = self.positions() / np.array([1.0, 1.0, s.downwash])
        ref = self.reference.positions(self.k * s.dt)[0]
        dist = cKDTree(p).query(p, k=2)[0][:, 1] if len(p) > 1 else np.full(len(p), np.inf)
        return {a: {"t": self.k * s.dt, "min_distance": float(dist[i]), "reference": ref[i].copy()}
                for i, a in enumerate(self.possible_agents) if a in self.agents}

    # ---- rendering
    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("FormationEnv.render() called without a render_mode")
            return None
        import matplotlib
        if self.render_mode == "rgb_array":
            matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        if self._figure is None:
            self._figure = plt.figure(figsize=(5, 5), dpi=80)
        fig = self._figure
        fig.clf()
        ax = fig.add_subplot(111)
        s = self.scenario
        p = self.positions()
        ref = self.reference.positions(self.k * s.dt)[0]
        ax.plot(ref[:, 0], ref[:, 1], "x", color="0.6", ms=4)
        ax.scatter(p[:, 0], p[:, 1], c=np.where(self.active, "tab:blue", "tab:red"), s=12)
        ax.set_xlim(s.workspace_min[0], s.workspace_max[0])
        ax.set_ylim(s.workspace_min[1], s.workspace_max[1])
        ax.set_aspect("equal")
        ax.set_title(f"{s.name}  t = {self.k * s.dt:.1f} s")
        fig.canvas.draw()
        if self.render_mode == "human":
            plt.pause(0.001)
            return None
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()

    def close(self):
        if self._figure is not None:
            import matplotlib.pyplot as plt
            plt.close(self._figure)
            self._figure = None

    def _jittered(self, sc: Scenario) -> Scenario:
        """`sc` with every start moved by a random offset of at most start_jitter d_safe (class docstring)."""
        return replace(sc, starts=scenario_mod.jittered(sc.starts, self.start_jitter * sc.d_safe, self._episodes,
                                                        self.model.planar, sc.d_safe, sc.downwash,
                                                        sc.workspace_min, sc.workspace_max))

    def _load(self, seed: int | None) -> Scenario:
        if isinstance(self._source, Scenario):
            sc = self._source
            return sc if seed is None else replace(sc, seed=seed)
        return scenario_mod.load(self._source, n_agents=self._n_override, seed=seed)


def _check_args(n_agents, seed, max_cycles, k_neighbors, k_obstacles, collision_penalty, render_mode) -> None:
    """One clear InputError for a bad constructor argument."""
    def integer(name, value, low):
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low):
            raise InputError(f"FormationEnv: {name}: expected an integer >= {low}, got {value!r}")
    integer("n_agents", n_agents, 1)
    integer("seed", seed, 0)
    if seed is not None and seed >= 2**32:
        raise InputError(f"FormationEnv: seed: expected an integer < 2^32, got {seed!r}")
    integer("max_cycles", max_cycles, 1)
    integer("k_neighbors", k_neighbors, 0)
    integer("k_obstacles", k_obstacles, 0)
    if (isinstance(collision_penalty, bool) or not isinstance(collision_penalty, (int, float))
            or not 0 <= collision_penalty < float("inf")):
        raise InputError(f"FormationEnv: collision_penalty: expected a finite number >= 0, got {collision_penalty!r}")
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise InputError(f"FormationEnv: render_mode: expected one of {', '.join(RENDER_MODES)} or None, "
                         f"got {render_mode!r}")


def _check_kinds(scenario, **flags: object) -> None:
    """The scenario is a path, a name or a Scenario; the switches are booleans."""
    if not isinstance(scenario, (str, Path, Scenario)):
        raise InputError(f"FormationEnv: scenario: expected a file, a built-in name or a Scenario, got {scenario!r}")
    for name, value in flags.items():
        if not isinstance(value, (bool, np.bool_)):
            raise InputError(f"FormationEnv: {name}: expected True or False, got {value!r}")


def raw_env(**kwargs) -> FormationEnv:
    return FormationEnv(**kwargs)


def parallel_env(**kwargs) -> FormationEnv:
    return FormationEnv(**kwargs)


def env(**kwargs):
    """The AEC version, for the tools that expect one."""
    return parallel_to_aec(FormationEnv(**kwargs))
