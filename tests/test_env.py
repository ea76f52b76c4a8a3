"""The PettingZoo environment: the library's own checks, our multi-step checks, and NBSPolicy = run."""

import numpy as np
import pytest
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, parallel_seed_test, render_test

import nbsdmpc.sim.env as env_module
from nbsdmpc.errors import InputError
from nbsdmpc.planners.base import make_planner
from nbsdmpc.problem import scenario
from nbsdmpc.problem.reference import build as build_reference
from nbsdmpc.sim.closed_loop import simulate
from nbsdmpc.sim.env import FormationEnv, env, parallel_env
from nbsdmpc.sim.policies import DecentralizedPolicy, NBSPolicy

from .conftest import TINY_UNICYCLE, write

pytestmark = pytest.mark.filterwarnings("ignore:Agent's m")


def test_pettingzoo_parallel_api():
    parallel_api_test(parallel_env(), num_cycles=60)


def test_pettingzoo_aec_api():
    api_test(env(), num_cycles=60)


def test_pettingzoo_seed_and_render_and_max_cycles():
    parallel_seed_test(parallel_env, num_cycles=30)
    render_test(lambda render_mode=None: env(render_mode=render_mode))
    max_cycles_test(env_module)


def random_rollout(seed, steps=40):
    e = parallel_env(scenario="random_transition", n_agents=6)
    obs, _ = e.reset(seed=seed)
    rng = np.random.default_rng(seed)
    trace = []
    for _ in range(steps):
        actions = {a: rng.uniform(-1, 1, 3).astype(np.float32) for a in e.agents}
        obs, rewards, terms, truncs, infos = e.step(actions)
        trace.append((e.state().copy(), sorted(rewards.items())))
        if not e.agents:
            break
    return trace


def test_multi_step_determinism():
    a, b, c = random_rollout(1), random_rollout(1), random_rollout(2)
    assert len(a) == len(b)
    for (sa, ra), (sb, rb) in zip(a, b):
        np.testing.assert_array_equal(sa, sb)
        assert ra == rb
    assert not np.array_equal(a[0][0], c[0][0])  # another seed, other random starts


def test_observations_stay_in_their_space_and_spaces_are_cached():
    e = parallel_env(scenario="random_transition", n_agents=8)
    obs, _ = e.reset(seed=0)
    assert e.observation_space("drone_0") is e.observation_space("drone_0")
    assert e.action_space("drone_3") is e.action_space("drone_3")
    for _ in range(30):
        for agent, o in obs.items():
            assert e.observation_space(agent).contains(o), agent
        actions = {a: e.action_space(a).sample() for a in e.agents}
        obs, rewards, terms, truncs, infos = e.step(actions)
        assert all(type(v) is bool for v in terms.values()) and all(type(v) is bool for v in truncs.values())
        assert set(infos[next(iter(infos))]) == {"t", "min_distance", "reference"}
        if not e.agents:
            break


def test_collided_drones_leave_the_agents(tmp_path):
    # two drones flying straight at each other with no planner collide and terminate
    e = FormationEnv(scenario=write(tmp_path, TINY_UNICYCLE), max_cycles=100)
    e.reset()
    ended = set()
    for _ in range(60):
        actions = {a: np.array([8.0, 0.0], dtype=np.float32) for a in e.agents}
        _, _, terms, truncs, _ = e.step(actions)
        ended |= {a for a, t in terms.items() if t}
        assert not (ended & set(e.agents))
        if not e.agents:
            break
    assert ended == {"drone_0", "drone_1"} and e.agents == []


def test_nbs_policy_reproduces_nbsdmpc_run(tmp_path):
    path = write(tmp_path, TINY_UNICYCLE + "\n[planner.nbs]\nworkers = 1\n")
    sc = scenario.load(path)
    steps = 40
    expected = simulate(sc, make_planner("nbs"), progress=False, n_steps=steps)
    e = FormationEnv(scenario=path, max_cycles=steps, randomize=False)  # replay exactly
    policy = NBSPolicy(e)
    obs, _ = e.reset()
    positions = [e.positions()]
    while e.agents:
        obs, *_ = e.step(policy(obs))
        positions.append(e.positions())
    policy.close()
    np.testing.assert_allclose(np.array(positions), expected.positions, atol=1e-9, rtol=0)


def test_mixed_fleet(tmp_path):
    e = parallel_env(scenario="random_transition", n_agents=5, max_cycles=15)
    policy = DecentralizedPolicy(e, workers=1)
    obs, _ = e.reset(seed=3)
    rng = np.random.default_rng(0)
    while e.agents:
        actions = policy(obs)
        if "drone_0" in actions:
            actions["drone_0"] = rng.uniform(-1, 1, 3).astype(np.float32)  # an "RL" drone
        obs, *_ = e.step(actions)
    policy.close()
    assert e.k == 15


@pytest.mark.parametrize("kwargs,fragment", [
    ({"n_agents": 0}, "n_agents"), ({"max_cycles": -3}, "max_cycles"), ({"render_mode": "gif"}, "render_mode"),
    ({"k_neighbors": 1.5}, "k_neighbors"), ({"scenario": "no_such"}, "not a scenario"),
    ({"start_jitter": -0.1}, "start_jitter"), ({"randomize": "yes"}, "randomize"),
])
def test_bad_constructor_arguments(kwargs, fragment):
    with pytest.raises(InputError, match=fragment):
        FormationEnv(**kwargs)


class _Steady:
    """A planner that asks every drone for the same input: the plant alone decides the trajectory."""

    name = "steady"

    def __init__(self, u):
        self.u = np.asarray(u, float)

    def reset(self, scenario, reference, rng):
        self.n = scenario.n_agents

    def step(self, k, states, u_prev):
        from nbsdmpc.planners.base import StepInfo
        return np.tile(self.u, (self.n, 1)), StepInfo(0.0, np.zeros(self.n), 0, np.zeros((self.n, 1, 3)))

    def close(self):
        pass


def test_wind_and_dropouts_move_the_env_like_nbsdmpc_run(tmp_path):
    text = TINY_UNICYCLE + ("\n[wind]\nspeed = [2.0, 0.5, 0.0]\ngust = 1.0\ngust_time = 1.0\nmax = 4.0\n"
                            "\n[faults]\ndropout = [{ agent = 1, at = 0.55 }]\n")
    path = write(tmp_path, text)
    steps, u = 12, [1.0, 0.1]
    expected = simulate(scenario.load(path), _Steady(u), progress=False, n_steps=steps)
    e = FormationEnv(scenario=path, max_cycles=steps, randomize=False)  # replay exactly
    e.reset()
    positions, ended = [e.positions()], {}
    while e.agents:
        _, _, terminations, _, _ = e.step({a: np.array(u) for a in e.agents})
        positions.append(e.positions())
        ended.update({a: e.k for a, done in terminations.items() if done})
    np.testing.assert_allclose(np.array(positions), expected.positions, atol=1e-12, rtol=0)
    assert ended == {"drone_1": 6}  # the first step ending at t >= 0.55 s (dt 0.1 s)
    assert np.all(np.linalg.norm(e.wind, axis=1) > 0.5)  # ground velocity = the model's + the wind's
    np.testing.assert_allclose(e.velocities(), e.model.velocities(e.x, e.u_prev) + e.wind)


class _SteadyFollowing(_Steady):
    """_Steady that accepts a re-assigned reference (and ignores it)."""

    def set_reference(self, reference):
        self.reference = reference


def test_reassignment_moves_the_env_references_like_nbsdmpc_run():
    """The built-in dropout show (drone 0 out at 5 s, the rest re-assigned): the env's reference slots, in
    its infos, are those `nbsdmpc run` flies against, before and after the dropout."""
    steps, u = 125, [1.0, 0.05]
    sc = scenario.load("dropout")
    expected = simulate(sc, _SteadyFollowing(u), progress=False, n_steps=steps)
    e = FormationEnv(scenario="dropout", max_cycles=steps, randomize=False)
    _, infos = e.reset()
    references = [np.array([infos[a]["reference"] for a in e.possible_agents])]
    while e.agents:
        _, _, _, _, infos = e.step({a: np.array(u) for a in e.agents})
        references.append(np.array([infos[a]["reference"] if a in infos else np.nan * np.ones(3)
                                    for a in e.possible_agents]))
    references = np.array(references)
    live = ~np.isnan(references)
    np.testing.assert_allclose(references[live], expected.references[live], atol=1e-9, rtol=0)
    unassigned = build_reference(sc).positions(steps * sc.dt)[0]
    assert np.abs(expected.references[-1, 1:] - unassigned[1:]).max() > 5.0  # the slots did change


def test_episodes_are_drawn_from_the_seed():
    """antipodal_circle has no random pattern: the seed draws the episode by jittering the starts (within
    start_jitter d_safe, horizontally for the unicycle, the starts still >= d_safe apart); the same seed
    gives the same episode, another seed or a reset without seed another one; randomize=False replays."""
    from scipy.spatial.distance import pdist

    e = parallel_env(scenario="antipodal_circle", n_agents=8)
    file_starts = scenario.load("antipodal_circle", n_agents=8).starts
    draws = {}
    for seed in (1, 1, 2):
        obs, _ = e.reset(seed=seed)
        draws.setdefault(seed, []).append(e.scenario.starts.copy())
        np.testing.assert_allclose(e.positions(), e.scenario.starts)
    again = (e.reset()[0], e.scenario.starts.copy())[1]  # no seed: the next episode of seed 2's stream
    np.testing.assert_array_equal(draws[1][0], draws[1][1])
    for other in (draws[2][0], again):
        assert not np.allclose(other, draws[1][0])
    for starts in (draws[1][0], draws[2][0], again):
        move = starts - file_starts
        assert np.all(move[:, 2] == 0.0) and np.all(np.linalg.norm(move, axis=1) <= 0.1 * e.scenario.d_safe + 1e-12)
        assert np.linalg.norm(move, axis=1).max() > 0.01 * e.scenario.d_safe
        assert pdist(starts).min() >= e.scenario.d_safe
    exact = parallel_env(scenario="antipodal_circle", n_agents=8, randomize=False)
    for seed in (1, 2):
        exact.reset(seed=seed)
        np.testing.assert_array_equal(exact.scenario.starts, file_starts)


def test_jitter_never_brings_tight_starts_below_d_safe(tmp_path):
    """Starts exactly 1.01 d_safe apart leave room for 0.005 d_safe of jitter, whatever start_jitter asks."""
    text = TINY_UNICYCLE.replace("[[-20.0, 0.0, 100.0], [20.0, 0.0, 100.0]]", "[[-2.525, 0.0, 100.0], [2.525, 0.0, 100.0]]")
    e = FormationEnv(scenario=write(tmp_path, text), start_jitter=0.5)
    for seed in range(20):
        e.reset(seed=seed)
        assert np.linalg.norm(e.scenario.starts[0] - e.scenario.starts[1]) >= e.scenario.d_safe - 1e-12
