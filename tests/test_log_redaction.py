"""No token reaches the logs: the redaction filter on its own, and a real server's access log
(captured from its output) after requests that carry tokens in query parameters."""

from __future__ import annotations

import logging

import httpx
import pytest
from service_server import Server
from websockets.sync.client import connect

from service.auth import new_token
from service.logs import REDACTED, RedactTokens, install_redaction

R = REDACTED

ADMIN = "not-shaped-like-a-token-7f3a"


@pytest.mark.parametrize(
    ("text", "cleaned"),
    [
        ("GET /ws?token=abc123&count=10 HTTP/1.1", f"GET /ws?token={R}&count=10 HTTP/1.1"),
        ("/x?api_key=k1", f"/x?api_key={R}"),
        ("/x?access_token=t1&y=2", f"/x?access_token={R}&y=2"),
        ("/x?access%5Ftoken=t1", f"/x?access%5Ftoken={R}"),
        ("/x?a=1&Client_Secret=s;password=p#top", f"/x?a=1&Client_Secret={R};password={R}#top"),
        ("/x?X-Amz-Signature=ab&sessionid=cd&auth=ef", f"/x?X-Amz-Signature={R}&sessionid={R}&auth={R}"),
        ("Authorization: Bearer eyJhbGci.eyJzdWIi.sig-_", f"Authorization: Bearer {R}"),
        ("authorization: Basic dXNlcjpwYXNz", f"authorization: Basic {R}"),
        ("/x?count=10&tick=5&uav=u1", "/x?count=10&tick=5&uav=u1"),  # nothing secret: untouched
        ("basic checks passed: pharos_ticks_overrun", "basic checks passed: pharos_ticks_overrun"),
    ],
)  # fmt: skip
def test_the_filter_redacts_token_shaped_values_and_nothing_else(text, cleaned):
    assert RedactTokens().clean(text) == cleaned


def test_pharos_tokens_and_the_admin_token_are_redacted_anywhere():
    f = RedactTokens()
    f.secrets.add(ADMIN)
    token = new_token()
    assert f.clean(f"minted {token} for u1") == f"minted {REDACTED} for u1"
    assert f.clean(f"/v1/x/{ADMIN}/y?q={ADMIN}") == f"/v1/x/{REDACTED}/y?q={REDACTED}"


def test_every_logger_is_covered_and_args_stay_args():
    """Records of any logger (a child of ``pharos`` too) are cleaned as they are made, and the
    access log's args stay a tuple (uvicorn's access formatter unpacks them)."""
    install_redaction(ADMIN)
    records: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record)

    handler = Keep()
    for name in ("pharos.service.anything", "uvicorn.access", "some.library"):
        logger = logging.getLogger(name)
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
    try:
        logging.getLogger("pharos.service.anything").info("admin token is %s", ADMIN)
        logging.getLogger("uvicorn.access").info(
            '%s - "%s %s HTTP/%s" %d', "127.0.0.1:5", "GET", "/v1/airspace/ws?token=abc", "1.1", 101
        )
        logging.getLogger("some.library").warning("GET http://h/x?api_key=zz failed")
    finally:
        for name in ("pharos.service.anything", "uvicorn.access", "some.library"):
            logging.getLogger(name).removeHandler(handler)
    said = [r.getMessage() for r in records]
    assert said == [
        f"admin token is {REDACTED}",
        f'127.0.0.1:5 - "GET /v1/airspace/ws?token={REDACTED} HTTP/1.1" 101',
        f"GET http://h/x?api_key={REDACTED} failed",
    ]
    assert records[1].args[2] == f"/v1/airspace/ws?token={REDACTED}" and len(records[1].args) == 5


def test_a_real_servers_access_log_holds_no_token(tmp_path):
    operator = None
    with Server(tmp_path, admin_token=ADMIN, log_level="info") as server:
        with server.client() as admin:
            r = admin.post("/v1/tokens", json={"scope": "operator", "name": "log test"})
            assert r.status_code == 201, r.text
            operator = r.json()["token"]
        secrets = {"token": operator, "api_key": ADMIN, "access_token": operator, "foo": ADMIN}
        for name, value in secrets.items():
            r = httpx.get(f"{server.url}/v1/metrics?{name}={value}", timeout=10)
            assert r.status_code in (200, 401), r.text
        ws_url = server.url.replace("http", "ws")
        with connect(f"{ws_url}/v1/airspace/ws?access_token={operator}") as ws:
            assert ws.recv(timeout=60)  # the snapshot: the socket was accepted, and logged
        log = server.log()
    assert operator not in log and ADMIN not in log, log
    for name in secrets:  # the requests are in the access log, their tokens redacted
        assert f"/v1/metrics?{name}={REDACTED}" in log, log
    assert f"/v1/airspace/ws?access_token={REDACTED}" in log, log
