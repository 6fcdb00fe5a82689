"""OpenStreetMap import: exact cells for a hand-written fixture, the real Helsinki extract, the
``pharos.map/1`` format and its loader, and clear errors for malformed input."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from airspace.osm import (
    HeightRules,
    ImportOptions,
    MapError,
    MapImportError,
    box_from_bbox,
    box_from_centre,
    building_extent,
    import_map,
    load_map,
    merge_rectangles,
    parse_lengths,
    rasterise,
    read_map,
)
from pharos.maps import map_app

DATA = Path(__file__).parent / "data"
ROOT = Path(__file__).parent.parent
FIXTURE = DATA / "fixture.osm"
HELSINKI = DATA / "helsinki-buildings.osm.pbf"
SHIPPED = [ROOT / "maps" / "helsinki-block.json", ROOT / "maps" / "helsinki-district.json"]


def box_cells(i: range, j: range, k: range) -> set[tuple[int, int, int]]:
    return {(a, b, c) for a in i for b in j for c in k}


# The fixture's buildings in cells of the 40 m × 30 m box centred on its origin: cell (i, j, k) has
# its centre at (i − 19.5, j − 14.5, k + 0.5) m, see the node comments in tests/data/fixture.osm.
EXPECTED = {
    # L-shape, height "12 m"
    "way/1": box_cells(range(2, 12), range(2, 6), range(12))
    | box_cells(range(2, 6), range(6, 12), range(12)),
    # crosses the east edge at x = 20: clipped; height "3;4" gives the larger value
    "way/2": box_cells(range(35, 40), range(10, 20), range(4)),
    # triangle under x + y = −5.75 (in metres): centres with i ≥ 2, j ≥ 17, i + j ≤ 28; "25 ft" = 7.62 m
    "way/3": {(i, j, k) for i in range(2, 12) for j in range(17, 27) if i + j <= 28 for k in range(8)},
    # no height: the default top (7 m here), bottom from min_height "2"
    "way/4": box_cells(range(32, 38), range(23, 28), range(2, 7)),
    # height "tall" is unusable: (2 levels + 1 roof level) × 3 m
    "way/5": box_cells(range(15, 19), range(1, 5), range(9)),
    # multipolygon with a courtyard, 3 levels
    "relation/10": box_cells(range(20, 30), range(15, 25), range(9))
    - box_cells(range(23, 26), range(18, 22), range(9)),
}


def cells_by_building(doc) -> dict[str, set[tuple[int, int, int]]]:
    lo, cell = np.array(doc.world.min), doc.world.cell
    out: dict[str, set] = {}
    for b in doc.buildings:
        i0 = np.rint((np.array(b.min) - lo) / cell).astype(int)
        i1 = np.rint((np.array(b.max) - lo) / cell).astype(int)
        cells = box_cells(*(range(i0[a], i1[a]) for a in range(3)))
        source = b.id.split("#")[0]
        assert not out.get(source, set()) & cells, f"cuboids of {source} overlap"
        out.setdefault(source, set()).update(cells)
    return out


def run(*args: str):
    return CliRunner().invoke(map_app, ["import", *args])


@pytest.fixture(scope="module")
def fixture_map(tmp_path_factory):
    out = tmp_path_factory.mktemp("maps") / "fixture.json"
    result = run(
        "--osm", str(FIXTURE), "--center", "60,25", "--size", "40x30", "--out", str(out),
        "--height-default", "7", "--quiet",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    return out, result.output


# --- the hand-written fixture -------------------------------------------------------------------


def test_fixture_gives_exactly_the_expected_cells(fixture_map):
    doc = read_map(fixture_map[0])
    assert cells_by_building(doc) == EXPECTED
    assert doc.world.min == (-20.0, -15.0, 0.0)
    assert doc.world.max == (20.0, 15.0, 22.0)  # tallest kept top 12 m + 10 m of headroom
    assert doc.world.origin.lat == 60.0 and doc.world.origin.lon == 25.0


def test_fixture_cuboids_are_few(fixture_map):
    doc = read_map(fixture_map[0])
    counts: dict[str, int] = {}
    for b in doc.buildings:
        counts[b.id.split("#")[0]] = counts.get(b.id.split("#")[0], 0) + 1
    # an L is two boxes, a square with a courtyard four, a 1 m staircase one box per step
    assert counts == {"way/1": 2, "way/2": 1, "way/3": 10, "way/4": 1, "way/5": 1, "relation/10": 4}


def test_fixture_summary_counts_what_was_read_and_dropped(fixture_map):
    out, printed = fixture_map
    s = read_map(out).source.summary
    # read: ways 1-5, 9, 13 and relation 10 (way 6 is building=no, way 7 a road, way 8 unclosed)
    assert s["buildings_read"] == 8 and s["buildings_broken"] == 1
    assert s["buildings_in_box"] == 7  # not way 9 (outside)
    assert s["buildings_kept"] == 6  # not the kiosk, way 13, which covers no cell centre
    assert s["cuboids"] == 19
    assert s["blocked_cells"] == sum(len(c) for c in EXPECTED.values())
    assert s["blocked_volume_m3"] == s["blocked_cells"]
    assert s["top_from"] == {"default": 1, "height": 3, "levels": 2}
    assert s["unusable_tags"] == {"height": 1}
    assert "cuboids" in printed and "blocked volume" in printed


def test_fixture_world_blocks_exactly_those_cells(fixture_map):
    world = load_map(fixture_map[0])
    index = np.stack(np.meshgrid(*(np.arange(n) for n in world.shape), indexing="ij"), axis=-1).reshape(-1, 3)
    blocked = world.blocked[world.key(index)]
    expected = set().union(*EXPECTED.values())
    assert {tuple(i) for i in index[blocked].tolist()} == expected
    assert world.origin.lat == 60.0 and world.building_ids[0] == "way/1#0"


def test_the_recorded_command_reproduces_the_file(fixture_map, tmp_path):
    out, _ = fixture_map
    doc = read_map(out)
    args = shlex.split(doc.source.command)
    assert args[:3] == ["pharos", "map", "import"]
    again = tmp_path / "again.json"
    args[args.index("--out") + 1] = str(again)
    assert run(*args[3:], "--quiet").exit_code == 0
    assert again.read_text().replace(str(again), str(out)) == out.read_text()


def test_a_bbox_gives_the_same_cells(tmp_path):
    # the geographic envelope of the 40 m × 30 m box, as recorded for it
    box = box_from_bbox("59.9998654,24.9996416,60.0001346,25.0003584", cell=1.0)
    assert (box.width, box.depth) == (40.0, 30.0)
    result = import_map(FIXTURE, box, ImportOptions(heights=HeightRules(default=7.0)))
    assert cells_by_building(result.map) == EXPECTED


def test_height_bands_and_ceiling(tmp_path):
    box = box_from_centre("60,25", "40x30", cell=1.0)
    result = import_map(FIXTURE, box, ImportOptions(heights=HeightRules(default=7.0), max_height=8.0))
    cut = cells_by_building(result.map)
    assert result.map.world.max[2] == 8.0
    assert cut["way/1"] == {c for c in EXPECTED["way/1"] if c[2] < 8}
    assert cut["way/4"] == EXPECTED["way/4"]
    coarse = import_map(FIXTURE, box_from_centre("60,25", "40x30", 2.0), ImportOptions(cell=2.0))
    assert coarse.map.world.cell == 2.0 and coarse.map.world.max[0] == 20.0


def test_plot(tmp_path):
    from airspace.plot_map import plot_import

    result = import_map(FIXTURE, box_from_centre("60,25", "40x30", 1.0))
    plot_import(result, tmp_path / "fixture.png", dpi=40)
    assert (tmp_path / "fixture.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --- heights from tags --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "metres"),
    [
        ("12", [12.0]),
        ("12.5", [12.5]),
        ("12 m", [12.0]),
        ("12m", [12.0]),
        (" 7 metres ", [7.0]),
        ("3;4", [3.0, 4.0]),
        ("3; 4.5 m", [3.0, 4.5]),
        ("40 ft", [12.192]),
        ("40'", [12.192]),
        ("12'6\"", [3.81]),
        ("tall", None),
        ("12,5", None),
        ("-3", None),
        ("", None),
        ("3;x", None),
        ("12 km", None),
    ],
)
def test_parse_lengths(text, metres):
    got = parse_lengths(text)
    assert got == metres if metres is None else got == pytest.approx(metres)


@pytest.mark.parametrize(
    ("tags", "extent"),
    [
        ({"height": "12 m"}, (0.0, 12.0, "height", [])),
        ({"height": "3;4"}, (0.0, 4.0, "height", [])),
        ({"building:levels": "5"}, (0.0, 15.0, "levels", [])),
        ({"building:levels": "5", "roof:levels": "1"}, (0.0, 18.0, "levels", [])),
        ({"height": "tall", "building:levels": "2"}, (0.0, 6.0, "levels", ["height"])),
        ({"height": "0", "building:levels": "0"}, (0.0, 10.0, "default", ["height", "building:levels"])),
        ({}, (0.0, 10.0, "default", [])),
        ({"height": "10", "min_height": "2;3"}, (2.0, 10.0, "height", [])),
        ({"building:levels": "5", "building:min_level": "2"}, (6.0, 15.0, "levels", [])),
        ({"min_height": "low", "building:min_level": "1"}, (3.0, 10.0, "default", ["min_height"])),
        ({"height": "10", "min_height": "12"}, (0.0, 10.0, "height", ["min_height"])),
        ({"building:levels": "2", "building:min_level": "2"}, (6.0, 16.0, "default", [])),
        ({"min_height": "18", "roof:height": "5"}, (18.0, 23.0, "roof", [])),
        ({"min_height": "18", "roof:height": "steep"}, (18.0, 28.0, "default", ["roof:height"])),
    ],
)
def test_building_extent(tags, extent):
    assert building_extent(tags, HeightRules(default=10.0, level=3.0)) == extent


# --- rasterising and merging against slow references --------------------------------------------


def reference_inside(rings, x: float, y: float) -> bool:
    """Even-odd point in polygon, one point, straight from the definition."""
    inside = False
    for ring in rings:
        n = len(ring)
        for k in range(n):
            (x0, y0), (x1, y1) = ring[k], ring[(k + 1) % n]
            if (y0 > y) != (y1 > y) and x > x0 + (y - y0) * (x1 - x0) / (y1 - y0):
                inside = not inside
    return inside


def test_rasterise_matches_the_reference_on_random_polygons():
    rng = np.random.default_rng(1)
    for _ in range(40):
        cell = float(rng.choice([1.0, 0.7, 2.5]))
        origin = rng.uniform(-5, 5, 2)
        shape = rng.integers(3, 25, 2)
        centre = origin + rng.uniform(-0.2, 1.2, 2) * shape * cell
        rings = []
        for _ in range(rng.integers(1, 4)):
            n = rng.integers(3, 12)
            angles = np.sort(rng.uniform(0, 2 * np.pi, n))
            radius = rng.uniform(0.5, 0.6 * shape.max() * cell, n)
            offset = rng.uniform(-3, 3, 2) * cell
            rings.append(
                centre + offset + np.column_stack([np.cos(angles), np.sin(angles)]) * radius[:, None]
            )
        expected = np.array(
            [
                [
                    reference_inside(rings, *(origin + (np.array([i, j]) + 0.5) * cell))
                    for j in range(shape[1])
                ]
                for i in range(shape[0])
            ]
        )
        got = np.zeros(shape, dtype=bool)
        raster = rasterise(rings, origin, cell, shape)
        if raster is not None:
            i0, j0, mask = raster
            got[i0 : i0 + mask.shape[0], j0 : j0 + mask.shape[1]] = mask
        np.testing.assert_array_equal(got, expected)


def test_merge_rectangles_covers_each_cell_once():
    rng = np.random.default_rng(2)
    for _ in range(60):
        mask = np.zeros(rng.integers(1, 30, 2), dtype=bool)
        for _ in range(rng.integers(0, 6)):
            a, b = (
                sorted(rng.integers(0, mask.shape[0] + 1, 2)),
                sorted(rng.integers(0, mask.shape[1] + 1, 2)),
            )
            mask[a[0] : a[1], b[0] : b[1]] ^= True
        mask |= rng.random(mask.shape) < 0.05
        rects = merge_rectangles(mask)
        cover = np.zeros(mask.shape, dtype=int)
        for a0, b0, a1, b1 in rects:
            assert a1 > a0 and b1 > b0
            cover[a0:a1, b0:b1] += 1
        np.testing.assert_array_equal(cover, mask.astype(int))


def test_merge_rectangles_keeps_shapes_compact():
    ring = np.ones((10, 10), dtype=bool)
    ring[3:6, 3:7] = False
    assert len(merge_rectangles(ring)) == 4
    ell = np.zeros((8, 8), dtype=bool)
    ell[:, :2] = ell[-2:, :] = True
    assert len(merge_rectangles(ell)) == 2
    assert len(merge_rectangles(np.zeros((4, 4), dtype=bool))) == 0


# --- the real extract and the shipped maps ------------------------------------------------------


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_map_is_what_its_command_makes(path, tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)  # the command names its files relative to the repository
    doc = read_map(path)
    args = shlex.split(doc.source.command)
    assert args[:3] == ["pharos", "map", "import"]
    assert args[args.index("--osm") + 1] == "tests/data/helsinki-buildings.osm.pbf"
    out = tmp_path / "again.json"
    args[args.index("--out") + 1] = str(out)
    if "--plot" in args:  # the figure does not change the map
        del args[args.index("--plot") : args.index("--plot") + 2]
    result = CliRunner().invoke(map_app, [*args[2:], "--quiet"])
    assert result.exit_code == 0, result.output
    again = json.loads(out.read_text())
    shipped = json.loads(path.read_text())
    for d in (again, shipped):
        d["source"].pop("command")
    assert again == shipped


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_map_has_buildings_inside_its_bounds(path):
    doc = read_map(path)
    lo, hi = np.array(doc.world.min), np.array(doc.world.max)
    b = np.array([[x.min, x.max] for x in doc.buildings])
    assert len(b) > 100 and doc.source.summary["buildings_kept"] >= 15
    assert np.all(b[:, 0] >= lo) and np.all(b[:, 1] <= hi) and np.all(b[:, 1] > b[:, 0])
    assert np.all(b[:, 0, 2] >= 0) and hi[2] <= 60
    assert doc.source.attribution == "© OpenStreetMap contributors" and doc.source.license == "ODbL-1.0"
    assert path.stat().st_size < 200_000


def test_the_real_extract_imports_inside_bounds():
    box = box_from_centre("60.1685,24.9440", "120x100", cell=1.0)
    result = import_map(HELSINKI, box)
    doc = result.map
    assert doc.source.summary["buildings_read"] == 446
    assert doc.source.summary["buildings_kept"] >= 5
    b = np.array([[x.min, x.max] for x in doc.buildings])
    assert np.all(b[:, 0] >= doc.world.min) and np.all(b[:, 1] <= doc.world.max)
    # each footprint's cuboids are exactly its rasterised footprint
    for f in result.footprints:
        assert f.cuboids == sum(1 for x in doc.buildings if x.id.split("#")[0] == f.id)


def test_the_block_loads_as_a_world():
    world = load_map(SHIPPED[0])
    doc = read_map(SHIPPED[0])
    assert tuple(world.shape) == tuple(doc.source.summary["world_cells"])
    index = np.stack(np.meshgrid(*(np.arange(n) for n in world.shape), indexing="ij"), axis=-1).reshape(-1, 3)
    assert world.blocked[world.key(index)].sum() == doc.source.summary["blocked_cells"]
    assert world.origin.lat == doc.world.origin.lat and len(world.destination_keys) > 0


# --- malformed input ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--bbox", "60,25,61"], "--bbox: expected S,W,N,E"),
        (["--bbox", "a,b,c,d"], "--bbox: expected S,W,N,E"),
        (["--bbox", "61,25,60,26"], "south 61.0 must be less than north 60.0"),
        (["--bbox", "60,26,61,25"], "west 26.0 must be less than east 25.0"),
        (["--bbox", "95,25,96,26"], "latitude 95.0 is not in [-90, 90]"),
        (["--bbox", "60,25,60.001,25.001", "--center", "60,25"], "not both"),
        ([], "give the box as --bbox"),
        (["--center", "60,25"], "give the box as --bbox"),
        (["--center", "60;25", "--size", "40x30"], "--center: expected LAT,LON"),
        (["--center", "60,25", "--size", "40"], "--size: expected WxH"),
        (
            ["--center", "60,25", "--size", "40.5x30"],
            "--size width: 40.5 m is not a positive whole number of 1 m",
        ),
        (
            ["--center", "60,25", "--size", "40x30", "--max-height", "0.5"],
            "--max-height: 0.5 m is less than one",
        ),
        (["--center", "60,25", "--size", "40x30", "--cell", "-1"], "--cell: must be a positive"),
        (["--center", "60,25", "--size", "9000x9000"], "at most 2000000000 are supported"),
        (["--center", "61,25", "--size", "40x30"], "lies outside the data of"),
        (["--center", "25,60", "--size", "40x30"], "(latitude and longitude swapped?)"),
    ],
)
def test_bad_boxes_fail_clearly(args, message, tmp_path):
    result = run("--osm", str(FIXTURE), "--out", str(tmp_path / "m.json"), *args)
    assert result.exit_code == 1, result.output
    assert message in result.output
    assert not (tmp_path / "m.json").exists()


def test_box_without_buildings_fails_clearly(tmp_path):
    # inside the data (its <bounds>) but 300 m from every building
    result = run(
        "--osm", str(FIXTURE), "--out", str(tmp_path / "m.json"), "--center", "60.003,25", "--size", "40x30"
    )
    assert result.exit_code == 1 and "no building of" in result.output


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("missing.osm", None, "no such file"),
        ("not-osm.osm", None, "not a readable OpenStreetMap file (XML parsing error"),
        ("truncated.osm", None, "not a readable OpenStreetMap file (XML parsing error"),
        ("no-buildings.osm", None, "the file has no building"),
        ("garbage.osm.pbf", bytes(range(256)) * 8, "not a readable OpenStreetMap file (PBF error"),
        ("map.json", b"{}", "not a readable OpenStreetMap file"),
    ],
)
def test_bad_files_fail_clearly(name, content, message, tmp_path):
    path = DATA / name
    if content is not None:
        path = tmp_path / name
        path.write_bytes(content)
    result = run(
        "--osm", str(path), "--out", str(tmp_path / "m.json"), "--center", "60,25", "--size", "40x30"
    )
    assert result.exit_code == 1, result.output
    assert message in result.output and str(path) in result.output


def test_import_map_raises_map_import_error():
    with pytest.raises(MapImportError, match="not a file"):
        import_map(DATA, box_from_centre("60,25", "40x30", 1.0))


# --- the pharos.map/1 loader ---------------------------------------------------------------------


def broken_map(tmp_path, fixture_map, change) -> Path:
    data = json.loads(fixture_map[0].read_text())
    change(data)
    path = tmp_path / "broken.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(
    ("change", "field", "message"),
    [
        (lambda d: d.update(format="pharos.map/2"), "format", "pharos.map/1"),
        (lambda d: d.pop("source"), "source", "Field required"),
        (lambda d: d["source"].pop("command"), "source.command", "Field required"),
        (lambda d: d["world"].pop("origin"), "world.origin", "a map needs the WGS84 origin"),
        (lambda d: d["world"]["origin"].update(lat=123), "world.origin.lat", "less than or equal to 90"),
        (lambda d: d["world"].update(cell=0.7), "world.cell", "not a whole number"),
        (lambda d: d["buildings"][3]["max"].__setitem__(2, -1.0), "buildings.3.max", "max must exceed min"),
        (lambda d: d["buildings"][1].update(id=d["buildings"][0]["id"]), "buildings.1.id", "duplicate id"),
        (lambda d: d["buildings"][2].update(min=[100, 100, 0], max=[101, 101, 1]), "buildings.2", "outside"),
        (lambda d: d["buildings"][0].update(min="x"), "buildings.0.min", "valid array"),
        (lambda d: d.update(extra=1), "extra", "Extra inputs"),
    ],
)
def test_malformed_maps_name_the_field(change, field, message, tmp_path, fixture_map):
    path = broken_map(tmp_path, fixture_map, change)
    with pytest.raises(MapError) as info:
        load_map(path)
    assert any(f == field and message in m for f, m in info.value.errors), info.value.errors
    assert str(path) in str(info.value)


def test_invalid_json_is_a_map_error(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('{"format": ')
    with pytest.raises(MapError, match="Invalid JSON"):
        read_map(path)
