"""Fear-aware routes: the cost to go of every move when a move costs one cell plus the fear it
causes (Eq. 2), for the shield's preferences (``route_preferences``) and the PIBT planner.

A move from cell c along unit step u_k costs ``1 + weight · P^f(c + e·u_k, e·u_k/Δt)``: the fear it
causes at its end cell with its velocity, against the humans where they are now (the same number
as the observation's fear feature F_i[k] for a UAV at c). Humans walk at about a tenth of a cell per
step, so the fields are rebuilt as they age (``FearRoutes``) and each UAV follows the first move
of its cheapest path.
Unlike a cost per cell, a move away from a person or alongside one costs just its cell, so the
route keeps to the shortest path wherever it scares nobody and leaves it only where it would.

The cost to go from every free cell to a destination is one Dijkstra on the transposed move graph.
The graph has a node per free cell of the world; ``ROUTE_CELL_LIMIT`` bounds the worlds it is built
for (``FearRoutes.available``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .fear import human_context, human_pairs
from .params import DEFAULT_PARAMS, HOVER, Params
from .world import World

#: Worlds with more free cells than this get no route field: a step that rebuilds fields builds
#: the move graph (about 10 ms for the paper's 8,203 free cells) and runs a Dijkstra per field
#: (about 1.3 ms there), both growing with the cells: at this limit, 16 rebuilt fields take about
#: 60 ms of the 100 ms tick.
ROUTE_CELL_LIMIT = 15_000
#: Cost to go of a cell from which the destination cannot be reached.
UNREACHABLE = float(1 << 20)
#: Extra cost of a move into a cell the shield keeps clear of a person (``Params.human_clearance``
#: from a predicted centre): a route goes round someone standing in its way instead of waiting.
HUMAN_CELL_COST = 100.0
#: ``route_preferences`` spans at most e^−60 … 1, within float32 (the service's preferences).
PREFERENCE_SPAN = 60.0


@dataclass(frozen=True)
class RouteSettings:
    """How the service (``service.engine.Engine``) and the evaluation's ``pharos:route=…`` weight
    the policy's preferences by the route: ``route_preferences(costs, sharpness, p ** temper)``
    with ``FearRoutes(world, fear, max_age=max_age)``. docs/evaluation/README.md has what each
    setting bought on the development seeds."""

    fear: float = 10.0
    """Fear weight of a move's cost (0: no routes, the policy's preferences as they are)."""
    sharpness: float = 10.0
    """How strongly a cheaper route outranks the policy: e^−sharpness per cell of cost."""
    temper: float = 0.1
    """Exponent on the policy's probabilities: below 1 the policy only breaks the route's near-ties."""
    max_age: int = 1
    """Steps a destination's field is kept before it is rebuilt against the humans of the day
    (steps that ask for routes: a tick with no UAV on a mission ages nothing)."""
    rebuild_limit: int = 16
    """At most this many old fields are rebuilt in a step, the oldest first (a new destination's
    is always built): it bounds a step's cost for large fleets, whose fields then age a little."""


class FearRoutes:
    """Fear-weighted cost to go on one world, for the destinations asked, step after step.

    Each destination's field is kept and rebuilt once it is ``max_age`` steps old (1: every
    step; at most ``rebuild_limit`` old ones a step, the oldest first), or when ``blocked``
    changes; the UAV's own move is always costed against the humans of
    this step. Humans walk about a tenth of a cell per step, so a field a few steps old differs
    little, and a service with many destinations spreads their rebuilding over the steps."""

    def __init__(
        self,
        world: World,
        weight: float,
        params: Params = DEFAULT_PARAMS,
        max_age: int = 1,
        rebuild_limit: int | None = None,
    ):
        if not weight >= 0:
            raise ValueError(f"route fear weight must be ≥ 0, got {weight}")
        if max_age < 1:
            raise ValueError(f"route max_age must be ≥ 1 step, got {max_age}")
        self.world, self.weight, self.params, self.max_age = world, float(weight), params, int(max_age)
        self.rebuild_limit = rebuild_limit
        self.available = not world.chunked and len(world.free_keys) <= ROUTE_CELL_LIMIT
        self._fields: dict[int, tuple[int, np.ndarray]] = {}  # destination → (step built, field)
        self._step = 0
        self._closed: np.ndarray | None = None

    def costs(
        self,
        keys: np.ndarray,
        goals: np.ndarray,
        human_pos: np.ndarray,
        human_vel: np.ndarray,
        blocked: np.ndarray | None = None,
    ) -> np.ndarray:
        """(N, 7) cost of each action and the cheapest way on from its cell, for UAVs at padded
        keys ``keys`` bound for ``goals`` (N,), humans (H, 2) positions and velocities; one call
        is one step. Column HOVER is the cost to go from where the UAV is; a move's column adds
        its own fear (its cell of cost is common to every move and left out, so a move one cell
        closer on a fear-free way ranks below hovering by exactly one). ``blocked`` (npad,) bool
        may close more cells than the world's buildings (constraints); inf for a move into a
        closed cell."""
        if not self.available:
            raise ValueError("route fields are built for worlds of at most ROUTE_CELL_LIMIT free cells")
        if not len(keys):
            return np.zeros((0, 7))
        world = self.world
        closed = world.blocked if blocked is None else (world.blocked | blocked)
        if self._closed is None or not np.array_equal(closed, self._closed):
            self._fields.clear()
            self._closed = closed.copy()
        self._step += 1
        unique, inverse = np.unique(goals, return_inverse=True)
        new = [g for g in unique.tolist() if g not in self._fields]
        old = [
            g
            for g in unique.tolist()
            if g in self._fields and self._step - self._fields[g][0] >= self.max_age
        ]
        if self.rebuild_limit is not None and len(old) > self.rebuild_limit:
            old = sorted(old, key=lambda g: self._fields[g][0])[: self.rebuild_limit]
        stale = new + old
        if stale:
            dist = self._dijkstra(closed, np.array(stale), human_pos, human_vel)
            for g, field in zip(stale, dist, strict=True):
                self._fields[g] = (self._step, field)
        if len(self._fields) > 4 * len(unique) + 16:  # forget destinations nobody flies to any more
            for g in self._fields.keys() - set(unique.tolist()):
                del self._fields[g]
        targets = keys[:, None] + world.action_offsets
        out = np.stack([self._fields[g][1] for g in unique.tolist()])[inverse[:, None], targets]
        here = world.cell_centre(world.key_to_index(keys))
        own = human_context(
            here[None], np.zeros_like(here)[None], human_pos[None], human_vel[None], world.cell, self.params
        ).fear_features[0, :, 1:]
        out[:, 1:] += self.weight * own + HUMAN_CELL_COST * self._near_humans(
            targets[:, 1:], human_pos, human_vel
        )
        out[:, 1:] = np.where(closed[targets[:, 1:]], np.inf, out[:, 1:])
        return out

    def _near_humans(self, keys: np.ndarray, human_pos: np.ndarray, human_vel: np.ndarray) -> np.ndarray:
        """Whether each cell's centre (keys, any shape) lies within ``human_clearance`` of a
        person's predicted centre (position + velocity · Δt at h̄): cells the shield keeps clear."""
        p = self.params
        flat = keys.reshape(-1)
        out = np.zeros(flat.shape, dtype=bool)
        if len(human_pos) and len(flat):
            centres = self.world.cell_centre(self.world.key_to_index(flat))
            predicted = human_pos + human_vel * p.dt
            pairs = human_pairs(centres[None], predicted[None], p.human_clearance, p.human_height)
            out[pairs.uav] = True
        return out.reshape(keys.shape)

    def _dijkstra(self, closed, goals, human_pos, human_vel) -> np.ndarray:
        """(G, npad) cost to go to each of ``goals`` from every cell, against these humans."""
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import dijkstra

        world = self.world
        free = np.flatnonzero(~closed)
        centre = world.cell_centre(world.key_to_index(free))
        context = human_context(
            centre[None],
            np.zeros_like(centre)[None],
            human_pos[None],
            human_vel[None],
            world.cell,
            self.params,
        )
        move_fear = context.fear_features[0, :, 1:]  # (F, 6): the fear of each move from each cell
        near = np.zeros(world.npad, dtype=bool)
        near[free] = self._near_humans(free, human_pos, human_vel)
        rows, cols, weights = [], [], []
        for k, off in enumerate(world.action_offsets[1:].tolist()):
            n = free + off
            ok = ~closed[n]
            rows.append(n[ok])
            cols.append(free[ok])
            weights.append(1.0 + self.weight * move_fear[ok, k] + HUMAN_CELL_COST * near[n[ok]])
        rows, cols, weights = np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)
        # transposed graph: the edge n → c weighs the move c → n, so Dijkstra from a destination
        # gives the cost of the cheapest path from every cell to it
        graph = csr_matrix((weights, (rows, cols)), shape=(world.npad, world.npad))
        dist = dijkstra(graph, directed=True, indices=goals)
        return np.where(np.isfinite(dist), dist, UNREACHABLE)


def route_preferences(
    costs: np.ndarray, sharpness: float, prior: np.ndarray | None = None, temper: float = 1.0
) -> np.ndarray:
    """Shield preferences (N, 7) from route costs: exp(−sharpness · (cost − cheapest)), times
    ``prior`` ** ``temper`` (e.g. the policy's probabilities) where given; 0 for a move into a
    closed cell, and for one the prior gives 0 (masked). Large ``sharpness`` follows the route's
    ranking and a small ``temper`` leaves the prior only its near-ties."""
    rel = costs - np.min(costs, axis=1, keepdims=True)
    # capped so that float32 keeps every finite one above zero (beyond the cap the prior decides)
    prefs = np.where(np.isfinite(rel), np.exp(-np.minimum(sharpness * rel, PREFERENCE_SPAN)), 0.0)
    # hover is never refused (it may then rank above a move dearer by more than 60 / sharpness)
    prefs[:, HOVER] = np.maximum(prefs[:, HOVER], 1e-12)
    if prior is None:
        return prefs
    prior = np.asarray(prior, dtype=np.float64)
    return prefs * np.where(prior > 0, prior**temper, 0.0)
