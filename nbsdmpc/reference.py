"""The show as a reference for every drone: it moves from slot to slot between keyframes.

Leg k runs from the previous formation (or the start positions) to keyframe k's formation, whose slots
are given to the drones by target assignment. It departs when the previous formation has been held for
its `hold` and arrives at the keyframe's `at`, or later when that would be faster than the reference
speed (REFERENCE_SPEED_FRACTION of the model's speed limit, minus the spin speed); the arrival times
actually used are kept in `Reference.arrivals`. Within a leg the blend s(tau) is quintic ("smooth",
zero velocity and acceleration at both ends), linear, or a step (the point-to-point transitions of the
QP DMPC papers: the goal is the reference from the start). Formations with a spin rotate about the
vertical axis through their centre, with zero rotation at their arrival time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .assignment import assign
from .scenario import Keyframe, Scenario

REFERENCE_SPEED_FRACTION = 0.8
PEAK_RATE = {"smooth": 1.875, "linear": 1.0, "step": 0.0}  # max ds/dtau of each profile


@dataclass(frozen=True)
class Leg:
    depart: float
    arrive: float
    profile: str
    source: "Formation"
    target: "Formation"


@dataclass(frozen=True)
class Formation:
    """Assigned slot positions (row i = drone i) that may spin about `center`, zero rotation at `t0`."""

    slots: np.ndarray
    center: np.ndarray
    spin: float
    t0: float

    def at(self, t: np.ndarray) -> np.ndarray:
        """(T, N, 3) slot positions at times t."""
        angle = self.spin * (np.asarray(t, float) - self.t0)
        c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
        rel = self.slots - self.center
        x = c * rel[None, :, 0] - s * rel[None, :, 1]
        y = s * rel[None, :, 0] + c * rel[None, :, 1]
        z = np.broadcast_to(rel[None, :, 2], x.shape)
        return np.stack([x, y, z], axis=-1) + self.center


@dataclass(frozen=True)
class Reference:
    legs: tuple[Leg, ...]
    assignments: tuple[np.ndarray, ...]  # per keyframe: slot index of drone i

    @property
    def arrivals(self) -> tuple[float, ...]:
        return tuple(leg.arrive for leg in self.legs)

    @property
    def final_arrival(self) -> float:
        return self.legs[-1].arrive

    def positions(self, t) -> np.ndarray:
        """(T, N, 3) reference positions at times t (scalar or array)."""
        t = np.atleast_1d(np.asarray(t, float))
        out = self.legs[-1].target.at(t)
        for leg in reversed(self.legs):
            inside = t < leg.arrive
            if not inside.any():
                continue
            tt = t[inside]
            s = _blend(leg, tt)[:, None, None]
            out[inside] = (1 - s) * leg.source.at(tt) + s * leg.target.at(tt)
            hold = inside & (t < leg.depart)
            if hold.any():
                out[hold] = leg.source.at(t[hold])
        return out


    def waypoints(self, t) -> np.ndarray:
        """(T, N, 3) where each drone's current leg ends (its slot at the leg's arrival); the reference
        itself outside legs (holds, after the last arrival)."""
        t = np.atleast_1d(np.asarray(t, float))
        out = self.positions(t)
        for leg in self.legs:
            inside = (t >= leg.depart) & (t < leg.arrive)
            if inside.any():
                out[inside] = leg.target.at(np.array([leg.arrive]))[0]
        return out


def build(scenario: Scenario) -> Reference:
    """Assign the drones to the slots of each keyframe in turn and time the legs."""
    v_ref = REFERENCE_SPEED_FRACTION * scenario.make_model().v_max
    current = Formation(scenario.starts, scenario.starts.mean(axis=0), 0.0, 0.0)
    depart, legs, assignments = 0.0, [], []
    for frame in scenario.show:
        perm = assign(scenario.assignment, current.slots, frame.slots)
        assignments.append(perm)
        arrive = max(frame.at, depart + _min_duration(current, frame, perm, v_ref))
        target = Formation(frame.slots[perm], frame.center, frame.spin, arrive)
        legs.append(Leg(depart, arrive, frame.profile, current, target))
        current, depart = target, arrive + frame.hold
    return Reference(tuple(legs), tuple(assignments))


def _min_duration(source: Formation, frame: Keyframe, perm: np.ndarray, v_ref: float) -> float:
    """Shortest leg duration keeping the blended reference near or below v_ref (slot distance and spin)."""
    if frame.profile == "step":
        return 0.0
    distance = float(np.max(np.linalg.norm(frame.slots[perm] - source.slots, axis=1)))
    spin_speed = max(_spin_speed(source.slots, source.center, source.spin),
                     _spin_speed(frame.slots, frame.center, frame.spin))
    room = max(v_ref - spin_speed, 0.1 * v_ref)
    return PEAK_RATE[frame.profile] * distance / room


def _spin_speed(slots: np.ndarray, center: np.ndarray, spin: float) -> float:
    return abs(spin) * float(np.max(np.linalg.norm(slots[:, :2] - center[:2], axis=1)))


def _blend(leg: Leg, t: np.ndarray) -> np.ndarray:
    if leg.profile == "step" or leg.arrive <= leg.depart:
        return (t >= leg.depart).astype(float)
    tau = np.clip((t - leg.depart) / (leg.arrive - leg.depart), 0.0, 1.0)
    if leg.profile == "linear":
        return tau
    return tau**3 * (10 - 15 * tau + 6 * tau**2)
