"""The OpenAPI document is true: schemathesis, every one of its checks, over ≥ 1,000 generated
cases, stateful too (links lead from POST /v1/uavs to the per-UAV operations, so they are reached
with real ids), against a live server.

Where a check cannot pass by its nature, ``tests/schemathesis.toml`` says why, and the served
document says the same in the fields' descriptions (the world box and the buildings). One check
is left out here: ``ensure_resource_availability`` flags a 404 right after a POST for a path under
the created resource; a UAV's lease exists only from the tick after its first report (or its
registration with a position), so GET .../lease right after POST /v1/uavs is 404 by design
(GET /v1/uavs/{uav_id} is there at once). schemathesis 4.32 does not honour a per-operation
setting for that check in its stateful phase, so it is excluded on the command line.
"""

from __future__ import annotations

import re
import subprocess
import sys

import httpx
import pytest
from service_server import ROOT, Server

CONFIG = ROOT / "tests" / "schemathesis.toml"
CASES = 1000


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("openapi")
    replay = tmp / "trajectory.jsonl"  # so GET /v1/replays/{name} has a file to serve
    replay.write_text('{"format": "pharos.trajectory/1", "scenario": "s", "controller": "hover"}\n')
    with Server(tmp, replay=f'["{replay}"]') as s:
        yield s


def test_the_served_document_says_where_the_world_is(server):
    doc = httpx.get(server.url + "/openapi.json").json()
    position = doc["components"]["schemas"]["Telemetry"]["properties"]["position"]["description"]
    assert "world box [" in position and "buildings" in position and "422" in position
    links = doc["paths"]["/v1/uavs"]["post"]["responses"]["201"]["links"]
    assert {link["operationId"] for link in links.values()} >= {"telemetry", "get_lease", "deregister"}


def test_schemathesis_every_check_passes(server, tmp_path):
    cmd = [
        sys.executable, "-m", "schemathesis.cli", "--config-file", str(CONFIG), "run",
        f"{server.url}/openapi.json", "--checks", "all", "--exclude-checks", "ensure_resource_availability",
        "--max-examples", "30", "--seed", "16", "--request-timeout", "60", "--no-color",
        "-H", f"Authorization: Bearer {server.admin_token}",
    ]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    text = out.stdout + out.stderr
    assert out.returncode == 0, text[-6000:]
    generated = re.search(r"(\d+) generated, (\d+) passed", text)
    assert generated is not None, text[-3000:]
    assert int(generated.group(1)) >= CASES and generated.group(1) == generated.group(2), generated.group(0)
    assert re.search(r"Stateful\b", text) and "Scenarios" in text  # the linked sequences ran
