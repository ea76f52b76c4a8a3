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

Obstacles get the same treatment: at every step h = 1..K, the plane separating the drone's current
position p_i from the obstacle's centre c_o(h) at that step (scripted for moving obstacles), shifted
by the obstacle's planning radius R_o = radius_o + margin d_safe (see `qp_dmpc`):

    nᵀ p(h) >= nᵀ c_o(h) + R_o,   n = (p_i - c_o(h)) / ||p_i - c_o(h)||   (horizontal for a vertical cylinder),

so staying at p_i satisfies every row (when p_i is outside R_o), as staying in one's cell does;
one slack per obstacle shared by its K rows. The formation term is the one of `qp_dmpc`.
"""

from __future__ import annotations

import numpy as np

from baselines.qp_dmpc import QPDMPC, QPSettings, Rows, clearance_offsets


class BVC(QPDMPC):
    name = "bvc"
    soft = True
    detour = True

    def row_layout(self, settings: QPSettings, n_agents: int, n_obstacles: int) -> tuple[int, tuple[int, ...]]:
        """K rows per neighbour (the `max_constraints` nearest), then K per obstacle; one slack per K rows."""
        self.max_neighbors = min(settings.max_constraints, max(n_agents - 1, 1))
        blocks = self.max_neighbors + n_obstacles
        return blocks * self.K, tuple(np.repeat(np.arange(blocks), self.K).tolist())

    def obstacle_rows(self, predictions: np.ndarray, tracks: np.ndarray) -> list[Rows]:
        """Every obstacle's separating plane from each drone's current position, shifted by R_o, at all K steps."""
        steps = np.arange(1, self.K + 1)
        out = []
        for i in range(len(predictions)):
            d = clearance_offsets(predictions[i, 0], tracks, self.cylinder)  # (O, K, 3) p_i - c_o(h)
            norm = np.linalg.norm(d, axis=2, keepdims=True)
            n = np.where(norm > 1e-9, d / np.maximum(norm, 1e-9), np.array([1.0, 0.0, 0.0]))
            rho = np.sum(n * tracks, axis=2) + self.obstacle_radius[:, None]
            # block o = rows o*K .. o*K + K-1, after the neighbours' blocks (row_layout)
            out.append(Rows(np.tile(steps, len(d)), n.reshape(-1, 3), rho.reshape(-1), np.ones(d.shape[0] * self.K)))
        return out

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
