"""``pharos.trajectory/1`` (DESIGN.md): JSON Lines, a header line then one line per step.

Positions are those at the start of the step; the lease covers that step.

>>> with TrajectoryWriter(path, scenario="s.json", controller="pharos") as w: w.write(step)
>>> header, steps = read_trajectory(path)
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

FORMAT = "pharos.trajectory/1"


@dataclass
class UavState:
    id: str
    position: list[float]
    velocity: list[float]
    destination: list[float]
    action: int
    """Executed action index (ACTION_NAMES order)."""
    lease: dict[str, list[float]]
    """{"min": [x, y, z], "max": [x, y, z]}"""


@dataclass
class HumanState:
    id: str
    position: list[float]
    """[x, y] on the ground plane."""
    velocity: list[float]


@dataclass
class Step:
    t: int
    uavs: list[UavState]
    humans: list[HumanState]
    arrivals: list[str] = field(default_factory=list)
    """Ids of the UAVs that reached their destination during this step."""
    step_ms: float = 0.0


@dataclass
class Header:
    scenario: str
    controller: str
    model: str | None = None
    format: str = FORMAT

    def as_json(self) -> dict[str, Any]:
        data = {"format": self.format, "scenario": self.scenario, "controller": self.controller}
        if self.model is not None:
            data["model"] = self.model
        return data


class TrajectoryError(ValueError):
    """A file that is not a valid ``pharos.trajectory/1`` document; names the line."""


class TrajectoryWriter:
    """Streams steps to a ``.jsonl`` file, one line each, so a long run is readable while it runs."""

    def __init__(
        self, path: str | os.PathLike[str], scenario: str, controller: str, model: str | None = None
    ):
        self._file = Path(path).open("w", encoding="utf-8")
        self._line(Header(scenario, controller, model).as_json())

    def _line(self, data: dict[str, Any]) -> None:
        self._file.write(json.dumps(data, separators=(",", ":")) + "\n")

    def write(self, step: Step) -> None:
        self._line(asdict(step))

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> TrajectoryWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _step(data: dict[str, Any]) -> Step:
    return Step(
        t=int(data["t"]),
        uavs=[UavState(**u) for u in data["uavs"]],
        humans=[HumanState(**h) for h in data["humans"]],
        arrivals=list(data.get("arrivals", [])),
        step_ms=float(data.get("step_ms", 0.0)),
    )


def read_trajectory(path: str | os.PathLike[str]) -> tuple[Header, list[Step]]:
    """Read a trajectory file → (header, steps); raises TrajectoryError naming the bad line."""
    lines = Path(path).read_text(encoding="utf-8").splitlines()
    if not lines:
        raise TrajectoryError(f"{path}: empty file, expected a {FORMAT} header line")
    try:
        head = json.loads(lines[0])
    except json.JSONDecodeError as e:
        raise TrajectoryError(f"{path}:1: not JSON ({e})") from None
    if not isinstance(head, dict) or head.get("format") != FORMAT:
        raise TrajectoryError(
            f"{path}:1: format {head.get('format') if isinstance(head, dict) else head!r}, "
            f"expected {FORMAT!r}"
        )
    try:
        header = Header(head["scenario"], head["controller"], head.get("model"))
    except KeyError as e:
        raise TrajectoryError(f"{path}:1: header lacks {e}") from None
    steps = []
    for number, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        try:
            steps.append(_step(json.loads(line)))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise TrajectoryError(f"{path}:{number}: not a valid step ({type(e).__name__}: {e})") from None
    return header, steps
