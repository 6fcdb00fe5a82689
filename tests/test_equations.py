"""The vectorised core equals the scalar references of ``tests/reference.py`` on random inputs.

Each test draws small random scenes (UAVs in and next to buildings, coincident UAVs, hovering UAVs,
standing humans, humans at exactly r̄ or μ/2, fleets of 1–80 with a training fleet size K below N)
and compares the batch-first result with the reference, float64 at ~1e-9 relative and the float32
observation at ~1e-5. Both the dense and the k-d tree paths of the pair searches are exercised.
"""

from __future__ import annotations

import dataclasses
import math
from unittest import mock

import numpy as np
import pytest
import reference as ref  # tests/reference.py (pytest puts tests/ on sys.path)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import airspace.fear as fear_mod
import airspace.observation as obs_mod
import airspace.world as world_mod
from airspace import entropy, geometry, reward, shield
from airspace.env import EnvConfig, VectorEnv
from airspace.params import ACTIONS, Params
from airspace.world import World, WorldBatch

SETTINGS = dict(
    deadline=None,
    # function_scoped_fixture: the dense/tree patch is meant to hold for every example of a test
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
        HealthCheck.function_scoped_fixture,
    ],
)
F64 = dict(rtol=1e-9, atol=1e-9)
F32 = dict(rtol=1e-5, atol=1e-5)

PMINS = [(0.0, 0.0, 0.0), (-2.0, 3.0, 0.0), (0.25, -1.5, -0.5)]
CELLS = [1.0, 0.5, 2.0]
#: horizontal human offsets from a UAV (its cell centre in scenes): exactly r̄, just beyond it,
#: exactly μ/2, coincident, ...
HUMAN_OFFSETS = [
    (3.0, 4.0),
    (-4.0, 3.0),
    (0.0, 5.0),
    (-5.0, 0.0),
    (3.0, 4.0 + 1e-9),
    (0.25, 0.0),
    (0.0, -0.25),
    (0.15, 0.2),
    (0.0, 0.0),
    (1.0, 1.0),
]

finite = dict(allow_nan=False, allow_infinity=False)


def coord(lo=-20.0, hi=20.0):
    return st.floats(lo, hi, **finite)


def vec3(lo=-20.0, hi=20.0):
    return st.tuples(coord(lo, hi), coord(lo, hi), coord(lo, hi))


def ref_params(p: Params) -> ref.RefParams:
    return ref.RefParams(**{f.name: getattr(p, f.name) for f in dataclasses.fields(ref.RefParams)})


def tup(a) -> tuple:
    return tuple(float(x) for x in a)


def fear_scale(p, humans, params) -> float:
    """Σ_h 2/d over humans in reach: bounds |P^f|, so it scales the rounding error allowed."""
    total = 0.0
    for h in humans:
        d = ref.norm(ref.sub((h[0], h[1], params.human_height), p))
        if d <= params.fear_radius + 1e-6:
            total += 2.0 / max(d, params.distance_floor)
    return total


def repulsion_scale(positions, i, params) -> float:
    """Σ_{j≠i} 1/d²: bounds the terms of ρ_i, so it scales the rounding error allowed."""
    total = 0.0
    for j, q in enumerate(positions):
        if j != i:
            total += 1.0 / max(ref.norm(ref.sub(positions[i], q)), params.distance_floor) ** 2
    return total


# --- scene strategies ------------------------------------------------------------------------


@st.composite
def box(draw, max_side=5, max_z=4):
    """(cell, p_min, p_max, shape) of a world whose cell grid is exact in binary."""
    cell = draw(st.sampled_from(CELLS))
    p_min = draw(st.sampled_from(PMINS))
    shape = (draw(st.integers(1, max_side)), draw(st.integers(1, max_side)), draw(st.integers(1, max_z)))
    p_max = tuple(p_min[k] + shape[k] * cell for k in range(3))
    return cell, p_min, p_max, shape


@st.composite
def buildings(draw, p_min, shape, cell, max_buildings=4):
    """Cuboids on a quarter-cell lattice (some cell-aligned), in, across or just outside the box."""
    out = []
    for _ in range(draw(st.integers(0, max_buildings))):
        aligned = draw(st.booleans())
        q = 4 if aligned else 1
        lo = [draw(st.integers(-2, 4 * shape[k])) // q * q for k in range(3)]
        size = [max(q, draw(st.integers(1, 4 * shape[k] + 2)) // q * q) for k in range(3)]
        out.append(
            (
                tuple(p_min[k] + lo[k] * cell / 4 for k in range(3)),
                tuple(p_min[k] + (lo[k] + size[k]) * cell / 4 for k in range(3)),
            )
        )
    return tuple(out)


@st.composite
def velocity(draw, cell, dt):
    kind = draw(st.sampled_from(["hover", "move", "move", "free"]))
    if kind == "hover":
        return (0.0, 0.0, 0.0)
    if kind == "move":
        a = ACTIONS[draw(st.integers(1, 6))]
        return tuple(float(a[k]) * cell / dt for k in range(3))
    return draw(vec3(-15.0, 15.0))


@st.composite
def fleet(draw, n, shape, cell, p_min, dt, continuous=False):
    """n UAVs at cell centres (or anywhere in their cell), some coincident; velocities; destinations;
    and the cell centres (anchors for humans at exact distances)."""
    cells = []
    for _ in range(n):
        if cells and draw(st.integers(0, 5)) == 0:
            cells.append(draw(st.sampled_from(cells)))  # coincident with another UAV
        else:
            cells.append(tuple(draw(st.integers(0, shape[k] - 1)) for k in range(3)))
    positions = []
    for c in cells:
        frac = draw(st.tuples(*[st.floats(-0.49, 0.49)] * 3)) if continuous else (0.0, 0.0, 0.0)
        positions.append(tuple(p_min[k] + (c[k] + 0.5 + frac[k]) * cell for k in range(3)))
    velocities = [draw(velocity(cell, dt)) for _ in range(n)]
    destinations = []
    for i in range(n):
        if draw(st.integers(0, 3)) == 0:
            destinations.append(positions[i])  # at the destination
        else:
            c = tuple(draw(st.integers(0, shape[k] - 1)) for k in range(3))
            destinations.append(tuple(p_min[k] + (c[k] + 0.5) * cell for k in range(3)))
    centres = [tuple(p_min[k] + (c[k] + 0.5) * cell for k in range(3)) for c in cells]
    return positions, velocities, destinations, centres


@st.composite
def crowd(draw, h, anchors, velocities, p_min, p_max):
    """h humans: at exact horizontal offsets (r̄, μ/2, 0, ...) from a UAV's cell centre, or anywhere
    around the box; standing, walking at random, or head-on against a UAV.

    Offsets are taken from cell centres, where the arithmetic is exact, so that "exactly r̄" is
    exact (a UAV off its centre is then not on the boundary at all, never a rounding error away)."""
    humans, vels = [], []
    for _ in range(h):
        if anchors and draw(st.booleans()):
            i = draw(st.integers(0, len(anchors) - 1))
            ox, oy = draw(st.sampled_from(HUMAN_OFFSETS))
            humans.append((anchors[i][0] + ox, anchors[i][1] + oy))
        else:
            humans.append((draw(coord(p_min[0] - 6, p_max[0] + 6)), draw(coord(p_min[1] - 6, p_max[1] + 6))))
        kind = draw(st.sampled_from(["stand", "walk", "head-on"]))
        if kind == "stand" or not velocities:
            vels.append((0.0, 0.0))
        elif kind == "walk":
            vels.append((draw(coord(-2.5, 2.5)), draw(coord(-2.5, 2.5))))
        else:
            v = velocities[draw(st.integers(0, len(velocities) - 1))]
            vels.append((-0.1 * v[0], -0.1 * v[1]))
    return humans, vels


@st.composite
def scenes(draw, n_min=1, n_max=8, h_max=5, max_side=5, envs=(1, 2, 3), continuous=False, max_buildings=4):
    """E envs sharing one box: per env its buildings, fleet and crowd; plus K and the params."""
    cell, p_min, p_max, shape = draw(box(max_side))
    params = Params(human_height=draw(st.sampled_from([1.7, 1.5])))
    E = draw(st.sampled_from(envs))
    n = draw(st.integers(n_min, n_max))
    h = draw(st.integers(0, h_max))
    envs_ = []
    for _ in range(E):
        # envs may share one World object (the batch then stores its static grids once)
        layout = draw(st.integers(0, len(envs_))) if envs_ else 0
        b = (
            envs_[layout]["buildings"]
            if layout < len(envs_)
            else draw(buildings(p_min, shape, cell, max_buildings))
        )
        pos, vel, dest, centres = draw(fleet(n, shape, cell, p_min, params.dt, continuous))
        hum, hvel = draw(crowd(h, centres, vel, p_min, p_max))
        envs_.append(
            dict(
                layout=layout,
                buildings=b,
                positions=pos,
                velocities=vel,
                destinations=dest,
                humans=hum,
                human_vels=hvel,
            )
        )
    k = draw(st.integers(1, n + 2))
    return dict(cell=cell, p_min=p_min, p_max=p_max, params=params, envs=envs_, fleet_size=k, n=n, h=h)


def scene_arrays(scene):
    """Core inputs (WorldBatch and (E, ...) arrays) of a scene."""
    layouts = {}
    for env in scene["envs"]:
        if env["layout"] not in layouts:
            layouts[env["layout"]] = World(
                scene["p_min"],
                scene["p_max"],
                scene["cell"],
                np.array(env["buildings"]).reshape(-1, 2, 3),
                params=scene["params"],
            )
    worlds = [layouts[env["layout"]] for env in scene["envs"]]
    h = scene["h"]
    arr = {
        name: np.array([e[name] for e in scene["envs"]], dtype=np.float64).reshape(len(worlds), -1, 3)
        for name in ("positions", "velocities", "destinations")
    }
    for name in ("humans", "human_vels"):
        arr[name] = np.array([e[name] for e in scene["envs"]], dtype=np.float64).reshape(len(worlds), h, 2)
    return WorldBatch(worlds), arr


def ref_world(scene, e) -> ref.RefWorld:
    return ref.RefWorld(scene["p_min"], scene["p_max"], scene["cell"], scene["envs"][e]["buildings"])


@pytest.fixture
def paths(request):
    """Force the dense or the k-d tree pair searches (and, with them, precomputed per-cell move
    rows or per-target gathers for the static features)."""
    dense = request.param == "dense"
    with (
        mock.patch.object(fear_mod, "DENSE_PAIR_LIMIT", 10**9 if dense else 0),
        mock.patch.object(obs_mod, "DENSE_NEIGHBOUR_LIMIT", 10**9 if dense else 0),
        mock.patch.object(world_mod, "PRECOMPUTED_MOVES_LIMIT", 10**9 if dense else 0),
    ):
        yield request.param


both_paths = pytest.mark.parametrize("paths", ["dense", "tree"], indirect=True)


# --- Table 1 and the action set ---------------------------------------------------------------


def test_params_are_table_1():
    core = Params()
    for f in dataclasses.fields(ref.RefParams):
        assert getattr(core, f.name) == getattr(ref.RefParams(), f.name), f.name
    assert [tuple(a) for a in ACTIONS.tolist()] == [tuple(a) for a in ref.ACTIONS]


# --- geometry ---------------------------------------------------------------------------------

cuboid = st.tuples(vec3(-5, 5), st.tuples(*[st.sampled_from([0.0, 0.5, 1.0, 2.0]) | coord(0, 4)] * 3)).map(
    lambda t: (t[0], tuple(t[0][k] + t[1][k] for k in range(3)))
)


@settings(max_examples=200, **SETTINGS)
@given(st.lists(st.tuples(cuboid, cuboid | st.just(None)), min_size=1, max_size=20))
def test_intersection_volume(pairs):
    pairs = [(a, a if b is None else b) for a, b in pairs]  # None: a cuboid against itself
    a_min, a_max, b_min, b_max = (np.array([p[i][j] for p in pairs]) for i in range(2) for j in range(2))
    got = geometry.intersection_volume(a_min, a_max, b_min, b_max)
    want = [ref.intersection_volume(a[0], a[1], b[0], b[1]) for a, b in pairs]
    np.testing.assert_allclose(got, want, **F64)
    # broadcasting: every a against every b
    grid = geometry.intersection_volume(a_min[:, None], a_max[:, None], b_min[None], b_max[None])
    for i, (a, _) in enumerate(pairs):
        for j, (_, b) in enumerate(pairs):
            assert math.isclose(
                grid[i, j], ref.intersection_volume(a[0], a[1], b[0], b[1]), rel_tol=1e-9, abs_tol=1e-12
            )


@settings(max_examples=200, **SETTINGS)
@given(st.lists(st.tuples(vec3(-8, 8), cuboid), min_size=1, max_size=20))
def test_point_cuboid_distance(cases):
    p = np.array([c[0] for c in cases])
    lo = np.array([c[1][0] for c in cases])
    hi = np.array([c[1][1] for c in cases])
    got = geometry.point_cuboid_distance(p, lo, hi)
    np.testing.assert_allclose(got, [ref.point_cuboid_distance(c[0], *c[1]) for c in cases], **F64)


@settings(max_examples=100, **SETTINGS)
@given(
    st.lists(st.tuples(st.tuples(*[st.integers(-5, 5)] * 3), st.integers(0, 6)), min_size=1, max_size=20),
    st.sampled_from(CELLS),
)
def test_exclusive_space(cases, cell):
    p = np.array([[(c + 0.5) * cell for c in idx] for idx, _ in cases])
    actions = np.array([a for _, a in cases])
    lo, hi = geometry.exclusive_space(p, actions, cell)
    for i in range(len(cases)):
        want_lo, want_hi = ref.exclusive_space(tup(p[i]), int(actions[i]), cell)
        np.testing.assert_allclose(lo[i], want_lo, **F64)
        np.testing.assert_allclose(hi[i], want_hi, **F64)
        # hover: a cell cube; a move: 1 × 1 × 2 cells covering both
        assert math.isclose(
            ref.intersection_volume(want_lo, want_hi, want_lo, want_hi),
            cell**3 * (1 if actions[i] == 0 else 2),
        )


# --- world grids --------------------------------------------------------------------------------


@settings(max_examples=60, **SETTINGS)
@given(st.data())
def test_world_grids(data):
    """Blocked cells, A_{u,b} at cell centres, the potential field and destination-eligible cells."""
    cell, p_min, p_max, shape = data.draw(box(max_side=6))
    b = data.draw(buildings(p_min, shape, cell, max_buildings=5))
    params = Params(apf_radius=data.draw(st.sampled_from([20.0, 3.5, 1.0])))
    world = World(p_min, p_max, cell, np.array(b).reshape(-1, 2, 3), params=params)
    rw = ref.RefWorld(p_min, p_max, cell, b)
    cells = ref.all_cells(rw)
    keys = world.key(np.array(cells))
    centres = [ref.cell_centre(rw, c) for c in cells]
    assert world.blocked[keys].tolist() == [ref.cell_blocked(rw, c) for c in cells]
    assert world.centre_collisions[keys].tolist() == [ref.building_hits(x, b) for x in centres]
    want = [ref.potential(x, b, params.apf_radius) for x in centres]
    np.testing.assert_allclose(world.potential[keys], want, **F64)
    assert sorted(world.destination_keys.tolist()) == sorted(
        int(k) for k, c in zip(keys, cells, strict=True) if ref.destination_eligible(rw, c)
    )
    # everything outside the box is blocked: one cell beyond each face
    for c in cells:
        for e in ref.MOVES:
            out = ref.add(c, e)
            if not ref.in_world(rw, out):
                assert world.blocked[world.key(np.array(out))]


# --- human fear (Eq. 2) -------------------------------------------------------------------------


@settings(max_examples=200, **SETTINGS)
@given(
    st.lists(
        st.tuples(
            vec3(-8, 8),
            vec3(-15, 15) | st.just((0.0, 0.0, 0.0)),
            st.tuples(coord(-8, 8), coord(-8, 8)) | st.sampled_from(HUMAN_OFFSETS),
            st.tuples(coord(-2, 2), coord(-2, 2)) | st.just((0.0, 0.0)),
        ),
        min_size=1,
        max_size=30,
    ),
    st.sampled_from([1.7, 1.5]),
)
def test_fear_terms(cases, height):
    """One summand of Eq. 2 per (UAV position, UAV velocity, human offset, human velocity)."""
    params = Params(human_height=height)
    rp = ref_params(params)
    p = np.array([c[0] for c in cases])
    v = np.array([c[1] for c in cases])
    hc = np.array([(c[0][0] + c[2][0], c[0][1] + c[2][1], height) for c in cases])
    hv = np.array([(c[3][0], c[3][1], 0.0) for c in cases])
    got = fear_mod.fear_terms(p, v, hc, hv, params)
    for i, c in enumerate(cases):
        want = ref.fear_term(c[0], c[1], tup(hc[i]), tup(hv[i]), rp)
        tol = 1e-9 * (1 + fear_scale(c[0], [tup(hc[i])], rp))
        assert math.isclose(got[i], want, rel_tol=1e-9, abs_tol=tol), (i, got[i], want)


@pytest.mark.parametrize(
    "offset, expected",
    [((3.0, 4.0), 2.0 / 5.0), ((0.0, 5.0), 2.0 / 5.0), ((3.0, 4.0 + 1e-9), 0.0), ((5.0 + 1e-12, 0.0), 0.0)],
)
def test_fear_at_radius(offset, expected):
    """A human exactly r̄ away in the UAV's path, walking head-on, counts 2/r̄; just beyond, 0."""
    p = np.array([[[0.5, 0.5, 1.7]]])
    d = np.array(offset + (0.0,))
    v = (d / np.linalg.norm(d) * 10.0).reshape(1, 1, 3)  # flying straight at the human
    human = np.array([[[0.5 + offset[0], 0.5 + offset[1]]]])
    hv = -v[..., :2] * 0.1  # head-on
    got = fear_mod.fear(p, v, human, hv)[0, 0]
    want = ref.fear(tup(p[0, 0]), tup(v[0, 0]), [tup(human[0, 0])], [tup(hv[0, 0])])
    assert math.isclose(want, expected, rel_tol=1e-9, abs_tol=1e-15)
    assert math.isclose(got, want, rel_tol=1e-9, abs_tol=1e-15)


@both_paths
@settings(max_examples=80, **SETTINGS)
@given(scenes(n_max=12, h_max=8, continuous=True))
def test_fear(paths, scene):
    world, a = scene_arrays(scene)
    rp = ref_params(scene["params"])
    got = fear_mod.fear(a["positions"], a["velocities"], a["humans"], a["human_vels"], scene["params"])
    for e, env in enumerate(scene["envs"]):
        for i, p in enumerate(env["positions"]):
            want = ref.fear(p, env["velocities"][i], env["humans"], env["human_vels"], rp)
            tol = 1e-9 * (1 + fear_scale(p, env["humans"], rp))
            assert math.isclose(got[e, i], want, rel_tol=1e-9, abs_tol=tol), (e, i, got[e, i], want)


@both_paths
@settings(max_examples=80, **SETTINGS)
@given(scenes(n_max=12, h_max=8, continuous=True))
def test_human_context(paths, scene):
    """F_i (item 7) and Σ_h A_{u,h} (Eq. 1)."""
    world, a = scene_arrays(scene)
    rp = ref_params(scene["params"])
    ctx = fear_mod.human_context(
        a["positions"], a["velocities"], a["humans"], a["human_vels"], world.cell, scene["params"]
    )
    for e, env in enumerate(scene["envs"]):
        for i, p in enumerate(env["positions"]):
            want = ref.fear_features(
                p, env["velocities"][i], env["humans"], env["human_vels"], world.cell, rp
            )
            scale = max(
                fear_scale(ref.add(p, ref.scale(m, world.cell)), env["humans"], rp) for m in ref.ACTIONS
            )
            np.testing.assert_allclose(ctx.fear_features[e, i], want, rtol=1e-9, atol=1e-9 * (1 + scale))
            assert ctx.collisions[e, i] == ref.human_hits(p, env["humans"], rp)


# --- observation pieces (float64) ------------------------------------------------------------


@both_paths
@settings(max_examples=80, **SETTINGS)
@given(scenes(n_max=14, h_max=0, continuous=True), st.booleans())
def test_neighbour_repulsion(paths, scene, on_grid):
    """ρ_i over the κ = K−1 nearest other UAVs; ties (many on a grid) go to the lower slot."""
    world, a = scene_arrays(scene)
    pos = a["positions"]
    if on_grid:
        pos = world.cell_centre(world.cell_index(pos))
    k = scene["fleet_size"]
    got = obs_mod.neighbour_repulsion(pos, k - 1, scene["params"].distance_floor)
    for e in range(len(pos)):
        plist = [tup(p) for p in pos[e]]
        for i in range(len(plist)):
            atol = 1e-9 + 1e-12 * repulsion_scale(plist, i, scene["params"])
            np.testing.assert_allclose(got[e, i], ref.repulsion(plist, i, k - 1), rtol=1e-9, atol=atol)
    # only some rows asked for (what the service does): those rows are the same, the rest 0
    wanted = np.random.default_rng(len(pos[0])).random(pos.shape[:2]) < 0.5
    part = obs_mod.neighbour_repulsion(pos, k - 1, scene["params"].distance_floor, wanted)
    np.testing.assert_array_equal(part[wanted], got[wanted])
    assert not part[~wanted].any()


@settings(max_examples=150, **SETTINGS)
@given(st.integers(0, 2**32 - 1), st.booleans(), st.integers(1, 11))
def test_repulsion_update_reuses_only_what_still_holds(seed, lattice, kappa):
    """ρ from ``repulsion_update`` after points moved, came and went (the service's ticks, and
    its guess between them) is the slow reference's, row by row, for the rows asked for."""
    rng = np.random.default_rng(seed)
    floor = 0.5

    def points(n):  # a lattice (cell centres: many ties) or anywhere
        return rng.integers(0, 5, size=(n, 3)) + 0.5 if lattice else rng.random((n, 3)) * 5

    n = int(rng.integers(2, 40))
    keys = np.sort(rng.choice(100, n, replace=False))
    p = points(n).astype(float)
    prev = None
    for _ in range(4):  # a chain of updates, each from the last one's result
        wanted = rng.random(len(keys)) < 0.7
        rho, prev = obs_mod.repulsion_update(prev, keys, p, kappa, floor, wanted)
        plist = [tup(q) for q in p]
        for i in np.flatnonzero(wanted):
            atol = 1e-12 * (1 + repulsion_scale(plist, i, ref.RefParams(distance_floor=floor)))
            want = ref.repulsion(plist, i, kappa, ref.RefParams(distance_floor=floor))
            np.testing.assert_allclose(rho[i], want, rtol=1e-9, atol=atol)
        assert not rho[~wanted].any()
        # then some move (a cell or anywhere), some go, some come
        stay = rng.random(len(keys)) < 0.9
        keys, p = keys[stay], p[stay]
        step = rng.random(len(keys)) < 0.15
        p[step] = p[step] + ACTIONS[rng.integers(0, 7, step.sum())] if lattice else points(step.sum())
        come = rng.choice(np.setdiff1d(np.arange(100), keys), int(rng.integers(0, 3)), replace=False)
        keys, p = np.concatenate([keys, come]), np.concatenate([p, points(len(come))])
        order = np.argsort(keys)
        keys, p = keys[order], p[order]
        if len(keys) < 2:
            break


def test_repulsion_update_searches_only_where_something_changed():
    """Reuse is real: with nothing changed nothing is searched; one point moving makes only the
    rows it can affect search again (and each planted bug in the checks gives a wrong ρ)."""
    rng = np.random.default_rng(3)
    keys = np.arange(400)
    p = rng.random((400, 3)) * 100
    wanted = np.ones(400, dtype=bool)
    _, prev = obs_mod.repulsion_update(None, keys, p, 9, 0.5, wanted)
    with mock.patch.object(obs_mod, "_knn_tree", side_effect=AssertionError("searched")):
        rho, _ = obs_mod.repulsion_update(prev, keys, p.copy(), 9, 0.5, wanted)
    np.testing.assert_array_equal(rho, prev.rho)
    moved = p.copy()
    moved[7] += 3.0
    searched = []
    real = obs_mod._knn_tree

    def spy(pts, k, floor, rows):
        searched.append(len(rows))
        return real(pts, k, floor, rows)

    with mock.patch.object(obs_mod, "_knn_tree", side_effect=spy):
        rho, _ = obs_mod.repulsion_update(prev, keys, moved, 9, 0.5, wanted)
    assert 1 <= searched[0] < 60, searched
    np.testing.assert_allclose(rho, obs_mod.neighbour_repulsion(moved[None], 9, 0.5)[0], rtol=1e-12)


@settings(max_examples=60, **SETTINGS)
@given(scenes(n_max=14, h_max=0, continuous=True))
def test_neighbour_velocity(scene):
    world, a = scene_arrays(scene)
    keys = world.keys(world.cell_index(a["positions"]))
    got = obs_mod.neighbour_velocity(world, keys, a["velocities"], scene["params"])
    rp = ref_params(scene["params"])
    for e, env in enumerate(scene["envs"]):
        rw = ref_world(scene, e)
        for i in range(scene["n"]):
            want = ref.neighbour_velocity(rw, env["positions"], env["velocities"], i, rp)
            np.testing.assert_allclose(got[e, i], want, **F64)


def farthest_building(rw) -> float:
    """Largest distance from any cell centre of the world to any building."""
    return max(
        (
            ref.point_cuboid_distance(ref.cell_centre(rw, c), lo, hi)
            for c in ref.all_cells(rw)
            for lo, hi in rw.buildings
        ),
        default=0.0,
    )


@settings(max_examples=60, **SETTINGS)
@given(scenes(n_max=6, h_max=0, max_buildings=5), st.sampled_from([20.0, 3.5]))
def test_building_features(scene, apf_radius):
    """pharos-v1's potential differences (SPEC's formula wherever every building lies within the
    cutoff R, else the cut-off field of ``Params.apf_radius``) and the static mask, at cell centres.
    The batch keeps the field in float32, hence the tolerance."""
    scene = dict(scene, params=dataclasses.replace(scene["params"], apf_radius=apf_radius))
    world, a = scene_arrays(scene)
    keys = world.keys(world.cell_index(a["positions"]))
    pot = obs_mod.building_potential_differences(world, keys)
    mask = obs_mod.static_action_mask(world, keys)
    for e, env in enumerate(scene["envs"]):
        rw = ref_world(scene, e)
        atol = 1e-6 * (1 + len(rw.buildings))
        spec_applies = farthest_building(rw) + rw.cell < apf_radius
        for i, p in enumerate(env["positions"]):
            cutoff = math.inf if spec_applies else apf_radius
            np.testing.assert_allclose(
                pot[e, i], ref.potential_differences(rw, p, cutoff), rtol=1e-6, atol=atol
            )
            assert mask[e, i].astype(float).tolist() == ref.static_mask(rw, p)


# --- whole observation (float32) -------------------------------------------------------------


def ref_reserved(env) -> list:
    """Slow reference of the service's reserved-cell rule in training, per env and UAV: the moves
    whose target cell lies in another UAV's last lease [lo, hi) (held one more step)."""
    E, N = env.num_envs, env.num_uavs
    cells, lo, hi = env.cells.tolist(), env._lease_lo.tolist(), env._lease_hi.tolist()
    out = []
    for e in range(E):
        rows = []
        for i in range(N):
            row = [False] * 7
            for a in range(1, 7):
                t = [cells[e][i][k] + int(ACTIONS[a][k]) for k in range(3)]
                row[a] = any(
                    j != i and all(lo[e][j][k] <= t[k] < hi[e][j][k] for k in range(3)) for j in range(N)
                )
            rows.append(row)
        out.append(rows)
    return out


def check_observation(
    spec, scene_like, fleet_size, params, got_obs, got_mask=None, got_state=None, reserved=None
):
    """Compare observe()'s output for every env and UAV with the reference; ``reserved`` (per env
    and UAV, 7 flags, e.g. ``ref_reserved``): moves off the mask besides the static ones."""
    rp = ref_params(params)
    all_obs = []
    for e, env in enumerate(scene_like["envs"]):
        rw = ref_world(scene_like, e)
        obs_e = [
            ref.observation(
                spec,
                rw,
                env["positions"],
                env["velocities"],
                env["destinations"],
                env["humans"],
                env["human_vels"],
                fleet_size,
                i,
                rp,
            )
            for i in range(len(env["positions"]))
        ]
        for i, want in enumerate(obs_e):
            assert len(want) == got_obs.shape[-1]
            mask = ref.static_mask(rw, env["positions"][i])
            if reserved is not None:
                mask = [float(m and not r) for m, r in zip(mask, reserved[e][i], strict=True)]
                if spec == "pharos-v1":
                    want = list(want[:30]) + mask
            scale = max(
                fear_scale(ref.add(env["positions"][i], ref.scale(m, rw.cell)), env["humans"], rp)
                for m in ref.ACTIONS
            )
            atol = 1e-5 * (1 + scale) + 1e-12 * repulsion_scale(env["positions"], i, rp)
            np.testing.assert_allclose(got_obs[e, i], want, rtol=1e-5, atol=atol, err_msg=f"env {e} uav {i}")
            if got_mask is not None:
                assert got_mask[e, i].astype(float).tolist() == mask
        if got_state is not None:  # [p_min, p_max, o_1, …, o_N], of exactly these observations
            want = ref.global_state(rw, got_obs[e].tolist())
            assert got_state[e].dtype == np.float32 and got_state[e].tolist() == np.float32(want).tolist()
        all_obs.append(obs_e)
    return all_obs


@both_paths
@settings(max_examples=80, **SETTINGS)
@given(scenes(n_max=8, h_max=5), st.sampled_from(["paper-24", "pharos-v1"]))
def test_observation(paths, scene, spec):
    world, a = scene_arrays(scene)
    o = obs_mod.observe(
        spec,
        world,
        a["positions"],
        a["velocities"],
        a["destinations"],
        a["humans"],
        a["human_vels"],
        scene["fleet_size"],
        scene["params"],
    )
    assert o.obs.dtype == np.float32
    state = obs_mod.global_state(world, o.obs)
    assert state.shape == (len(scene["envs"]), 6 + scene["n"] * o.obs.shape[-1])
    check_observation(spec, scene, scene["fleet_size"], scene["params"], o.obs, o.action_mask, state)


@both_paths
@settings(max_examples=20, **SETTINGS)
@given(scenes(n_min=40, n_max=80, h_max=6, max_side=6, envs=(1,)), st.integers(1, 6))
def test_observation_large_fleet(paths, scene, k):
    """N up to 80 on a small grid (many equal distances) with K ≪ N: κ-NN ties and the tree path."""
    world, a = scene_arrays(scene)
    o = obs_mod.observe(
        "pharos-v1",
        world,
        a["positions"],
        a["velocities"],
        a["destinations"],
        a["humans"],
        a["human_vels"],
        k,
        scene["params"],
    )
    check_observation("pharos-v1", scene, k, scene["params"], o.obs, o.action_mask)


@both_paths
@settings(max_examples=30, **SETTINGS)
@given(scenes(n_max=8, h_max=5, continuous=True))
def test_observation_live_positions(paths, scene):
    """Live UAVs report positions anywhere in their cell; SPEC's 24 values take p itself."""
    world, a = scene_arrays(scene)
    o = obs_mod.observe(
        "paper-24",
        world,
        a["positions"],
        a["velocities"],
        a["destinations"],
        a["humans"],
        a["human_vels"],
        scene["fleet_size"],
        scene["params"],
    )
    check_observation("paper-24", scene, scene["fleet_size"], scene["params"], o.obs, o.action_mask)


@settings(max_examples=30, **SETTINGS)
@given(scenes(n_max=4, h_max=0, continuous=True, max_buildings=5))
def test_building_features_live_positions(scene):
    """SPEC (Extension): Σ_b 1/(1 + d(p+e_k, b)) − Σ_b 1/(1 + d(p, b)). Decision (ours, see the
    `observe` docstring): like σ and the static mask, it is a feature of the discrete model and is
    taken at the centre of the cell that holds a live UAV's position."""
    world, a = scene_arrays(scene)
    o = obs_mod.observe(
        "pharos-v1",
        world,
        a["positions"],
        a["velocities"],
        a["destinations"],
        a["humans"],
        a["human_vels"],
        scene["fleet_size"],
        scene["params"],
    )
    for e, env in enumerate(scene["envs"]):
        rw = ref_world(scene, e)
        assert farthest_building(rw) + rw.cell < scene["params"].apf_radius  # the cutoff changes nothing
        for i, p in enumerate(env["positions"]):
            centre = [
                lo + (math.floor((x - lo) / rw.cell) + 0.5) * rw.cell
                for x, lo in zip(p, scene["p_min"], strict=True)
            ]
            np.testing.assert_allclose(
                o.obs[e, i, 24:30],
                ref.potential_differences(rw, centre),
                **F32,
                err_msg=f"env {e} uav {i} at {p}",
            )


# --- collision penalty, progression, team reward (Eq. 1, 3, 4) -------------------------------


@st.composite
def leases(draw):
    """Cell-aligned leases in two envs: hovers and moves, with shared cells, swaps and coincidences."""
    cell, p_min, p_max, shape = draw(box(max_side=4, max_z=3))
    E = 2
    n = draw(st.integers(1, 10))
    cells = np.zeros((E, n, 3), dtype=np.int64)
    actions = np.zeros((E, n), dtype=np.int64)
    for e in range(E):
        for u in range(n):
            if u and draw(st.integers(0, 3)) == 0:  # swap with, or sit on, an earlier UAV
                w = draw(st.integers(0, u - 1))
                a = ACTIONS[actions[e, w]]
                if draw(st.booleans()):
                    cells[e, u] = cells[e, w] + a
                    actions[e, u] = [0, 2, 1, 4, 3, 6, 5][actions[e, w]]
                else:
                    cells[e, u] = cells[e, w]
                    actions[e, u] = draw(st.integers(0, 6))
            else:
                cells[e, u] = [draw(st.integers(0, shape[k] - 1)) for k in range(3)]
                actions[e, u] = draw(st.integers(0, 6))
    return cell, p_min, p_max, cells, actions


@settings(max_examples=150, **SETTINGS)
@given(leases())
def test_shared_cells_is_half_intersection(case):
    """cell³·shared = Σ_{u'≠u} I(c_u, c_u') for cell-aligned leases (per env, never across envs)."""
    cell, p_min, p_max, cells, actions = case
    world = WorldBatch.of(World(p_min, p_max, cell), 2)
    keys = world.keys(cells)
    shared = shield.shared_cells(world, shield.lease_cells(world, keys, actions), actions != 0)
    rw = ref.RefWorld(p_min, p_max, cell)
    penalty = reward.collision_penalty(shared, np.zeros(shared.shape), np.zeros(shared.shape), cell)
    for e in range(2):
        ls = [
            ref.exclusive_space(ref.cell_centre(rw, tuple(c)), int(a), cell)
            for c, a in zip(cells[e], actions[e], strict=True)
        ]
        for u in range(len(ls)):
            assert math.isclose(
                penalty[e, u], ref.collision_penalty(ls, u, 0, 0), rel_tol=1e-9, abs_tol=1e-12
            )


@settings(max_examples=100, **SETTINGS)
@given(st.integers(1, 3), st.integers(1, 6), st.randoms(use_true_random=False))
def test_rewards(E, N, rnd):
    """Eq. 1 from its parts, Eq. 3 (including exact arrivals) and Eq. 4."""
    rng = np.random.default_rng(rnd.getrandbits(32))
    shared = rng.integers(0, 4, (E, N)).astype(float)
    bh = rng.integers(0, 3, (E, N)).astype(float)
    hh = rng.integers(0, 3, (E, N)).astype(float)
    cell = float(rng.choice(CELLS))
    p_s = reward.collision_penalty(shared, bh, hh, cell)
    prev = rng.integers(-3, 3, (E, N, 3)) + 0.5
    cur = prev + ACTIONS[rng.integers(0, 7, (E, N))]
    dest = np.where(rng.random((E, N, 1)) < 0.4, cur, rng.integers(-3, 3, (E, N, 3)) + 0.5)
    dest = dest + np.where(rng.random((E, N, 1)) < 0.2, rng.uniform(-0.03, 0.03, (E, N, 3)), 0.0)
    r_l, r_g = reward.progression(prev, cur, dest)
    p_f = rng.exponential(1.0, (E, N)) * (rng.random((E, N)) < 0.5)
    team = reward.team_reward(p_s, p_f, r_l, r_g)
    for e in range(E):
        for u in range(N):
            # shared·cell³ is Σ I, so P^s = ½ Σ I + hits
            assert math.isclose(p_s[e, u], 0.5 * shared[e, u] * cell**3 + bh[e, u] + hh[e, u], rel_tol=1e-12)
            want_l, want_g = ref.progression(tup(prev[e, u]), tup(cur[e, u]), tup(dest[e, u]))
            assert r_l[e, u] == want_l
            assert math.isclose(r_g[e, u], want_g, rel_tol=1e-9, abs_tol=1e-12)
        want = ref.team_reward(p_s[e].tolist(), p_f[e].tolist(), r_l[e].tolist(), r_g[e].tolist())
        assert math.isclose(team.total[e], want, rel_tol=1e-9, abs_tol=1e-9)
        assert math.isclose(
            team.total[e],
            team.collision[e] + team.fear[e] + team.arrival[e] + team.progress[e],
            rel_tol=1e-12,
            abs_tol=1e-12,
        )


@pytest.mark.parametrize("offset", [0.02, 0.019999999, 0.0, 1.0])
def test_arrival_threshold_is_strict(offset):
    """R^l = 1 iff d(p, p̃) < δ: exactly δ away is not an arrival."""
    cur = np.zeros((1, 1, 3))
    dest = np.array([[[0.0, offset, 0.0]]])
    r_l, r_g = reward.progression(cur + 1.0, cur, dest)
    want_l, want_g = ref.progression((1.0, 1.0, 1.0), (0.0, 0.0, 0.0), (0.0, offset, 0.0))
    assert r_l[0, 0] == want_l == (1.0 if offset < 0.02 else 0.0)
    assert math.isclose(r_g[0, 0], want_g, rel_tol=1e-12)


# --- one env step, recomputed from its before/after state ---------------------------------------


def env_state(env, e):
    w = env.world.worlds[e]
    return dict(
        buildings=tuple((tup(b[0]), tup(b[1])) for b in w.buildings),
        positions=[tup(p) for p in env.positions[e]],
        velocities=[tup(v) for v in env.velocity[e]],
        destinations=[tup(d) for d in env.destinations[e]],
        humans=[tup(h) for h in env.human_pos[e]],
        human_vels=[tup(v) for v in env.human_vel[e]],
    )


def env_scene(env):
    w = env.world
    return dict(
        p_min=tup(w.p_min),
        p_max=tup(w.p_max),
        cell=float(w.cell),
        envs=[env_state(env, e) for e in range(env.num_envs)],
    )


def lease_outside(lease, rw) -> bool:
    lo, hi = lease
    return any(lo[k] < rw.p_min[k] - 1e-12 or hi[k] > rw.p_max[k] + 1e-12 for k in range(3))


def lease_meets_building(lease, rw) -> bool:
    return any(ref.intersection_volume(*lease, lo, hi) > 0 for lo, hi in rw.buildings)


@settings(max_examples=50, **SETTINGS)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 10),
    h=st.integers(0, 6),
    b=st.integers(0, 6),
    use_shield=st.booleans(),
    spec=st.sampled_from(["paper-24", "pharos-v1"]),
    k=st.integers(0, 12),
    size=st.sampled_from([(6, 5, 4), (8, 8, 5)]),
    as_preferences=st.booleans(),
)
def test_env_step(seed, n, h, b, use_shield, spec, k, size, as_preferences):
    """Team reward, conflicts, leases, motion, arrivals and the next observation of each step,
    recomputed with the references from the state before and after it (SPEC: rewards at p')."""
    config = EnvConfig(
        num_envs=2,
        num_uavs=n,
        num_humans=h,
        num_buildings=b,
        size=size,
        layouts=2,
        humans=h > 0,
        buildings=b > 0,
        shield=use_shield,
        obs_spec=spec,
        fleet_size=k or None,
        max_steps=1000,
    )
    env = VectorEnv(config)
    params = env.params
    rp = ref_params(params)
    K = k or n
    obs, state, mask = env.reset(seed=seed)
    check_observation(spec, env_scene(env), K, params, obs, mask, state, ref_reserved(env))
    rng = np.random.default_rng(seed)
    for _ in range(3):
        before = env_scene(env)
        if as_preferences:
            prefs = rng.integers(0, 4, (2, n, 7)).astype(float)
            # the most preferred action; np.argmax breaks ties to the lower index like the env
            proposed = [[int(np.argmax(prefs[e, u])) for u in range(n)] for e in range(2)]
            res = env.step(prefs)
        else:
            acts = rng.integers(0, 7, (2, n))
            proposed = acts.tolist()
            res = env.step(acts)
        after, reserved = env_scene(env), ref_reserved(env)
        cell = before["cell"]
        assert not res.truncated.any()
        for e in range(2):
            rw = ref.RefWorld(before["p_min"], before["p_max"], cell, before["envs"][e]["buildings"])
            b_e, a_e = before["envs"][e], after["envs"][e]
            executed = res.actions[e].tolist()
            prop_leases = [ref.exclusive_space(b_e["positions"][u], proposed[e][u], cell) for u in range(n)]
            leases_ = [ref.exclusive_space(b_e["positions"][u], executed[u], cell) for u in range(n)]
            if use_shield:  # safe by construction
                for u in range(n):
                    assert ref.shared_volume(leases_, u) == 0
                    assert not lease_meets_building(leases_[u], rw)
                    assert not lease_outside(leases_[u], rw)
            else:  # only moves that leave the world become hover
                for u in range(n):
                    want = 0 if lease_outside(prop_leases[u], rw) else proposed[e][u]
                    assert executed[u] == want
            for u in range(n):
                np.testing.assert_allclose(res.lease_min[e, u], leases_[u][0], **F64)
                np.testing.assert_allclose(res.lease_max[e, u], leases_[u][1], **F64)
            # motion: p' = p + a·e, v = (p' − p)/Δt
            p_next = [
                ref.add(b_e["positions"][u], ref.scale(ref.ACTIONS[executed[u]], cell)) for u in range(n)
            ]
            np.testing.assert_allclose(a_e["positions"], p_next, **F64)
            v_next = [ref.scale(ref.sub(p_next[u], b_e["positions"][u]), 1 / params.dt) for u in range(n)]
            np.testing.assert_allclose(a_e["velocities"], v_next, **F64)
            # humans: one step of the walking model from where they were (with a fresh velocity on a turn)
            for j in range(len(a_e["humans"])):
                v_new = a_e["human_vels"][j]
                options = [
                    ref.human_step(b_e["humans"][j], v, rw.p_min[:2], rw.p_max[:2], params.dt)
                    for v in (v_new, (-v_new[0], -v_new[1]))
                ]
                assert any(
                    np.allclose(o[0], a_e["humans"][j], rtol=0, atol=1e-12)
                    and np.allclose(o[1], v_new, rtol=0, atol=0)
                    for o in options
                ), (e, j)
            # Eq. 1–4 at the post-step state, with the destinations the step was flown towards
            p_s, p_f, r_l, r_g = [], [], [], []
            for u in range(n):
                nb = ref.building_hits(p_next[u], rw.buildings, rp)
                nh = ref.human_hits(p_next[u], a_e["humans"], rp)
                p_s.append(ref.collision_penalty(leases_, u, nb, nh))
                p_f.append(ref.fear(p_next[u], v_next[u], a_e["humans"], a_e["human_vels"], rp))
                arrive, progress = ref.progression(b_e["positions"][u], p_next[u], b_e["destinations"][u], rp)
                r_l.append(arrive)
                r_g.append(progress)
            tol = 1e-9 * (1 + sum(abs(x) for x in p_s) * 100 + sum(p_f) * 10)
            assert math.isclose(
                res.reward.total[e], ref.team_reward(p_s, p_f, r_l, r_g, rp), rel_tol=1e-9, abs_tol=tol
            )
            assert math.isclose(res.reward.collision[e], -rp.beta_s * sum(p_s), rel_tol=1e-9, abs_tol=tol)
            assert math.isclose(res.reward.fear[e], -rp.beta_f * sum(p_f), rel_tol=1e-9, abs_tol=tol)
            assert math.isclose(res.reward.arrival[e], rp.alpha_l * sum(r_l), rel_tol=1e-9, abs_tol=tol)
            assert math.isclose(res.reward.progress[e], rp.alpha_g * sum(r_g), rel_tol=1e-9, abs_tol=tol)
            # arrivals get a new destination: a free cell at least the clearance from every building
            for u in range(n):
                assert bool(res.arrivals[e, u]) == (r_l[u] == 1.0)
                if r_l[u]:
                    assert ref.destination_eligible(rw, ref.cell_of(rw, a_e["destinations"][u]), rp)
                else:
                    assert a_e["destinations"][u] == b_e["destinations"][u]
            # conflicts of the executed leases (humans: after they moved) and of the proposed ones
            # (humans: where they were predicted to be, p_h + a_h·Δt)
            ex = res.executed
            assert ex.uav_overlap[e] == sum(ref.shared_volume(leases_, u) > 0 for u in range(n))
            assert ex.building[e] == sum(lease_meets_building(lz, rw) for lz in leases_)
            assert ex.out_of_world[e] == sum(lease_outside(lz, rw) for lz in leases_)
            assert ex.human[e] == sum(ref.human_hits(p, a_e["humans"], rp) > 0 for p in p_next)
            pr = res.proposed
            predicted = [
                (hp[0] + hv[0] * params.dt, hp[1] + hv[1] * params.dt)
                for hp, hv in zip(b_e["humans"], b_e["human_vels"], strict=True)
            ]
            p_prop = [
                ref.add(b_e["positions"][u], ref.scale(ref.ACTIONS[proposed[e][u]], cell)) for u in range(n)
            ]
            assert pr.uav_overlap[e] == sum(ref.shared_volume(prop_leases, u) > 0 for u in range(n))
            assert pr.building[e] == sum(lease_meets_building(lz, rw) for lz in prop_leases)
            assert pr.out_of_world[e] == sum(lease_outside(lz, rw) for lz in prop_leases)
            assert pr.human[e] == sum(ref.human_hits(p, predicted, rp) > 0 for p in p_prop)
        check_observation(spec, after, K, params, res.obs, res.action_mask, res.state, reserved)


# --- spatial entropy (Eq. 10) -------------------------------------------------------------------


def test_spatial_entropy_reference():
    """The reference itself on a hand-computed case: 2 UAVs, 2 steps, cells {a: 2, b: 1, c: 1}."""
    rw = ref.RefWorld((0.0, 0.0, 0.0), (4.0, 4.0, 4.0))
    traj = [[(0.5, 0.5, 0.5), (1.5, 0.5, 0.5)], [(0.5, 0.5, 0.5), (2.5, 0.5, 0.5)]]
    raw = -(1.0 * math.log(1.0) + 2 * 0.5 * math.log(0.5))
    assert math.isclose(ref.spatial_entropy(rw, traj), raw)
    norm = -(0.5 * math.log(0.5) + 2 * 0.25 * math.log(0.25))
    assert math.isclose(ref.spatial_entropy(rw, traj, normalised=True), norm)


@settings(max_examples=50, **SETTINGS)
@given(st.data())
def test_spatial_entropy(data):
    """Raw and normalised H from positions rounded to cells (as indices, as keys, streamed)."""
    cell, p_min, p_max, shape = data.draw(box(max_side=4, max_z=3))
    T, N = data.draw(st.integers(1, 6)), data.draw(st.integers(1, 5))
    idx = data.draw(
        st.lists(st.tuples(*[st.integers(0, s - 1) for s in shape]), min_size=T * N, max_size=T * N)
    )
    frac = data.draw(st.lists(st.tuples(*[st.floats(-0.49, 0.49)] * 3), min_size=T * N, max_size=T * N))
    traj = (np.asarray(p_min) + (np.array(idx) + 0.5 + np.array(frac)) * cell).reshape(T, N, 3)
    world = World(p_min, p_max, cell)
    rw = ref.RefWorld(p_min, p_max, cell)
    lists = [[tup(p) for p in step] for step in traj]
    want = (ref.spatial_entropy(rw, lists), ref.spatial_entropy(rw, lists, normalised=True))
    cells = world.cell_index(traj)
    acc = entropy.EntropyAccumulator(world.npad)
    for step in world.key(cells):
        acc.add(step)
    for got in (entropy.spatial_entropy(cells), entropy.spatial_entropy(world.key(cells)), acc.value()):
        assert math.isclose(got[0], want[0], rel_tol=1e-9, abs_tol=1e-12), (got, want)
        assert math.isclose(got[1], want[1], rel_tol=1e-9, abs_tol=1e-12), (got, want)
