"""Fear-aware routes (``airspace.route``): the cost to go against a slow reference (Eq. 2 per
move from ``airspace.fear.fear`` and a plain Dijkstra over the forward moves) on random worlds,
the preferences it gives the shield, and a route that leaves the shortest path only to spare a
person."""

from __future__ import annotations

import heapq

import numpy as np
import pytest

from airspace import ACTIONS, HOVER, World
from airspace.fear import fear
from airspace.params import DEFAULT_PARAMS
from airspace.route import HUMAN_CELL_COST, PREFERENCE_SPAN, UNREACHABLE, FearRoutes, route_preferences


def _reference_costs(world, weight, keys, goals, human_pos, human_vel, blocked):
    """Each move's Eq. 2 fear from ``fear`` (one UAV at the move's end with its velocity), then
    Dijkstra from every UAV's cell, one at a time, over the forward moves."""
    closed = world.blocked | blocked
    dt, cell = DEFAULT_PARAMS.dt, world.cell

    predicted = np.concatenate(
        [human_pos + human_vel * dt, np.full((len(human_pos), 1), DEFAULT_PARAMS.human_height)], axis=1
    )

    def move_cost(k: int, a: int) -> float:
        """weight · fear of the move, + HUMAN_CELL_COST / weight into a cell the shield keeps clear"""
        p = world.cell_centre(world.key_to_index(np.array(k))) + ACTIONS[a] * cell
        v = ACTIONS[a] * cell / dt
        f = float(fear(p[None, None], v[None, None], human_pos[None], human_vel[None])[0, 0])
        near = any(np.linalg.norm(p - c) <= DEFAULT_PARAMS.human_clearance for c in predicted)
        return f + (HUMAN_CELL_COST / weight if near else 0.0)

    def cost_to_go(start: int, goal: int) -> float:
        best, heap = {start: 0.0}, [(0.0, start)]
        while heap:
            d, k = heapq.heappop(heap)
            if k == goal:
                return d
            if d > best[k]:
                continue
            for a in range(1, 7):
                n = k + int(world.action_offsets[a])
                if closed[n]:
                    continue
                nd = d + 1.0 + weight * move_cost(k, a)
                if nd < best.get(n, np.inf):
                    best[n] = nd
                    heapq.heappush(heap, (nd, n))
        return UNREACHABLE

    out = np.full((len(keys), 7), np.inf)
    for u, (k, g) in enumerate(zip(keys.tolist(), goals.tolist(), strict=True)):
        for a in range(7):
            n = k + int(world.action_offsets[a])
            if a != HOVER and closed[n]:
                continue
            out[u, a] = cost_to_go(n, g) + (weight * move_cost(k, a) if a != HOVER else 0.0)
    return out


@pytest.mark.parametrize("seed", range(4))
def test_costs_match_the_reference_on_random_worlds(seed):
    rng = np.random.default_rng(seed)
    size = np.array([7, 6, 4])
    buildings = []
    for _ in range(3):
        lo = rng.integers(0, size - 1)
        buildings.append([lo, lo + rng.integers(1, 3, 3)])
    world = World([0, 0, 0], size, 1.0, np.array(buildings, dtype=np.float64))
    free = world.free_keys.astype(np.int64)
    keys, goals = rng.choice(free, 4), rng.choice(free, 4)
    goals[-1] = keys[-1]  # one UAV already there
    human_pos = rng.uniform(0, size[:2], (4, 2))
    human_vel = rng.normal(0, 1.3, (4, 2))
    human_vel[0] = 0.0  # a standing human counts cos θ = 0
    blocked = np.zeros(world.npad, dtype=bool)
    blocked[rng.choice(free, 3)] = True  # constraints: closed to routes and moves alike
    blocked[keys] = False  # (not where a UAV is)
    weight = float(rng.uniform(0.5, 20))
    got = FearRoutes(world, weight).costs(keys, goals, human_pos, human_vel, blocked)
    want = _reference_costs(world, weight, keys, goals, human_pos, human_vel, blocked)
    np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
    finite = np.isfinite(want)
    np.testing.assert_allclose(got[finite], want[finite], rtol=1e-9, atol=1e-9)


def test_a_route_leaves_the_shortest_path_only_to_spare_a_person():
    # a corridor 3 m wide and 10 m high, the UAV at 1.5 m bound 11 m along x at the same height
    world = World([0, 0, 0], [12, 3, 10], 1.0)
    keys = world.key(np.array([[0, 1, 1]]))
    goals = world.key(np.array([[11, 1, 1]]))
    nobody = np.zeros((0, 2)), np.zeros((0, 2))
    alone = FearRoutes(world, 10.0).costs(keys, goals, *nobody)[0]
    # with nobody about, the cost to go is the path length and +x is the cheapest move
    assert alone[HOVER] == 11 and alone[1] == 10 and np.argmin(alone) == 1
    # a person ahead walking towards the UAV: +x flies at their head, the route goes over
    towards = np.array([[6.5, 1.5]]), np.array([[-1.3, 0.0]])
    costs = FearRoutes(world, 10.0).costs(keys, goals, *towards)[0]
    along_x = np.array([[[0.5 + x, 1.5, 1.5]] for x in range(1, 12)]).reshape(1, 11, 3)
    straight = fear(along_x, np.broadcast_to([10.0, 0, 0], (1, 11, 3)), towards[0][None], towards[1][None])
    assert straight.sum() > 1  # flying straight on would scare them
    # so the route costs more than the path's length, and less than its fear: over the top
    assert 11 < costs[HOVER] < 11 + 10.0 * straight.sum() - 5
    assert costs[2] == np.inf  # (−x leaves the world)
    # someone walking the UAV's way (cos θ = 1) a metre to its side is passed at no cost
    along = np.array([[6.5, 0.5]]), np.array([[1.3, 0.0]])
    np.testing.assert_array_equal(FearRoutes(world, 10.0).costs(keys, goals, *along)[0], alone)
    # weight 0 ignores everyone's fear, but not where someone stands: round them
    standing = np.array([[6.5, 1.5]]), np.zeros((1, 2))
    costs = FearRoutes(world, 0.0).costs(keys, goals, *standing)[0]
    assert costs[HOVER] == 13  # a sidestep and back
    beside = np.array([[6.5, 0.5]]), np.zeros((1, 2))
    np.testing.assert_array_equal(FearRoutes(world, 0.0).costs(keys, goals, *beside)[0], alone)


def test_preferences_keep_the_route_ranking_in_float32_and_respect_the_prior():
    costs = np.array([[5.0, 4.0, 6.0, np.inf, 4.5, 5.0 + 1e3, 6.0]])
    prefs = route_preferences(costs, 10.0).astype(np.float32)
    assert prefs[0, 3] == 0  # blocked
    assert np.all(prefs[0, [0, 1, 2, 4, 5, 6]] > 0)  # finite ones stay above zero in float32
    order = np.argsort(-prefs[0, [1, 4, 0, 2]], kind="stable")
    assert order.tolist() == [0, 1, 2, 3]  # cheapest first
    assert prefs[0, 5] == pytest.approx(np.exp(-PREFERENCE_SPAN), rel=1e-6)
    prior = np.array([[1.0, 0.1, 1.0, 1.0, 1.0, 1.0, 0.0]])
    both = route_preferences(costs, 1.0, prior)
    assert both[0, 6] == 0 and both[0, 4] > both[0, 1]  # the prior outweighs half a cell at sharpness 1


def test_fields_age_are_rebuilt_oldest_first_and_afresh_when_cells_close():
    world = World([0, 0, 0], [8, 6, 4], 1.0)
    rng = np.random.default_rng(3)
    free = world.free_keys.astype(np.int64)
    keys, goals = rng.choice(free, 3, replace=False), rng.choice(free, 3, replace=False)
    walks = [(rng.uniform(0, 6, (3, 2)), rng.normal(0, 1.3, (3, 2))) for _ in range(6)]

    def built(routes):
        return [routes._fields[int(g)][0] for g in goals]

    aged = FearRoutes(world, 10.0, max_age=3)
    for step, humans in enumerate(walks[:5], start=1):
        got = aged.costs(keys, goals, *humans)
        assert built(aged) == [1 if step < 4 else 4] * 3
        if step in (1, 4):  # just rebuilt: the same as a field made afresh for these humans
            np.testing.assert_array_equal(got, FearRoutes(world, 10.0).costs(keys, goals, *humans))
    # at most one old field a step, the oldest first; a new destination is built at once
    limited = FearRoutes(world, 10.0, rebuild_limit=1)
    limited.costs(keys, goals, *walks[0])
    assert built(limited) == [1, 1, 1]
    limited.costs(keys, goals, *walks[1])
    assert sorted(built(limited)) == [1, 1, 2]
    limited.costs(keys, goals, *walks[2])
    assert sorted(built(limited)) == [1, 2, 3]
    # a cell closing (a constraint) makes every field anew, against the closed cell
    blocked = np.zeros(world.npad, dtype=bool)
    blocked[free[~np.isin(free, np.concatenate([keys, goals]))][:5]] = True
    got = limited.costs(keys, goals, *walks[3], blocked)
    assert built(limited) == [4, 4, 4]
    np.testing.assert_array_equal(got, FearRoutes(world, 10.0).costs(keys, goals, *walks[3], blocked))
    assert FearRoutes(world, 1.0).costs(keys[:0], goals[:0], *walks[0]).shape == (0, 7)


def test_large_worlds_get_no_field(monkeypatch):
    import airspace.route as route

    monkeypatch.setattr(route, "ROUTE_CELL_LIMIT", 10)
    world = World([0, 0, 0], [4, 4, 2], 1.0)
    routes = FearRoutes(world, 1.0)
    assert not routes.available
    with pytest.raises(ValueError, match="ROUTE_CELL_LIMIT"):
        routes.costs(
            np.array([world.free_keys[0]]), np.array([world.free_keys[1]]), np.zeros((0, 2)), np.zeros((0, 2))
        )
    with pytest.raises(ValueError, match="≥ 0"):
        FearRoutes(world, float("nan"))
