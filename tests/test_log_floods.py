"""A condition that lasts is logged when it starts, summarised every 10 s while it lasts, and
when it ends; the metrics still count every tick. (Time is given, never waited for.)"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from airspace.osm import load_map
from airspace.policy import load_policy
from service.engine import Engine, Persisting
from service.settings import DEFAULT_MAP, DEFAULT_MODEL

WORLD = load_map(DEFAULT_MAP)
POLICY = load_policy(DEFAULT_MODEL)
DT = 0.1


def test_persisting_starts_summarises_and_ends():
    p = Persisting(every=10.0, quiet=1.0)
    events = [(k, p.seen(k * DT, k, present=k < 250 and k != 120)) for k in range(300)]
    logged = [(k, e) for k, e in events if e is not None]
    # one episode: the one clean tick at 120 is shorter than `quiet`, so it does not end it
    assert logged == [(0, "start"), (100, "still"), (200, "still"), (259, "end")]
    assert (p.first_tick, p.last_tick, p.ticks) == (0, 249, 249)
    assert p.seen(30.0, 300, True) == "start" and p.ticks == 1


def test_two_uavs_in_one_cell_log_a_few_lines_not_one_per_tick(caplog):
    e = Engine(WORLD, POLICY)
    cell = WORLD.sample_cells(np.random.default_rng(7), 1, destinations=False)[0]
    here = WORLD.cell_centre(np.asarray(cell)).tolist()
    for uav in ("a", "b"):
        e.register(uav)
    t0 = 1000.0
    with caplog.at_level(logging.WARNING, logger="pharos.engine"):
        for k in range(300):  # 30 s of two UAVs reporting from one cell, then b leaves
            now = t0 + k * DT
            e.ingest("a", here, [0, 0, 0], now, now=now)
            if k < 250:
                e.ingest("b", here, [0, 0, 0], now, now=now)
            elif k == 250:
                e.deregister("b")
            e.step(now=now)
    lines = [r.getMessage() for r in caplog.records if r.name == "pharos.engine"]
    assert len(lines) == 4, lines
    assert lines[0].startswith("tick 1: 1 cells covered by two leases: a (")
    assert lines[1].startswith("tick 101: still (in ") and lines[2].startswith("tick 201: still (in ")
    # the end: once no overlap was seen for a second (b's last tick is 250)
    assert lines[3].startswith("tick 260: no cell covered twice since tick 250 (overlaps in ")
    # the metrics count every tick with an overlap (one cell each here): the very ticks of the episode
    assert e.conflicts_total == e.overlapping.ticks > 200


@pytest.mark.parametrize("pattern", ["late", "overrun"])
def test_ticker_late_and_long_ticks_are_summarised(pattern, caplog):
    from service.committer import Committer
    from service.settings import Settings
    from service.store import Commit, Fence
    from service.store.memory import MemoryStore
    from service.ticker import Ticker

    committer = Committer(MemoryStore(), Fence("test", 1, 3000), 2.7, lambda: Commit(registry=({}, {})))
    t = Ticker(Settings(insecure_no_auth=True), Engine(WORLD, POLICY), committer, lambda r: None)
    log = t._log_late if pattern == "late" else (lambda x, period: t._log_overrun(x, period, 0.0))
    with caplog.at_level(logging.INFO, logger="pharos.service"):
        for k in range(200):
            t.engine.tick = k
            log(0.5, 0.1)  # every tick 500 ms late (or long)
    assert 1 <= len(caplog.records) <= 3  # the start, and a summary per 10 s of wall time at most
