"""The Python tour: load a built-in scenario, fly a planner, read the checker's metrics, write the run.

    python examples/run_planner.py [OUT]      # then: nbsdmpc check OUT (default runs/antipodal_4)
"""

import sys

import nbsdmpc

scenario = nbsdmpc.load_scenario("antipodal_circle", n_agents=4)
result = nbsdmpc.simulate(scenario, planner="decentral", steps=30)
print("min separation", round(result.metrics["min_separation_m"], 2), "m; collisions", result.metrics["collision_pairs"])
result.write(sys.argv[1] if len(sys.argv) > 1 else "runs/antipodal_4")
