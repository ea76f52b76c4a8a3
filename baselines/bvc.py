"""Buffered Voronoi Cells (`bvc`, the comparison of seed 000): the QP DMPC of `qp_dmpc` with the
on-demand rows replaced by each drone's buffered Voronoi cell, imposed at EVERY step of the horizon.

In the Θ-scaled space q = Θ⁻¹ p (Θ = diag(1, 1, c)) the cell of drone i against neighbour j is the
half-space on i's side of the bisector of the current positions q_i, q_j, shifted towards i by r / 2
(r = d_safe (1 + margin)): with n = (q_j - q_i) / ||q_j - q_i||,

    nᵀ Θ⁻¹ p_i(h) <= nᵀ (q_i + q_j) / 2 - r / 2,   h = 1..K,

so two drones in their cells are at least r apart (ellipsoidally). Rows are built for the
`max_constraints` nearest neighbours (ellipsoidally). A double integrator moving towards a cell
boundary may be unable to stop inside it, so the rows are soft like those of `qp-dmpc`: one slack
ε_j <= 0 per neighbour shared by its K rows, with the same linear + quadratic penalty.
"""

from __future__ import annotations

import numpy as np

from baselines.qp_dmpc import QPDMPC, QPSettings, Rows


class BVC(QPDMPC):
    name = "bvc"
    soft = True

    def row_layout(self, settings: QPSettings, n_agents: int) -> tuple[int, tuple[int, ...]]:
        """K rows per neighbour (the `max_constraints` nearest), one slack per neighbour."""
        self.max_neighbors = min(settings.max_constraints, max(n_agents - 1, 1))
        return self.max_neighbors * self.K, tuple(np.repeat(np.arange(self.max_neighbors), self.K).tolist())

    def collision_rows(self, predictions: np.ndarray) -> list[Rows]:
        """The buffered Voronoi cell of every drone at its current position, at all K steps."""
        q = predictions[:, 0] / self.theta
        steps = np.arange(1, self.K + 1)
        out = []
        for i in range(len(q)):
            gap = np.linalg.norm(q - q[i], axis=1)
            gap[i] = np.inf
            js = np.argsort(gap, kind="stable")[: self.max_neighbors]
            js = js[np.isfinite(gap[js])]
            n = (q[js] - q[i]) / np.maximum(gap[js], 1e-9)[:, None]
            nu = -n / self.theta  # (−Θ⁻¹ n)ᵀ p >= r/2 − nᵀ (q_i + q_j)/2
            rho = self.radius / 2 - np.sum(n * (q[i] + q[js]) / 2, axis=1)
            # row m = neighbour m // K at step m % K + 1, matching the slack layout of row_layout
            out.append(Rows(np.tile(steps, len(js)), np.repeat(nu, self.K, axis=0), np.repeat(rho, self.K),
                            np.ones(len(js) * self.K)))
        return out
