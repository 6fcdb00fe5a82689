"""Fear-aware routes: the cost to go of every move when a move costs one cell plus the fear it
causes (Eq. 2), for the shield's preferences (``route_preferences``) and the PIBT planner.

A move from cell c along unit step u_k costs ``1 + weight · P^f(c + e·u_k, e·u_k/Δt)``: the fear it
causes at its end cell with its velocity, against the humans where they are now (the same number
as the observation's fear feature F_i[k] for a UAV at c). Humans walk at about a tenth of a cell per
step, so the field is recomputed each step and each UAV follows the first move of its cheapest path.
Unlike a cost per cell, a move away from a person or alongside one costs just its cell, so the
route keeps to the shortest path wherever it scares nobody and leaves it only where it would.

The cost to go from every free cell to a destination is one Dijkstra on the transposed move graph.
The graph has a node per free cell of the world; ``ROUTE_CELL_LIMIT`` bounds the worlds it is built
for (``FearRoutes.available``).
"""

from __future__ import annotations

import numpy as np

from .fear import human_context
from .params import DEFAULT_PARAMS, HOVER, Params
from .world import World

#: Worlds with more free cells than this get no route field (one Dijkstra per destination and step).
ROUTE_CELL_LIMIT = 200_000
#: Cost to go of a cell from which the destination cannot be reached.
UNREACHABLE = float(1 << 20)
#: ``route_preferences`` spans at most e^−60 … 1, within float32 (the service's preferences).
PREFERENCE_SPAN = 60.0


class FearRoutes:
    """Fear-weighted cost to go on one world, for the destinations asked, one step at a time."""

    def __init__(self, world: World, weight: float, params: Params = DEFAULT_PARAMS):
        if not weight >= 0:
            raise ValueError(f"route fear weight must be ≥ 0, got {weight}")
        self.world, self.weight, self.params = world, float(weight), params
        self.available = not world.chunked and len(world.free_keys) <= ROUTE_CELL_LIMIT

    def costs(
        self,
        keys: np.ndarray,
        goals: np.ndarray,
        human_pos: np.ndarray,
        human_vel: np.ndarray,
        blocked: np.ndarray | None = None,
    ) -> np.ndarray:
        """(N, 7) cost of each action and the cheapest way on from its cell, for UAVs at padded
        keys ``keys`` bound for ``goals`` (N,), humans (H, 2) positions and velocities. Column
        HOVER is the cost to go from where the UAV is; a move's column adds its own fear (its
        cell of cost is common to every move and left out, so a move one cell closer on a
        fear-free way ranks below hovering by exactly one). ``blocked`` (npad,) bool may close
        more cells than the world's buildings (constraints); inf for a move into a blocked cell."""
        if not self.available:
            raise ValueError("route fields are built for worlds of at most ROUTE_CELL_LIMIT free cells")
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import dijkstra

        world = self.world
        closed = world.blocked if blocked is None else (world.blocked | blocked)
        free = np.flatnonzero(~closed)
        centre = world.cell_centre(world.key_to_index(free))
        context = human_context(
            centre[None], np.zeros_like(centre)[None], human_pos[None], human_vel[None], world.cell, self.params
        )
        move_fear = context.fear_features[0, :, 1:]  # (F, 6): the fear of each move from each cell
        rows, cols, weights = [], [], []
        for k, off in enumerate(world.action_offsets[1:].tolist()):
            n = free + off
            ok = ~closed[n]
            rows.append(n[ok])
            cols.append(free[ok])
            weights.append(1.0 + self.weight * move_fear[ok, k])
        rows, cols, weights = np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)
        # transposed graph: the edge n → c weighs the move c → n, so Dijkstra from a destination
        # gives the cost of the cheapest path from every cell to it
        graph = csr_matrix((weights, (rows, cols)), shape=(world.npad, world.npad))
        unique, inverse = np.unique(goals, return_inverse=True)
        dist = dijkstra(graph, directed=True, indices=unique)
        dist = np.where(np.isfinite(dist), dist, UNREACHABLE)
        targets = keys[:, None] + world.action_offsets
        out = dist[inverse[:, None], targets]
        here = np.searchsorted(free, keys)
        inside = (here < len(free)) & (free[np.minimum(here, len(free) - 1)] == keys)
        out[inside, 1:] += self.weight * move_fear[here[inside]]
        out[:, 1:] = np.where(closed[targets[:, 1:]], np.inf, out[:, 1:])
        return out


def route_preferences(costs: np.ndarray, sharpness: float, prior: np.ndarray | None = None) -> np.ndarray:
    """Shield preferences (N, 7) from route costs: exp(−sharpness · (cost − cheapest)), times
    ``prior`` (e.g. the policy's probabilities) where given; 0 for a move into a blocked cell.
    Large ``sharpness`` follows the route's ranking and leaves the prior to break near-ties."""
    rel = costs - np.min(costs, axis=1, keepdims=True)
    # capped so that float32 keeps every finite one above zero (beyond the cap the prior decides)
    prefs = np.where(np.isfinite(rel), np.exp(-np.minimum(sharpness * rel, PREFERENCE_SPAN)), 0.0)
    prefs[:, HOVER] = np.maximum(prefs[:, HOVER], 1e-12)  # hover stays possible, last at worst
    return prefs if prior is None else prefs * prior
