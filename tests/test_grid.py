"""Chunked grids (airspace/grid.py) against the dense arrays they stand for: a world built both
ways gives the same grids, observations, shield decisions, reservations and closures, bit for bit,
on random inputs; the scratch grid behaves as the numpy array it replaces."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest

import airspace.grid as grid_mod
import airspace.world as world_mod
from airspace.generate import city_world
from airspace.grid import BitGrid, KeyCounts, ScratchGrid, SegmentBuilder, add_at, minimum_at, reset
from airspace.leases import Reservations
from airspace.leases.closures import Closures, Volume
from airspace.observation import observe
from airspace.params import DEFAULT_PARAMS, NUM_ACTIONS
from airspace.shield import shared_cells, shield
from airspace.world import World, WorldBatch


def _random_world(rng: np.random.Generator, chunked: bool) -> World:
    """Off-grid buildings (some of several cuboids) in an off-grid box, so every rounding counts."""
    p_min = rng.uniform(-20, 20, 3)
    cell = float(rng.choice([0.5, 1.0, 2.0]))
    shape = rng.integers([20, 15, 6], [60, 50, 20])
    lo = p_min + rng.uniform(-0.1, 1, (25, 3)) * shape * cell
    lo[:, 2] = p_min[2] + rng.uniform(-1, 2, 25)
    hi = lo + rng.uniform(0.3, 6, (25, 3)) * cell
    ids = [f"way/{i // 2}#{i % 2}" if i < 10 else f"b{i}" for i in range(25)]
    return World(
        p_min, p_min + shape * cell, cell, np.stack([lo, hi], axis=1), building_ids=ids, chunked=chunked
    )


@pytest.fixture(autouse=True)
def _thin_slabs(monkeypatch, tmp_path):
    monkeypatch.setattr(world_mod, "SLAB_CELLS", 1)  # slabs of 16 x planes: buildings span several
    monkeypatch.setenv("PHAROS_GRID_CACHE", str(tmp_path / "grids"))


@pytest.mark.parametrize("seed", range(4))
def test_chunked_world_has_the_dense_grids(seed):
    rng = np.random.default_rng(seed)
    dense, chunked = _random_world(rng, False), _random_world(np.random.default_rng(seed), True)
    assert not dense.chunked and chunked.chunked
    keys = np.arange(dense.npad)
    np.testing.assert_array_equal(chunked.blocked[keys], dense.blocked)
    np.testing.assert_array_equal(chunked.outside[keys], dense.outside)
    np.testing.assert_array_equal(chunked.centre_collisions[keys], dense.centre_collisions)
    np.testing.assert_array_equal(chunked.potential32[keys], dense.potential32)
    np.testing.assert_array_equal(np.asarray(chunked.free_keys), dense.free_keys)
    np.testing.assert_array_equal(np.asarray(chunked.destination_keys), dense.destination_keys)
    assert np.asarray(chunked.free_keys).dtype == dense.free_keys.dtype
    some = rng.integers(0, len(dense.free_keys), (7, 3))
    np.testing.assert_array_equal(chunked.free_keys[some], dense.free_keys[some])
    for k in rng.integers(0, dense.npad, 50).tolist():  # one key at a time
        assert chunked.blocked[k] == dense.blocked[k] and chunked.potential32[k] == dense.potential32[k]
    for destinations in (True, False):
        a = dense.sample_cells(np.random.default_rng(seed), 30, destinations=destinations)
        b = chunked.sample_cells(np.random.default_rng(seed), 30, destinations=destinations)
        np.testing.assert_array_equal(a, b)


def _reference_grids(world: World) -> dict[str, np.ndarray]:
    """A world's inner grids straight from their definitions: every cuboid's distance at every
    cell centre (no boxes, no slabs), a building's the nearest of its cuboids'."""
    p = world.params
    k = np.indices(world.shape).reshape(3, -1).T
    c = world.cell_centre(k)  # (N, 3)
    lo, hi = world.buildings[:, None, 0], world.buildings[:, None, 1]  # (B, 1, 3)
    gap2 = np.maximum(np.maximum(lo - c, c - hi), 0.0) ** 2
    d = np.sqrt(gap2[..., 0] + gap2[..., 1] + gap2[..., 2])  # (B, N)
    eps = 1e-9  # (blocked: the cube meets the building with positive volume, as world.py rounds)
    i0 = np.floor((world.buildings[:, 0] - world.p_min) / world.cell + eps)
    i1 = np.ceil((world.buildings[:, 1] - world.p_min) / world.cell - eps)
    blocked = np.any(np.all((k >= i0[:, None]) & (k < i1[:, None]), axis=-1), axis=0)
    names = [name.split("#", 1)[0] for name in world.building_ids]
    potential, hits, near = np.zeros(len(c)), np.zeros(len(c), dtype=np.int16), np.full(len(c), np.inf)
    for name in dict.fromkeys(names):  # buildings in the order of their first cuboid
        d_b = d[[i for i, n in enumerate(names) if n == name]].min(axis=0)
        potential += np.maximum(1.0 / (1.0 + d_b) - 1.0 / (1.0 + p.apf_radius), 0.0)
        hits += d_b <= p.mu / 2
        near = np.minimum(near, d_b)
    destination = (near.astype(np.float32) >= np.float32(p.destination_clearance)) & ~blocked
    out = {"blocked": blocked, "centre_collisions": hits, "potential": potential, "destination": destination}
    return {name: v.reshape(world.shape) for name, v in out.items()}


@pytest.mark.parametrize("seed", range(8))
def test_grids_are_their_definitions(seed):
    rng = np.random.default_rng(seed)
    world = _random_world(rng, chunked=False)
    if seed % 2:  # other reaches: the potential's radius below μ/2 or the clearance, or above
        params = dataclasses.replace(
            DEFAULT_PARAMS,
            apf_radius=float(rng.uniform(0.2, 6)),
            mu=float(rng.uniform(0.2, 3)),
            destination_clearance=float(rng.uniform(0, 3)),
        )
        world = World(
            world.p_min,
            world.p_max,
            world.cell,
            world.buildings,
            building_ids=world.building_ids,
            params=params,
        )
    inner = tuple(slice(world.pad, world.pad + n) for n in world.shape)
    got = {
        "blocked": world.blocked,
        "centre_collisions": world.centre_collisions,
        "potential": world.potential,
        "destination": np.isin(np.arange(world.npad), world.destination_keys),
    }
    for name, want in _reference_grids(world).items():
        np.testing.assert_array_equal(got[name].reshape(world.padded_shape)[inner], want, err_msg=name)
    assert world.potential.any() and world.centre_collisions.any() and world.destination_keys.size


def test_a_chunked_world_loads_its_grids_from_the_cache_as_derived(tmp_path):
    rng = np.random.default_rng(11)
    first = _random_world(rng, True)
    assert len(list((tmp_path / "grids").iterdir())) == 1
    again = _random_world(np.random.default_rng(11), True)
    assert isinstance(np.load(next((tmp_path / "grids").iterdir()) / "blocked.npy", mmap_mode="r"), np.memmap)
    keys = np.arange(first.npad)
    for name in ("blocked", "outside", "centre_collisions", "potential32"):
        np.testing.assert_array_equal(getattr(again, name)[keys], getattr(first, name)[keys])
    np.testing.assert_array_equal(np.asarray(again.destination_keys), np.asarray(first.destination_keys))
    other = World(first.p_min, first.p_max, first.cell, first.buildings[:-1], chunked=True)
    assert len(list((tmp_path / "grids").iterdir())) == 2  # another map: another entry
    assert other.blocked[keys].sum() <= first.blocked[keys].sum()


def test_a_large_world_is_chunked_by_default_and_its_free_air_costs_nothing():
    world = World((0, 0, 0), (400, 400, 60), 1.0, [[[10, 10, 0], [30, 20, 25]]])
    assert world.chunked and world.npad > 9_000_000
    stored = world.blocked.nbytes + world.outside.nbytes + world.potential32.nbytes
    assert stored < world.npad  # (dense: 14 bytes a cell; bits and tables: about half a byte)


def _fleet(world: World, rng: np.random.Generator, n: int):
    cells = world.key_to_index(world.free_keys[rng.choice(len(world.free_keys), n, replace=False)])
    pos = world.cell_centre(cells) + rng.uniform(-0.49, 0.49, (n, 3)) * world.cell
    return cells[None], pos[None]


@pytest.mark.parametrize("seed", range(3))
def test_observations_and_shield_agree(seed):
    rng = np.random.default_rng(seed)
    dense = city_world(seed, size=(64, 48, 24))
    chunked = city_world(seed, size=(64, 48, 24))
    chunked = World(chunked.p_min, chunked.p_max, chunked.cell, chunked.buildings, chunked=True)
    n = 120
    cells, pos = _fleet(dense, rng, n)
    vel = rng.uniform(-1, 1, (1, n, 3))
    dest = dense.cell_centre(dense.sample_cells(rng, n))[None]
    hp, hv = rng.uniform(0, 48, (1, 6, 2)), rng.uniform(-1, 1, (1, 6, 2))
    prefs = rng.random((1, n, NUM_ACTIONS))
    prio = rng.random((1, n))
    out = []
    for w in (dense, chunked):
        batch = WorldBatch.of(w)
        obs = observe("pharos-v1", batch, pos, vel, dest, hp, hv, 10)
        res = shield(batch, cells, prefs, prio, hp, hv)
        plain = shield(batch, cells, prefs, prio, hp, hv, observation=obs)
        keys = batch.keys(cells)
        moving = res.actions != 0
        lease = np.stack([keys, keys + batch.action_offsets[res.actions]], axis=-1)
        out.append((obs.obs, obs.action_mask, obs.occupants, res, plain, shared_cells(batch, lease, moving)))
    for a, b in zip(out[0], out[1], strict=True):
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b)
        else:
            for f in ("actions", "lease_min", "lease_max", "overridden", "pushed"):
                np.testing.assert_array_equal(getattr(a, f), getattr(b, f))


@pytest.mark.parametrize("seed", range(3))
def test_reservations_agree(seed):
    rng = np.random.default_rng(seed)
    size = 50_000
    dense, sparse = Reservations(size, dense=True), Reservations(size, dense=False)
    assert isinstance(sparse.owner, ScratchGrid)
    offsets = np.array([0, 1, -1, 37, -37, 1000, -1000])
    for _ in range(5):
        for _ in range(20):
            keys = rng.integers(1000, size - 1000, rng.integers(1, 40))
            holder = int(rng.integers(-3, 30))
            dense.hold(keys, holder)
            sparse.hold(keys, holder)
        lo, hi = rng.integers(1000, size - 1000, (2, 30))
        who = rng.integers(0, 30, 30)
        dense.hold_small(lo, hi, who)
        sparse.hold_small(lo, hi, who)
        probe = rng.integers(1000, size - 1000, 300)
        me = rng.integers(-1, 30, 300)
        np.testing.assert_array_equal(dense.holder(probe), sparse.holder(probe))
        np.testing.assert_array_equal(
            dense.moves_into_others(probe, offsets, me), sparse.moves_into_others(probe, offsets, me)
        )
        dense.clear()
        sparse.clear()
        assert np.all(dense.owner == -1) and np.all(sparse.owner[np.arange(size)] == -1)


def test_closures_agree():
    base = city_world(2, size=(64, 48, 24))
    worlds = [World(base.p_min, base.p_max, base.cell, base.buildings, chunked=c) for c in (False, True)]
    volumes = {
        "a": Volume.box([3, 3, 0], [25, 20, 12]),
        "b": Volume(np.array([[30.0, 5], [60, 10], [45, 40]]), (2.0, 30.0)),
    }
    got = []
    for w in worlds:
        c = Closures(w)
        c.update(volumes)
        c.update({"a": volumes["a"]})
        c.update(volumes)
        keys = np.arange(w.npad)
        offsets = w.action_offsets
        inner = c.keys[(c.keys > offsets.max()) & (c.keys < w.npad - offsets.max())]
        got.append((c.keys, c.closed(keys), c.depth[keys], c.outward(inner, offsets)))
    for a, b in zip(*got, strict=True):
        np.testing.assert_array_equal(a, b)


def test_scratch_grid_is_the_array_it_replaces():
    rng = np.random.default_rng(7)
    size = 100_000  # (writes of up to 600 keys: the grid grows its rows more than once)
    kinds = ((-1, np.int64), (0, np.int32), (False, bool), (np.iinfo(np.int16).max, np.int16))
    for (fill, dtype), keep in zip(kinds, (0, 1 << 19, 1 << 12, 0), strict=True):
        ref, grid = np.full(size, fill, dtype=dtype), ScratchGrid(size, fill, dtype, keep=keep)
        for _ in range(4):
            written = []
            for _ in range(10):
                keys = rng.integers(0, size, (rng.integers(1, 300), 2))
                values = rng.integers(0, 100, keys.shape).astype(dtype)
                op = rng.integers(0, 3)
                if op == 0:
                    ref[keys] = values
                    grid[keys] = values
                elif op == 1:
                    add_at(ref, keys, values)
                    add_at(grid, keys, values)
                else:
                    minimum_at(ref, keys, values)
                    minimum_at(grid, keys, values)
                written.append(keys)
                probe = rng.integers(0, size, (5, 7))
                np.testing.assert_array_equal(grid[probe], ref[probe])
                assert grid[int(probe[0, 0])] == ref[probe[0, 0]]
            reset(ref, written, fill)
            reset(grid, written, fill)
            np.testing.assert_array_equal(grid[np.arange(size)], ref)
            assert grid.rows == 1 or grid.rows << grid.shift <= keep  # (runs kept up to ``keep``)


def test_packed_grids_read_like_arrays():
    rng = np.random.default_rng(3)
    a = rng.random(1000) < 0.3
    v = np.where(rng.random(1000) < 0.2, rng.random(1000), 0).astype(np.float32)
    bits = BitGrid(1000, np.concatenate([BitGrid.pack(a[:504]), BitGrid.pack(a[504:])]))
    build = SegmentBuilder(1000, np.float32)
    build.add(0, v[:512])
    build.add(512, v[512:])
    seg = build.done()
    keys = rng.integers(0, 1000, (4, 9))
    np.testing.assert_array_equal(bits[keys], a[keys])
    np.testing.assert_array_equal(seg[keys], v[keys])
    assert bits[keys].dtype == bool and seg[keys].dtype == np.float32
    assert bits[5] == a[5] and seg[7] == v[7]
    again = pickle.loads(pickle.dumps(bits))  # (a world goes to its worker pickled)
    np.testing.assert_array_equal(again[keys], a[keys])
    assert again[int(keys[0, 0])] == a[keys[0, 0]]
    assert seg.data.size < 1000  # the zero runs share one row


def test_compact_bit_grids_read_as_their_bits():
    rng = np.random.default_rng(8)
    a = np.zeros(20_000, dtype=bool)  # runs that repeat (free air, a wall), and some noise
    a[4096:12288] = np.tile(rng.random(512) < 0.5, 16)  # (rows of 512 cells)
    a[15_000:15_100] = rng.random(100) < 0.5
    plain = BitGrid(len(a), BitGrid.pack(a))
    compact = BitGrid(len(a), BitGrid.compact(BitGrid.pack(a)))
    assert compact.nbytes < plain.nbytes / 3
    keys = rng.integers(0, len(a), (50, 3))
    np.testing.assert_array_equal(compact[keys], a[keys])
    np.testing.assert_array_equal(compact[np.arange(len(a))], a)
    assert compact[keys].dtype == bool
    for k in rng.integers(0, len(a), 200).tolist():  # one key at a time
        assert compact[k] is bool(a[k])
    again = pickle.loads(pickle.dumps(compact))
    np.testing.assert_array_equal(again[np.arange(len(a))], a)
    assert again[int(keys[0, 0])] == a[keys[0, 0]]


@pytest.mark.parametrize("collide", [False, True])
def test_segments_with_the_same_values_share_a_row(monkeypatch, collide):
    if collide:  # every row hashes alike: more rows are stored, and they read the same
        monkeypatch.setattr(grid_mod, "_hash", lambda words: np.zeros(len(words), dtype=np.uint64))
    rng = np.random.default_rng(4)
    pool = np.where(rng.random((6, 8)) < 0.5, rng.random((6, 8)), 0).astype(np.float32)
    pool[0] = 0  # (not stored)
    pool[1, 0], pool[2] = -0.0, pool[3]  # (-0.0 is stored, its own bits)
    pool[2, 5] = np.nextafter(pool[3, 5], 1, dtype=np.float32)  # (one bit apart)
    v = pool[rng.integers(0, 6, 200)].reshape(-1)  # segments of 8: rows of the pool
    build = SegmentBuilder(len(v) - 5, np.float32, 3)
    build.add(0, v[:800])
    build.add(800, v[800:-5])
    seg = build.done()
    np.testing.assert_array_equal(seg[np.arange(len(v) - 5)].view(np.uint32), v[:-5].view(np.uint32))
    rows = len(seg.data) // 8  # (row 0: the zeros)
    assert rows > 1 + 2 * 5 if collide else rows <= 1 + 2 * 5 + 1  # (+ 1: the last, cut short)


def test_key_counts_are_the_dense_counts():
    rng = np.random.default_rng(5)
    ref, counts = np.zeros(5000, dtype=np.int64), KeyCounts()
    window = []
    for _ in range(200):  # a sliding window of ticks, as the engine's entropy keeps it
        keys = rng.integers(0, 5000, rng.integers(0, 40))
        window.append(keys)
        changes = [(keys, 1)] + ([(window.pop(0), -1)] if len(window) > 10 else [])
        for add, sign in changes:
            u, k = np.unique(add, return_counts=True)
            old = counts[u]
            np.testing.assert_array_equal(old, ref[u])
            ref[u] = old + sign * k
            counts[u] = old + sign * k
        np.testing.assert_array_equal(counts[np.arange(5000)], ref)
        assert len(counts) == np.count_nonzero(ref)  # (only the keys counted are held)
