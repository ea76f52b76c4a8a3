"""Faults of a show (scenario `[faults]`): drones dropping out and radio links losing messages.

Dropout: from its time `at`, a drone stops planning; the plant flies the model's braking input
(`Model.brake`) until it hovers, and it stays there, an obstacle the others must avoid (it is still a
drone in trajectory.csv, so the checker checks every approach to it). Its hover plan stays known to the
others (they see it). Metrics leave a dropped drone out of tracking error and mission time after `at`.

Re-assignment (`reassign = true`): at the step of a dropout the remaining drones close the formation:
every later keyframe becomes its pattern for the drones still flying, assigned afresh
(`reference.reassign`), and the dropped drones' reference is frozen at their hover point (`hover_point`).

Communication loss: every step, each directed link j -> i independently loses j's new plan with
probability `comm_loss`. The receiver then uses the last plan it received from j, shifted by its age
(the steps since it was received; past that plan's end the last point is held) and moved so that it
starts at j's measured position (a radio-independent range sensor is assumed, as for picking the
neighbours, which uses the true positions). The age of
information is logged per step (mean and max over the neighbour links used). A neighbour whose plan is
older than `stale_after` steps is avoided with the planning margin widened by `stale_margin`
(d_safe (1 + margin + stale_margin) instead of d_safe (1 + margin)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

COMM_STREAM = 0x434F4D4D  # "COMM": the random stream of the link losses


@dataclass(frozen=True)
class Dropout:
    agent: int
    at: float  # s


@dataclass(frozen=True)
class Faults:
    """The [faults] table."""

    dropouts: tuple[Dropout, ...] = ()
    comm_loss: float = 0.0  # probability per directed link per step
    stale_after: int = 3  # steps
    stale_margin: float = 0.5  # added to the planning margin for stale neighbours
    reassign: bool = False  # after a dropout the others close the formation (module docstring)

    def dropped(self, t: float, n: int) -> np.ndarray:
        """(N,) bool: the drones that have dropped out by time t."""
        out = np.zeros(n, bool)
        for d in self.dropouts:
            out[d.agent] |= t >= d.at - 1e-9
        return out

    def active(self, times: np.ndarray, n: int) -> np.ndarray:
        """(T, N) bool: the drones still flying the show at each time."""
        return ~np.array([self.dropped(float(t), n) for t in np.atleast_1d(times)])


def braking(model, x: np.ndarray, u: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(steps+1, N, nx) states and (steps, N, nu) inputs of the model's braking input flown from x, u."""
    states, inputs = [np.atleast_2d(x)], []
    u = np.atleast_2d(u)
    for _ in range(steps):
        u = model.brake(states[-1], u)
        states.append(model.step(states[-1], u))
        inputs.append(u)
    return np.stack(states), np.stack(inputs).reshape(steps, *u.shape)


def hover_point(model, x: np.ndarray, u: np.ndarray, altitude: np.ndarray, max_steps: int = 1000) -> np.ndarray:
    """(N, 3) where drones braking from x, u come to rest (calm air; after max_steps if they never do)."""
    states = braking(model, x, u, max_steps)[0]
    return model.positions(states[-1], altitude)


class Links:
    """Per directed link the age of the last received plan, and the plans themselves (module docstring)."""

    def __init__(self, faults: Faults, n: int, horizon: int, seed: int):
        self.faults, self.n, self.H = faults, n, horizon
        self.rng = np.random.default_rng([seed, COMM_STREAM])
        self.age = np.zeros((n, n), int)  # age[i, j]: steps since receiver i last received j's plan
        self.history: list[np.ndarray] = []  # history[a]: everyone's predictions broadcast a steps ago
        self.log: list[tuple[float, int, float]] = []  # per step: mean age, max age, % lost

    def exchange(self, predictions: np.ndarray, neighbors: list[np.ndarray]) -> None:
        """Broadcast this step's predictions (N, H+1, 3); each link loses them with probability comm_loss."""
        lost = self.rng.random((self.n, self.n)) < self.faults.comm_loss
        np.fill_diagonal(lost, False)
        if not self.history:
            lost[:] = False  # the show starts with everyone's plan known
        self.age = np.where(lost, self.age + 1, 0)
        self.history = [predictions.copy()] + self.history[: self.H]
        ages = np.concatenate([self.age[i, nb] for i, nb in enumerate(neighbors)] or [np.zeros(0, int)])
        self.log.append((float(ages.mean()) if ages.size else 0.0, int(ages.max()) if ages.size else 0,
                         100.0 * float(lost.sum()) / max(self.n * (self.n - 1), 1)))

    def seen(self, i: int, ids: np.ndarray, fresh: np.ndarray) -> np.ndarray:
        """(len(ids), H+1, 3) what receiver i knows of drones `ids`: `fresh` where the link delivered this
        step, else the last received plan shifted by its age (last point held past its end) and moved to
        start at j's measured position, fresh[j, 0]."""
        return self.seen_pairs(np.full(len(ids), i), np.asarray(ids, int), fresh)

    def seen_pairs(self, receivers: np.ndarray, senders: np.ndarray, fresh: np.ndarray) -> np.ndarray:
        """`seen` for the links receivers[r] <- senders[r], (len(senders), H+1, 3)."""
        out = fresh[senders].copy()
        for row in np.flatnonzero(self.age[receivers, senders]):
            i, j = receivers[row], senders[row]
            age = int(self.age[i, j])
            old = self.history[min(age, len(self.history) - 1)][j]
            shift = min(age, self.H)
            stale = np.concatenate([old[shift:], np.repeat(old[-1:], shift, axis=0)])
            out[row] = stale + (fresh[j, 0] - stale[0])
        return out

    def stale(self, i: int, ids: np.ndarray) -> np.ndarray:
        """(len(ids),) bool: the neighbours whose plan is older than stale_after steps."""
        return self.age[i, ids] > self.faults.stale_after
