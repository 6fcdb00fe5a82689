"""A UAV that never reports, or falls silent for longer than ``release_after``, is released: its
space is freed (after its last lease would have lapsed), it stays registered, and its next report
starts it again with a newer lease."""

from __future__ import annotations

import numpy as np

from airspace.osm import load_map
from airspace.policy import load_policy
from service.engine import Engine
from service.settings import DEFAULT_MAP, DEFAULT_MODEL

WORLD = load_map(DEFAULT_MAP)
POLICY = load_policy(DEFAULT_MODEL)
DT = 0.1
AFTER = 60.0


def centre(cell) -> list[float]:
    return WORLD.cell_centre(np.asarray(cell)).tolist()


def test_silent_and_never_reporting_uavs_are_released_and_come_back():
    e = Engine(WORLD, POLICY)
    a, b, c = (centre(cell) for cell in WORLD.sample_cells(np.random.default_rng(3), 3, destinations=False))
    t0 = 1000.0
    e.register("flies")
    e.register("placed")  # registered with a position, never reports
    e.register("listed")  # registered without one: holds nothing, nothing to release
    e.ingest("placed", b, [0, 0, 0], None, now=t0, registration=True)
    for k in range(5):
        e.ingest("flies", a, [0, 0, 0], t0 + k * DT, now=t0 + k * DT)
        e.step(now=t0 + k * DT)
    assert e.uav_view(e.slot("placed"), t0)["state"] == "stale"  # its contingency volume
    version = e.lease_dict(e.slot("flies"))["version"]

    assert e.release_silent(t0 + AFTER, AFTER) == []  # not yet: silent for less than AFTER
    assert sorted(e.release_silent(t0 + 0.4 + AFTER + 0.01, AFTER)) == ["flies", "placed"]
    for uav in ("flies", "placed", "listed"):
        view = e.uav_view(e.slot(uav), t0 + AFTER + 1)
        assert (view["state"], view["lease"], view["position"]) == ("pending", None, None)
    result = e.step(now=t0 + AFTER + 1)
    assert result.uav_ids == []  # nobody holds space now

    # its next report starts it again, with a lease newer than any it had
    now = t0 + AFTER + 2
    e.ingest("flies", c, [0, 0, 0], now, now=now)
    e.step(now=now)
    lease = e.lease_dict(e.slot("flies"))
    assert lease["kind"] == "normal" and lease["version"] > version
    assert e.uav_view(e.slot("flies"), now)["state"] != "pending"


def test_a_released_lease_stays_reserved_until_it_would_have_lapsed():
    e = Engine(WORLD, POLICY)
    cell = WORLD.sample_cells(np.random.default_rng(5), 1, destinations=False)[0]
    t0 = 1000.0
    e.register("gone")
    e.ingest("gone", centre(cell), [0, 0, 0], t0, now=t0)
    e.step(now=t0)
    assert e.release_silent(t0 + 0.05, 0.01) == ["gone"]  # (in the tick its lease was issued)
    e.register("other")
    e.ingest("other", centre(cell), [0, 0, 0], t0 + DT, now=t0 + DT)
    e.step(now=t0 + DT)
    # the aircraft may still be in its last lease: a UAV reported there is in conflict
    assert e.lease_dict(e.slot("other"))["kind"] == "conflict"
