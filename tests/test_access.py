"""Every HTTP route under /v1 declares who may call it: without a token each answers 401, and with
a pedestrian feed's token every one but those open to it answers 403, before reading any body."""

from __future__ import annotations

import re

from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings

ADMIN = "test-admin-token"
# (what is closed, like the map, is public knowledge for any caller the service knows: a UAV's
# bridge uploads it to its autopilot)
OPEN_TO_A_FEED = {
    ("post", "/v1/pedestrians"),
    ("get", "/v1/airspace/map"),
    ("get", "/v1/constraints"),
    ("get", "/v1/constraints/someone"),
    ("get", "/v1/constraints/someone/volume4d"),
}


def test_every_route_refuses_callers_without_the_scope_it_declares():
    with TestClient(create_app(Settings(admin_token=ADMIN))) as client:
        admin = {"Authorization": f"Bearer {ADMIN}"}
        feed = client.post("/v1/tokens", json={"scope": "feed"}, headers=admin).json()["token"]
        operations = [
            (method, re.sub(r"\{[^}]+\}", "someone", path))
            for path, item in client.get("/openapi.json").json()["paths"].items()
            if path.startswith("/v1/")
            for method in item
        ]
        assert len(operations) > 15
        for method, path in operations:
            r = client.request(method, path)
            assert r.status_code == 401, (method, path, r.text)
            if (method, path) in OPEN_TO_A_FEED:
                continue
            r = client.request(method, path, headers={"Authorization": f"Bearer {feed}"})
            assert r.status_code == 403 and "feed token cannot" in r.json()["error"], (method, path, r.text)
