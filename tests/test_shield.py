"""Shield properties: safe leases on random fleets, determinism, priority, and no deadlock."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from airspace.generate import city_world, paper_world
from airspace.geometry import intersection_volume
from airspace.params import ACTIONS, DEFAULT_PARAMS
from airspace.shield import shield
from airspace.world import World, WorldBatch


def random_fleet(world: World, n: int, h: int, seed: int):
    rng = np.random.default_rng(seed)
    cells = world.sample_cells(rng, n, destinations=False)[None]
    prefs = rng.normal(size=(1, n, 7))
    # some UAVs insist on moving (hover ranked last), some are happy to hover
    insist = rng.random(n) < 0.5
    prefs[0, insist, 0] = -10.0
    priority = rng.integers(0, 5, size=(1, n))
    # humans next to UAVs often, so the clearance rule is exercised
    near = world.cell_centre(cells[0, rng.integers(0, n, size=h)])[:, :2]
    human_pos = np.clip(near + rng.normal(scale=1.0, size=(h, 2)), world.p_min[:2], world.p_max[:2])[None]
    human_vel = rng.normal(scale=1.3, size=(1, h, 2))
    return cells, prefs, priority, human_pos, human_vel


def check_safe(world: World, cells, result, human_pos, human_vel, params=DEFAULT_PARAMS):
    lo, hi = result.lease_min[0], result.lease_max[0]
    n = len(lo)
    # pairwise interior-disjoint: every pair of leases has intersection volume 0
    vol = intersection_volume(lo[:, None, :], hi[:, None, :], lo[None, :, :], hi[None, :, :])
    vol[np.arange(n), np.arange(n)] = 0.0
    assert vol.max(initial=0.0) == 0.0, "two leases overlap"
    # never into a building, always inside the world
    if len(world.buildings):
        bvol = intersection_volume(
            lo[:, None, :], hi[:, None, :], world.buildings[:, 0], world.buildings[:, 1]
        )
        assert bvol.max() == 0.0, "a lease meets a building"
    assert np.all(lo >= world.p_min - 1e-12) and np.all(hi <= world.p_max + 1e-12), "a lease leaves the world"
    # each lease is the exclusive space of the executed action from the UAV's own cell
    centres = world.cell_centre(cells[0])
    nxt = centres + ACTIONS[result.actions[0]] * world.cell
    assert np.allclose(lo, np.minimum(centres, nxt) - 0.5) and np.allclose(hi, np.maximum(centres, nxt) + 0.5)
    # human clearance for every UAV that moves
    moving = result.actions[0] != 0
    predicted = np.concatenate(
        [human_pos[0] + human_vel[0] * params.dt, np.full((human_pos.shape[1], 1), params.human_height)],
        axis=1,
    )
    if predicted.size and moving.any():
        d = np.linalg.norm(nxt[moving][:, None, :] - predicted[None], axis=-1)
        assert d.min() >= params.human_clearance - 1e-9, "a move comes too close to a human"


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 300), h=st.integers(0, 40), seed=st.integers(0, 2**31 - 1))
def test_random_fleets_in_paper_world_get_safe_leases(n, h, seed):
    world = paper_world(seed)
    cells, prefs, priority, hp, hv = random_fleet(world, n, h, seed)
    batch = WorldBatch.of(world)
    result = shield(batch, cells, prefs, priority, hp, hv)
    check_safe(world, cells, result, hp, hv)
    again = shield(batch, cells, prefs, priority, hp, hv)
    assert np.array_equal(result.actions, again.actions), "the shield is not deterministic"


@pytest.mark.parametrize("n", [500, 2000])
def test_large_fleets_in_a_city_get_safe_leases(n):
    world = city_world(3, size=(120, 120, 30))
    for seed in range(3):
        cells, prefs, priority, hp, hv = random_fleet(world, n, n // 2, seed)
        result = shield(WorldBatch.of(world), cells, prefs, priority, hp, hv)
        check_safe(world, cells, result, hp, hv)
        assert (result.actions != 0).mean() > 0.3, "most UAVs that want to move should be able to"


def test_dense_crowd_still_safe_and_hover_is_always_available():
    # every free cell of a tiny world is taken: nobody can move, everybody must hover
    world = World((0, 0, 0), (3, 3, 2), 1.0, [[[1, 1, 0], [2, 2, 2]]])
    cells = world.key_to_index(world.free_keys)[None]
    n = cells.shape[1]
    prefs = np.tile([-1.0, 1, 1, 1, 1, 1, 1], (1, n, 1))
    result = shield(
        WorldBatch.of(world), cells, prefs, np.zeros((1, n)), np.zeros((1, 0, 2)), np.zeros((1, 0, 2))
    )
    assert np.all(result.actions == 0)
    check_safe(world, cells, result, np.zeros((1, 0, 2)), np.zeros((1, 0, 2)))


def test_higher_priority_wins_a_contested_cell():
    world = World((0, 0, 0), (3, 1, 1))
    cells = np.array([[[0, 0, 0], [2, 0, 0]]])
    prefs = np.zeros((1, 2, 7))
    prefs[0, 0, 1] = 1.0  # UAV 0 wants +x into the middle cell
    prefs[0, 1, 2] = 1.0  # UAV 1 wants -x into the same cell
    none = np.zeros((1, 0, 2))
    first = shield(WorldBatch.of(world), cells, prefs, np.array([[0, 5]]), none, none)
    assert first.actions.tolist() == [[0, 2]]
    tie = shield(WorldBatch.of(world), cells, prefs, np.array([[1, 1]]), none, none)
    assert tie.actions.tolist() == [[1, 0]], "ties go to the lower slot"


def test_a_uav_blocking_a_higher_priority_one_makes_way():
    world = World((0, 0, 0), (3, 2, 1))
    cells = np.array([[[0, 0, 0], [1, 0, 0]]])
    prefs = np.zeros((1, 2, 7))
    prefs[0, 0, 1] = 1.0  # UAV 0 wants the cell UAV 1 sits in
    prefs[0, 1, 0] = 1.0  # UAV 1 is happy to hover
    none = np.zeros((1, 0, 2))
    result = shield(WorldBatch.of(world), cells, prefs, np.array([[9, 0]]), none, none)
    assert result.pushed[0, 1] and result.actions[0, 1] != 0, "the blocker should move aside"
    assert result.actions[0, 0] == 0, "the pusher waits one step for the cell to be vacated"


def greedy_preferences(world: World, cells: np.ndarray, dest: np.ndarray) -> np.ndarray:
    """Progress towards the destination per action; hover scores 0."""
    p = world.cell_centre(cells)
    d_now = np.linalg.norm(dest - p, axis=-1)[..., None]
    d_next = np.linalg.norm(dest[:, :, None, :] - (p[:, :, None, :] + ACTIONS), axis=-1)
    return d_now - d_next


def test_head_on_in_a_one_cell_corridor_both_get_through():
    # 13 × 3 × 1 m: a corridor of width 1 between x = 3 and x = 10, open bays at both ends
    walls = [[[3, 0, 0], [10, 1, 1]], [[3, 2, 0], [10, 3, 1]]]
    world = World((0, 0, 0), (13, 3, 1), 1.0, walls)
    batch = WorldBatch.of(world)
    cells = np.array([[[0, 1, 0], [12, 1, 0]]])
    dest_cells = np.array([[[12, 1, 0], [0, 1, 0]]])
    dest = world.cell_centre(dest_cells)
    none = np.zeros((1, 0, 2))
    age = np.zeros((1, 2))
    arrived_at = [None, None]
    for t in range(80):
        prefs = greedy_preferences(world, cells, dest)
        result = shield(batch, cells, prefs, age, none, none)
        check_safe(world, cells, result, none, none)
        cells = cells + ACTIONS[result.actions]
        age += 1
        for u in range(2):
            if arrived_at[u] is None and np.array_equal(cells[0, u], dest_cells[0, u]):
                arrived_at[u] = t
    assert None not in arrived_at, f"deadlock: arrivals {arrived_at}, final cells {cells[0].tolist()}"
    assert max(arrived_at) < 60, arrived_at


@settings(max_examples=20, deadline=None)
@given(
    n=st.integers(1, 120),
    h=st.integers(1, 40),
    seed=st.integers(0, 2**31 - 1),
    radius=st.sampled_from([0.5, 5.0]),
)
def test_reusing_the_observations_human_pairs_changes_nothing(n, h, seed, radius):
    from dataclasses import replace

    from airspace.fear import human_context

    params = replace(DEFAULT_PARAMS, fear_radius=radius)  # 0.5: too small to reuse, so refound
    world = paper_world(seed, params=params)
    cells, prefs, priority, hp, hv = random_fleet(world, n, h, seed)
    batch = WorldBatch.of(world)
    pairs = human_context(world.cell_centre(cells), np.zeros(cells.shape), hp, hv, 1.0, params).pairs
    fresh = shield(batch, cells, prefs, priority, hp, hv, params)
    reused = shield(batch, cells, prefs, priority, hp, hv, params, pairs=pairs)
    np.testing.assert_array_equal(fresh.actions, reused.actions)
    check_safe(world, cells, reused, hp, hv, params)


def test_nan_preferences_still_give_safe_leases():
    world = paper_world(11)
    cells, prefs, priority, hp, hv = random_fleet(world, 200, 20, 11)
    prefs[0, ::3] = np.nan
    prefs[0, 1::3, 2] = np.nan
    result = shield(WorldBatch.of(world), cells, prefs, priority, hp, hv)
    check_safe(world, cells, result, hp, hv)
    assert np.all(result.actions[0, ::3] == 0), "a UAV with no usable preference holds"


@settings(max_examples=20, deadline=None)
@given(n=st.integers(1, 150), h=st.integers(0, 30), seed=st.integers(0, 2**31 - 1))
def test_reusing_the_observation_changes_nothing(n, h, seed):
    from airspace.observation import observe

    world = paper_world(seed)
    cells, prefs, priority, hp, hv = random_fleet(world, n, h, seed)
    batch = WorldBatch.of(world)
    pos = world.cell_centre(cells)
    o = observe("pharos-v1", batch, pos, np.zeros_like(pos), pos, hp, hv, 10)
    fresh = shield(batch, cells, prefs, priority, hp, hv)
    reused = shield(batch, cells, prefs, priority, hp, hv, observation=o)
    np.testing.assert_array_equal(fresh.actions, reused.actions)
    np.testing.assert_array_equal(fresh.pushed, reused.pushed)
    # an observation of another state is not used
    other = observe("pharos-v1", batch, np.roll(pos, 1, axis=1), np.zeros_like(pos), pos, hp, hv, 10)
    if n > 1 and not np.array_equal(np.roll(cells, 1, axis=1), cells):
        np.testing.assert_array_equal(
            shield(batch, cells, prefs, priority, hp, hv, observation=other).actions, fresh.actions
        )
