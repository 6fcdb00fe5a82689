"""The AsyncAPI document of the WebSocket channels: the committed file is what the code generates,
it is a well-formed AsyncAPI 3.0 document, and the frames the service really sends fit it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, get_args

import numpy as np
import pytest
import yaml

from service.asyncapi import asyncapi_document, asyncapi_text

ROOT = Path(__file__).resolve().parent.parent
PATH = ROOT / "openapi" / "asyncapi.yaml"
DOC = asyncapi_document()

# the fixed fields AsyncAPI 3.0.0 requires of each object this document uses
REQUIRED = {
    "document": ("asyncapi", "info"),
    "info": ("title", "version"),
    "server": ("host", "protocol"),
    "operation": ("action", "channel"),
    "securityScheme": ("type",),
    "http": ("scheme",),
    "httpApiKey": ("name", "in"),
}


def resolve(ref: str) -> Any:
    """The object a local ``$ref`` points to (a JSON pointer into the document)."""
    assert ref.startswith("#/"), f"only local references are used: {ref}"
    node: Any = DOC
    for part in ref[2:].split("/"):
        part = part.replace("~1", "/").replace("~0", "~")
        assert isinstance(node, dict) and part in node, f"{ref} does not resolve (at {part!r})"
        node = node[part]
    return node


def deref(node: Any) -> Any:
    while isinstance(node, dict) and set(node) == {"$ref"}:
        node = resolve(node["$ref"])
    return node


def refs(node: Any):
    if isinstance(node, dict):
        for k, v in node.items():
            if k == "$ref":
                yield v
            else:
                yield from refs(v)
    elif isinstance(node, list):
        for v in node:
            yield from refs(v)


def validator(schema: dict):
    """A draft-07 validator (what AsyncAPI Schema extends) for a schema of this document."""
    jsonschema_rs = pytest.importorskip("jsonschema_rs")
    return jsonschema_rs.Draft7Validator({**schema, "components": DOC["components"]})


def test_asyncapi_document_is_current():
    assert PATH.read_text() == asyncapi_text(), "openapi/asyncapi.yaml drifted: run `pharos asyncapi`"
    assert yaml.safe_load(PATH.read_text()) == DOC


def test_document_has_the_required_fields_of_asyncapi_3():
    assert DOC["asyncapi"] == "3.0.0"
    for key in REQUIRED["document"]:
        assert key in DOC
    for key in REQUIRED["info"]:
        assert isinstance(DOC["info"][key], str) and DOC["info"][key]
    for name, server in DOC["servers"].items():
        for key in REQUIRED["server"]:
            assert key in server, (name, key)
        assert server["protocol"] in ("ws", "wss")
    for name, op in DOC["operations"].items():
        for key in REQUIRED["operation"]:
            assert key in op, (name, key)
        assert op["action"] in ("send", "receive"), name
    for name, scheme in DOC["components"]["securitySchemes"].items():
        for key in REQUIRED["securityScheme"] + REQUIRED.get(scheme["type"], ()):
            assert key in scheme, (name, key)
    schemes = {(s["type"], s.get("in")) for s in DOC["components"]["securitySchemes"].values()}
    assert schemes == {("http", None), ("httpApiKey", "query")}  # the header and ?access_token=


def test_every_ref_resolves():
    found = list(refs(DOC))
    assert len(found) > 20
    for ref in found:
        assert resolve(ref) is not None


def test_every_message_of_a_channel_has_a_payload_schema():
    assert set(DOC["channels"]) == {"uav", "operator"}
    for name, channel in DOC["channels"].items():
        assert channel["address"].startswith("/v1/") and channel["messages"], name
        for key, message in channel["messages"].items():
            payload = deref(deref(message).get("payload"))
            assert isinstance(payload, dict) and ("type" in payload or "allOf" in payload), (name, key)


def test_operations_use_messages_of_their_channel():
    for name, op in DOC["operations"].items():
        for part in (op, op.get("reply") or {}):
            channel = part.get("channel", op["channel"])["$ref"]
            for message in part.get("messages", []):
                assert message["$ref"].startswith(channel + "/messages/"), (name, message)
                resolve(message["$ref"])
    parts = [p for op in DOC["operations"].values() for p in (op, op.get("reply") or {})]
    sent = {m["$ref"] for part in parts for m in part.get("messages", [])}
    every = {f"#/channels/{c}/messages/{m}" for c, ch in DOC["channels"].items() for m in ch["messages"]}
    assert sent == every, "every message of a channel belongs to an operation"


def test_message_examples_fit_their_payload_schema():
    for name, message in DOC["components"]["messages"].items():
        check = validator(message["payload"])
        for example in message.get("examples", []):
            errors = [e.message for e in check.iter_errors(example["payload"])]
            assert not errors, (name, example["name"], errors)


def test_the_frames_the_service_sends_fit_the_document():
    from airspace.leases import KIND_LABELS, STATE_LABELS
    from service.api.uav_socket import _error
    from service.runtime import Service
    from service.schemas import LeaseKind, UavState
    from service.settings import Settings
    from service.sockets import Mailbox

    assert tuple(get_args(UavState)) == STATE_LABELS  # the REST schema's states are the stream's
    assert set(get_args(LeaseKind)) == set(KIND_LABELS) - {"none"}
    svc = Service(Settings(insecure_no_auth=True))
    e, world, rng = svc.engine, svc.world, np.random.default_rng(0)
    for i, cell in enumerate(world.sample_cells(rng, 3, destinations=False)):
        e.register(f"u{i}")
        e.set_destination(f"u{i}", world.cell_centre(world.sample_cells(rng, 1)[0]).tolist())
        e.ingest(f"u{i}", world.cell_centre(cell).tolist(), [0.0, 0.0, 0.0], None, lease_version=0)
    x, y = (world.p_min[:2] + world.p_max[:2]) / 2
    e.add_pedestrians("feed", [("p1", float(x), float(y), 0.5, 0.0)], ttl=5.0)
    schemas = DOC["components"]["schemas"]
    result = e.step()
    frames = [(text, "LeaseFrame") for text in result.texts]
    box = Mailbox()

    def published(schema: str) -> tuple[str, str]:
        """The operator frame of the engine's tick, as publish gives it to a socket that keeps up."""
        box.latest = None  # the socket's sender took the frame before
        svc.operators.publish(e.tick, {box})
        return box.latest, schema

    frames += [published("SnapshotFrame"), published("DiffFrame")]
    e.deregister("u2")
    e.step()
    frames.append(published("DiffFrame"))
    frames.append((_error(409, [("t", "t = 1 is older than the last accepted report (2)")]), "ErrorFrame"))
    for text, schema in frames:
        frame = json.loads(text)
        errors = [err.message for err in validator(schemas[schema]).iter_errors(frame)]
        assert not errors, (schema, frame, errors)
    assert json.loads(frames[-2][0])["removed"] == ["u2"]
    assert json.loads(frames[-2][0])["after"] == json.loads(frames[-3][0])["tick"]
