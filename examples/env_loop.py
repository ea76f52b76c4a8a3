"""The standard PettingZoo loop over nbsdmpc's FormationEnv: NBS-DMPC flies the fleet, drone_0 flies random.

    python examples/env_loop.py
"""

from nbsdmpc.sim.env import parallel_env
from nbsdmpc.sim.policies import NBSPolicy


def main() -> None:
    env = parallel_env(scenario="antipodal_circle", n_agents=6, max_cycles=300)
    policy = NBSPolicy(env)
    observations, infos = env.reset(seed=0)
    returns = {agent: 0.0 for agent in env.possible_agents}
    while env.agents:
        actions = policy(observations)
        if "drone_0" in actions:  # a mixed fleet: this drone ignores the planner
            actions["drone_0"] = env.action_space("drone_0").sample()
        observations, rewards, terminations, truncations, infos = env.step(actions)
        for agent, reward in rewards.items():
            returns[agent] += reward
    policy.close()
    print({agent: round(value, 1) for agent, value in returns.items()})


if __name__ == "__main__":
    main()
