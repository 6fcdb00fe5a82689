"""No read may delay a tick: the lease log's pages are read and joined off the event loop, and
bounded; they follow a cursor through the whole log."""

from __future__ import annotations

import threading
import time
from uuid import uuid4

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
