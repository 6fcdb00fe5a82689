"""PIBT (Okumura et al., priority inheritance with backtracking) as an evaluation controller,
adapted to exclusive-space leases, its fear-aware variant ``pibt-fear``, ``pibt-high`` (climb
first, descend last among equally short moves) and further ranking options (``PibtOptions``).

One call plans one step. A UAV's lease covers its cell and its next cell, so a move may enter
only a cell that no other UAV holds (its cell or its last lease: the action mask) and nobody has
claimed this step. PIBT's "push the occupant and follow it in" becomes: ask the occupant to plan
now with the pusher's priority and leave (backtracking over its moves), and book the cell so its
holder cannot come back before the pusher is let in. docs/evaluation/README.md has the details.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from airspace import ACTIONS, HOVER, VectorEnv, World
from airspace.controllers import Controller
from airspace.fear import human_context
from airspace.params import DEFAULT_PARAMS
from airspace.route import FearRoutes

#: Worlds with at most this many padded cells get exact (BFS) distances to each destination;
#: larger ones start from the Manhattan distance and learn around obstacles (LRTA*).
EXACT_DISTANCE_LIMIT = 200_000
#: How deep a chain of pushes may go (the recursion is Python's).
MAX_PUSH_DEPTH = 64
UNREACHABLE = 1 << 20
#: ties of the distance to go (several shortest moves) go to the move that leaves the least
#: straight-line distance, the greedy reference's choice, then at random (both stay below one
#: cell of distance on worlds up to 10 km across)
_STRAIGHT, _TIE_NOISE = 1e-4, 1e-6
#: ``high``: among equally short moves, the one that ends highest first (climb first, descend
#: last), above the straight-line tie-break and below one cell of distance on worlds up to 100 m high
_HIGH = 1e-2
_UNPLANNED, _PENDING = -1, -2


@dataclass(frozen=True)
class PibtOptions:
    """How a UAV ranks its moves (all off: plain PIBT). ``make_controller`` takes them as
    ``pibt:key=value:…``; docs/evaluation/README.md has what each bought on development seeds."""

    fear: float = 0.0
    """Add fear · P^f of each move (Eq. 2, against the humans' current positions) to its distance
    to go; ``pibt-fear`` uses β^f/α^g = 2.5, the team reward's (Eq. 4) exchange rate."""
    fear_cap: float = math.inf
    """Cap that fear term; below 1 it only chooses among the equally short moves."""
    high: bool = False
    """Among equally short moves, the one that ends highest first: climb first, descend last
    (``pibt-high``). Fear (Eq. 2) reaches r̄ = 5 m from a head at 1.7 m, so a horizontal leg
    flown at the higher of its two ends scares fewer people at no cost in path length."""
    fear_field: float = 0.0
    """Distances to go by Dijkstra, entering a cell costing 1 + fear_field · Σ_h 1/d over the
    humans within r̄ (recomputed every step; small worlds only): a path around people."""
    fear_edges: float = 0.0
    """Distances to go by ``airspace.route.FearRoutes``: each move costs 1 + fear_edges · P^f of
    that move (Eq. 2 at its end cell and velocity, against the humans' current positions;
    recomputed every step; small worlds only), the move itself included: unlike ``fear_field``,
    a move away from or alongside a person costs just its cell."""
    policy: float = 0.0
    """Add policy · (−log p) of the shipped policy's probability of each move (policy-guided)."""
    model: str | None = None
    """The ONNX policy for ``policy`` (default: the shipped model)."""


def pibt_controller(fear: bool = False, seed: int = 0, options: PibtOptions | None = None) -> Controller:
    """PIBT, one step per call. With ``fear`` (``pibt-fear``) a candidate move is ranked by its
    distance to go plus β^f/α^g · P^f of the move (Eq. 2 against the humans' current positions):
    the exchange rate of the team reward (Eq. 4) between a metre of progress and fear.
    ``options`` change the ranking further (``PibtOptions``).
    ``seed`` drives the tie-breaking, reseeded at every episode start, so runs repeat exactly."""
    options = options or PibtOptions()
    if fear and not options.fear:
        options = replace(options, fear=DEFAULT_PARAMS.beta_f / DEFAULT_PARAMS.alpha_g)
    return _Pibt(options, seed).control


class _Pibt:
    def __init__(self, options: PibtOptions, seed: int):
        self.options, self.seed = options, seed
        self.policy = None
        if options.policy:
            from airspace.policy import load_policy

            self.policy = load_policy(options.model or "models/pharos-mappo.onnx")
        self.env: VectorEnv | None = None

    def _start_episode(self, env: VectorEnv) -> None:
        self.env, self.rng = env, np.random.default_rng(self.seed)
        E, N = env.num_envs, env.num_uavs
        self.tiebreak = self.rng.random((E, N))  # PIBT's ε_i: fixed per UAV and episode
        self.fields: list[dict[int, np.ndarray]] = [{} for _ in range(E)]  # destination → BFS
        self.learned: dict[tuple[int, int], tuple[int, dict[int, float]]] = {}  # (e, u) → LRTA*
        self.since = np.zeros((E, N))  # steps since each UAV last got closer to its destination
        self.last = np.full((E, N), np.inf)  # its distance to go then
        self.last_goal = np.full((E, N), -1)

    def control(self, obs: np.ndarray, mask: np.ndarray, env: VectorEnv) -> np.ndarray:
        if env is not self.env or env.t == 0:
            self._start_episode(env)
        E, N = env.num_envs, env.num_uavs
        opt, fear = self.options, None
        if opt.fear and env.num_humans > 0:
            fear = (
                opt.fear
                * human_context(
                    env.positions, env.velocity, env.human_pos, env.human_vel, env.world.cell, env.params
                ).fear_features
            )
            fear[..., HOVER] = 0.0  # a hovering UAV causes no fear (Eq. 2); [0] is the current motion
            fear = np.minimum(fear, opt.fear_cap)
        probs = None if self.policy is None else self.policy(obs, mask)
        actions = np.zeros((E, N), dtype=np.int64)
        for e in range(E):
            world = env.world.worlds[e]
            keys, goals = world.key(env.cells[e]), world.key(env.dest_cells[e])
            targets = keys[:, None] + world.action_offsets  # (N, 7) keys of each action's cell
            free = ~world.blocked[targets]
            score = self._distances(e, world, env.cells[e], env.dest_cells[e], goals, targets, free)
            # priority: steps since the UAV last got closer (or a new destination), + ε_i
            closer = (score[:, HOVER] < self.last[e]) | (goals != self.last_goal[e])
            self.since[e] = np.where(closer, 0, self.since[e] + 1)
            self.last[e], self.last_goal[e] = score[:, HOVER], goals
            priority = self.since[e] + self.tiebreak[e]
            if fear is not None:
                score = score + fear[e]
            if opt.high:
                score = score - _HIGH * (env.cells[e][:, None, 2] + ACTIONS[:, 2])
            if probs is not None:
                score = score - opt.policy * np.log(np.maximum(probs[e], 1e-6))
            straight = np.linalg.norm(
                env.destinations[e][:, None] - env.positions[e][:, None] - ACTIONS * world.cell, axis=-1
            )
            score = score + _STRAIGHT * straight + _TIE_NOISE * self.rng.random((N, 7))
            score = np.where(free, score, np.inf)
            held = np.isin(targets, keys)
            held[:, HOVER] = False
            enterable = mask[e] & free & ~held
            actions[e] = _plan(np.argsort(score, axis=1), free.sum(1), targets, enterable, keys, priority)
        return env.preferences_from_actions(actions)

    def _distances(self, e, world: World, cells, dest, goals, targets, free) -> np.ndarray:
        """(N, 7) distance to go from each action's cell: exact (BFS) on small worlds, else the
        Manhattan distance raised where LRTA* has learned better (the exact one never needs it)."""
        N = len(goals)
        if self.options.fear_field and world.npad <= EXACT_DISTANCE_LIMIT:
            env = self.env
            h = _fear_fields(world, goals, targets, env.human_pos[e], self.options.fear_field, env.params)
        elif (
            self.options.fear_edges
            and (routes := FearRoutes(world, self.options.fear_edges, self.env.params)).available
        ):
            h = routes.costs(targets[:, HOVER], goals, self.env.human_pos[e], self.env.human_vel[e])
            h = np.minimum(h, UNREACHABLE)  # (a larger world: the distances below, without fear)
        elif world.npad <= EXACT_DISTANCE_LIMIT:
            fields = self.fields[e]
            for g in set(goals.tolist()) - fields.keys():
                fields[g] = _bfs(world, g)
            if len(fields) > 4 * N:  # forget destinations nobody flies to any more
                for g in fields.keys() - set(goals.tolist()):
                    del fields[g]
            h = np.stack([fields[g][t] for g, t in zip(goals.tolist(), targets, strict=True)])
            h = h.astype(np.float64)
        else:
            h = np.abs(cells[:, None, :] + ACTIONS - dest[:, None, :]).sum(-1).astype(np.float64)
        # LRTA*: h(here) ← max(h(here), 1 + min over free neighbours h(n)), remembered per
        # destination, so a UAV in a dead end of the base distance learns its way out
        for (env_, u), (goal, values) in list(self.learned.items()):
            if env_ != e:
                continue
            if goal != goals[u]:  # a new destination: start afresh
                del self.learned[(e, u)]
                continue
            for a, k in enumerate(targets[u].tolist()):
                if k in values:
                    h[u, a] = values[k]
        best = np.where(free[:, 1:], h[:, 1:], np.inf).min(1) + 1
        # (not where boxed in, nor where the destination cannot be reached at all)
        learn = (best > h[:, HOVER] + 1e-9) & (best < UNREACHABLE)
        for u in np.flatnonzero(learn).tolist():
            self.learned.setdefault((e, u), (int(goals[u]), {}))[1][int(targets[u, HOVER])] = best[u]
            h[u, HOVER] = best[u]
        return h


def _fear_fields(world: World, goals, targets, human_pos, weight, params) -> np.ndarray:
    """(N, 7) cost to go from each action's cell when entering a cell costs 1 + weight · Σ_h 1/d
    over the humans within r̄ of its centre (Dijkstra from each destination)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    free = np.flatnonzero(~world.blocked)
    centre = world.cell_centre(world.key_to_index(free))
    hc = np.concatenate([human_pos, np.full((len(human_pos), 1), params.human_height)], axis=1)
    d = np.linalg.norm(centre[:, None, :] - hc[None], axis=-1)
    near = d <= params.fear_radius
    cost = 1.0 + weight * np.where(near, 1.0 / np.maximum(d, 0.5), 0.0).sum(1)
    full_cost = np.zeros(world.npad)
    full_cost[free] = cost
    rows, cols = [], []
    for off in world.action_offsets[1:].tolist():
        n = free + off
        ok = ~world.blocked[n]
        rows.append(n[ok])
        cols.append(free[ok])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    # transposed graph: edge n → u weighs the cost of entering n, so Dijkstra from the goal gives
    # the cost of every path u → … → goal
    graph = csr_matrix((full_cost[rows], (rows, cols)), shape=(world.npad, world.npad))
    unique, inverse = np.unique(goals, return_inverse=True)
    dist = dijkstra(graph, directed=True, indices=unique)
    dist = np.where(np.isfinite(dist), dist, UNREACHABLE)
    return dist[inverse[:, None], targets]


def _bfs(world: World, goal: int) -> np.ndarray:
    """(npad,) int32 moves from every cell to ``goal`` on the 6-connected free grid."""
    dist = np.full(world.npad, UNREACHABLE, dtype=np.int32)
    free, offsets = ~world.blocked, world.action_offsets[1:]
    dist[goal], frontier, d = 0, np.array([goal]), 0
    while frontier.size:  # padding: a free cell's neighbours are always inside the grid
        d += 1
        nxt = (frontier[:, None] + offsets).ravel()
        nxt = np.unique(nxt[free[nxt] & (dist[nxt] == UNREACHABLE)])
        dist[nxt] = d
        frontier = nxt
    return dist


def _plan(
    order: np.ndarray,
    valid: np.ndarray,
    targets: np.ndarray,
    enterable: np.ndarray,
    keys: np.ndarray,
    priority: np.ndarray,
) -> np.ndarray:
    """One env's actions (N,): order (N, 7) actions best first, the first ``valid`` (N,) of
    them statically free; targets (N, 7) keys; enterable (N, 7) free of every other UAV's lease.

    A UAV whose best move is enterable and nobody else's best is granted it at once (PIBT would
    give it the same, except when a higher-priority UAV falls back onto that cell); the others
    run PIBT in priority order."""
    N = len(keys)
    rows = np.arange(N)
    best = order[:, 0]
    best_key = targets[rows, best]
    moving = best != HOVER
    _, inverse, counts = np.unique(best_key[moving], return_inverse=True, return_counts=True)
    alone = np.zeros(N, dtype=bool)
    alone[moving] = counts[inverse] == 1
    granted = moving & alone & enterable[rows, best]
    act = np.where(granted, best, _UNPLANNED)
    rest = np.flatnonzero(~granted)
    if not len(rest):
        return act
    claimed = set(best_key[granted].tolist())  # next cells taken this step
    booked: set[int] = set()  # held cells a UAV waits for: their holder may not move back in
    occupant = dict(zip(keys.tolist(), range(N), strict=True))
    ranks = {u: order[u, : valid[u]].tolist() for u in rest.tolist()}
    cell_of = {u: targets[u].tolist() for u in rest.tolist()}
    can_enter = {u: enterable[u].tolist() for u in rest.tolist()}
    act_list = act.tolist()

    def plan(u: int, pushed: bool, depth: int) -> None:
        act_list[u] = _PENDING
        for a in ranks[u]:
            if a == HOVER:
                if pushed:
                    continue  # asked to make room: stay only if nothing else is left
                act_list[u] = HOVER
                return
            c = cell_of[u][a]
            if c in claimed or c in booked:
                continue
            if can_enter[u][a]:
                claimed.add(c)
                act_list[u] = a
                return
            # held by another's lease: nobody enters it this step; its occupant, if it has not
            # planned yet, plans now with u's priority and moves away so u can enter later
            w = occupant.get(c)
            if w is not None and act_list[w] == _UNPLANNED and depth < MAX_PUSH_DEPTH:
                plan(w, True, depth + 1)
            booked.add(c)
        act_list[u] = HOVER

    for u in rest[np.argsort(-priority[rest], kind="stable")].tolist():
        if act_list[u] == _UNPLANNED:
            plan(u, False, 0)
    return np.array(act_list, dtype=np.int64)
