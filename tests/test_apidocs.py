"""``/docs`` and ``/redoc`` as a newcomer without internet meets them: a real browser (the system
Chromium) against a live ``pharos serve`` lists the endpoints, and no request leaves the origin."""

from __future__ import annotations

from pathlib import Path

import pytest
from playwright import sync_api
from service_server import Server

CHROMIUM = Path("/usr/bin/chromium")
if not CHROMIUM.exists():  # never skip silently: `make test` installs it
    raise RuntimeError("the API docs tests drive /usr/bin/chromium: make /usr/bin/chromium")

ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run"]  # fmt: skip
WAIT_MS = 60_000
"""Bounds a wait for something that must happen (a hang), never how fast it does."""


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("apidocs")) as s:
        yield s


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
        yield b
        b.close()


def visit(browser, server: Server, path: str):
    """Open ``path`` in a fresh tab; every request off the origin is answered with an error (as
    offline) and recorded, with the page's errors."""
    page = browser.new_page()
    foreign, errors = [], []

    def route(r):
        if r.request.url.startswith((server.url, "data:", "blob:")):
            r.continue_()
        else:
            foreign.append(r.request.url)
            r.abort("internetdisconnected")

    page.route("**/*", route)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(server.url + path)
    return page, foreign, errors


def test_swagger_ui_lists_the_endpoints_offline(browser, server):
    page, foreign, errors = visit(browser, server, "/docs")
    page.wait_for_selector(".opblock-summary-path[data-path='/v1/uavs/{uav_id}/telemetry']", timeout=WAIT_MS)
    paths = set(page.locator(".opblock-summary-path").all_inner_texts())
    assert {"/v1/uavs", "/v1/airspace", "/healthz"} <= {p.replace("\u200b", "") for p in paths}
    assert foreign == [] and errors == []
    page.close()


def test_redoc_lists_the_endpoints_offline(browser, server):
    page, foreign, errors = visit(browser, server, "/redoc")
    page.locator("h2", has_text="Register a UAV (admin)").wait_for(timeout=WAIT_MS)
    assert page.locator("h2", has_text="Report position and velocity (own token)").count() == 1
    assert foreign == [] and errors == []
    page.close()


def test_the_docs_assets_carry_their_licences(server):
    import httpx

    for name in ("swagger-ui-bundle.js", "swagger-ui.css", "redoc.standalone.js", "swagger-ui.LICENSE",
                 "redoc.LICENSE"):  # fmt: skip
        assert httpx.get(f"{server.url}/apidocs/{name}").status_code == 200, name
    pages = [httpx.get(server.url + path) for path in ("/docs", "/redoc")]
    assert all(p.headers["content-security-policy"].startswith("default-src 'self'") for p in pages)
    html = "".join(p.text for p in pages)
    assert "cdn." not in html and "fonts.googleapis" not in html
