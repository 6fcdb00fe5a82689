"""The ``pharos.scenario/1`` file format: a world, its buildings, UAV missions and pedestrians, with
validation that names the offending field (``uavs.3.position``), and scenario generators.

>>> scenario = paper_scenario(num_uavs=10, seed=0)
>>> save_scenario(scenario, "s.json"); assert load_scenario("s.json") == scenario
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictInt, ValidationError, model_validator
from pydantic_core import InitErrorDetails, PydanticCustomError

from .generate import paper_world
from .geometry import intersection_volume
from .humans import draw_velocities
from .params import DEFAULT_PARAMS, Params
from .world import GeoOrigin, World

FORMAT = "pharos.scenario/1"

#: Larger worlds are refused. Above ``world.DENSE_LIMIT`` cells a ``World``'s grids are chunked,
#: so memory follows the buildings rather than the volume: a 2 × 2 km × 120 m city at 1 m cells
#: (0.48 G cells) takes ~0.9 GB of grids; this bound keeps a load within minutes and gigabytes.
MAX_CELLS = 2_000_000_000

#: A finite float; a JSON integer is accepted, a string or a bool is not.
Real = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Vec2 = tuple[Real, Real]
Vec3 = tuple[Real, Real, Real]
Id = Annotated[str, Field(strict=True, min_length=1)]

_AXES = "xyz"


class _Problems:
    """Collects field-located errors so a model validator can report several at once, each at its
    own location (pydantic prefixes the location of the enclosing model)."""

    def __init__(self, title: str):
        self.title = title
        self.details: list[InitErrorDetails] = []

    def add(self, loc: tuple[str | int, ...], kind: str, message: str, value: Any) -> None:
        # the message goes in through the context so that braces in user ids are not templates
        error = PydanticCustomError(kind, "{message}", {"message": message})
        self.details.append(InitErrorDetails(type=error, loc=loc, input=value))

    def raise_any(self) -> None:
        if self.details:
            raise ValidationError.from_exception_data(self.title, self.details)


def _check_box(problems: _Problems, lo: tuple[float, ...], hi: tuple[float, ...]) -> bool:
    """Report ``max`` where it does not exceed ``min`` on some axis; True when the box is valid."""
    bad = [f"{_AXES[a]}: {hi[a]} <= {lo[a]}" for a in range(len(lo)) if not hi[a] > lo[a]]
    if bad:
        problems.add(("max",), "box_inverted", f"max must exceed min on every axis ({', '.join(bad)})", hi)
    return not bad


def _check_unique_ids(problems: _Problems, name: str, items: list) -> None:
    """Report every repeated ``id`` in the list field ``name``, naming the first use."""
    first: dict[str, int] = {}
    for i, item in enumerate(items):
        if item.id in first:
            problems.add(
                (name, i, "id"),
                "duplicate_id",
                f"duplicate id {item.id!r} (also {name}.{first[item.id]}.id)",
                item.id,
            )
        first.setdefault(item.id, i)


def _check_buildings(problems: _Problems, world: WorldSpec, buildings: list) -> None:
    """Unique building ids, and no building entirely outside the world box."""
    _check_unique_ids(problems, "buildings", buildings)
    lo, hi = np.array(world.min), np.array(world.max)
    b_min = np.array([b.min for b in buildings]).reshape(-1, 3)
    b_max = np.array([b.max for b in buildings]).reshape(-1, 3)
    for i in np.flatnonzero(intersection_volume(b_min, b_max, lo, hi) <= 0):
        problems.add(
            ("buildings", int(i)),
            "building_outside_world",
            f"building {buildings[i].id!r} lies entirely outside the world box",
            buildings[i].id,
        )


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Origin(_Model):
    """WGS84 position of the ENU origin: degrees, metres above the ellipsoid."""

    lat: Annotated[Real, Field(ge=-90.0, le=90.0)]
    lon: Annotated[Real, Field(ge=-180.0, le=180.0)]
    alt: Real = 0.0


class WorldSpec(_Model):
    """The world box ``[min, max]`` (ENU metres), cut into cubes of edge ``cell``."""

    min: Vec3
    max: Vec3
    cell: Annotated[Real, Field(gt=0.0)]
    origin: Origin | None = None

    @model_validator(mode="after")
    def _whole_cells(self) -> WorldSpec:
        problems = _Problems("WorldSpec")
        if _check_box(problems, self.min, self.max):
            extent = np.subtract(self.max, self.min) / self.cell
            cells = np.rint(extent)
            # stricter than World's own test, so whatever passes here World accepts
            if np.any(np.abs(extent - cells) > 1e-9 * np.maximum(cells, 1.0)):
                problems.add(
                    ("cell",),
                    "fractional_cells",
                    f"world extent {tuple(np.subtract(self.max, self.min).tolist())} m is not a whole "
                    f"number of {self.cell} m cells",
                    self.cell,
                )
            elif np.prod(cells) > MAX_CELLS:
                problems.add(
                    ("cell",),
                    "too_many_cells",
                    f"the world has {int(np.prod(cells))} cells; at most {MAX_CELLS} are supported",
                    self.cell,
                )
        problems.raise_any()
        return self

    @property
    def shape(self) -> np.ndarray:
        """(3,) number of cells along each axis."""
        return np.rint(np.subtract(self.max, self.min) / self.cell).astype(np.int64)


class Building(_Model):
    """An axis-aligned cuboid obstacle ``[min, max]``."""

    id: Id
    min: Vec3
    max: Vec3

    @model_validator(mode="after")
    def _ordered(self) -> Building:
        problems = _Problems("Building")
        _check_box(problems, self.min, self.max)
        problems.raise_any()
        return self


class Uav(_Model):
    """A UAV's start position and destination, and optionally its velocity (m/s)."""

    id: Id
    position: Vec3
    destination: Vec3
    velocity: Vec3 | None = None


class Human(_Model):
    """A pedestrian on the ground plane: position ``[x, y]`` and velocity ``[vx, vy]``."""

    id: Id
    position: Vec2
    velocity: Vec2


class Scenario(_Model):
    """One ``pharos.scenario/1`` document. ENU metres, z up.

    UAV positions and destinations must lie in a cell of the world (``min ≤ p < max``) that no
    building meets; humans stand in the world's ground box; every building meets the world.
    """

    format: Literal["pharos.scenario/1"]
    world: WorldSpec
    buildings: list[Building]
    uavs: Annotated[list[Uav], Field(min_length=1)]
    humans: list[Human]
    steps: Annotated[StrictInt, Field(ge=1)]
    """Decision steps to simulate."""
    dt: Annotated[Real, Field(gt=0.0)]
    """Decision step in seconds."""
    seed: Annotated[StrictInt, Field(ge=0)]
    """Seed of the simulation's randomness (pedestrian turns, new destinations)."""

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        problems = _Problems("Scenario")
        for name in ("uavs", "humans"):
            _check_unique_ids(problems, name, getattr(self, name))
        _check_buildings(problems, self.world, self.buildings)
        w = self.world
        lo, hi = np.array(w.min), np.array(w.max)
        b_min = np.array([b.min for b in self.buildings]).reshape(-1, 3)
        b_max = np.array([b.max for b in self.buildings]).reshape(-1, 3)

        for field in ("position", "destination"):
            points = np.array([getattr(u, field) for u in self.uavs])  # (U, 3)
            index = np.floor((points - lo) / w.cell)
            inside = np.all((index >= 0) & (index < w.shape), axis=-1)
            cell_lo = lo + index * w.cell
            # (U, B): the UAV's cell meets the building with positive volume
            hits = (
                intersection_volume(cell_lo[:, None], cell_lo[:, None] + w.cell, b_min[None], b_max[None]) > 0
            )
            for u in np.flatnonzero(~inside):
                problems.add(
                    ("uavs", int(u), field),
                    "outside_world",
                    f"{tuple(points[u].tolist())} is outside the world's cells [{w.min}, {w.max})",
                    getattr(self.uavs[u], field),
                )
            for u in np.flatnonzero(inside & hits.any(axis=-1)):
                names = ", ".join(repr(self.buildings[b].id) for b in np.flatnonzero(hits[u]))
                problems.add(
                    ("uavs", int(u), field),
                    "in_building",
                    f"{tuple(points[u].tolist())} lies in a cell occupied by building {names}",
                    getattr(self.uavs[u], field),
                )

        if self.humans:
            ground = np.array([h.position for h in self.humans])  # (H, 2)
            outside = np.any((ground < lo[:2]) | (ground > hi[:2]), axis=-1)
            for h in np.flatnonzero(outside):
                problems.add(
                    ("humans", int(h), "position"),
                    "outside_world",
                    f"{tuple(ground[h].tolist())} is outside the world's ground box "
                    f"[{w.min[:2]}, {w.max[:2]}]",
                    self.humans[h].position,
                )
        problems.raise_any()
        return self

    def to_world(self, params: Params = DEFAULT_PARAMS) -> World:
        """The static airspace of this scenario (buildings keep their ids and order)."""
        w = self.world
        origin = None if w.origin is None else GeoOrigin(w.origin.lat, w.origin.lon, w.origin.alt)
        boxes = np.array([[b.min, b.max] for b in self.buildings], dtype=np.float64).reshape(-1, 2, 3)
        return World(
            w.min,
            w.max,
            w.cell,
            boxes,
            origin=origin,
            building_ids=[b.id for b in self.buildings],
            params=params,
        )


class ScenarioError(ValueError):
    """A scenario file that is not valid JSON or not a valid ``pharos.scenario/1`` document.

    ``errors`` lists ``(field, message)``, the field dotted like ``uavs.3.position`` ("" for the
    document as a whole, e.g. malformed JSON).
    """

    def __init__(self, source: str, errors: list[tuple[str, str]]):
        self.source = source
        self.errors = errors
        lines = [f"{field}: {message}" if field else message for field, message in errors]
        if len(lines) == 1:
            text = f"{source}: {lines[0]}"
        else:
            text = f"{source}: {len(lines)} errors\n" + "\n".join(f"  {line}" for line in lines)
        super().__init__(text)

    @classmethod
    def from_validation(cls, source: str, error: ValidationError) -> ScenarioError:
        errors = []
        for e in error.errors(include_url=False):
            message = e["msg"]
            value = e.get("input")
            if e["type"] not in _OWN_ERRORS and isinstance(value, int | float | str) and e["loc"]:
                message += f" (got {value!r:.60})"
            errors.append((".".join(str(part) for part in e["loc"]), message))
        return cls(source, errors)


# errors whose message already shows the offending value
_OWN_ERRORS = {
    "box_inverted",
    "fractional_cells",
    "too_many_cells",
    "duplicate_id",
    "building_outside_world",
    "outside_world",
    "in_building",
}


def load_scenario(path: str | os.PathLike[str]) -> Scenario:
    """Read and validate a scenario file; raises ``ScenarioError`` naming the file and the field."""
    path = Path(path)
    try:
        return Scenario.model_validate_json(path.read_bytes())
    except ValidationError as e:
        raise ScenarioError.from_validation(str(path), e) from None


def save_scenario(scenario: Scenario, path: str | os.PathLike[str]) -> None:
    """Write a scenario as JSON, one building / UAV / human per line (floats round-trip exactly)."""
    data = scenario.model_dump(mode="json", exclude_none=True)
    lines = []
    for key, value in data.items():
        if isinstance(value, list) and value:
            items = ",\n".join(f"    {json.dumps(item)}" for item in value)
            lines.append(f"  {json.dumps(key)}: [\n{items}\n  ]")
        else:
            lines.append(f"  {json.dumps(key)}: {json.dumps(value)}")
    Path(path).write_text("{\n" + ",\n".join(lines) + "\n}\n", encoding="utf-8")


def generate_scenario(
    world: World, num_uavs: int, num_humans: int, seed: int, steps: int = 200, dt: float = DEFAULT_PARAMS.dt
) -> Scenario:
    """UAVs at distinct free cell centres with distinct destination-eligible destinations; humans
    uniform on the ground box with the simulation's velocity model. Deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    starts = world.cell_centre(world.sample_cells(rng, num_uavs, destinations=False))
    goals = world.cell_centre(world.sample_cells(rng, num_uavs, destinations=True))
    human_pos = rng.uniform(world.p_min[:2], world.p_max[:2], size=(num_humans, 2))
    human_vel = draw_velocities(rng, (num_humans,))
    o = world.origin
    return Scenario(
        format=FORMAT,
        world=WorldSpec(
            min=world.p_min.tolist(),
            max=world.p_max.tolist(),
            cell=world.cell,
            origin=None if o is None else Origin(lat=o.lat, lon=o.lon, alt=o.alt),
        ),
        buildings=[
            Building(id=i, min=lo, max=hi)
            for i, (lo, hi) in zip(world.building_ids, world.buildings.tolist(), strict=True)
        ],
        uavs=[
            Uav(id=f"uav_{k}", position=p, destination=d)
            for k, (p, d) in enumerate(zip(starts.tolist(), goals.tolist(), strict=True))
        ],
        humans=[
            Human(id=f"human_{k}", position=p, velocity=v)
            for k, (p, v) in enumerate(zip(human_pos.tolist(), human_vel.tolist(), strict=True))
        ],
        steps=int(steps),
        dt=float(dt),
        seed=int(seed),
    )


#: Held-out ``paper_scenario`` seeds, which no training run sees (training draws its worlds from
#: 63-bit seeds of its own generator): the shipped model's evaluation and the paper's table use them.
EVAL_SEEDS: tuple[int, ...] = (900_001, 900_002, 900_003, 900_004, 900_005)


def paper_scenario(num_uavs: int, seed: int) -> Scenario:
    """The paper's evaluation setting: 30×30×10 m, 10 buildings, 10 humans, 200 steps of 0.1 s."""
    return generate_scenario(paper_world(seed), num_uavs, num_humans=10, seed=seed)
