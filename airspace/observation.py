"""Observations (Eq. 5–8), the static action mask and the critic's global state.

An observation spec has a name and a size; the model card records the name, and whoever loads a
model refuses one whose spec is not in ``SPECS``. ``paper-24`` is exactly SPEC.md's 24 values;
``pharos-v1`` appends the building potential-field differences of the six moves and the static
action mask, so a policy can see walls before it hits them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .fear import HumanContext, human_context
from .geometry import dot3, kd_tree
from .params import ACTIONS, DEFAULT_PARAMS, NUM_ACTIONS, Params
from .world import WorldBatch

#: Above this fleet size per env, nearest neighbours come from a k-d tree.
DENSE_NEIGHBOUR_LIMIT = 64


@dataclass(frozen=True)
class ObservationSpec:
    name: str
    version: int
    size: int
    description: str


SPECS: dict[str, ObservationSpec] = {
    "paper-24": ObservationSpec("paper-24", 1, 24, "SPEC.md's 24 values, in order"),
    "pharos-v1": ObservationSpec(
        "pharos-v1", 1, 24 + 6 + NUM_ACTIONS, "paper-24 + building APF differences (6) + static mask (7)"
    ),
}


def get_spec(name: str) -> ObservationSpec:
    try:
        return SPECS[name]
    except KeyError:
        raise ValueError(f"unknown observation spec {name!r}; known: {', '.join(SPECS)}") from None


@dataclass(frozen=True)
class Observation:
    obs: np.ndarray
    """(E, N, D) float32 observations."""
    action_mask: np.ndarray
    """(E, N, 7) statically feasible actions (in the world, not into a building; hover always)."""
    humans: HumanContext
    """Fear features and human collisions at these positions, reused by the reward."""
    cells: np.ndarray
    """(E, N, 3) cell index of each UAV."""
    keys: np.ndarray
    """(E, N) batch key of each UAV's cell."""
    occupants: np.ndarray
    """(E, N, 7) slot of the UAV in each action's target cell (−1 if none), for the shield."""


def static_action_mask(world: WorldBatch, keys: np.ndarray) -> np.ndarray:
    """(E, N) cell keys → (E, N, 7): the action's target cell is in the world and not blocked."""
    return _static_mask(world, world.static(keys)[..., None] + world.action_offsets)


def _static_mask(world: WorldBatch, targets: np.ndarray) -> np.ndarray:
    ok = ~world.blocked[targets]
    ok[..., 0] = True
    return ok


def neighbour_repulsion(
    positions: np.ndarray, kappa: int, floor: float, wanted: np.ndarray | None = None
) -> np.ndarray:
    """ρ_i of Eq. 6: Σ over the κ nearest other UAVs of (p_i − p_j)/d³. (E, N, 3) → (E, N, 3).

    Ties in distance are broken by the lower slot index, so the result is a function of the input.
    ``wanted`` (E, N) bool: only those rows are computed (from every UAV's position); the others
    are 0. The service asks only for the UAVs the policy is run for.
    """
    E, N, _ = positions.shape
    k = min(kappa, N - 1)
    if k <= 0:
        return np.zeros_like(positions)
    if N <= DENSE_NEIGHBOUR_LIMIT:
        diff = [positions[:, :, None, c] - positions[:, None, :, c] for c in range(3)]  # p_i − p_j
        d2 = diff[0] * diff[0] + diff[1] * diff[1] + diff[2] * diff[2]
        eye = np.eye(N, dtype=bool)
        if k < N - 1:
            order = np.argsort(np.where(eye, np.inf, d2), axis=-1, kind="stable")[..., :k]
            chosen = np.zeros((E, N, N), dtype=bool)
            np.put_along_axis(chosen, order, True, axis=-1)
        else:
            chosen = ~eye
        d = np.maximum(np.sqrt(d2), floor)
        w = np.where(chosen, 1.0 / (d * d * d), 0.0)
        rho = np.stack([np.einsum("enm,enm->en", w, dc) for dc in diff], axis=-1)
        return rho if wanted is None else np.where(wanted[..., None], rho, 0.0)
    out = np.empty_like(positions)
    for e in range(E):  # large fleets come one env at a time; the work inside is a tree query
        rows = None if wanted is None else np.flatnonzero(wanted[e])
        out[e] = _repulsion_tree(positions[e], k, floor, rows)
    return out


def _repulsion_tree(p: np.ndarray, k: int, floor: float, rows: np.ndarray | None = None) -> np.ndarray:
    """ρ for one large fleet (N, 3) from a k-d tree, exact including ties (by slot). Only
    ``rows`` (default: all) are computed; the others are 0."""
    rho = np.zeros_like(p)
    rows = np.arange(len(p)) if rows is None else rows
    if len(rows):
        rho[rows] = _knn_tree(p, k, floor, rows)[0]
    return rho


def _knn_tree(p: np.ndarray, k: int, floor: float, rows: np.ndarray):
    """The k nearest other points of ``p[rows]`` and their ρ, from a k-d tree, exact including
    ties (by index): (ρ (R, 3), neighbours (R, k) indices into p, k-th squared distance (R,)).

    The tree gives the nearest q candidates per row. A row is settled once some candidate lies
    beyond its k-th distance (so every point at or below that distance was seen); the k nearest are
    then those strictly closer plus, among those at exactly the k-th distance, the lowest indices.
    Unsettled rows (ties reaching past the query) are asked again with q doubled.
    """
    N, R = len(p), len(rows)
    rho, nbr, kth_out = np.empty((R, 3)), np.empty((R, k), dtype=np.int64), np.empty(R)
    at = np.arange(R)  # where each row still asked for goes in the output
    tree = kd_tree(p)
    q = min(N, k + 3)  # self + k + 2: on a lattice, ties at the k-th distance rarely reach past it
    big = np.iinfo(np.int64).max
    while len(rows):
        _, idx = tree.query(p[rows], k=q)
        idx[idx == rows[:, None]] = -1  # self never counts
        diff = p[rows, None, :] - p[idx]
        d2 = np.where(idx >= 0, dot3(diff, diff), np.inf)
        kth = np.partition(d2, k - 1, axis=-1)[:, k - 1 : k]
        settled = (q >= N) | np.any(np.isfinite(d2) & (d2 > kth), axis=-1)
        chosen = d2 <= kth
        extra = chosen.sum(axis=-1) > k  # ties at the k-th distance: keep the lowest indices
        if extra.any():
            t = np.flatnonzero(extra)
            tie = d2[t] == kth[t]
            need = k - (d2[t] < kth[t]).sum(axis=-1, keepdims=True)
            cut = np.take_along_axis(np.sort(np.where(tie, idx[t], big), axis=-1), need - 1, axis=-1)
            chosen[t] &= ~tie | (idx[t] <= cut)
        d = np.maximum(np.sqrt(d2), floor)
        w = np.where(chosen, 1.0 / (d * d * d), 0.0)
        done = at[settled]
        rho[done] = np.einsum("rq,rqc->rc", w[settled], diff[settled])
        nbr[done] = idx[settled][chosen[settled]].reshape(-1, k)  # exactly k chosen per row
        kth_out[done] = kth[settled, 0]
        rows, at = rows[~settled], at[~settled]
        q = min(N, 2 * q)
    return rho, nbr, kth_out


@dataclass(frozen=True)
class Neighbours:
    """ρ and the κ nearest neighbours of some points of a set, kept so that the next set, where a
    few points moved, came or went, is searched again only where that can change the answer
    (``repulsion_update``)."""

    keys: np.ndarray
    """(N,) ascending: each point's identity (the service's slots); ties go to the lower key."""
    p: np.ndarray
    """(N, 3) the positions."""
    k: int
    floor: float
    rows: np.ndarray
    """(R,) the points whose neighbours are known, as indices into ``keys``."""
    nbr: np.ndarray
    """(R, k) their k nearest other points (indices into ``keys``)."""
    kth: np.ndarray
    """(R,) the squared distance to the k-th of them."""
    rho: np.ndarray
    """(R, 3) their ρ."""


def repulsion_update(
    prev: Neighbours | None, keys: np.ndarray, p: np.ndarray, kappa: int, floor: float, wanted: np.ndarray
) -> tuple[np.ndarray, Neighbours]:
    """ρ of Eq. 6 for the ``wanted`` (N,) rows of the points ``p`` (N, 3) named by ``keys`` (N,
    ascending), reusing ``prev`` wherever it still holds; the other rows are 0. Returns ρ (N, 3)
    and what was found, for the next call.

    Exact, like ``neighbour_repulsion``: a row keeps its old answer only if it did not move, none
    of its k nearest moved or went, and no point that moved or came lies within its old k-th
    distance (ties included, since a newcomer with a lower key may win one). Then its k nearest,
    and so its ρ, are the same; every other wanted row is searched again.
    """
    N = len(p)
    k = min(kappa, N - 1)
    rho = np.zeros_like(p)
    want = np.flatnonzero(wanted)
    if k <= 0 or len(want) == 0:
        return rho, Neighbours(keys, p, k, floor, want[:0], np.zeros((0, max(k, 0)), np.int64),
                               np.zeros(0), np.zeros((0, 3)))  # fmt: skip
    reuse = np.zeros(0, dtype=np.int64)
    if prev is not None and prev.k == k and prev.floor == floor and len(prev.rows):
        old = np.minimum(np.searchsorted(prev.keys, keys), len(prev.keys) - 1)
        present = prev.keys[old] == keys
        old = np.where(present, old, -1)  # each point's index in prev, −1 if it came since
        changed = ~present | np.any(prev.p[old] != p, axis=1)  # came or moved
        new_of_old = np.full(len(prev.keys), -1, dtype=np.int64)
        new_of_old[old[present]] = np.flatnonzero(present)
        left = new_of_old < 0  # went
        left[old[present & changed]] = True  # or moved
        prow = np.full(len(prev.keys), -1, dtype=np.int64)
        prow[prev.rows] = np.arange(len(prev.rows))
        pr = np.where(present, prow[np.maximum(old, 0)], -1)  # each point's row in prev, or −1
        cand = want[~changed[want] & (pr[want] >= 0)]
        r = pr[cand]
        ok = ~np.any(left[prev.nbr[r]], axis=1)
        moved = np.flatnonzero(changed)
        if len(moved) and ok.any():
            gap = p[cand[ok], None, :] - p[None, moved, :]
            ok[ok] = ~np.any(dot3(gap, gap) <= prev.kth[r[ok], None], axis=1)
        reuse, r = cand[ok], r[ok]
        rho[reuse] = prev.rho[r]
        nbr_reused, kth_reused = new_of_old[prev.nbr[r]], prev.kth[r]
    search = np.setdiff1d(want, reuse, assume_unique=True)
    if len(search):
        found = _knn_tree(p, k, floor, search)
        rho[search] = found[0]
    if len(reuse) == 0:
        return rho, Neighbours(keys, p, k, floor, search, found[1], found[2], found[0])
    if len(search) == 0:
        return rho, Neighbours(keys, p, k, floor, reuse, nbr_reused, kth_reused, rho[reuse])
    rows = np.concatenate([reuse, search])
    return rho, Neighbours(
        keys, p, k, floor, rows, np.concatenate([nbr_reused, found[1]]),
        np.concatenate([kth_reused, found[2]]), rho[rows],
    )  # fmt: skip


def neighbour_velocity(
    world: WorldBatch,
    keys: np.ndarray,
    velocities: np.ndarray,
    params: Params,
    occupant: np.ndarray | None = None,
) -> np.ndarray:
    """σ_i^e of Eq. 7 for the six directions in action order: (E, N) cell keys → (E, N, 6).

    At the first λ ∈ 1..Λ with a UAV j in cell p_i + λe: 0.5 + ε·sign((v_i − v_j)·e)/λ, else 0.
    UAVs must lie inside the world. ``occupant`` may give ``occupants_along(world, keys, Λ)``.
    """
    E, N = keys.shape
    if occupant is None:
        occupant = occupants_along(world, keys, params.lookahead)
    found = np.full((E, N, 6), -1, dtype=np.int64)  # nearest UAV in each direction
    lam = np.zeros((E, N, 6))
    for step in range(params.lookahead, 0, -1):  # farthest first, so nearer hits overwrite
        j = occupant[:, :, step - 1, 1:]
        hit = j >= 0
        found = np.where(hit, j, found)
        lam = np.where(hit, step, lam)
    along = velocities @ ACTIONS[1:].T.astype(np.float64)  # (E, N, 6): v·e for each direction
    other = along.reshape(-1)[np.maximum(found, 0) * 6 + np.arange(6)]
    closing = along - other  # (v_i − v_j)·e, positive when they approach
    return np.where(found >= 0, 0.5 + params.epsilon * np.sign(closing) / np.maximum(lam, 1), 0.0)


def occupants_along(world: WorldBatch, keys: np.ndarray, lookahead: int) -> np.ndarray:
    """(E, N, Λ, 7): slot of the UAV in the cell λ steps along each action (−1 if none).

    Action 0 (hover) is the UAV's own cell; λ = 1 are the cells the shield's moves target.
    """
    steps = np.arange(1, lookahead + 1)
    return world.occupants(keys, keys[..., None, None] + steps[:, None] * world.action_offsets)


def building_potential_differences(world: WorldBatch, keys: np.ndarray) -> np.ndarray:
    """Building potential difference φ(p + e_k) − φ(p) for the six moves: (E, N) keys → (E, N, 6).

    φ(p) = Σ_b max(0, 1/(1+d(p, b)) − 1/(1+R)), SPEC.md's APF with a cutoff R = ``apf_radius``
    (see Params). A move out of the world gets 0 (the static mask already rules it out).
    """
    return _potential_differences(world, world.static(keys)[..., None] + world.action_offsets)


def _potential_differences(world: WorldBatch, targets: np.ndarray) -> np.ndarray:
    pot = world.potential[targets]  # (E, N, 7), index 0 = here; 0 outside the world
    return np.where(world.outside[targets[..., 1:]], 0.0, pot[..., 1:] - pot[..., :1])


def observe(
    spec: str,
    world: WorldBatch,
    positions: np.ndarray,
    velocities: np.ndarray,
    destinations: np.ndarray,
    human_pos: np.ndarray,
    human_vel: np.ndarray,
    fleet_size: int,
    params: Params = DEFAULT_PARAMS,
    rho: np.ndarray | None = None,
    reserved: np.ndarray | None = None,
) -> Observation:
    """Build every UAV's observation at once.

    Features of the discrete model (σ, the building potential differences, the static mask) use
    the cell that contains each UAV's position; ρ and F use the positions themselves.

    positions, velocities, destinations: (E, N, 3); human_pos, human_vel: (E, H, 2);
    fleet_size: K, the training fleet size (id = slot mod K, κ = K − 1).
    rho: (E, N, 3) ρ already found (e.g. by ``repulsion_update`` for the UAVs a policy is run
    for); default: computed here for every UAV.
    reserved: (E, N, 7) moves into cells reserved for another UAV's valid lease
    (``airspace.leases.Reservations.moves_into_others``): off the action mask, so the policy sees
    them and the shield refuses them (the service and training pass the same rule's mask).
    """
    spec_ = get_spec(spec)
    E, N, _ = positions.shape
    extent = world.p_max - world.p_min
    cells = world.cell_index(positions)
    keys = world.keys(cells)
    norm_pos = (positions - world.p_min) / extent
    offset = destinations - positions
    to_goal = offset / extent
    length = np.sqrt(dot3(to_goal, to_goal))[..., None]
    direction = np.where(length > 0, to_goal / np.where(length > 0, length, 1.0), 0.0)
    gap = np.abs(offset)
    manhattan = (gap[..., 0] + gap[..., 1] + gap[..., 2]) / extent.sum()
    if rho is None:
        rho = neighbour_repulsion(positions, fleet_size - 1, params.distance_floor)
    occupant = occupants_along(world, keys, params.lookahead)
    sigma = neighbour_velocity(world, keys, velocities, params, occupant)
    humans = human_context(positions, velocities, human_pos, human_vel, world.cell, params)
    static = world.static(keys)
    if world.move_mask is not None:  # small worlds: one precomputed row per cell
        mask = world.move_mask[static]
    else:
        targets = static[..., None] + world.action_offsets  # (E, N, 7) static keys
        mask = _static_mask(world, targets)
    if reserved is not None:
        mask = mask & ~reserved
    obs = np.empty((E, N, spec_.size), dtype=np.float32)
    obs[..., 0] = np.arange(N) % fleet_size
    obs[..., 1:4] = norm_pos
    obs[..., 4:7] = direction
    obs[..., 7] = manhattan
    obs[..., 8:11] = rho
    obs[..., 11:17] = sigma
    obs[..., 17:24] = humans.fear_features
    if spec_.name == "pharos-v1":
        if world.move_potential is not None:
            obs[..., 24:30] = world.move_potential[static]
        else:
            obs[..., 24:30] = _potential_differences(world, targets)
        obs[..., 30:37] = mask
    return Observation(obs, mask, humans, cells, keys, occupant[:, :, 0])


def global_state(world: WorldBatch, obs: np.ndarray) -> np.ndarray:
    """The centralised critic's input [p_min, p_max, o_1, …, o_N]: (E, N, D) → (E, 6 + N·D)."""
    E = obs.shape[0]
    bounds = np.broadcast_to(np.concatenate([world.p_min, world.p_max]), (E, 6))
    return np.concatenate([bounds, obs.reshape(E, -1)], axis=-1).astype(np.float32)
