"""What a newcomer reads when something is wrong: every refusal names the field and the fix, the
command line says what it wants, and a scenario file can be made without Python."""

from __future__ import annotations

import socket
import subprocess
import sys

import pytest
from service_server import ROOT, Server, free_port
from typer.testing import CliRunner

from airspace.scenario import load_scenario
from clients.sdk import Conflict, PharosClient
from pharos.cli import app


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("messages")) as s:
        yield s


def refusal(r) -> tuple[int, list[tuple[str, str]]]:
    return r.status_code, [(d["field"], d["message"]) for d in r.json()["detail"]]


def test_a_bare_coordinate_list_shows_the_shape_wanted(server):
    with server.client() as admin:
        status, detail = refusal(admin.post("/v1/uavs", json={"id": "flat", "position": [0, 20, 30]}))
    assert status == 422 and detail[0][0] == "position"
    assert '{"position": [x, y, z]}' in detail[0][1] and "Value error" not in detail[0][1]


def test_a_body_without_its_content_type_says_so(server):
    with server.client() as admin:
        r = admin.post("/v1/uavs", content=b'{"id": "typeless"}', headers={"content-type": ""})
    status, detail = refusal(r)
    assert status == 422 and "content-type: application/json" in detail[0][1]


def test_a_far_geodetic_fix_names_the_point(server):
    with server.client() as admin:
        assert admin.post("/v1/uavs", json={"id": "far"}).status_code == 201
        r = admin.post("/v1/uavs/far/telemetry", json={"geodetic": {"lat": 10.0, "lon": 24.9, "alt": 30.0}})
    status, detail = refusal(r)
    assert status == 422 and detail[0][0] == "geodetic"
    assert detail[0][1].startswith("(10, 24.9) lies ") and "entry ()" not in detail[0][1]


def test_another_uavs_telemetry_names_the_uav(server):
    with server.client() as admin:
        token = admin.post("/v1/uavs", json={"id": "mine"}).json()["token"]
        admin.post("/v1/uavs", json={"id": "theirs"})
    with server.client(token) as uav:
        status, detail = refusal(uav.post("/v1/uavs/theirs/telemetry", json={"position": [0, 0, 30]}))
    assert status == 403 and detail == [("uav_id", "this token belongs to UAV 'mine', not 'theirs'")]
    with server.client("not-a-token") as stranger:
        assert refusal(stranger.get("/v1/uavs"))[1][0][0] == "authorization"


def test_the_sdk_says_a_duplicate_registration_once(server):
    with PharosClient(server.url, server.admin_token) as admin:
        admin.register_uav("twice")
        with pytest.raises(Conflict) as e:
            admin.register_uav("twice")
    assert str(e.value) == "409: id: UAV 'twice' is already registered"


def test_serve_on_a_busy_port_says_so_and_stops():
    with socket.socket() as s:
        s.bind(("127.0.0.1", free_port()))
        s.listen()
        port = s.getsockname()[1]
        serve = [sys.executable, "-m", "pharos.cli", "serve", "--port", str(port), "--insecure-no-auth"]
        r = subprocess.run(serve, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert f"port {port} on 127.0.0.1 is taken" in r.stderr and "Errno" not in r.stderr
    assert "serving on" not in r.stderr


def test_serve_help_shows_the_defaults():
    out = CliRunner().invoke(app, ["serve", "--help"], env={"COLUMNS": "250"}).output
    for default in (
        "maps/helsinki-block.json",
        "models/pharos-mappo.onnx",
        "127.0.0.1",
        "8000",
        "100.0",
        "120.0",
    ):
        assert f"[default: ({default})]" in out, out
    assert "env PHAROS_PORT" in out


def test_evaluate_without_arguments_shows_its_help():
    r = CliRunner().invoke(app, ["evaluate"], env={"COLUMNS": "200"})
    # (click exits 2 after a help it shows for want of arguments, as for a bare `pharos`)
    assert "evaluate [OPTIONS] COMMAND" in r.output and "--scenario" in r.output and "Error" not in r.output


def test_a_scenario_without_python(tmp_path):
    out = tmp_path / "mine.json"
    runner = CliRunner()
    r = runner.invoke(
        app, ["scenario", "new", "--out", str(out), "--uavs", "3", "--humans", "2", "--steps", "10"]
    )
    assert r.exit_code == 0, r.output
    s = load_scenario(out)
    assert (len(s.uavs), len(s.humans), s.steps) == (3, 2, 10)
    again = runner.invoke(app, ["scenario", "new", "--out", str(out)])
    assert again.exit_code != 0 and "--force" in again.output
    on_map = tmp_path / "block.json"
    r = runner.invoke(
        app, ["scenario", "new", "--out", str(on_map), "--map", str(ROOT / "maps/helsinki-block.json")]
    )
    assert r.exit_code == 0 and len(load_scenario(on_map).buildings) > 100
    ev = runner.invoke(
        app, ["evaluate", "--scenario", str(out), "--controller", "greedy", "--out", str(tmp_path / "ev")]
    )
    assert ev.exit_code == 0, ev.output
    assert (tmp_path / "ev" / "metrics.json").is_file()


def test_a_wrong_method_lists_every_method_of_the_path(server):
    with server.client() as admin:
        for path, allowed in (("/v1/uavs", "GET, POST"), ("/v1/uavs/anyone", "GET, DELETE"),
                              ("/v1/uavs/anyone/destination", "PUT, DELETE")):  # fmt: skip
            r = admin.patch(path, json={})
            assert (r.status_code, r.headers["allow"]) == (405, allowed)


def test_a_token_request_names_the_field_not_the_union(server):
    with server.client() as admin:
        assert refusal(admin.post("/v1/tokens", json={"scope": "uav"})) == (
            422,
            [("uav_id", "Field required")],
        )
        status, detail = refusal(admin.post("/v1/tokens", json={"scope": "feed", "uav_id": "u1"}))
    assert status == 422 and detail[0][0] == "uav_id" and "only a uav token" in detail[0][1]
