"""The local finite-horizon OCP of one drone, built once per shape and solved warm many times.

Multiple shooting over H steps (decision variables X_0..X_H, U_0..U_{H-1}); everything that changes
between solves is a parameter: the state, the last input, the reference, the neighbours' predicted
positions, the obstacles and the penalty weight 1/sigma. Costs (seed 003, DESIGN section 3):

    J   = sum_{h=1..H} q ||p_ref(h) - p(h)||^2 + sum_{h=0..H-1} ||u(h)||_R^2
    P   = sum of max(0, g_c)^2 over collision (ellipsoidal, Theta = diag(1, 1, c)), obstacle,
          workspace and (optionally) communication-range constraints g_c <= 0
    Jhat = J + P / sigma

Optional terms, off by default: formation keeping (seed 000) q_f sum_h sum_j ||p_i - p_j - d_ij,ref||^2
over the neighbours, with d_ij,ref the references' offset; temporal alignment (seed 003)
beta sum_h (t_i - t_ref)^2 with t = (distance to the leg's waypoint) / v_ref for the drone and for its
reference, i.e. being ahead of or behind the show's schedule.

Every term is a weighted sum of squares; `formulate` keeps the residuals (J = ||r_J||^2, P = ||r_P||^2)
and the dynamics beside the NLP, so the Gauss-Newton solver (gn_sqp.py) shares this one definition. Two
solvers take the same NLP: Ipopt (`LocalOCP`) and Gauss-Newton SQP (`gn_sqp.GaussNewtonSQP`); both keep
per-agent warm starts and the stall rule of `WarmStartedOCP`.

The h = 0 tracking term of the seed is a constant (the current position) and is left out. Collision
and obstacle terms use an inflated radius d_safe (1 + margin) so the exterior penalty pushes drones
apart before the true limit is reached.

With hard collision rows (`OCPShape.hard`) the plan also keeps every sample h = 1..H inside a box the
problem carries (`LocalProblem.box`: the workspace tightened by the motion's deviation between samples,
widened where the committed plan is outside it, `Fleet.boxes`), so the workspace holds in continuous time
and the committed plan stays feasible; the workspace penalty stays, and is zero inside.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from nbsdmpc.models import Model
from nbsdmpc.ocp.buffered import Buffered
from nbsdmpc.problem.disturbance import drifted

SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


@dataclass(frozen=True)
class OCPShape:
    """Everything fixed when the NLP is built; one solver per distinct shape."""

    horizon: int
    max_neighbors: int
    max_obstacles: int
    q: float
    r: tuple[float, ...]
    d_safe: float
    downwash: float
    margin: float
    d_com: float
    workspace_min: tuple[float, float, float]
    workspace_max: tuple[float, float, float]
    max_iter: int = 200
    tol: float = 1e-6
    q_formation: float = 0.0  # q_f of seed 000's formation-keeping term (0 = off)
    beta: float = 0.0  # beta of seed 003's temporal-alignment term (0 = off)
    v_ref: float = 1.0  # m/s, converts distance-to-waypoint into time-to-waypoint for the beta term
    solver: str = "ipopt"  # local solver: "ipopt" (LocalOCP) or "gn-sqp" (gn_sqp.GaussNewtonSQP)
    codegen: bool = False  # gn-sqp: compile its CasADi Functions with the C compiler (cached on disk)
    hard: bool = False  # hard collision rows (separating planes, separation.py), workspace box rows, rest at the end
    plane_slots: int = 0  # hard: separating-plane rows for this many neighbours, then obstacles
    keep_connected: bool = False  # the penalty on leaving d_com of a neighbour (off: not built, which saves time)


@dataclass(frozen=True)
class LocalProblem:
    """The data of one agent's solve. Arrays are horizon-aligned: row h-1 is time k+h, h = 1..H."""

    agent: int
    x0: np.ndarray  # (nx,)
    u_prev: np.ndarray  # (nu,) input applied in the previous control step
    altitude: float
    p_ref: np.ndarray  # (H, 3)
    neighbors: np.ndarray  # (M, H, 3) predicted positions, unused rows anywhere
    neighbor_mask: np.ndarray  # (M,) weight of each collision term: 0 = unused, 1 = the seed's (nash: 1 + g_i/g_j)
    connect_mask: np.ndarray  # (M,) 1 = keep within d_com of this neighbour
    obstacles: np.ndarray  # (O, H, 3) obstacle centres over the horizon
    obstacle_radius: np.ndarray  # (O,)
    obstacle_cylinder: np.ndarray  # (O,) 1 = vertical cylinder (horizontal distance), 0 = sphere
    obstacle_mask: np.ndarray  # (O,)
    sigma_inv: float  # penalty weight 1/sigma
    neighbor_offset: np.ndarray | None = None  # (M, H, 3) desired p_i - neighbor parameter (formation term)
    waypoint: np.ndarray | None = None  # (H, 3) the slot this leg heads for (temporal term)
    new_step: bool = True  # True: shift the warm start by one control step; False: same step again
    neighbor_scale: np.ndarray | None = None  # (M,) factor on the planning distance (stale plans), default 1
    drift: np.ndarray | None = None  # (3,) m/s disturbance estimate moving the position (wind), default 0
    plane_normal: np.ndarray | None = None  # (Mp, H, 3) hard rows: separating-plane normals (scaled), 0 = unused
    plane_lower: np.ndarray | None = None  # (Mp, H, 2) hard rows: n . q >= lower at each interval's start and end
    committed: tuple[np.ndarray, np.ndarray] | None = None  # hard rows: the committed plan's states (H+1, nx) and
    # inputs (H, nu), a feasible first guess
    box: tuple[np.ndarray, np.ndarray] | None = None  # hard rows: lower and upper corners (3,) every sample keeps to
    max_iter: int = 0  # gn-sqp: at most this many iterations, returning its best feasible iterate (0: shape's)


@dataclass(frozen=True)
class LocalSolution:
    agent: int
    success: bool
    status: str
    states: np.ndarray  # (H+1, nx) planned states, row 0 = x0
    inputs: np.ndarray  # (H, nu)
    positions: np.ndarray  # (H+1, 3)
    J: float  # tracking + effort cost
    P: float  # penalty
    Jhat: float  # J + sigma_inv P
    solve_time_s: float
    iterations: int


@dataclass(frozen=True)
class Formulation:
    """The symbolic NLP of one agent: decision vector w, parameters p, costs J and P, constraints.

    J = ||r_J||^2 and P = ||r_P||^2 (every term is a weighted sum of squares), and `x_next` is the
    dynamics the g rows `dynamics_rows` enforce, so a solver may eliminate the states (gn_sqp.py)."""

    w: ca.SX
    p: ca.SX
    J: ca.SX
    P: ca.SX
    g: ca.SX
    lbg: np.ndarray
    ubg: np.ndarray
    lbw: np.ndarray
    ubw: np.ndarray
    params: "_Params"
    X: ca.SX  # (nx, H+1) states
    U: ca.SX  # (nu, H) inputs
    x_next: ca.SX  # (nx, H) f(X_h, U_h) + the drift carry
    dynamics_rows: np.ndarray  # rows of g that fix X_0 and the dynamics (the rest: rate and path rows)
    plane_rows: np.ndarray  # rows of g that are hard collision rows (separating planes)
    r_J: ca.SX  # residuals of J
    r_P: ca.SX  # residuals of P


class _SumOfSquares:
    """A cost built term by term, weight * ||e||^2, that keeps the residuals sqrt(weight) * e."""

    def __init__(self):
        self.value, self.residuals = 0, []

    def add(self, *terms: ca.SX, weight=None) -> None:
        """Add weight * (||e_1||^2 + ... ) for vector terms e."""
        total = ca.sumsqr(terms[0])
        for e in terms[1:]:
            total = total + ca.sumsqr(e)
        self.value += total if weight is None else weight * total
        self.residuals += [e if weight is None else ca.sqrt(weight) * e for e in terms]

    def add_square(self, e: ca.SX, weight) -> None:
        """Add weight * e^2 for a scalar e."""
        self.value += weight * e**2
        self.residuals.append(ca.sqrt(weight) * e)

    def stacked(self) -> ca.SX:
        return ca.vertcat(*self.residuals) if self.residuals else ca.SX(0, 1)


def formulate(model: Model, shape: OCPShape) -> Formulation:
    """Build the multiple-shooting NLP of the module docstring."""
    m, s = model, shape
    H, M, O, nx, nu = s.horizon, s.max_neighbors, s.max_obstacles, m.nx, m.nu
    X = ca.SX.sym("X", nx, H + 1)
    U = ca.SX.sym("U", nu, H)
    par = _Params(nx, nu, H, M, O, s.plane_slots if s.hard else 0)
    p = par.symbols

    theta_inv = ca.DM([1.0, 1.0, 1.0 / s.downwash])
    lo, hi = ca.DM(s.workspace_min), ca.DM(s.workspace_max)
    R = ca.DM(s.r)

    J, P = _SumOfSquares(), _SumOfSquares()
    g, lbg, ubg = [X[:, 0] - p["x0"]], [np.zeros(nx)], [np.zeros(nx)]
    dynamics_rows, x_next, plane_rows = [np.arange(nx)], [], []
    du = m.du_max
    rate_rows = np.flatnonzero(np.isfinite(du)).tolist()
    rows = [m.state_names.index(a) for a in ("x", "y", "z") if a in m.state_names]
    carry = ca.SX.zeros(nx)
    carry[rows] = p["drift"][: len(rows)] * m.dt  # the estimated disturbance moves the position
    for h in range(H):
        f_h = m.f(X[:, h], U[:, h])
        x_next.append(f_h + carry)
        dynamics_rows.append(sum(map(len, lbg)) + np.arange(nx))
        g.append(X[:, h + 1] - f_h - carry)
        lbg.append(np.zeros(nx))
        ubg.append(np.zeros(nx))
        prev = p["u_prev"] if h == 0 else U[:, h - 1]
        if rate_rows:
            g.append((U[:, h] - prev)[rate_rows])
            lbg.append(-du[rate_rows])
            ubg.append(du[rate_rows])
        for expr, low, high in m.sym_path_constraints(X[:, h], U[:, h]):
            g.append(expr)
            lbg.append(np.atleast_1d(low))
            ubg.append(np.atleast_1d(high))
        J.add(ca.sqrt(R) * U[:, h])

        pos = m.sym_position(X[:, h + 1], p["altitude"])
        if s.hard:  # the interval [t_h, t_h+1] on this drone's side of each plane (separation.py)
            start = theta_inv * m.sym_position(X[:, h], p["altitude"])
            for j in range(par.Mp):
                normal, lower = p["plane_n"][j][:, h], p["plane_lo"][j][:, h]
                rows = [ca.dot(normal, theta_inv * pos) - lower[1]]
                if h > 0:  # the first interval starts at the measured state: a constant
                    rows.append(ca.dot(normal, start) - lower[0])
                g.append(ca.vertcat(*rows))
                plane_rows.append(sum(map(len, lbg)) + np.arange(len(rows)))
                lbg.append(np.zeros(len(rows)))
                ubg.append(np.full(len(rows), np.inf))
        if s.hard:  # the workspace box, tightened for the motion between samples (Fleet.boxes)
            for a in range(3):
                if ca.depends_on(pos[a], X[:, h + 1]):  # the unicycle's z is its fixed altitude
                    g.append(ca.vertcat(pos[a] - p["box_lo"][a], p["box_hi"][a] - pos[a]))
                    lbg.append(np.zeros(2))
                    ubg.append(np.full(2, np.inf))
        J.add(p["p_ref"][:, h] - pos, weight=s.q)
        for j in range(M):
            _slot_terms(J, P, s, pos, p["nbr"][j][:, h], p["nbr_scale"][j], p["nbr_mask"][j], p["conn_mask"][j],
                        p["nbr_off"][j][:, h])
        if s.beta > 0:
            t_i = ca.sqrt(ca.sumsqr(pos - p["waypoint"][:, h]) + 1e-9) / s.v_ref
            t_ref = ca.sqrt(ca.sumsqr(p["p_ref"][:, h] - p["waypoint"][:, h]) + 1e-9) / s.v_ref
            J.add_square(t_i - t_ref, s.beta)
        for o in range(O):
            rel = pos - p["obs"][o][:, h]
            flat = ca.vertcat(rel[0], rel[1], (1 - p["obs_cyl"][o]) * rel[2])
            clearance = ca.sqrt(ca.sumsqr(flat) + 1e-9) - p["obs_r"][o]
            P.add_square(ca.fmax(0, s.margin * s.d_safe - clearance), p["obs_mask"][o])
        P.add(ca.fmax(0, lo - pos), ca.fmax(0, pos - hi))
    if s.hard:  # the plan ends at rest, a safe invariant set: its shift is feasible next step
        for expr, low, high in m.sym_terminal(X[:, H], U[:, H - 1]):
            g.append(expr)
            lbg.append(np.atleast_1d(low))
            ubg.append(np.atleast_1d(high))

    xlb, xub = m.x_bounds
    ulb, uub = m.u_bounds
    return Formulation(
        w=ca.vertcat(ca.vec(X), ca.vec(U)), p=par.vector, J=J.value, P=P.value, g=ca.vertcat(*g),
        lbg=np.concatenate(lbg), ubg=np.concatenate(ubg),
        lbw=np.concatenate([np.tile(xlb, H + 1), np.tile(ulb, H)]),
        ubw=np.concatenate([np.tile(xub, H + 1), np.tile(uub, H)]), params=par,
        X=X, U=U, x_next=ca.horzcat(*x_next), dynamics_rows=np.concatenate(dynamics_rows),
        plane_rows=np.concatenate(plane_rows) if plane_rows else np.zeros(0, int),
        r_J=J.stacked(), r_P=P.stacked(),
    )


def _slot_terms(J: _SumOfSquares, P: _SumOfSquares, s: OCPShape, pos: ca.SX, nbr: ca.SX, scale: ca.SX, mask: ca.SX,
                connect: ca.SX, offset: ca.SX) -> None:
    """What one neighbour slot adds to J and P at one sample: the pair penalty (ellipsoidal, inflated radius
    scaled by `scale`), the communication range and the formation term where they are on."""
    rel = ca.DM([1.0, 1.0, 1.0 / s.downwash]) * (pos - nbr)
    dist = ca.sqrt(ca.sumsqr(rel) + 1e-9)
    P.add_square(ca.fmax(0, s.d_safe * (1.0 + s.margin) * scale - dist), mask)
    if s.keep_connected:
        gap = ca.sqrt(ca.sumsqr(pos - nbr) + 1e-9) - s.d_com
        P.add_square(ca.fmax(0, gap), connect)
    if s.q_formation > 0:
        J.add(pos - nbr - offset, weight=s.q_formation * mask)


def slot_costs(shape: OCPShape) -> ca.Function:
    """(J, P) that one neighbour slot adds over h = 1..H, from the drone's and the neighbour's tracks (3H,
    h-major like LocalProblem.neighbors), the slot's scale, masks and formation offset (3H): the part of a
    drone's costs another drone's plan enters (neighbourhood.py)."""
    H = shape.horizon
    own, nbr, offset = ca.SX.sym("own", 3 * H), ca.SX.sym("nbr", 3 * H), ca.SX.sym("offset", 3 * H)
    scale, mask, connect = ca.SX.sym("scale"), ca.SX.sym("mask"), ca.SX.sym("connect")
    J, P = _SumOfSquares(), _SumOfSquares()
    for h in range(H):
        rows = slice(3 * h, 3 * h + 3)
        _slot_terms(J, P, shape, own[rows], nbr[rows], scale, mask, connect, offset[rows])
    return ca.Function("slot_costs", [own, nbr, scale, mask, connect, offset], [J.value, P.value])


class LocalCosts:
    """J and P of given plans against given problems, without solving (NBS disagreement, logs)."""

    def __init__(self, model: Model, shape: OCPShape, form: Formulation | None = None):
        form = form or formulate(model, shape)
        self.params = form.params
        self.function = ca.Function("costs", [form.w, form.p], [form.J, form.P], ["w", "p"], ["J", "P"])
        self._buffered = Buffered(self.function)

    def __call__(self, prob: LocalProblem, states: np.ndarray, inputs: np.ndarray) -> tuple[float, float]:
        return self.values(np.concatenate([np.ravel(states), np.ravel(inputs)]), self.params.pack(prob))

    def values(self, w: np.ndarray, pvec: np.ndarray) -> tuple[float, float]:
        """J and P of the decision vector w under the packed parameters pvec."""
        out = self._buffered(w=w, p=pvec)
        return float(out["J"][0]), float(out["P"][0])


class WarmStartedOCP:
    """What every local solver of the NLP shares: parameters, costs, per-agent warm starts (shifted by one
    step), and the stall rule. Subclasses build a solver and implement `_run` (one solve from a guess)."""

    duals = True  # the solver warm-starts from multipliers (False: the guesses carry zeros, not shifted ones)

    def __init__(self, model: Model, shape: OCPShape, form: Formulation):
        self.model, self.shape = model, shape
        self.costs = LocalCosts(model, shape, form)
        self.params = form.params
        self.lbg, self.ubg, self.lbw, self.ubw = form.lbg, form.ubg, form.lbw, form.ubw
        self.nw = form.w.shape[0]
        self._warm: dict[int, dict[str, np.ndarray]] = {}
        self._pursuit: dict[int, tuple[tuple, dict[str, np.ndarray]]] = {}  # agent: (its start and reference, guess)

    # ---- solving ----
    def solve_batch(self, problems: list[LocalProblem]) -> list[LocalSolution]:
        """Each problem in turn (the executors' entry point; the QP planners batch theirs)."""
        return [self.solve(p) for p in problems]

    def solve(self, prob: LocalProblem) -> LocalSolution:
        """Solve one agent's NLP, warm-started from its last solution (shifted when `new_step`).

        A plan that stalls (moves less than 5 % of the way to a reference more than d_safe / 2 away)
        sits on a stationary point such as the unicycle's V = 0, where the heading has no gradient;
        it is solved again from the model's pursuit guess and the lower Jhat is kept.
        """
        pvec = self.params.pack(prob)
        best, warm = self._run(prob, pvec, self._initial_guess(prob))
        if self._stalled(prob, best):
            other, other_warm = self._run(prob, pvec, self._pursuit_guess(prob))
            spent = best.solve_time_s + other.solve_time_s
            if other.success and (not best.success or other.Jhat < best.Jhat):
                best, warm = other, other_warm
            best = replace(best, solve_time_s=spent)
        if best.success:
            self._warm[prob.agent] = warm
        else:
            self._warm.pop(prob.agent, None)
        return best

    def _run(self, prob: LocalProblem, pvec: np.ndarray,
             guess: dict[str, np.ndarray]) -> tuple[LocalSolution, dict[str, np.ndarray]]:
        raise NotImplementedError

    def _solution(self, prob: LocalProblem, pvec: np.ndarray, w: np.ndarray, success: bool, status: str,
                  elapsed: float, iterations: int, costs: tuple[float, float] | None = None) -> LocalSolution:
        """The LocalSolution of the decision vector w (states, inputs; J and P by the shared costs unless
        the solver evaluated them already)."""
        H, nx, nu = self.shape.horizon, self.model.nx, self.model.nu
        states = w[: nx * (H + 1)].reshape(H + 1, nx)
        inputs = w[nx * (H + 1):].reshape(H, nu)
        J, P = costs or self.costs.values(w, pvec)
        positions = self.model.positions(states, np.full(H + 1, prob.altitude))
        return LocalSolution(
            agent=prob.agent, success=success, status=status, states=states, inputs=inputs,
            positions=positions, J=J, P=P, Jhat=J + prob.sigma_inv * P, solve_time_s=elapsed,
            iterations=iterations,
        )

    def _stalled(self, prob: LocalProblem, sol: LocalSolution) -> bool:
        gap = float(np.linalg.norm(prob.p_ref[-1] - sol.positions[0]))
        carried = 0.0 if prob.drift is None else np.asarray(prob.drift) * self.shape.horizon * self.model.dt
        moved = float(np.linalg.norm(sol.positions[-1] - sol.positions[0] - carried))  # by its own inputs
        return gap > self.shape.d_safe / 2 and moved < 0.05 * gap

    def _pursuit_guess(self, prob: LocalProblem) -> dict[str, np.ndarray]:
        """States and inputs of the model's pursuit law, zero multipliers. Kept per agent for as long as its
        start and reference stay the same: the bargaining's solves of one control step ask for it again (in a
        jam, where many plans stall, flying the law cost 6 % of a run)."""
        key = tuple(None if a is None else np.asarray(a, float).tobytes()
                    for a in (prob.x0, prob.u_prev, prob.p_ref, prob.drift))
        kept = self._pursuit.get(prob.agent)
        if kept is None or kept[0] != key:
            kept = (key, self._flown_guess(prob, self.model.pursuit(prob.x0, prob.u_prev, prob.p_ref)))
            self._pursuit[prob.agent] = kept
        return {name: value.copy() for name, value in kept[1].items()}

    def _flown_guess(self, prob: LocalProblem, inputs: np.ndarray) -> dict[str, np.ndarray]:
        """`inputs` (H, nu) flown from x0 (with the drift carry, as the NLP's dynamics), zero multipliers."""
        states = [np.asarray(prob.x0, float)]
        for u in inputs:
            x = self.model.step(states[-1], u)[0]
            if prob.drift is not None:
                x = drifted(self.model, x[None], np.asarray(prob.drift)[None])[0]
            states.append(x)
        w = np.concatenate([np.ravel(states), np.ravel(inputs)])
        return {"x": w, "lam_x": np.zeros(self.nw), "lam_g": np.zeros(len(self.lbg))}

    def _initial_guess(self, prob: LocalProblem) -> dict[str, np.ndarray]:
        """Last solution (shifted by one step for a new control step; bound multipliers shifted with it,
        constraint multipliers reused), else the model's pursuit law."""
        H, nx, nu = self.shape.horizon, self.model.nx, self.model.nu
        ng = len(self.lbg)
        last = self._warm.get(prob.agent)
        if last is not None and not prob.new_step:
            return last
        if prob.committed is not None:  # feasible by construction: start every new step from it
            guess = {"x": np.concatenate([np.ravel(prob.committed[0]), np.ravel(prob.committed[1])])}
        elif last is None:
            return self._pursuit_guess(prob)
        else:
            guess = {"x": _shift(last["x"], nx, nu, H, prob.x0)}
        if last is None or not self.duals:
            guess.update(lam_x=np.zeros(self.nw), lam_g=np.zeros(ng))
        else:
            guess.update(lam_x=_shift_duals(last["lam_x"], nx, nu, H),
                         lam_g=np.zeros(ng) if len(last["lam_g"]) != ng else last["lam_g"])
        return guess


class LocalOCP(WarmStartedOCP):
    """The NLP of one agent for a given model and shape, solved by Ipopt, with per-agent warm starts."""

    def __init__(self, model: Model, shape: OCPShape):
        form = formulate(model, shape)
        super().__init__(model, shape, form)
        nlp = {"x": form.w, "p": form.p, "f": form.J + form.params.symbols["sigma_inv"] * form.P, "g": form.g}
        opts = {
            "print_time": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.max_iter": shape.max_iter,
            "ipopt.tol": shape.tol,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.mu_strategy": "adaptive",
        }
        self.solver = ca.nlpsol("local_ocp", "ipopt", nlp, opts)

    def _run(self, prob: LocalProblem, pvec: np.ndarray,
             guess: dict[str, np.ndarray]) -> tuple[LocalSolution, dict[str, np.ndarray]]:
        start = time.perf_counter()
        try:
            sol = self.solver(
                x0=guess["x"], lam_x0=guess["lam_x"], lam_g0=guess["lam_g"], p=pvec,
                lbx=self.lbw, ubx=self.ubw, lbg=self.lbg, ubg=self.ubg,
            )
            stats = self.solver.stats()
        except RuntimeError as exc:  # CasADi raises when the solver cannot run at all: a failed solve
            sol = {"x": guess["x"], "lam_x": guess["lam_x"], "lam_g": guess["lam_g"]}
            stats = {"success": False, "return_status": f"error: {str(exc).splitlines()[0][:80]}"}
        elapsed = time.perf_counter() - start
        w = np.asarray(sol["x"]).ravel()
        status = str(stats.get("return_status", "unknown"))
        success = (bool(stats.get("success", False)) or status in SUCCESS_STATUSES) and bool(np.all(np.isfinite(w)))
        solution = self._solution(prob, pvec, w, success, status, elapsed, int(stats.get("iter_count", -1)))
        warm = {"x": w, "lam_x": np.asarray(sol["lam_x"]).ravel(), "lam_g": np.asarray(sol["lam_g"]).ravel()}
        return solution, warm


def _shift(w: np.ndarray, nx: int, nu: int, H: int, x0: np.ndarray) -> np.ndarray:
    """Shift a multiple-shooting guess one step forward, repeating the last state and input."""
    X = w[: nx * (H + 1)].reshape(H + 1, nx)
    U = w[nx * (H + 1):].reshape(H, nu)
    X = np.vstack([X[1:], X[-1:]])
    X[0] = x0
    U = np.vstack([U[1:], U[-1:]])
    return np.concatenate([X.ravel(), U.ravel()])


def _shift_duals(lam: np.ndarray, nx: int, nu: int, H: int) -> np.ndarray:
    X = lam[: nx * (H + 1)].reshape(H + 1, nx)
    U = lam[nx * (H + 1):].reshape(H, nu)
    return np.concatenate([np.vstack([X[1:], X[-1:]]).ravel(), np.vstack([U[1:], U[-1:]]).ravel()])


UNBOUNDED = 1e9  # m: the box rows of a problem without a box never bind


class _Params:
    """Layout of the parameter vector p: named symbolic slices and the matching numeric packing."""

    def __init__(self, nx: int, nu: int, H: int, M: int, O: int, Mp: int):
        self.H, self.M, self.O, self.Mp = H, M, O, Mp
        self.sizes = {
            "x0": nx, "u_prev": nu, "altitude": 1, "p_ref": 3 * H, "nbr": 3 * H * M, "nbr_mask": M,
            "conn_mask": M, "nbr_off": 3 * H * M, "waypoint": 3 * H, "obs": 3 * H * O, "obs_r": O, "obs_cyl": O, "obs_mask": O, "sigma_inv": 1,
            "nbr_scale": M, "drift": 3, "plane_n": 3 * H * Mp, "plane_lo": 2 * H * Mp, "box_lo": 3, "box_hi": 3,
        }
        self.vector = ca.SX.sym("p", sum(self.sizes.values()))
        self.symbols: dict = {}
        offset = 0
        for name, size in self.sizes.items():
            self.symbols[name] = self.vector[offset:offset + size]
            offset += size
        sym = self.symbols
        sym["p_ref"] = ca.reshape(sym["p_ref"], 3, H)
        sym["nbr"] = [ca.reshape(sym["nbr"][3 * H * j:3 * H * (j + 1)], 3, H) for j in range(M)]
        sym["nbr_off"] = [ca.reshape(sym["nbr_off"][3 * H * j:3 * H * (j + 1)], 3, H) for j in range(M)]
        sym["waypoint"] = ca.reshape(sym["waypoint"], 3, H)
        sym["obs"] = [ca.reshape(sym["obs"][3 * H * o:3 * H * (o + 1)], 3, H) for o in range(O)]
        sym["plane_n"] = [ca.reshape(sym["plane_n"][3 * H * j:3 * H * (j + 1)], 3, H) for j in range(Mp)]
        sym["plane_lo"] = [ca.reshape(sym["plane_lo"][2 * H * j:2 * H * (j + 1)], 2, H) for j in range(Mp)]

    def pack(self, prob: LocalProblem) -> np.ndarray:
        """The numeric p for one problem (column-major 3 x H blocks to match ca.reshape)."""
        return np.concatenate([
            prob.x0, prob.u_prev, [prob.altitude], prob.p_ref.ravel(),
            np.asarray(prob.neighbors, float).reshape(self.M, self.H, 3).ravel(),
            prob.neighbor_mask, prob.connect_mask,
            np.zeros(3 * self.H * self.M) if prob.neighbor_offset is None
            else np.asarray(prob.neighbor_offset, float).reshape(self.M, self.H, 3).ravel(),
            (prob.p_ref if prob.waypoint is None else np.asarray(prob.waypoint, float)).ravel(),
            np.asarray(prob.obstacles, float).reshape(self.O, self.H, 3).ravel(),
            prob.obstacle_radius, prob.obstacle_cylinder, prob.obstacle_mask, [prob.sigma_inv],
            np.ones(self.M) if prob.neighbor_scale is None else prob.neighbor_scale,
            np.zeros(3) if prob.drift is None else prob.drift,
            np.zeros(3 * self.H * self.Mp) if prob.plane_normal is None or not self.Mp
            else np.asarray(prob.plane_normal, float).reshape(self.Mp, self.H, 3).ravel(),
            np.full(2 * self.H * self.Mp, -1.0) if prob.plane_lower is None or not self.Mp
            else np.asarray(prob.plane_lower, float).reshape(self.Mp, self.H, 2).ravel(),
            np.full(3, -UNBOUNDED) if prob.box is None else prob.box[0],
            np.full(3, UNBOUNDED) if prob.box is None else prob.box[1],
        ])
