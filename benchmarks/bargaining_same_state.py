"""Bargaining variants compared from the same states (run from the repo root; Linux: uses os.fork).

    python benchmarks/bargaining_same_state.py antipodal_circle --agents 20 --steps 80:200:6 \
        --variant base --variant gs:mode=gauss-seidel --variant col:mode=colored

The closed-loop convergence study cannot rank bargaining variants: each variant flies its own trajectory,
so its sampled steps are other states. Here one base run (default settings, one process) forks at every
sampled step; each child flies one variant's step from the identical planner state (committed plans, warm
starts) and sends back its outcome. The parent solves the centralized NBS (nash.solve) started from every
variant's outcome and takes the best log-product found, or the best outcome, as the reference, so every
variant's gap is measured against the same, best known, bargain. Prints one line per step and a summary.
"""

from __future__ import annotations

import argparse
import os
import pickle
import time
from dataclasses import replace

import numpy as np

from nbsdmpc.planners import nash
from nbsdmpc.planners.nbs import NBSDMPC
from nbsdmpc.problem import scenario
from nbsdmpc.sim.closed_loop import simulate


def parse_variant(text: str) -> tuple[str, dict]:
    """'name:key=value,key=value' -> (name, overrides); values as int, float, true/false or text."""
    name, _, rest = text.partition(":")
    overrides = {}
    for item in filter(None, rest.split(",")):
        key, value = item.split("=")
        overrides[key] = _value(value)
    return name, overrides


def _value(text: str):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text, text)


class Forking(NBSDMPC):
    """NBS-DMPC that, at the sampled steps, first flies every variant's step in a forked child."""

    def __init__(self, steps: set[int], variants: dict[str, dict], **overrides):
        super().__init__(**overrides)
        self.sampled, self.variants, self.rows = steps, variants, []

    def step(self, k, states, u_prev):
        if k in self.sampled:
            self._compare(k, {name: self._forked(k, states, u_prev, over) for name, over in self.variants.items()})
        return super().step(k, states, u_prev)

    def _forked(self, k, states, u_prev, overrides: dict) -> dict:
        read, write = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: one variant's step, its outcome down the pipe, exit
            os.close(read)
            try:
                self.bargain = replace(self.bargain, **overrides)
                start = time.perf_counter()
                _, info = super().step(k, states, u_prev)
                out = dict(iterations=info.iterations, fallbacks=info.ir_fallbacks, time=time.perf_counter() - start,
                           **self._outcome(k, states, u_prev))
            except Exception as exc:  # reported to the parent, never a hung pipe
                out = dict(error=repr(exc))
            with os.fdopen(write, "wb") as f:
                pickle.dump(out, f)
            os._exit(0)
        os.close(write)
        with os.fdopen(read, "rb") as f:
            out = pickle.load(f)
        os.waitpid(pid, 0)
        if "error" in out:
            raise RuntimeError(out["error"])
        return out

    def _outcome(self, k, states, u_prev) -> dict:
        """What the parent needs to evaluate this step's outcome: the joint problems and both profiles."""
        last, fleet = self.last_step, self.fleet
        positions = np.array([s.positions for s in last.final])
        problems = fleet.problems(k, states, u_prev, positions, last.neighbors,
                                  np.full(fleet.n, 1 / self.settings.sigma), False)
        profile = (lambda plans: (np.array([s.states for s in plans]), np.array([s.inputs for s in plans])))
        return dict(problems=problems, neighbors=last.neighbors, shape=fleet.shape,
                    disagreement=profile(last.disagreement), final=profile(last.final))

    def _compare(self, k: int, outs: dict[str, dict]) -> None:
        first = next(iter(outs.values()))
        costs = nash.JointCosts(self.fleet.model, first["shape"], first["problems"], first["neighbors"])
        sigma_inv = 1 / self.settings.sigma
        Jd, Pd = costs(*first["disagreement"])
        d, B = Jd + sigma_inv * Pd, nash.players(Pd)
        if not len(B):
            return
        mine, reference = {}, -np.inf
        for name, out in outs.items():
            J, P = costs(*out["final"])
            mine[name] = nash.log_product(d, J + sigma_inv * P, B)
            central = nash.solve(costs, d, sigma_inv, B, *out["final"])
            if central.success and np.isfinite(central.log_product):
                reference = max(reference, central.log_product)
        reference = max(reference, *mine.values())
        for name, out in outs.items():
            self.rows.append(dict(step=k, variant=name, players=len(B), gap=reference - mine[name],
                                  iterations=out["iterations"], fallbacks=out["fallbacks"], time_s=out["time"]))
        print(k, len(B), {n: (round(reference - v, 3), outs[n]["iterations"], outs[n]["fallbacks"],
                              f"{outs[n]['time']:.1f} s") for n, v in mine.items()}, flush=True)


def summary(rows: list[dict], names: list[str]) -> list[str]:
    """Per variant: steps compared, gap median / p90, steps within 0.1, infinite gaps, iterations and step
    time median."""
    out = []
    for name in names:
        gap = np.array([r["gap"] for r in rows if r["variant"] == name])
        if not len(gap):
            continue
        its = [r["iterations"] for r in rows if r["variant"] == name]
        times = [r["time_s"] for r in rows if r["variant"] == name]
        out.append(f"{name}: {len(gap)} steps, gap median {np.median(gap):.3g}, p90 {np.percentile(gap, 90):.3g}, "
                   f"<= 0.1 in {int((gap <= 0.1).sum())}, infinite in {int(np.isinf(gap).sum())}, "
                   f"iterations median {np.median(its):g}, step time median {np.median(times):.3g} s")
    return out


def run(name: str, agents: int | None, steps: range, variants: dict[str, dict]) -> list[dict]:
    """The base run up to the last sampled step; the comparison rows."""
    sc = scenario.load(name, n_agents=agents)
    planner = Forking(set(steps), variants, workers=1)
    simulate(sc, planner, n_steps=steps.stop, progress=False)
    return planner.rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario")
    parser.add_argument("--agents", type=int, default=None)
    parser.add_argument("--steps", default="80:200:6", help="start:stop:every of the sampled steps")
    parser.add_argument("--variant", action="append", default=[], help="name[:key=value,...] (repeatable)")
    args = parser.parse_args()
    variants = dict(parse_variant(v) for v in (args.variant or ["base"]))
    rows = run(args.scenario, args.agents, range(*map(int, args.steps.split(":"))), variants)
    print("\n".join(summary(rows, list(variants))))


if __name__ == "__main__":
    main()
