"""Starting the service: the map's world, how long each step took (said in the log line of a
worker that serves; ``pharos bench start`` reads it to say where a cold start's time goes), and
the collector meanwhile."""

from __future__ import annotations

import gc
import json
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from airspace.world import World

#: what the clock started at, and when (monotonic)
_began: tuple[str, float] = ("the process started", time.monotonic())
#: (step, when it ended), in order
_steps: list[tuple[str, float]] = []
#: CPU seconds that the process this one was forked from spent on the way (0: none, or not counted)
_cpu_before = 0.0


def begin(what: str) -> None:
    """Start the clock again: ``what`` happened just now ("`pharos serve` began", "worker 2 was
    forked": a forked process's own CPU count starts at 0)."""
    global _began, _cpu_before
    _began, _cpu_before = (what, time.monotonic()), 0.0
    _steps.clear()


def step(name: str) -> None:
    """The step ``name`` ended just now (it began when the last one ended)."""
    _steps.append((name, time.monotonic()))


def forked(cpu_before: float) -> None:
    """(In the first worker.) Its fork was the last step, and its supervisor had spent
    ``cpu_before`` CPU seconds until then, since its exec."""
    global _cpu_before
    _cpu_before = cpu_before
    step("fork")


def summary() -> str:
    """``ready 0.62 s after `pharos serve` began, 0.71 s of CPU on the way (0.30 s before the
    fork): fork 0.12 s, …`` (the CPU counts a first worker's supervisor since its exec)."""
    what, t = _began
    took = []
    for name, end in _steps:
        took.append(f"{name} {end - t:.2f} s")
        t = end
    ready, cpu = time.monotonic() - _began[1], _cpu_before + time.process_time()
    before = f" ({_cpu_before:.2f} s before the fork)" if _cpu_before else ""
    return f"ready {ready:.2f} s after {what}, {cpu:.2f} s of CPU on the way{before}: " + ", ".join(took)


def freeze_heap() -> None:
    """Keep the collector off what is loaded now (``gc.freeze``: it is never garbage, and a
    forked worker's pages stay shared), collecting first unless collection is off: ``pharos
    serve`` turns it off while it starts, where a full pass would cost 0.1–0.2 s to free the few
    hundred objects that importing left over."""
    if gc.isenabled():
        gc.collect()
    gc.freeze()


def log_to_stderr(level: str) -> None:
    """``pharos serve``'s log: its lines from ``level`` up, with their time and logger, to stderr
    (nothing if this process has a log already)."""
    logging.basicConfig(level=level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def load_world(path: Path) -> World:
    """A ``pharos.map/1`` or ``pharos.scenario/1`` file's world. (Here, not with the service: the
    supervisor loads it while its first worker imports the service, and does not wait for the
    service's own modules first.)"""
    from airspace.osm import load_map  # (pydantic models a supervised worker does not need)
    from airspace.scenario import load_scenario

    head = json.loads(Path(path).read_text())
    fmt = head.get("format") if isinstance(head, dict) else None
    if fmt == "pharos.scenario/1":
        return load_scenario(path).to_world()
    return load_map(path)
