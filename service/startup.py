"""Starting the service: how long each step took, said in the log line of a worker that serves
(``pharos bench start`` reads it to say where a cold start's time goes), and the collector then."""

from __future__ import annotations

import gc
import time

#: what the clock started at, and when (monotonic)
_began: tuple[str, float] = ("the process started", time.monotonic())
#: (step, when it ended), in order
_steps: list[tuple[str, float]] = []


def begin(what: str) -> None:
    """Start the clock again: ``what`` happened just now ("`pharos serve` began")."""
    global _began
    _began = (what, time.monotonic())
    _steps.clear()


def step(name: str) -> None:
    """The step ``name`` ended just now (it began when the last one ended)."""
    _steps.append((name, time.monotonic()))


def summary() -> str:
    """``ready 0.62 s after `pharos serve` began: fork 0.12 s, imports 0.35 s, …``"""
    what, t = _began
    took = []
    for name, end in _steps:
        took.append(f"{name} {end - t:.2f} s")
        t = end
    return f"ready {time.monotonic() - _began[1]:.2f} s after {what}: " + ", ".join(took)


def freeze_heap() -> None:
    """Keep the collector off what is loaded now (``gc.freeze``: it is never garbage, and a
    forked worker's pages stay shared), collecting first unless collection is off: ``pharos
    serve`` turns it off while it starts, where a full pass would cost 0.1–0.2 s to free the few
    hundred objects that importing left over."""
    if gc.isenabled():
        gc.collect()
    gc.freeze()
