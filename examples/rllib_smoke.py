"""RLlib smoke test through PettingZoo's wrapper (needs the `ray` extra: pip install -e ".[ray]").

    python examples/rllib_smoke.py

Trains PPO for one iteration on 3 drones sharing one policy; it only shows that the env plugs in.
"""

from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
from ray.tune.registry import register_env

from nbsdmpc.sim.env import parallel_env

register_env("nbsdmpc_formation", lambda config: ParallelPettingZooEnv(parallel_env(n_agents=3, max_cycles=50)))
config = (
    PPOConfig()
    .environment("nbsdmpc_formation")
    .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, *args, **kwargs: "shared")
    .env_runners(num_env_runners=0)
    .training(train_batch_size=200)
)
algo = config.build_algo()
print(algo.train()["env_runners"]["episode_return_mean"])
algo.stop()
