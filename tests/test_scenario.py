import copy
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from airspace.generate import city_world, paper_world
from airspace.scenario import (
    FORMAT,
    Scenario,
    ScenarioError,
    generate_scenario,
    load_scenario,
    paper_scenario,
    save_scenario,
)
from airspace.world import GeoOrigin, World


def small_document() -> dict:
    """A valid scenario: a 10×10×5 m world, two buildings, three UAVs, two humans."""
    return {
        "format": FORMAT,
        "world": {"min": [0, 0, 0], "max": [10, 10, 5], "cell": 1.0, "origin": {"lat": 48.1, "lon": 11.5}},
        "buildings": [
            {"id": "tower", "min": [2, 2, 0], "max": [4, 4, 3]},
            {"id": "hall", "min": [6.2, 6.2, 0], "max": [8, 9, 2]},
        ],
        "uavs": [
            {"id": "a", "position": [0.5, 0.5, 0.5], "destination": [9.5, 9.5, 4.5]},
            {"id": "b", "position": [5.5, 5.5, 1.5], "destination": [1.5, 1.5, 0.5], "velocity": [10, 0, 0]},
            {"id": "c", "position": [2.5, 2.5, 3.5], "destination": [0.25, 9.75, 0.1]},
        ],
        "humans": [
            {"id": "h0", "position": [1.0, 8.0], "velocity": [1.2, -0.3]},
            {"id": "h1", "position": [10.0, 0.0], "velocity": [0.0, 0.0]},
        ],
        "steps": 50,
        "dt": 0.1,
        "seed": 7,
    }


def write(tmp_path, document, name="scenario.json") -> str:
    path = tmp_path / name
    path.write_text(document if isinstance(document, str) else json.dumps(document))
    return str(path)


# --- round trip ------------------------------------------------------------------------------


def test_round_trip_is_exact(tmp_path):
    scenario = Scenario.model_validate(small_document())
    path = tmp_path / "s.json"
    save_scenario(scenario, path)
    loaded = load_scenario(path)
    assert loaded == scenario
    assert loaded.uavs[1].velocity == (10.0, 0.0, 0.0) and loaded.uavs[0].velocity is None
    assert json.loads(path.read_text())["format"] == FORMAT
    save_scenario(loaded, tmp_path / "again.json")
    assert (tmp_path / "again.json").read_text() == path.read_text()


def test_paper_scenario_round_trip(tmp_path):
    scenario = paper_scenario(num_uavs=30, seed=3)
    save_scenario(scenario, tmp_path / "paper.json")
    assert load_scenario(tmp_path / "paper.json") == scenario


finite = st.floats(allow_nan=False, allow_infinity=False)
inside = st.floats(min_value=0.0, max_value=10.0, exclude_max=True)


@settings(max_examples=50, deadline=None)
@given(
    position=st.tuples(inside, inside, inside),
    velocity=st.tuples(finite, finite, finite),
    human=st.tuples(st.floats(0.0, 10.0), st.floats(0.0, 10.0)),
    human_velocity=st.tuples(finite, finite),
)
def test_round_trip_any_floats(tmp_path_factory, position, velocity, human, human_velocity):
    document = {
        "format": FORMAT,
        "world": {"min": [0, 0, 0], "max": [10, 10, 10], "cell": 1.0},
        "buildings": [],
        "uavs": [{"id": "u", "position": position, "destination": position, "velocity": velocity}],
        "humans": [{"id": "h", "position": human, "velocity": human_velocity}],
        "steps": 1,
        "dt": 0.1,
        "seed": 0,
    }
    scenario = Scenario.model_validate(document)
    path = tmp_path_factory.mktemp("rt") / "s.json"
    save_scenario(scenario, path)
    loaded = load_scenario(path)
    assert loaded == scenario
    assert loaded.uavs[0].position == tuple(float(v) for v in position)


# --- validation: every error names its field ---------------------------------------------------


def at(document: dict, path: str, value) -> dict:
    """Set document[path] (dotted, list indices as numbers) to value; '-' deletes it."""
    *parents, last = [int(p) if p.isdigit() else p for p in path.split(".")]
    node = document
    for p in parents:
        node = node[p]
    if value == "-":
        del node[last]
    else:
        node[last] = value
    return document


NAN, INF = float("nan"), float("inf")

CASES = [
    # (what to change, new value, field the error must name)
    ("format", "pharos.scenario/2", "format"),
    ("format", "-", "format"),
    ("uavs.0.position.1", NAN, "uavs.0.position.1"),
    ("world.max.0", INF, "world.max.0"),
    ("humans.1.velocity.0", -INF, "humans.1.velocity.0"),
    ("uavs.0.position.0", "0.5", "uavs.0.position.0"),
    ("uavs.0.position", [0.5, 0.5], "uavs.0.position.2"),
    ("uavs.1.velocity", [1, 2, 3, 4], "uavs.1.velocity"),
    ("world.max", [10, 0, 5], "world.max"),
    ("world.max", [10, 10, 5.5], "world.cell"),
    ("world.cell", 0.0, "world.cell"),
    ("world.cell", 0.3, "world.cell"),
    ("world.max", [1e5, 1e5, 1e3], "world.cell"),
    ("world.origin.lat", 91.0, "world.origin.lat"),
    ("buildings.1.max", [8, 6.2, 2], "buildings.1.max"),
    ("buildings.1", {"id": "far", "min": [20, 20, 0], "max": [25, 25, 3]}, "buildings.1"),
    ("buildings.1.id", "tower", "buildings.1.id"),
    ("buildings.0.height", 3, "buildings.0.height"),
    ("uavs.2.position", [11.0, 5.0, 1.0], "uavs.2.position"),
    ("uavs.2.position", [5.0, 5.0, -0.1], "uavs.2.position"),
    ("uavs.2.destination", [10.0, 10.0, 5.0], "uavs.2.destination"),
    ("uavs.0.position", [3.0, 3.0, 1.0], "uavs.0.position"),
    ("uavs.1.destination", [6.1, 6.1, 0.5], "uavs.1.destination"),
    ("uavs.1.id", "a", "uavs.1.id"),
    ("uavs.1.id", "", "uavs.1.id"),
    ("uavs", [], "uavs"),
    ("humans.1.id", "h0", "humans.1.id"),
    ("humans.0.position", [-0.5, 3.0], "humans.0.position"),
    ("steps", 0, "steps"),
    ("steps", 2.5, "steps"),
    ("steps", True, "steps"),
    ("dt", 0.0, "dt"),
    ("dt", -0.1, "dt"),
    ("seed", -1, "seed"),
    ("seed", "-", "seed"),
    ("extra", 1, "extra"),
]


@pytest.mark.parametrize(("path", "value", "field"), CASES, ids=[f"{c[0]}={c[1]!r}" for c in CASES])
def test_invalid_content_names_the_field(tmp_path, path, value, field):
    document = at(copy.deepcopy(small_document()), path, value)
    file = write(tmp_path, document)
    with pytest.raises(ScenarioError) as raised:
        load_scenario(file)
    error = raised.value
    assert isinstance(error, ValueError)
    assert field in [f for f, _ in error.errors]
    assert str(error).startswith(file)
    assert field in str(error)


def test_several_errors_are_reported_together(tmp_path):
    document = small_document()
    at(document, "uavs.0.position", [3.0, 3.0, 1.0])
    at(document, "uavs.2.destination", [0.5, 0.5, 9.0])
    at(document, "humans.1.id", "h0")
    with pytest.raises(ScenarioError) as raised:
        load_scenario(write(tmp_path, document))
    fields = {f for f, _ in raised.value.errors}
    assert fields == {"uavs.0.position", "uavs.2.destination", "humans.1.id"}
    assert "'tower'" in str(raised.value)  # the building the UAV is in


@pytest.mark.parametrize("text", ['{"format": ', "", "[1, 2]", "\xff\xfe"])
def test_malformed_json_names_the_file(tmp_path, text):
    file = write(tmp_path, text, name="broken.json")
    with pytest.raises(ScenarioError, match="broken.json"):
        load_scenario(file)


def test_python_construction_validates_too():
    with pytest.raises(ValueError, match=r"uavs\.0\.position"):
        Scenario.model_validate(at(small_document(), "uavs.0.position", [3.0, 3.0, 1.0]))


@settings(max_examples=100, deadline=None)
@given(
    lo=st.tuples(*[st.floats(-1.0, 9.0)] * 3),
    size=st.tuples(*[st.floats(0.01, 4.0)] * 3),
    point=st.tuples(*[st.floats(0.0, 5.0, exclude_max=True)] * 3),
)
def test_building_cells_agree_with_world(lo, size, point):
    """A UAV position the scenario accepts lies in a cell the World may lease."""
    hi = tuple(a + b for a, b in zip(lo, size, strict=True))
    document = small_document()
    document["world"]["max"] = [5, 5, 5]
    document["buildings"] = [{"id": "b", "min": lo, "max": hi}]
    document["uavs"] = [{"id": "u", "position": point, "destination": point}]
    document["humans"] = []
    try:
        scenario = Scenario.model_validate(document)
    except ValueError as e:
        if "occupied by building" in str(e):
            return
        assert "entirely outside" in str(e)
        return
    world = scenario.to_world()
    assert not world.blocked[world.key(world.cell_index(np.array(point)))]


def test_cell_aligned_buildings_block_exactly_their_cells():
    world = paper_world(5)
    for index in [(0, 0, 0), (12, 7, 2), (29, 29, 9), (4, 1, 6)] + [
        tuple(c) for c in world.buildings[:, 0].astype(int)
    ]:
        centre = world.cell_centre(np.array(index)).tolist()
        document = paper_scenario(1, 5).model_dump()
        document["uavs"][0]["position"] = centre
        blocked = world.blocked[world.key(np.array(index))]
        if blocked:
            with pytest.raises(ValueError, match="occupied by building"):
                Scenario.model_validate(document)
        else:
            Scenario.model_validate(document)


# --- generation and conversion -----------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_generated_scenario_validates(seed):
    world = paper_world(seed)
    scenario = generate_scenario(world, num_uavs=20, num_humans=10, seed=seed)
    assert Scenario.model_validate_json(scenario.model_dump_json()) == scenario
    assert (scenario.steps, scenario.dt, scenario.seed) == (200, 0.1, seed)
    starts = np.array([u.position for u in scenario.uavs])
    goals = np.array([u.destination for u in scenario.uavs])
    assert len({tuple(p) for p in starts}) == 20 and len({tuple(p) for p in goals}) == 20
    keys = world.key(world.cell_index(starts))
    assert not world.blocked[keys].any()
    assert np.array_equal(world.cell_centre(world.cell_index(starts)), starts)  # cell centres
    assert np.isin(world.key(world.cell_index(goals)), world.destination_keys).all()
    humans = np.array([h.position for h in scenario.humans])
    assert humans.shape == (10, 2) and np.all((humans >= 0) & (humans <= 30))
    assert generate_scenario(world, 20, 10, seed) == scenario


def test_generate_keeps_origin_and_allows_no_humans():
    world = World((0, 0, 0), (8, 8, 4), 1.0, [[[2, 2, 0], [3, 3, 2]]], origin=GeoOrigin(1.0, 2.0, 3.0))
    scenario = generate_scenario(world, num_uavs=3, num_humans=0, seed=np.int64(4), steps=5, dt=0.2)
    assert scenario.humans == [] and scenario.seed == 4
    assert scenario.to_world().origin == GeoOrigin(1.0, 2.0, 3.0)


def test_paper_scenario():
    scenario = paper_scenario(num_uavs=10, seed=0)
    assert scenario.world.max == (30.0, 30.0, 10.0)
    assert (len(scenario.buildings), len(scenario.uavs), len(scenario.humans)) == (10, 10, 10)
    assert paper_scenario(10, 0) == scenario and paper_scenario(10, 1) != scenario


@pytest.mark.parametrize(
    "scenario",
    [
        Scenario.model_validate(small_document()),
        paper_scenario(10, 2),
        generate_scenario(city_world(0, size=(90, 90, 30)), 5, 3, 0),
    ],
    ids=["small", "paper", "city"],
)
def test_to_world_buildings_equal_the_scenario(scenario):
    world = scenario.to_world()
    assert np.array_equal(world.buildings, [[b.min, b.max] for b in scenario.buildings])
    assert world.building_ids == [b.id for b in scenario.buildings]
    assert tuple(world.p_min) == scenario.world.min and tuple(world.p_max) == scenario.world.max
    assert world.cell == scenario.world.cell


def test_to_world_origin():
    world = Scenario.model_validate(small_document()).to_world()
    assert world.origin == GeoOrigin(48.1, 11.5, 0.0)
    document = small_document()
    del document["world"]["origin"]
    assert Scenario.model_validate(document).to_world().origin is None
