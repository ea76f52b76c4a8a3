"""The show reference: legs timed within the speed limit, holds, spins, step profile."""

import numpy as np

from nbsdmpc.problem import reference, scenario

from .conftest import TINY_DI, TINY_UNICYCLE, write


def ref_speed(ref, t_end, dt=0.01):
    t = np.arange(0, t_end, dt)
    p = ref.positions(t)
    return np.linalg.norm(np.diff(p, axis=0), axis=2).max() / dt


def test_builtin_references_respect_the_reference_speed():
    for name in ("star_to_spiral", "heart_to_ring", "antipodal_circle"):
        sc = scenario.load(name)
        ref = reference.build(sc)
        v_ref = reference.REFERENCE_SPEED_FRACTION * sc.make_model().v_max
        assert ref_speed(ref, sc.duration) <= v_ref * 1.05, name
        np.testing.assert_allclose(ref.positions(0.0)[0], sc.starts, atol=1e-9)  # starts where the drones are


def test_too_early_keyframe_is_retimed(tmp_path):
    sc = scenario.load(write(tmp_path, TINY_UNICYCLE.replace("at = 6.0", "at = 1.0")))
    ref = reference.build(sc)
    # 40 m with the quintic profile at 0.8 * 10 m/s: 1.875 * 40 / 8 = 9.375 s
    assert ref.arrivals[0] > 1.0 and abs(ref.arrivals[0] - 9.375) < 1e-9
    np.testing.assert_allclose(ref.positions(ref.arrivals[0])[0], [[20, 0, 100], [-20, 0, 100]], atol=1e-9)


def test_step_profile_jumps_to_the_goal(tmp_path):
    sc = scenario.load(write(tmp_path, TINY_DI))
    ref = reference.build(sc)
    np.testing.assert_allclose(ref.positions(0.0)[0], sc.show[0].slots[ref.assignments[0]], atol=1e-12)


def test_spinning_formation_rotates_about_its_centre(tmp_path):
    text = TINY_UNICYCLE.replace(
        'formation = { pattern = "points", positions = [[20.0, 0.0, 100.0], [-20.0, 0.0, 100.0]] }',
        'formation = { pattern = "circle", radius = 20.0, altitude = 100.0, spin = 0.1 }')
    sc = scenario.load(write(tmp_path, text))
    ref = reference.build(sc)
    t0 = ref.arrivals[0]
    a, b = ref.positions([t0, t0 + 2.0])
    angle = np.arctan2(b[:, 1], b[:, 0]) - np.arctan2(a[:, 1], a[:, 0])
    np.testing.assert_allclose(np.mod(angle, 2 * np.pi), 0.2, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(b[:, :2], axis=1), 20.0, atol=1e-9)
