"""The safety shield: policy preferences in, leases out that are safe by construction.

Guarantees (SPEC.md, "Safety beyond the paper"), given UAVs in distinct in-world cells:
leases are pairwise interior-disjoint, never meet a building, stay inside the world, keep the next
cell centre at least ``human_clearance`` from every human's predicted centre, and hover is always
possible because each UAV's current cell is reserved for it first. Deterministic.

How: every UAV's current cell is reserved for it. A move may only target a cell that is free,
not blocked, in the world and clear of humans. In rounds of claim-and-resolve, each undecided UAV
claims its best still-possible action; where several claim one cell the highest priority wins and
the others retry with their next choice; hover never conflicts, so at most 7 rounds are needed.
Priority is the caller's (e.g. mission age: the UAV waiting longest for its destination goes
first), ties to the lower slot. A UAV that sits in the cell a higher-priority UAV wants, or whose
own cell comes too close to a human, is *pushed*: hover becomes its last resort, and it inherits
the pusher's priority, so a lower-priority UAV backs out of a corridor instead of deadlocking it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .fear import Pairs, human_centres, human_pairs
from .geometry import dot3, exclusive_space
from .grid import add_at, reset
from .params import ACTIONS, DEFAULT_PARAMS, HOVER, NUM_ACTIONS, Params
from .world import WorldBatch

if TYPE_CHECKING:
    from .observation import Observation


@dataclass(frozen=True)
class ShieldResult:
    actions: np.ndarray
    """(E, N) executed action per UAV."""
    lease_min: np.ndarray
    """(E, N, 3) lower corner of each lease (exclusive space)."""
    lease_max: np.ndarray
    """(E, N, 3) upper corner."""
    overridden: np.ndarray
    """(E, N) the executed action is not the UAV's first preference."""
    pushed: np.ndarray
    """(E, N) the UAV had to make way (for a higher-priority UAV or a human)."""


def human_distance2(
    world: WorldBatch,
    cells: np.ndarray,
    human_pos: np.ndarray,
    human_vel: np.ndarray,
    radius: float,
    params: Params = DEFAULT_PARAMS,
    pairs: Pairs | None = None,
) -> np.ndarray:
    """(E, N, 7): squared distance from each action's target centre to the nearest human's
    predicted centre (position + velocity·Δt at height h̄); inf beyond ``radius`` (values beyond
    it may also be reported). ``pairs`` may supply candidate pairs of the same state, e.g.
    ``HumanContext.pairs``; they are used only if their radius covers ``radius`` + a cell + half a
    cell diagonal + the farthest a human moves in a step, and found afresh otherwise."""
    E, N, _ = cells.shape
    out = np.full((E * N, NUM_ACTIONS), np.inf)
    if human_pos.shape[1] and radius > 0:
        centres = world.cell_centre(cells)
        predicted = human_pos + human_vel * params.dt
        # given pairs were found around today's humans and the UAVs' (maybe off-centre) positions:
        # they must reach tomorrow's humans from any target cell centre
        drift = float(np.sqrt(np.max(np.sum(human_vel**2, axis=-1), initial=0.0))) * params.dt
        if pairs is None or pairs.radius < radius + world.cell * (1 + np.sqrt(3) / 2) + drift:
            pairs = human_pairs(centres, predicted, radius + world.cell, params.human_height)
        if len(pairs.uav):
            hc = human_centres(predicted.reshape(-1, 2)[pairs.human], params.human_height)
            gap = hc - centres.reshape(-1, 3)[pairs.uav]
            near = dot3(gap, gap) <= (radius + world.cell) ** 2  # only these can reach a target
            pairs = Pairs(pairs.uav[near], pairs.human[near], radius + world.cell)
            hc = hc[near]
            delta = hc[:, None, :] - (centres.reshape(-1, 3)[pairs.uav][:, None, :] + ACTIONS * world.cell)
            d2 = np.sum(delta * delta, axis=-1)  # (P, 7)
            slot = pairs.uav[:, None] * NUM_ACTIONS + np.arange(NUM_ACTIONS)
            np.minimum.at(out.reshape(-1), slot.ravel(), d2.ravel())
    return out.reshape(E, N, NUM_ACTIONS)


def preference_order(preferences: np.ndarray) -> np.ndarray:
    """(..., 7) scores → (..., 7) actions from most to least preferred (ties: lower index)."""
    return np.argsort(-preferences, axis=-1, kind="stable")


def shield(
    world: WorldBatch,
    cells: np.ndarray,
    preferences: np.ndarray,
    priority: np.ndarray,
    human_pos: np.ndarray,
    human_vel: np.ndarray,
    params: Params = DEFAULT_PARAMS,
    human_d2: np.ndarray | None = None,
    pairs: Pairs | None = None,
    observation: Observation | None = None,
) -> ShieldResult:
    """Turn preferences into safe leases.

    cells: (E, N, 3) current cell of each UAV, inside the world; preferences: (E, N, 7) scores
    (higher = preferred; actions ranked below hover are only taken when the UAV is pushed);
    priority: (E, N), higher goes first; human_pos, human_vel: (E, H, 2); human_d2: optionally
    ``human_distance2(..., radius=params.human_clearance)`` if the caller has it already, or
    pairs: candidate UAV–human pairs for it, e.g. ``Observation.humans.pairs`` of the same state.
    observation: the ``observe`` result of this same state, whose occupancy, static mask and
    human pairs are then reused (ignored if its cells differ from ``cells``).
    """
    E, N, _ = cells.shape
    M = E * N
    idx = np.arange(M)
    prefs = preferences.reshape(M, NUM_ACTIONS)
    if np.isnan(prefs).any():  # a broken policy output may not pick anything; it is just unwanted
        prefs = np.where(np.isnan(prefs), -np.inf, prefs)
    top = np.argmax(prefs, axis=1)  # first maximum, as preference_order breaks ties
    own = world.keys(cells).reshape(M)
    cand = own[:, None] + world.action_offsets  # (M, 7) target cell of each action
    if observation is not None and np.array_equal(observation.keys.reshape(-1), own):
        static_ok = observation.action_mask.reshape(M, NUM_ACTIONS)  # hover's entry is unused
        occupant = observation.occupants.reshape(M, NUM_ACTIONS)
        pairs = observation.humans.pairs if pairs is None else pairs
    else:
        static_ok = ~world.blocked[world.static(cand.reshape(E, N, NUM_ACTIONS)).reshape(M, NUM_ACTIONS)]
        occupant = world.occupants(own.reshape(E, N), cand.reshape(E, N, NUM_ACTIONS)).reshape(M, NUM_ACTIONS)
    if human_d2 is None:
        human_d2 = human_distance2(world, cells, human_pos, human_vel, params.human_clearance, params, pairs)
    clear = human_d2.reshape(M, NUM_ACTIONS) >= params.human_clearance**2
    feasible = static_ok & clear & (occupant < 0)
    feasible[:, HOVER] = True

    # priority rank: 0 goes first
    by_priority = np.lexsort((idx, -priority.reshape(M)))
    prank = np.empty(M, dtype=np.int64)
    prank[by_priority] = idx

    # pushes: my first choice is a lower-priority UAV's cell, or humans crowd my own cell
    blocker = occupant[idx, top]
    push = (blocker >= 0) & (blocker != idx) & static_ok[idx, top]
    push &= prank < prank[np.maximum(blocker, 0)]
    pushed = ~clear[:, HOVER]
    pushed[blocker[push]] = True
    effective = prank.copy()
    np.minimum.at(effective, blocker[push], prank[push])

    claimed = world.claimed  # scratch flags, cleared again below
    taken: list[np.ndarray] = []
    try:
        # round one needs only each UAV's first choice (a pushed UAV's first move); most are
        # settled here, and only the rest pay for a full ranking of their preferences
        first = top.copy()
        if pushed.any():
            moves = prefs[pushed, 1:]
            first[pushed] = np.where(top[pushed] == HOVER, 1 + np.argmax(moves, axis=1), top[pushed])
        chosen = np.full(M, HOVER, dtype=np.int64)
        ok = feasible[idx, first]
        win = _resolve(first, cand[idx, first], ok, effective, claimed, taken)
        chosen[win] = first[win]
        rest = np.flatnonzero(~win)
        if len(rest):
            rank = preference_order(prefs[rest])
            if pushed[rest].any():  # a pushed UAV takes any possible move before holding
                p = np.flatnonzero(pushed[rest])
                demoted = np.argsort(rank[p] == HOVER, axis=1, kind="stable")
                rank[p] = np.take_along_axis(rank[p], demoted, axis=1)
            chosen[rest] = _claim_rounds(rank, cand[rest], feasible[rest], effective[rest], claimed, taken)
    finally:
        reset(claimed, taken, False)
    actions = chosen.reshape(E, N)
    lease_min, lease_max = exclusive_space(world.cell_centre(cells), actions, world.cell)
    overridden = actions != top.reshape(E, N)
    return ShieldResult(actions, lease_min, lease_max, overridden, pushed.reshape(E, N))


def _resolve(
    action: np.ndarray,
    key: np.ndarray,
    ok: np.ndarray,
    effective: np.ndarray,
    claimed: np.ndarray,
    taken: list[np.ndarray],
) -> np.ndarray:
    """One claim round: each UAV claims ``key`` for ``action`` where ``ok``. Hover always wins;
    among claims on one cell the best effective priority wins. Winning cells are flagged in
    ``claimed`` and appended to ``taken``. Returns the winners (bool, like action)."""
    hover = action == HOVER
    movers = np.flatnonzero(ok & ~hover)
    by = movers[np.lexsort((effective[movers], key[movers]))]
    k_sorted = key[by]
    head = np.ones(len(by), dtype=bool)
    head[1:] = k_sorted[1:] != k_sorted[:-1]
    win = hover.copy()
    win[by[head]] = True
    claimed[k_sorted[head]] = True
    taken.append(k_sorted[head])
    return win


def _claim_rounds(
    rank: np.ndarray,
    cand: np.ndarray,
    feasible: np.ndarray,
    effective: np.ndarray,
    claimed: np.ndarray,
    taken: list[np.ndarray],
) -> np.ndarray:
    """Later rounds for UAVs whose first choice failed: each takes its next still-possible
    action in ``rank`` order (A, 7), skipping the first. Returns the chosen action (A,)."""
    A = len(rank)
    chosen = np.full(A, HOVER, dtype=np.int64)
    pointer = np.ones(A, dtype=np.int64)
    undecided = np.ones(A, dtype=bool)
    for _ in range(NUM_ACTIONS - 1):
        act = np.flatnonzero(undecided)
        if len(act) == 0:
            break
        ranked = rank[act]
        keys = cand[act[:, None], ranked]
        ok = feasible[act[:, None], ranked] & (np.arange(NUM_ACTIONS) >= pointer[act, None])
        ok &= ~claimed[keys]
        ok |= ranked == HOVER  # nobody else can claim my own cell: always possible
        first = np.argmax(ok, axis=1)
        rows = np.arange(len(act))
        action = ranked[rows, first]
        win = _resolve(
            action, keys[rows, first], np.ones(len(act), dtype=bool), effective[act], claimed, taken
        )
        chosen[act[win]] = action[win]
        undecided[act[win]] = False
        pointer[act[~win]] = first[~win] + 1
    return chosen


@dataclass(frozen=True)
class Conflicts:
    """Per-env counts of unsafe leases: (E,) int arrays."""

    uav_overlap: np.ndarray
    """UAVs whose lease shares volume with another UAV's lease."""
    building: np.ndarray
    """UAVs whose lease meets a building."""
    out_of_world: np.ndarray
    """UAVs whose lease leaves the world box."""
    human: np.ndarray
    """UAVs whose next centre is within μ/2 of a human's centre."""

    def total(self) -> np.ndarray:
        return self.uav_overlap + self.building + self.out_of_world + self.human

    def as_dict(self) -> dict[str, np.ndarray]:
        return {
            "uav_overlap": self.uav_overlap,
            "building": self.building,
            "out_of_world": self.out_of_world,
            "human": self.human,
        }


def lease_cells(world: WorldBatch, keys: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Keys of the cells each lease covers: (E, N) own keys, actions → (E, N, 2) [here, there]."""
    return np.stack([keys, keys + world.action_offsets[actions]], axis=-1)


def shared_cells(world: WorldBatch, cells: np.ndarray, moving: np.ndarray) -> np.ndarray:
    """For each lease, Σ over its cells of how many *other* leases cover that cell: (E, N).

    cells: (E, N, 2) from ``lease_cells``; moving: (E, N) (a hover lease covers one cell).
    Multiplied by cell³ this is Σ_{u'≠u} I(c_u, c_u') of Eq. 1 for cell-aligned leases.
    """
    use = np.stack([np.ones_like(moving), moving], axis=-1)
    flat = cells[use]
    cover = world.cover  # scratch counts, cleared again below
    per = np.zeros(cells.shape, dtype=np.int64)
    try:
        add_at(cover, flat, np.ones(len(flat), dtype=cover.dtype))  # same dtype: the fast path
        per[use] = cover[flat] - 1
    finally:
        reset(cover, [flat], 0)
    return per.sum(axis=-1)
