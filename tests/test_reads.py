"""No read may delay a tick: the lease log's pages are read and joined off the event loop, and
bounded; they follow a cursor through the whole log."""

from __future__ import annotations

import threading
import time
from uuid import uuid4

import pytest
from fastapi.testclient import TestClient
from redis_server import redis_url  # noqa: F401  (the session fixture)

from service.app import create_app
from service.settings import Settings

ADMIN = "test-admin-token"
HEADERS = {"Authorization": f"Bearer {ADMIN}"}


def test_a_slow_lease_log_read_does_not_hold_the_ticks(redis_url):  # noqa: F811
    """The store's page read made to take a second (a slow Redis, a huge page): the ticks go on
    meanwhile, because the read runs in a thread (on the event loop it would stop them all)."""
    settings = Settings(admin_token=ADMIN, redis_url=redis_url, redis_prefix=f"t{uuid4().hex}:", tick_ms=50)
    app = create_app(settings)
    with TestClient(app) as client:
        svc = app.state.service
        read = svc.store.lease_log_page
        where: list[str] = []

        def slow(*args, **kwargs):
            where.append(threading.current_thread().name)
            time.sleep(1.0)
            return read(*args, **kwargs)

        svc.store.lease_log_page = slow
        while svc.engine.tick < 3:
            time.sleep(0.01)
        before = svc.engine.tick
        r = client.get("/v1/leases/log", params={"count": 5}, headers=HEADERS)
        during = svc.engine.tick - before
        assert r.status_code == 200 and len(r.json()) == 5
        assert during >= 5, f"only {during} ticks in a 1 s read (tick 50 ms)"
        assert where and where[0] != threading.main_thread().name


@pytest.mark.parametrize(
    ("path", "module", "name"),
    [
        ("/v1/airspace", "service.api.airspace", "airspace_json"),
        ("/v1/metrics/history", "service.api.airspace", "history_json"),
        ("/v1/uavs", "service.api.uavs", "uavs_json"),
    ],
)
def test_the_big_views_are_written_off_the_loop(path, module, name, monkeypatch):
    """Each view's text made to take a second: the ticks go on meanwhile (on the loop, the
    sleep would stop them)."""
    import importlib

    app = create_app(Settings(admin_token=ADMIN, tick_ms=50))
    target = importlib.import_module(module)
    build = getattr(target, name)

    def slow(*args):
        time.sleep(1.0)
        return build(*args)

    monkeypatch.setattr(target, name, slow)
    with TestClient(app) as client:
        svc = app.state.service
        while svc.engine.tick < 3:
            time.sleep(0.01)
        before = svc.engine.tick
        r = client.get(path, headers=HEADERS)
        assert r.status_code == 200, r.text
        during = svc.engine.tick - before
        assert during >= 5, f"only {during} ticks during a 1 s {path} (tick 50 ms)"


def test_lease_log_pages_follow_the_link_through_the_log(redis_url):  # noqa: F811
    settings = Settings(admin_token=ADMIN, redis_url=redis_url, redis_prefix=f"t{uuid4().hex}:", tick_ms=20,
                        lease_log_max=30)  # fmt: skip
    app = create_app(settings)
    with TestClient(app) as client:
        svc = app.state.service
        while svc.engine.tick < 40:
            time.sleep(0.01)
        svc.ticker.stopping = True  # the log stands still while it is walked
        time.sleep(0.2)
        ticks, url, pages = [], "/v1/leases/log?count=7", 0
        while url:
            r = client.get(url, headers=HEADERS)
            assert r.status_code == 200
            page = [e["tick"] for e in r.json()]
            assert 1 <= len(page) <= 7 and page == sorted(page)
            ticks = page + ticks
            pages += 1
            link = r.headers.get("link")
            url = link[1 : link.index(">")] if link else None
        assert pages == 5 and len(ticks) == 30 and ticks == list(range(ticks[0], ticks[0] + 30))
        bad = client.get("/v1/leases/log", params={"before": "drop table"}, headers=HEADERS)
        assert bad.status_code == 422 and bad.json()["detail"][0]["field"] == "query.before"


def test_the_views_built_off_the_loop_equal_the_engine_s_own():
    """``uavs_json`` (text from a snapshot, in a thread) against ``Engine.uav_view`` (the slow
    reference, one dict per UAV): UAVs without telemetry, on a mission, with and without a lease,
    and one whose lease text came back from a store that re-encoded it."""
    import json

    import numpy as np

    from airspace.osm import load_map
    from airspace.policy import load_policy
    from service.engine import Engine
    from service.settings import DEFAULT_MAP, DEFAULT_MODEL
    from service.views import UavSnapshot, history_json, uavs_json

    world = load_map(DEFAULT_MAP)
    e = Engine(world, load_policy(DEFAULT_MODEL))
    rng = np.random.default_rng(5)
    cells = world.sample_cells(rng, 6, destinations=False)
    dests = world.cell_centre(world.sample_cells(rng, 6))
    for i, cell in enumerate(cells):
        e.register(f"u{i}")
        if i % 3:
            e.ingest(f"u{i}", world.cell_centre(np.asarray(cell)).tolist(), [0.5, 0.0, 0.0], None)
        if i % 2:
            e.set_destination(f"u{i}", dests[i].tolist())
    e.step()
    slot = e.slot("u1")
    e.lease_texts[slot] = json.dumps(json.loads(e.lease_texts[slot]))  # spaces: not the engine's text
    now = 1.8e9
    reference = [e.uav_view(s, now) for s in e.slot_of.values()]
    assert json.loads(uavs_json(UavSnapshot.of(e, now))) == reference
    assert any(v["lease"] is None for v in reference) and any(v["lease"] for v in reference)
    rows = [(1, 2.5, 3.0), (2, 3.5, 4.0)]
    assert json.loads(history_json(("tick", "time", "ms"), rows)) == {
        "tick": [1, 2],
        "time": [2.5, 3.5],
        "ms": [3.0, 4.0],
    }
    assert json.loads(history_json(("tick", "time"), [])) == {"tick": [], "time": []}
