"""The show as a reference for every drone: it moves from slot to slot between keyframes.

Leg k runs from the previous formation (or the start positions) to keyframe k's formation, whose slots
are given to the drones by target assignment. It departs when the previous formation has been held for
its `hold` and arrives at the keyframe's `at`, or later when that would be faster than the reference
speed (REFERENCE_SPEED_FRACTION of the model's speed limit, minus the spin speed); the arrival times
actually used are kept in `Reference.arrivals`. Within a leg the blend s(tau) is quintic ("smooth",
zero velocity and acceleration at both ends), linear, or a step (the point-to-point transitions of the
QP DMPC papers: the goal is the reference from the start). Formations with a spin rotate about the
vertical axis through their centre, with zero rotation at their arrival time.

Re-assignment after a dropout (`reassign`, scenario `[faults] reassign = true`): from the dropout step
on, the drones still flying get every later keyframe as its pattern for their number (Keyframe.slots_for),
assigned by the scenario's method from their measured positions for the first of those legs and chained
as above for the rest. That first leg departs at the dropout (or at the end of a hold in progress) and
blends out of the reference they were following (a `Track`), so position and velocity stay continuous.
The dropped drones' reference is frozen at their hover point.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from nbsdmpc.problem.assignment import assign
if TYPE_CHECKING:  # types only: scenario.py builds references (scaled shows), so no runtime import back
    from nbsdmpc.problem.scenario import Keyframe, Scenario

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
class Track:
    """Rows `rows` of an earlier reference as the source of a leg (`slots`: them at the leg's timing)."""

    reference: "Reference"
    rows: np.ndarray
    slots: np.ndarray
    center: np.ndarray
    spin: float = 0.0

    def at(self, t: np.ndarray) -> np.ndarray:
        return self.reference.positions(t)[:, self.rows]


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


@dataclass(frozen=True)
class Reassigned(Reference):
    """`before` until `at`; from then on drones `alive` follow `after` (built for them) and the others
    hold `frozen`. `legs` and `assignments` are the keyframes' as flown (-1: no slot, dropped)."""

    before: Reference
    after: Reference
    at: float
    alive: np.ndarray
    frozen: np.ndarray  # (N, 3)

    def positions(self, t) -> np.ndarray:
        return self._switched(t, self.before.positions, self.after.positions)

    def waypoints(self, t) -> np.ndarray:
        return self._switched(t, self.before.waypoints, self.after.waypoints)

    def _switched(self, t, early, late) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        out = np.repeat(self.frozen[None], len(t), axis=0)
        after = t >= self.at - 1e-9
        if (~after).any():
            out[~after] = early(t[~after])
        if after.any():
            out[np.ix_(after, self.alive)] = late(t[after])
        return out


def build(scenario: Scenario) -> Reference:
    """Assign the drones to the slots of each keyframe in turn and time the legs."""
    current = Formation(scenario.starts, scenario.starts.mean(axis=0), 0.0, 0.0)
    return Reference(*_chain(scenario, scenario.show, current, 0.0, scenario.starts))


def reassign(scenario: Scenario, reference: Reference, t: float, positions: np.ndarray,
             dropped: np.ndarray, hover: np.ndarray) -> Reference:
    """The reference after the drones `dropped` (N,) are out at time t (module docstring): the others,
    at `positions` (N, 3), close the formation of every keyframe arriving after t; the dropped hold
    `hover` (N, 3). Unchanged when no keyframe is left or no drone flies."""
    later = [j for j, leg in enumerate(reference.legs) if leg.arrive > t + 1e-9]
    alive = np.flatnonzero(~dropped)
    if not later or not len(alive):
        return reference
    j = later[0]
    here = reference.positions(t)[0, alive]
    source = Track(reference, alive, here, here.mean(axis=0))
    legs, perms = _chain(scenario, scenario.show[j:], source, max(t, reference.legs[j].depart), positions[alive])
    after = Reference(legs, perms)
    frozen = reference.positions(t)[0]
    frozen[dropped] = hover[dropped]
    widened = []
    for perm in perms:
        full = np.full(len(dropped), -1)
        full[alive] = perm
        widened.append(full)
    return Reassigned(legs=reference.legs[:j] + legs, assignments=reference.assignments[:j] + tuple(widened),
                      before=reference, after=after, at=t, alive=alive, frozen=frozen)


def _chain(scenario: Scenario, frames, current, depart: float,
           positions: np.ndarray) -> tuple[tuple[Leg, ...], tuple[np.ndarray, ...]]:
    """Legs from `current` (departing at `depart`) through `frames`, each keyframe's pattern for
    len(positions) drones; the first is assigned from `positions`, the next from the previous slots."""
    v_ref = REFERENCE_SPEED_FRACTION * scenario.make_model().v_max
    legs, assignments = [], []
    for frame in frames:
        slots = frame.slots_for(len(positions))
        perm = assign(scenario.assignment, positions, slots)
        assignments.append(perm)
        arrive = max(frame.at, depart + _min_duration(current, frame, slots[perm], v_ref))
        target = Formation(slots[perm], frame.center, frame.spin, arrive)
        legs.append(Leg(depart, arrive, frame.profile, current, target))
        current, depart, positions = target, arrive + frame.hold, target.slots
    return tuple(legs), tuple(assignments)


def _min_duration(source, frame: Keyframe, slots: np.ndarray, v_ref: float) -> float:
    """Shortest leg duration keeping the blended reference near or below v_ref (slot distance and spin);
    `slots` are the assigned targets."""
    if frame.profile == "step":
        return 0.0
    distance = float(np.max(np.linalg.norm(slots - source.slots, axis=1)))
    spin_speed = max(_spin_speed(source.slots, source.center, source.spin),
                     _spin_speed(slots, frame.center, frame.spin))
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
