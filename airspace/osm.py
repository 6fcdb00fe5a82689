"""Real city maps: OpenStreetMap buildings → the ``pharos.map/1`` format, and its loader.

Footprints are rasterised onto the world's cell grid (a cell is a building's when its centre lies
inside the footprint, holes respected, and between the building's bottom and top) and each
building's cells are merged into a few axis-aligned cuboids, so an L-shaped block stays L-shaped.

    pharos map import --osm city.osm.pbf --center 60.1690,24.9410 --size 155x135 --out maps/block.json
    world = load_map("maps/block.json")          # a World with its geodetic origin

Only ``import_map`` needs osmium (the ``maps`` extra); loading a map needs neither it nor pyproj.
The command line (``pharos map import``) is ``pharos.maps``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError, model_validator

from .scenario import MAX_CELLS, Building, Id, Real, ScenarioError, WorldSpec, _check_buildings, _Problems
from .world import GeoOrigin, World

FORMAT = "pharos.map/1"
ATTRIBUTION = "© OpenStreetMap contributors"
LICENSE = "ODbL-1.0"

# --------------------------------------------------------------------------------------------
# The pharos.map/1 format
# --------------------------------------------------------------------------------------------


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class MapSource(_Model):
    """Where a map came from: the exact command that produced it, and what it was made of."""

    command: Id
    """The command line that regenerates this file byte for byte."""
    generator: str | None = None
    osm: str | None = None
    """The OpenStreetMap file, as given on the command line."""
    sha256: str | None = None
    """SHA-256 of that file."""
    bbox: tuple[Real, Real, Real, Real] | None = None
    """Geographic envelope of the world box: south, west, north, east (degrees)."""
    attribution: str | None = None
    license: str | None = None
    options: dict[str, Any] = {}
    summary: dict[str, Any] = {}


class MapFile(_Model):
    """One ``pharos.map/1`` document: a geo-referenced world box and its buildings as cuboids."""

    format: Literal["pharos.map/1"]
    world: WorldSpec
    buildings: list[Building]
    source: MapSource

    @model_validator(mode="after")
    def _consistent(self) -> MapFile:
        problems = _Problems("MapFile")
        if self.world.origin is None:
            problems.add(("world", "origin"), "missing", "a map needs the WGS84 origin of its frame", None)
        _check_buildings(problems, self.world, self.buildings)
        problems.raise_any()
        return self

    def to_world(self, **kwargs: Any) -> World:
        """The static airspace of this map (buildings keep their ids and order)."""
        w = self.world
        assert w.origin is not None  # checked by the validator
        boxes = np.array([[b.min, b.max] for b in self.buildings], dtype=np.float64).reshape(-1, 2, 3)
        return World(
            w.min,
            w.max,
            w.cell,
            boxes,
            origin=GeoOrigin(w.origin.lat, w.origin.lon, w.origin.alt),
            building_ids=[b.id for b in self.buildings],
            **kwargs,
        )


class MapError(ScenarioError):
    """A map file that is not valid JSON or not a valid ``pharos.map/1`` document; ``errors``
    lists ``(field, message)`` with the field dotted like ``buildings.3.max``."""


def read_map(path: str | os.PathLike[str]) -> MapFile:
    """Read and validate a map file (with its metadata); raises ``MapError`` naming the field."""
    path = Path(path)
    try:
        return MapFile.model_validate_json(path.read_bytes())
    except ValidationError as e:
        raise MapError.from_validation(str(path), e) from None


def load_map(path: str | os.PathLike[str], **world_kwargs: Any) -> World:
    """The ``World`` of a map file (extra keyword arguments, e.g. ``params``, go to ``World``)."""
    return read_map(path).to_world(**world_kwargs)


def save_map(doc: MapFile, path: str | os.PathLike[str]) -> None:
    """Write a map as JSON, one building per line (floats round-trip exactly)."""
    data = doc.model_dump(mode="json", exclude_none=True)
    lines = []
    for key, value in data.items():
        if key == "buildings" and value:
            items = ",\n".join(f"    {json.dumps(item, ensure_ascii=False)}" for item in value)
            lines.append(f'  "buildings": [\n{items}\n  ]')
        else:
            lines.append(f"  {json.dumps(key)}: {json.dumps(value, ensure_ascii=False)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("{\n" + ",\n".join(lines) + "\n}\n", encoding="utf-8")


# --------------------------------------------------------------------------------------------
# Heights from OSM tags
# --------------------------------------------------------------------------------------------

_NUMBER = r"(?:\d+(?:\.\d*)?|\.\d+)"
_LENGTH = re.compile(rf"^(?P<value>{_NUMBER})\s*(?P<unit>m|metres?|meters?|ft|feet|')?$", re.IGNORECASE)
_FEET_INCHES = re.compile(rf"^(?P<feet>\d+)\s*'\s*(?P<inches>{_NUMBER})\s*(?:\"|'')$")


def parse_lengths(text: str) -> list[float] | None:
    """An OSM length tag (``12``, ``12.5``, ``12 m``, ``40 ft``, ``12'6"``, ``3;4``) → metres, one
    value per ``;``-separated entry; None when any entry is not a plain non-negative length (a
    comma decimal, a range, a word), so the tag is ignored rather than half-read."""
    values = []
    for entry in text.split(";"):
        entry = entry.strip()
        if m := _LENGTH.match(entry):
            feet = (m["unit"] or "m").lower() in ("ft", "feet", "'")
            values.append(float(m["value"]) * (0.3048 if feet else 1.0))
        elif m := _FEET_INCHES.match(entry):
            values.append((float(m["feet"]) + float(m["inches"]) / 12.0) * 0.3048)
        else:
            return None
    return values


def parse_levels(text: str) -> list[float] | None:
    """A storey count (``5``, ``3.5``, ``3;4``) → one value per entry; None when not all numbers."""
    entries = [e.strip() for e in text.split(";")]
    if not all(re.fullmatch(_NUMBER, e) for e in entries):
        return None
    return [float(e) for e in entries]


@dataclass(frozen=True)
class HeightRules:
    """How a building's vertical extent is read from its tags.

    Top: ``height``, else (``building:levels`` + ``roof:levels``) × ``level``, else ``default``.
    Bottom: ``min_height``, else ``building:min_level`` × ``level``, else the ground.
    A bottom at or above the top: against a ``height`` tag the bottom is unusable and the ground is
    taken; against a guessed top the top is guessed again from the bottom, ``roof:height`` above it
    (a roof part, such as a church's) or else ``default`` above it.
    A tag with several values (``3;4``) gives its largest top and its lowest bottom: an obstacle
    drawn too small is the dangerous mistake.
    """

    default: float = 10.0
    """Top of a building whose tags give no usable height, metres."""
    level: float = 3.0
    """Height of one storey, metres."""


def building_extent(tags: Mapping[str, str], rules: HeightRules) -> tuple[float, float, str, list[str]]:
    """``(bottom, top, source, bad)``: the vertical extent in metres above ground, which rule gave
    the top (``height``, ``levels``, ``roof`` or ``default``), and the tags present but unusable."""
    bad: list[str] = []

    def read(key: str, parse: Callable[[str], list[float] | None], pick: Callable, positive: bool):
        if key not in tags:
            return None
        values = parse(tags[key])
        if values is None or (positive and pick(values) <= 0):
            bad.append(key)
            return None
        return pick(values)

    top, source = read("height", parse_lengths, max, True), "height"
    if top is None:
        levels = read("building:levels", parse_levels, max, True)
        roof = read("roof:levels", parse_levels, max, False) or 0.0
        top, source = (None, "default") if levels is None else ((levels + roof) * rules.level, "levels")
    if top is None:
        top = rules.default
    bottom, key = read("min_height", parse_lengths, min, False), "min_height"
    if bottom is None:
        min_level, key = read("building:min_level", parse_levels, min, False), "building:min_level"
        bottom = None if min_level is None else min_level * rules.level
    if bottom is not None and bottom >= top:
        if source == "height":
            bad.append(key)
            bottom = None
        else:
            roof_height = read("roof:height", parse_lengths, max, True)
            top, source = (
                (bottom + rules.default, "default") if roof_height is None else (bottom + roof_height, "roof")
            )
    return bottom or 0.0, top, source, bad


# --------------------------------------------------------------------------------------------
# The box to import
# --------------------------------------------------------------------------------------------


class MapImportError(ValueError):
    """Input the importer cannot use: a bad box, a missing or non-OSM file, a box without data."""


@dataclass(frozen=True)
class ImportBox:
    """The world's ground box: ``width × depth`` metres (east × north) centred on ``centre``, whose
    ENU frame (at ground altitude ``centre.alt``) the map uses."""

    centre: GeoOrigin
    width: float
    depth: float

    def lo_hi(self) -> tuple[np.ndarray, np.ndarray]:
        """(2,) x, y corners of the box in its ENU frame."""
        half = np.array([self.width, self.depth]) / 2
        return -half, half


def _check_lat_lon(lat: float, lon: float, what: str) -> None:
    if not (math.isfinite(lat) and -90.0 <= lat <= 90.0):
        raise MapImportError(f"{what}: latitude {lat} is not in [-90, 90]")
    if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
        raise MapImportError(f"{what}: longitude {lon} is not in [-180, 180]")


def _numbers(text: str, count: int, sep: str, what: str, form: str) -> list[float]:
    parts = [p.strip() for p in text.split(sep)]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise MapImportError(f"{what}: expected {form}, got {text!r}")
    return values


def _whole_cells(metres: float, cell: float, what: str) -> float:
    n = metres / cell
    if not (n >= 1 and abs(n - round(n)) <= 1e-9 * n):
        raise MapImportError(f"{what}: {metres:g} m is not a positive whole number of {cell:g} m cells")
    return round(n) * cell


def box_from_bbox(text: str, cell: float, alt: float = 0.0) -> ImportBox:
    """``"S,W,N,E"`` (degrees) → the box of whole cells nearest to it, centred on its middle.

    Width and depth are measured through the middle of the box and rounded to whole cells.
    """
    from .geodesy import EnuFrame

    s, w, n, e = _numbers(text, 4, ",", "--bbox", "S,W,N,E: four numbers in degrees")
    _check_lat_lon(s, w, "--bbox")
    _check_lat_lon(n, e, "--bbox")
    if not s < n:
        raise MapImportError(f"--bbox: south {s} must be less than north {n}")
    if not w < e:
        raise MapImportError(
            f"--bbox: west {w} must be less than east {e} (boxes across ±180° are not supported)"
        )
    centre = GeoOrigin((s + n) / 2, (w + e) / 2, alt)
    try:
        edges = EnuFrame(centre).to_enu(
            [[centre.lat, w, alt], [centre.lat, e, alt], [s, centre.lon, alt], [n, centre.lon, alt]]
        )
    except ValueError as err:
        raise MapImportError(f"--bbox: {err}") from None
    width, depth = (
        max(1, round(extent / cell)) * cell
        for extent in (edges[1, 0] - edges[0, 0], edges[3, 1] - edges[2, 1])
    )
    return ImportBox(centre, width, depth)


def box_from_centre(centre: str, size: str, cell: float, alt: float = 0.0) -> ImportBox:
    """``"LAT,LON"`` and ``"WxH"`` (metres east × north, whole cells) → the box."""
    lat, lon = _numbers(centre, 2, ",", "--center", "LAT,LON in degrees")
    _check_lat_lon(lat, lon, "--center")
    width, depth = _numbers(size.lower(), 2, "x", "--size", "WxH in metres, e.g. 155x135")
    width = _whole_cells(width, cell, "--size width")
    depth = _whole_cells(depth, cell, "--size depth")
    return ImportBox(GeoOrigin(lat, lon, alt), width, depth)


# --------------------------------------------------------------------------------------------
# Reading footprints with osmium
# --------------------------------------------------------------------------------------------


@dataclass
class Footprint:
    """One building: its polygons and vertical extent (metres above ground).

    ``polygons`` pairs each outer ring with its inner rings; rings are (n, 2) arrays, ``[lat, lon]``
    as read from the file and ``[x, y]`` once projected into a map's frame.
    """

    id: str
    polygons: list[tuple[np.ndarray, list[np.ndarray]]]
    bottom: float
    top: float
    source: str
    """Which rule gave the top: ``height``, ``levels``, ``roof`` or ``default``."""
    cuboids: int = 0
    """How many cuboids a map has of it."""

    def rings(self) -> list[np.ndarray]:
        return [ring for outer, inners in self.polygons for ring in (outer, *inners)]

    def envelope(self) -> tuple[float, float, float, float]:
        """``(min0, min1, max0, max1)`` of its outer rings: S, W, N, E or x0, y0, x1, y1."""
        outer = np.concatenate([o for o, _ in self.polygons])
        (a0, b0), (a1, b1) = outer.min(axis=0), outer.max(axis=0)
        return float(a0), float(b0), float(a1), float(b1)


@dataclass
class ReadStats:
    ways: int = 0
    """Ways tagged ``building`` (other than ``building=no``)."""
    relations: int = 0
    """Multipolygon (or boundary) relations tagged ``building``: those osmium makes areas of."""
    assembled: int = 0
    """Buildings osmium made a valid area of."""
    bad_tags: dict[str, int] = field(default_factory=dict)
    """Height tags present but unusable, by key (counted over every building read)."""
    envelope: tuple[float, float, float, float] | None = None
    """S, W, N, E of every building read."""
    bounds: tuple[float, float, float, float] | None = None
    """S, W, N, E of the file's header, where it has one."""

    @property
    def broken(self) -> int:
        """Building ways and relations without a valid area (unclosed, self-intersecting, members
        missing from the extract)."""
        return self.ways + self.relations - self.assembled


def _ring(nodes) -> np.ndarray:
    return np.array([(n.lat, n.lon) for n in nodes], dtype=np.float64).reshape(-1, 2)


def read_footprints(
    path: str | os.PathLike[str],
    rules: HeightRules,
    on_progress: Callable[[int], None] | None = None,
) -> tuple[list[Footprint], ReadStats]:
    """Every building of an ``.osm`` / ``.osm.pbf`` file: closed ways and multipolygon relations
    tagged ``building=*`` (not ``building=no``), assembled into areas by osmium."""
    import osmium

    path = Path(path)
    if not path.exists():
        raise MapImportError(f"{path}: no such file")
    if not path.is_file():
        raise MapImportError(f"{path}: not a file")
    stats = ReadStats()
    footprints: list[Footprint] = []
    lo = np.full(2, np.inf)
    hi = np.full(2, -np.inf)
    try:
        with osmium.io.Reader(str(path), osmium.osm.NOTHING) as reader:
            header = reader.header().box()
        if header.valid():
            b, t = header.bottom_left, header.top_right
            stats.bounds = (b.lat, b.lon, t.lat, t.lon)
        processor = (
            osmium.FileProcessor(str(path))
            .with_areas(osmium.filter.KeyFilter("building"))
            .with_filter(osmium.filter.KeyFilter("building"))
        )
        for obj in processor:
            if obj.tags.get("building") == "no":
                continue
            if obj.is_area():
                try:
                    polygons = [
                        (_ring(outer), [_ring(inner) for inner in obj.inner_rings(outer)])
                        for outer in obj.outer_rings()
                    ]
                except osmium.InvalidLocationError:
                    continue
                if not polygons:
                    continue
                bottom, top, source, bad = building_extent(obj.tags, rules)
                for key in bad:
                    stats.bad_tags[key] = stats.bad_tags.get(key, 0) + 1
                kind = "way" if obj.from_way() else "relation"
                footprints.append(Footprint(f"{kind}/{obj.orig_id()}", polygons, bottom, top, source))
                outer_points = np.concatenate([outer for outer, _ in polygons])
                lo = np.minimum(lo, outer_points.min(axis=0))
                hi = np.maximum(hi, outer_points.max(axis=0))
                stats.assembled += 1
                if on_progress is not None and stats.assembled % 200 == 0:
                    on_progress(stats.assembled)
            elif obj.is_way():
                stats.ways += 1
            elif obj.is_relation() and obj.tags.get("type") in ("multipolygon", "boundary"):
                stats.relations += 1
    except RuntimeError as err:
        # osmium reports unknown formats, bad PBF blobs and XML syntax errors as RuntimeError
        raise MapImportError(f"{path}: not a readable OpenStreetMap file ({err})") from None
    if footprints:
        stats.envelope = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    if on_progress is not None:
        on_progress(stats.assembled)
    return footprints, stats


# --------------------------------------------------------------------------------------------
# Rasterising and merging
# --------------------------------------------------------------------------------------------


def rasterise(
    rings: Sequence[np.ndarray], origin: np.ndarray, cell: float, shape: Sequence[int]
) -> tuple[int, int, np.ndarray] | None:
    """Cells of a 2-D grid whose centre lies inside a polygon (even-odd rule over all its rings,
    so holes and islands need no orientation).

    rings: (n, 2) ``[x, y]`` closed or open rings; the grid's cell ``(i, j)`` has its centre at
    ``origin + ((i, j) + 1/2)·cell`` for ``0 ≤ (i, j) < shape``. Returns ``(i0, j0, mask)`` with
    ``mask`` (ni, nj) bool covering cells ``[i0, i0 + ni) × [j0, j0 + nj)``, or None when the
    polygon covers no cell centre of the grid.

    Scan lines through the cell centres of each row: an edge crossing the line at x flips the
    parity of every cell whose centre lies east of x; a cumulative sum turns the flips into
    inside/outside. The cost is rows × (edges + columns), with no loop per cell.
    """
    pts = [np.asarray(r, dtype=np.float64) for r in rings if len(r) >= 3]
    if not pts:
        return None
    a = np.concatenate(pts)
    b = np.concatenate([np.roll(r, -1, axis=0) for r in pts])  # edges a → b, each ring closed
    keep = np.any(a != b, axis=1)
    a, b = a[keep], b[keep]
    lo = np.clip(np.ceil((a.min(axis=0) - origin) / cell - 0.5), 0, shape).astype(np.int64)
    hi = np.clip(np.floor((a.max(axis=0) - origin) / cell - 0.5) + 1, 0, shape).astype(np.int64)
    if np.any(hi <= lo):
        return None
    (i0, j0), (i1, j1) = lo, hi
    yc = origin[1] + (np.arange(j0, j1) + 0.5) * cell  # (R,) row centres
    below_a = a[None, :, 1] <= yc[:, None]  # (R, E)
    below_b = b[None, :, 1] <= yc[:, None]
    rows, edges = np.nonzero(below_a != below_b)
    t = (yc[rows] - a[edges, 1]) / (b[edges, 1] - a[edges, 1])
    x = a[edges, 0] + t * (b[edges, 0] - a[edges, 0])
    # first column whose centre lies strictly east of the crossing
    first = np.floor((x - origin[0]) / cell - 0.5).astype(np.int64) + 1 - i0
    flips = np.zeros((j1 - j0, i1 - i0 + 1), dtype=np.int32)
    np.add.at(flips, (rows, np.clip(first, 0, i1 - i0)), 1)
    inside = (np.cumsum(flips[:, :-1], axis=1) & 1).astype(bool)  # (R, C): [j, i]
    if not inside.any():
        return None
    return int(i0), int(j0), np.ascontiguousarray(inside.T)


def merge_rectangles(mask: np.ndarray) -> np.ndarray:
    """Cover the True cells of a 2-D mask with disjoint rectangles, (K, 4) ``[a0, b0, a1, b1]``
    (half-open cell ranges along axes 0 and 1).

    Greedy: from the first uncovered cell in row-major order, take the longest run along axis 1,
    then grow it along axis 0 while the whole run stays uncovered. Both orientations are tried and
    the one with fewer rectangles kept. One iteration per rectangle, array operations inside.
    """
    best = _greedy_rectangles(mask)
    flipped = _greedy_rectangles(mask.T)
    if len(flipped) < len(best):
        best = flipped[:, [1, 0, 3, 2]]
    return best


def _greedy_rectangles(mask: np.ndarray) -> np.ndarray:
    left = np.array(mask, dtype=bool, order="C")  # flat must be a view of it
    rows, cols = left.shape
    out = []
    flat = left.reshape(-1)
    start = 0
    while True:
        offset = int(np.argmax(flat[start:]))
        if not flat[start + offset]:
            break
        start += offset
        a0, b0 = divmod(start, cols)
        run = left[a0, b0:]
        b1 = b0 + (int(np.argmin(run)) if not run.all() else len(run))
        full = left[a0 + 1 :, b0:b1].all(axis=1)
        a1 = a0 + 1 + (int(np.argmin(full)) if not full.all() else len(full))
        left[a0:a1, b0:b1] = False
        out.append((a0, b0, a1, b1))
    return np.array(out, dtype=np.int64).reshape(-1, 4)


# --------------------------------------------------------------------------------------------
# The importer
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ImportOptions:
    """Everything besides the file and the box that decides a map."""

    cell: float = 1.0
    """Cell edge, metres."""
    heights: HeightRules = HeightRules()
    max_height: float = 60.0
    """Highest possible top of the world box, metres above ground; taller buildings are cut there."""
    headroom: float = 10.0
    """Airspace above the tallest building: the world's top is min(tallest + headroom, max_height)."""

    def check(self) -> None:
        for name, value in (
            ("--cell", self.cell),
            ("--height-default", self.heights.default),
            ("--level-height", self.heights.level),
            ("--max-height", self.max_height),
        ):
            if not (math.isfinite(value) and value > 0):
                raise MapImportError(f"{name}: must be a positive number of metres, got {value}")
        if not (math.isfinite(self.headroom) and self.headroom >= 0):
            raise MapImportError(f"--headroom: must be a non-negative number of metres, got {self.headroom}")
        if self.max_height < self.cell * (1 - 1e-9):
            raise MapImportError(f"--max-height: {self.max_height:g} m is less than one {self.cell:g} m cell")


@dataclass
class ImportResult:
    map: MapFile
    footprints: list[Footprint]
    """Buildings meeting the box, kept or not (for plots)."""
    summary: dict[str, Any]
    warnings: list[str]


def import_map(
    osm: str | os.PathLike[str],
    box: ImportBox,
    options: ImportOptions = ImportOptions(),
    command: str = "",
    progress: Any = None,
) -> ImportResult:
    """Read the buildings of ``osm`` and turn the part of them inside ``box`` into a map.

    ``command`` is recorded in the map as the one that made it; ``progress`` is something with
    ``rich.progress.Progress``'s ``add_task``, ``update`` and ``advance`` to report on (the command
    line passes one), or None.
    """
    from .geodesy import EnuFrame

    started = time.perf_counter()
    options.check()
    cell = options.cell
    shape_xy = np.array([round(box.width / cell), round(box.depth / cell)], dtype=np.int64)
    max_nz = math.floor(options.max_height / cell + 1e-9)
    if int(np.prod(shape_xy)) * max_nz > MAX_CELLS:
        raise MapImportError(
            f"the box would have up to {int(np.prod(shape_xy)) * max_nz} cells "
            f"({shape_xy[0]} × {shape_xy[1]} × {max_nz}); at most {MAX_CELLS} are supported: "
            "use a smaller box, a larger --cell or a lower --max-height"
        )
    frame = EnuFrame(box.centre)
    lo, hi = box.lo_hi()
    # corners and edge midpoints bound the box's latitudes and longitudes
    rim = np.array([[x, y, 0.0] for x in (lo[0], 0.0, hi[0]) for y in (lo[1], 0.0, hi[1])])
    geo = frame.to_geodetic(rim)
    envelope = (geo[:, 0].min(), geo[:, 1].min(), geo[:, 0].max(), geo[:, 1].max())

    reading = None if progress is None else progress.add_task(f"reading {osm}", total=None)
    footprints, stats = read_footprints(
        osm,
        options.heights,
        None if progress is None else lambda n: progress.update(reading, description=f"reading {osm}: {n}"),
    )
    _check_box_meets_data(envelope, stats, osm)
    warnings = []
    if stats.bounds is not None and not _contains(stats.bounds, envelope):
        warnings.append(
            f"the box (S,W,N,E {_fmt_box(envelope)}) reaches beyond the data of {osm} "
            f"(S,W,N,E {_fmt_box(stats.bounds)}): buildings there are missing"
        )

    # a cheap test in degrees first, so that far-away buildings are never projected
    margin = 5e-4  # ≥ 25 m up to latitude 60°, far more than the box's curvature in degrees
    candidates = [f for f in footprints if _meets(f.envelope(), _grow(envelope, margin))]
    meets = [
        f
        for f in _project(frame, box.centre.alt, candidates)
        if _meets(f.envelope(), (lo[0], lo[1], hi[0], hi[1]), strict=True)
    ]
    rasterising = None if progress is None else progress.add_task("rasterising", total=len(meets))
    if progress is not None:
        progress.update(reading, total=stats.assembled, completed=stats.assembled)
    kept = []  # (footprint, i0, j0, footprint mask, kz0, kz1)
    for f in meets:
        if progress is not None:
            progress.advance(rasterising)
        # cells whose centre lies in the footprint and between bottom and top
        raster = rasterise(f.rings(), lo, cell, shape_xy)
        kz0 = max(0, math.ceil(f.bottom / cell - 0.5))
        kz1 = min(max_nz, math.ceil(f.top / cell - 0.5))
        if raster is not None and kz1 > kz0:
            kept.append((f, *raster, kz0, kz1))
    if not kept:
        raise MapImportError(
            f"no building of {osm} covers a cell of the box (S,W,N,E {_fmt_box(envelope)}): "
            f"{len(meets)} meet it, none reaches a cell centre"
        )

    nz = min(max_nz, max(k[-1] for k in kept) + math.ceil(options.headroom / cell - 1e-9))
    p_min = np.array([lo[0], lo[1], 0.0])
    buildings, blocked_cells = _cuboids(kept, p_min, cell, (*shape_xy, nz))
    top_from: dict[str, int] = {}
    for f, *_ in kept:
        top_from[f.source] = top_from.get(f.source, 0) + 1
    summary = {
        "buildings_read": stats.assembled,
        "buildings_broken": stats.broken,
        "buildings_in_box": len(meets),
        "buildings_kept": len(kept),
        "cuboids": len(buildings),
        "blocked_cells": blocked_cells,
        "blocked_volume_m3": _coord(blocked_cells * cell**3),
        "world_cells": [int(shape_xy[0]), int(shape_xy[1]), int(nz)],
        "top_from": dict(sorted(top_from.items())),
        "unusable_tags": dict(sorted(stats.bad_tags.items())),
    }
    o = box.centre
    doc = MapFile(
        format=FORMAT,
        world=WorldSpec(
            min=tuple(_coord(v) for v in p_min),
            max=(_coord(hi[0]), _coord(hi[1]), _coord(nz * cell)),
            cell=cell,
            origin={"lat": o.lat, "lon": o.lon, "alt": o.alt},
        ),
        buildings=buildings,
        source=MapSource(
            command=command or "(not recorded)",
            generator="pharos airspace.osm",
            osm=str(osm),
            sha256=hashlib.sha256(Path(osm).read_bytes()).hexdigest(),
            bbox=tuple(round(v, 7) for v in envelope),
            attribution=ATTRIBUTION,
            license=LICENSE,
            options={
                "cell": cell,
                "height_default": options.heights.default,
                "level_height": options.heights.level,
                "max_height": options.max_height,
                "headroom": options.headroom,
            },
            summary=summary,
        ),
    )
    summary = {**summary, "seconds": time.perf_counter() - started}
    return ImportResult(doc, meets, summary, warnings)


def _project(frame: Any, alt: float, footprints: list[Footprint]) -> list[Footprint]:
    """Footprints into the ENU frame (at ground altitude ``alt``), all nodes in one call."""
    rings = [ring for f in footprints for ring in f.rings()]
    if not rings:
        return []
    flat = np.concatenate(rings)
    enu = frame.to_enu(np.column_stack([flat, np.full(len(flat), alt)]))[:, :2]
    pieces = iter(np.split(enu, np.cumsum([len(r) for r in rings])[:-1]))
    return [
        replace(f, polygons=[(next(pieces), [next(pieces) for _ in inners]) for _, inners in f.polygons])
        for f in footprints
    ]


def _cuboids(
    kept: list, p_min: np.ndarray, cell: float, shape: tuple[int, ...]
) -> tuple[list[Building], int]:
    """Each kept footprint's cells as cuboids ``{id}#{k}``, and how many cells they block together
    (overlapping buildings, which OSM has, are counted once)."""
    blocked = np.zeros(shape, dtype=bool)
    buildings = []
    for f, i0, j0, mask, kz0, kz1 in kept:
        rects = merge_rectangles(mask)
        f.cuboids = len(rects)
        lo = np.column_stack([rects[:, :2] + (i0, j0), np.full(len(rects), kz0)])
        hi = np.column_stack([rects[:, 2:] + (i0, j0), np.full(len(rects), kz1)])
        for k, (a, b) in enumerate(zip(lo.tolist(), hi.tolist(), strict=True)):
            blocked[a[0] : b[0], a[1] : b[1], a[2] : b[2]] = True
            buildings.append(
                Building(
                    id=f"{f.id}#{k}",
                    min=tuple(_coord(p_min[i] + a[i] * cell) for i in range(3)),
                    max=tuple(_coord(p_min[i] + b[i] * cell) for i in range(3)),
                )
            )
    return buildings, int(blocked.sum())


def _grow(b: Sequence[float], margin: float) -> tuple[float, float, float, float]:
    return b[0] - margin, b[1] - margin, b[2] + margin, b[3] + margin


def _coord(v: float) -> float:
    """Grid coordinates without float noise (cell sizes like 0.3 m)."""
    return float(round(float(v), 9)) + 0.0


def _fmt_box(b: Sequence[float]) -> str:
    return ",".join(f"{v:.6f}" for v in b)


def _meets(a: Sequence[float], b: Sequence[float], strict: bool = False) -> bool:
    """Whether two boxes ``(lo0, lo1, hi0, hi1)`` meet (with positive area when ``strict``)."""
    if strict:
        return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]


def _contains(outer: Sequence[float], inner: Sequence[float]) -> bool:
    return outer[0] <= inner[0] and outer[1] <= inner[1] and inner[2] <= outer[2] and inner[3] <= outer[3]


def _check_box_meets_data(envelope: Sequence[float], stats: ReadStats, osm: Any) -> None:
    """Refuse a box outside the data, with a hint when swapping latitude and longitude would help."""
    if stats.envelope is None:
        raise MapImportError(f"{osm}: the file has no building")
    extent = stats.bounds or stats.envelope
    if _meets(envelope, extent):
        return
    s, w, n, e = envelope
    swapped = " (latitude and longitude swapped?)" if _meets((w, s, e, n), extent) else ""
    raise MapImportError(
        f"the box (S,W,N,E {_fmt_box(envelope)}) lies outside the data of {osm} "
        f"(S,W,N,E {_fmt_box(extent)}){swapped}"
    )
