"""The plant (nbsdmpc.sim.plant): what it applies, who brakes, the wind, for both models."""

import numpy as np
import pytest

from nbsdmpc.problem import scenario
from nbsdmpc.sim.plant import Plant

from .conftest import TINY_DI, TINY_UNICYCLE, write


@pytest.mark.parametrize("text", [TINY_DI, TINY_UNICYCLE], ids=["double_integrator", "unicycle"])
def test_inputs_are_clipped_bad_rows_and_braking_drones_brake(tmp_path, text):
    sc = scenario.load(write(tmp_path, text))
    model = sc.make_model()
    plant = Plant(sc, model)
    x = model.initial_states(sc.starts, sc.starts + [1.0, 0.0, 0.0])
    lo, hi = model.u_bounds
    u_prev = np.tile((lo + hi) / 2, (sc.n_agents, 1))
    u = np.tile(hi + 1.0, (sc.n_agents, 1))  # beyond the limits: clipped
    u[0] = np.nan  # not finite: braked and counted
    none = np.zeros(sc.n_agents, bool)
    x_next, applied, bad, wind = plant.step(x, u_prev, u, none)
    assert bad == 1 and wind is None
    np.testing.assert_array_equal(applied[0], model.brake(x[:1], u_prev[:1])[0])
    np.testing.assert_array_equal(applied[1], hi)
    np.testing.assert_array_equal(x_next, model.step(x, applied))
    _, braked, bad, _ = plant.step(x, u_prev, np.tile(hi, (sc.n_agents, 1)), ~none)  # every drone brakes
    assert bad == 0
    np.testing.assert_array_equal(braked, model.brake(x, u_prev))


def test_wind_drifts_the_drones_by_the_seeded_gusts(tmp_path):
    text = TINY_UNICYCLE + "\n[wind]\nspeed = [2.0, 0.5, 0.0]\ngust = 1.0\ngust_time = 1.0\nmax = 4.0\n"
    sc = scenario.load(write(tmp_path, text))
    model = sc.make_model()
    first, second = Plant(sc, model), Plant(sc, model)
    x, u = model.initial_states(sc.starts, sc.starts + [1.0, 0.0, 0.0]), model.rest_inputs(sc.n_agents)
    still = np.zeros(sc.n_agents, bool)
    a, _, _, wind = first.step(x, u, u, still)
    b, _, _, again = second.step(x, u, u, still)
    np.testing.assert_array_equal(a, b)  # the same seed, the same gusts
    np.testing.assert_array_equal(wind, again)
    calm = model.step(x, u)
    np.testing.assert_allclose(a[:, :2] - calm[:, :2], wind[:, :2] * sc.dt, atol=1e-12)  # drifted by wind dt
