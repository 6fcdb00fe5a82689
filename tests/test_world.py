"""World grids and batches: keys, blocked cells, sampling, generators, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from airspace.generate import city_world, paper_world
from airspace.geometry import intersection_volume
from airspace.world import World, WorldBatch


def all_cells(world: World) -> np.ndarray:
    return np.stack(np.meshgrid(*[np.arange(n) for n in world.shape], indexing="ij"), -1).reshape(-1, 3)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_blocked_cells_are_exactly_those_meeting_a_building(seed):
    rng = np.random.default_rng(seed)
    lo = rng.uniform(0, 8, size=(4, 3))
    b = np.stack([lo, lo + rng.uniform(0.2, 4, size=(4, 3))], axis=1)  # not cell-aligned on purpose
    world = World((0, 0, 0), (10, 8, 6), 1.0, b)
    cells = all_cells(world)
    c = world.cell_centre(cells)
    vol = intersection_volume(c[:, None] - 0.5, c[:, None] + 0.5, b[:, 0], b[:, 1]).max(axis=1)
    np.testing.assert_array_equal(world.blocked[world.key(cells)], vol > 0)


def test_keys_round_trip_and_padding_is_outside():
    world = paper_world(0)
    cells = all_cells(world)
    np.testing.assert_array_equal(world.key_to_index(world.key(cells)), cells)
    assert not world.outside[world.key(cells)].any()
    beyond = np.array([[-1, 0, 0], [30, 5, 5], [3, 3, -2], [3, 3, 10]])
    assert world.outside[world.key(beyond)].all() and world.blocked[world.key(beyond)].all()


def test_sampled_cells_are_distinct_free_and_destinations_clear_of_buildings():
    world = paper_world(4)
    rng = np.random.default_rng(0)
    starts = world.sample_cells(rng, 200, destinations=False)
    assert len({tuple(c) for c in starts.tolist()}) == 200
    assert not world.blocked[world.key(starts)].any()
    dest = world.sample_cells(rng, 200, destinations=True)
    assert world.building_distance(world.cell_centre(dest)).min() >= 1.0
    with pytest.raises(ValueError, match="eligible"):
        world.sample_cells(rng, world.ncells + 1)


def test_batch_shares_static_grids_of_repeated_layouts():
    a, b = paper_world(1), paper_world(2)
    batch = WorldBatch([a, b, a, a])
    assert len(batch.blocked) == 2 * a.npad  # two distinct layouts stored once each
    cells = np.tile(all_cells(a)[None], (4, 1, 1))
    got = batch.blocked[batch.static(batch.keys(cells))]
    for e, w in enumerate([a, b, a, a]):
        np.testing.assert_array_equal(got[e], w.blocked[w.key(cells[e])])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(p_min=(0, 0, 0), p_max=(10.5, 10, 10)), "whole number"),
        (dict(p_min=(0, 0, 0), p_max=(0, 10, 10)), "whole number"),
        (dict(p_min=(0, 0, np.nan), p_max=(10, 10, 10)), "finite"),
        (dict(p_min=(0, 0, 0), p_max=(10, 10, 10), cell=-1.0), "positive"),
        (dict(p_min=(0, 0, 0), p_max=(10, 10, 10), buildings=[[[1, 1, 0], [1, 2, 3]]]), "max > min"),
        (dict(p_min=(0, 0, 0), p_max=(1000.004, 10, 10)), "whole number"),
    ],
)
def test_bad_worlds_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        World(**kwargs)


def test_city_generator_is_seeded_and_leaves_streets_free():
    w1, w2 = city_world(5, size=(120, 120, 40)), city_world(5, size=(120, 120, 40))
    np.testing.assert_array_equal(w1.buildings, w2.buildings)
    assert len(w1.buildings) >= 16
    # street centre lines (x in [0, 5) of each block) are free at every height
    street = np.array([[2, y, z] for y in range(120) for z in range(40)])
    assert not w1.blocked[w1.key(street)].any()


def test_a_building_of_several_cuboids_counts_once():
    # an L-shape as two cuboids of one building, and the same two as separate buildings
    parts = [[[2, 2, 0], [5, 3, 4]], [[2, 3, 0], [3, 6, 4]]]
    one = World((0, 0, 0), (10, 10, 6), 1.0, parts, building_ids=["way/1#0", "way/1#1"])
    two = World((0, 0, 0), (10, 10, 6), 1.0, parts, building_ids=["a", "b"])
    np.testing.assert_array_equal(one.blocked, two.blocked)
    keys = one.key(all_cells(one))
    assert one.potential[keys].max() < two.potential[keys].max()
    # the potential of the L equals that of one building at the distance to its nearest part
    from airspace.geometry import point_cuboid_distance

    c = one.cell_centre(all_cells(one))
    d = np.minimum(
        point_cuboid_distance(c, *np.array(parts[0])), point_cuboid_distance(c, *np.array(parts[1]))
    )
    r = one.params.apf_radius
    np.testing.assert_allclose(one.potential[keys], np.maximum(1 / (1 + d) - 1 / (1 + r), 0), atol=1e-12)
    assert one.centre_collisions.max() == 1
