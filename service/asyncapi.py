"""The AsyncAPI 3.0 document of the service's two WebSocket channels, built from the code: the wire
models of ``service.schemas``, the frames the handlers send, their close codes and the settings'
defaults. ``pharos asyncapi`` writes it to ``openapi/asyncapi.yaml``; the tests check that file
for drift. The protocol itself is told in ``docs/protocol.md``."""

from __future__ import annotations

import json
from typing import Any, get_args

import yaml
from pydantic import ValidationError
from pydantic.json_schema import models_json_schema

from airspace.leases import HISTORY_DEPTH, KIND_LABELS, STATE_LABELS, TOL, UNNAMED_DEPTH
from airspace.params import ACTION_NAMES

from .api.uav_socket import BURST, _error
from .app import VERSION
from .operator_stream import HUMAN_FIELDS, UAV_FIELDS
from .schemas import Constraint, ErrorItem, Lease, Metrics, Telemetry, UavId
from .settings import Settings

# Literals of the handlers, mirrored here because the code has no named constant for them.
#: each frame's ``type``: the lease text (``airspace.leases.LeaseWriter``), the error frame
#: (api/uav_socket.py, ``_error``), the operator frames (operator_stream.py, ``OperatorStream``)
#: and the operator's resync request (api/airspace.py, ``_is_resync``)
LEASE, ERROR, SNAPSHOT, DIFF, RESYNC = "lease", "error", "snapshot", "diff", "resync"
#: the statuses of the UAV socket's error frames: 422 for a message that is no ``Telemetry``
#: (api/uav_socket.py), the rest from the ``EngineError`` of ``Engine.ingest`` (engine.py)
ERROR_STATUSES = {
    404: "the UAV was deregistered meanwhile (the socket closes with 4410 next)",
    409: "`t` is older than the last accepted report (a delayed or repeated report)",
    422: "not a valid Telemetry message, or a value the airspace refuses: outside the world, in a "
    "building, faster than max_speed, `t` more than 5 s ahead of the server's clock, a "
    "`lease_version` never issued to this UAV, `geodetic` on a map without a geodetic origin",
}
#: close codes: 4000 + the HTTP status of the refusal (api/uav_socket.py, api/deps.py ``refuse``),
#: 4401 on a revoked token (api/tokens.py), 4410 on deregistration (api/uavs.py); the 1xxx codes
#: are uvicorn's (its ``websockets-sansio`` implementation, the default of ``Settings.ws``)
CLOSE_CODES = {
    4401: "no bearer token, an unknown one, or the token was revoked while the socket was open",
    4403: "the token may not use this channel: another UAV's token, or a scope without the right",
    4404: "no UAV with this id is registered",
    4410: "the UAV was deregistered while its socket was open",
    1007: "a text frame that is not UTF-8",
    1009: "a message larger than max_body_bytes ({max_body_bytes} bytes by default)",
    1011: "the client did not answer the server's keepalive ping",
    1012: "the server is shutting down or restarting",
}
UAV_CLOSE_CODES = (4401, 4403, 4404, 4410, 1007, 1009, 1011, 1012)
OPERATOR_CLOSE_CODES = (4401, 4403, 1007, 1009, 1011, 1012)

SCHEMAS = "#/components/schemas/"
PROTOCOL = "docs/protocol.md"


def _default(name: str) -> Any:
    return Settings.model_fields[name].default


def _ref(path: str) -> dict[str, str]:
    return {"$ref": path}


def _close_codes(codes: tuple[int, ...]) -> list[dict[str, Any]]:
    text = {k: v.format(max_body_bytes=_default("max_body_bytes")) for k, v in CLOSE_CODES.items()}
    return [{"code": c, "meaning": text[c]} for c in codes]


def _bindings() -> dict[str, Any]:
    """The WebSocket binding of both channels: the token in the header or in the query."""
    return {
        "ws": {
            "method": "GET",
            "headers": {
                "type": "object",
                "properties": {
                    "Authorization": {"type": "string", "description": "`Bearer <token>` (preferred)"}
                },
            },
            "query": {
                "type": "object",
                "properties": {
                    "access_token": {
                        "type": "string",
                        "description": "the token, for clients that cannot set headers (browsers); "
                        "used only when no well-formed Authorization header is given",
                    }
                },
            },
            "bindingVersion": "0.1.0",
        }
    }


def _schemas() -> dict[str, Any]:
    """The pydantic models as they are on the wire, and the frames built around them."""
    _, defs = models_json_schema(
        [(Telemetry, "validation"), (Lease, "serialization"), (ErrorItem, "serialization"),
         (Metrics, "serialization"), (Constraint, "serialization")],
        ref_template=SCHEMAS + "{model}",
    )  # fmt: skip
    schemas = dict(defs["$defs"])
    number_or_null = {"type": ["number", "null"]}
    uav_columns = {
        "type": "object",
        "description": "Columnar UAV rows: the i-th entry of every list is one UAV.",
        "required": ["id", "state", "kind", "rows"],
        "properties": {
            "id": {"type": "array", "items": {"type": "string"}},
            "state": {"type": "array", "items": {"type": "string", "enum": list(STATE_LABELS)}},
            "kind": {
                "type": "array",
                "items": {"type": "string", "enum": list(KIND_LABELS)},
                "description": "The kind of the UAV's lease (`none`: it has none yet).",
            },
            "rows": {
                "type": "array",
                "description": "One row per UAV, the columns of the snapshot's `uav_fields`; null "
                "where unknown (no telemetry, no lease, no destination).",
                "items": {
                    "type": "array",
                    "minItems": len(UAV_FIELDS),
                    "maxItems": len(UAV_FIELDS),
                    "items": number_or_null,
                },
            },
        },
    }
    humans = {
        "type": "array",
        "description": "Every live pedestrian, in every frame: rows of `human_fields`.",
        "items": {
            "type": "array",
            "minItems": len(HUMAN_FIELDS),
            "maxItems": len(HUMAN_FIELDS),
            "items": {"type": ["string", "number"]},
        },
    }

    constraints = {
        "type": "array",
        "items": _ref(SCHEMAS + "Constraint"),
        "description": "Every constraint in force or to come, as GET /v1/constraints lists them.",
    }

    def operator_frame(
        kind: str, description: str, extra: dict[str, Any], optional: dict[str, Any] | None = None
    ) -> dict[str, Any]:
        properties = {
            "type": {"const": kind},
            "tick": {"type": "integer", "description": "The tick this frame shows."},
            **({"after": extra.pop("after")} if "after" in extra else {}),
            "time": {"type": "number", "description": "Server unix time of the frame (s)."},
            "removed": {"type": "array", "items": {"type": "string"}, **extra.pop("removed")},
            "metrics": _ref(SCHEMAS + "Metrics"),
            **extra,
            "uavs": _ref(SCHEMAS + "UavColumns"),
            "humans": _ref(SCHEMAS + "HumanRows"),
        }
        return {
            "type": "object",
            "description": description,
            "required": list(properties),
            "properties": properties | (optional or {}),
        }

    schemas |= {
        "LeaseFrame": {
            "description": "A lease as the UAV socket sends it: the Lease and its frame `type`.",
            "allOf": [
                _ref(SCHEMAS + "Lease"),
                {
                    "type": "object",
                    "required": ["type"],
                    "properties": {
                        "type": {"const": LEASE},
                        "action": {"type": "string", "enum": list(ACTION_NAMES)},
                        "min": {"minItems": 3, "maxItems": 3},
                        "max": {"minItems": 3, "maxItems": 3},
                        "target": {"minItems": 3, "maxItems": 3},
                    },
                },
            ],
        },
        "ErrorFrame": {
            "type": "object",
            "description": "A telemetry message the server refused; the socket stays open.",
            "required": ["type", "status", "detail"],
            "additionalProperties": False,
            "properties": {
                "type": {"const": ERROR},
                "status": {
                    "type": "integer",
                    "enum": list(ERROR_STATUSES),
                    "description": "As the REST endpoint's status: "
                    + "; ".join(f"{k}: {v}" for k, v in ERROR_STATUSES.items()),
                },
                "detail": {"type": "array", "items": _ref(SCHEMAS + "ErrorItem")},
            },
        },
        "UavColumns": uav_columns,
        "HumanRows": humans,
        "SnapshotFrame": operator_frame(
            SNAPSHOT,
            "The whole airspace: the first frame, the frame after one this socket could not take "
            "in time, and the answer to a resync request.",
            {
                "removed": {"description": "Always empty in a snapshot."},
                "uav_fields": {"const": list(UAV_FIELDS)},
                "human_fields": {"const": list(HUMAN_FIELDS)},
                "constraints": constraints,
            },
        ),
        "DiffFrame": operator_frame(
            DIFF,
            "One tick's changes against the frame of tick `after`: the UAVs whose row, state or "
            "kind changed (telemetry age alone does not count) and the ids removed since.",
            {
                "removed": {"description": "UAVs deregistered since the frame of tick `after`."},
                "after": {
                    "type": "integer",
                    "description": "The tick of the frame this diff applies to: the previous "
                    "frame on this socket (a tick that failed has no frame, so it may be less "
                    "than `tick` - 1). Any other value is a gap: ask for a resync.",
                },
            },
            {
                "constraints": constraints
                | {"description": "Only when the list changed since the frame of `after`."}
            },
        ),
        "ResyncRequest": {
            "type": "object",
            "description": "Ask for a snapshot: the next tick's frame to this socket is one.",
            "required": ["type"],
            "properties": {"type": {"const": RESYNC}},
        },
    }
    return schemas


def _messages() -> dict[str, Any]:
    lease_example = {
        "type": LEASE, "uav_id": "u1", "tick": 1042, "issued_at": 1767000000.1,
        "valid_from": 1767000000.1, "valid_until": 1767000000.3, "version": 5310, "kind": "normal",
        "action": "+x", "min": [12.0, -4.0, 30.0], "max": [14.0, -3.0, 31.0],
        "target": [13.5, -3.5, 30.5],
    }  # fmt: skip
    return {
        "telemetry": {
            "name": "telemetry",
            "title": "Telemetry",
            "summary": "One position report: exactly one of `position` (ENU m) or `geodetic`.",
            "description": "Name the lease you fly in `lease_version` (0 before the first): "
            f"until a report names the newest lease, that lease is issued again unchanged. See {PROTOCOL}.",
            "contentType": "application/json",
            "payload": _ref(SCHEMAS + "Telemetry"),
            "examples": [
                {
                    "name": "flying",
                    "payload": {
                        "position": [13.2, -3.5, 30.5],
                        "velocity": [9.0, 0.0, 0.0],
                        "t": 1767000000.18,
                        "lease_version": 5310,
                    },
                }
            ],
        },
        "lease": {
            "name": "lease",
            "title": "Lease",
            "summary": "This UAV's lease of the tick, every tick, newest only.",
            "description": "The first frame after connecting is the current lease (if any). A slow "
            "socket skips to the newest lease; leases never arrive out of order on one connection. "
            f"`version` is unique and increasing across the airspace. See {PROTOCOL}.",
            "contentType": "application/json",
            "payload": _ref(SCHEMAS + "LeaseFrame"),
            "examples": [{"name": "a move one cell east", "payload": lease_example}],
        },
        "error": {
            "name": "error",
            "title": "Refused telemetry",
            "summary": "The answer to a telemetry message the server refused.",
            "contentType": "application/json",
            "payload": _ref(SCHEMAS + "ErrorFrame"),
            "examples": [{"name": "a coordinate that is no number", "payload": _refusal()}],
        },
        "snapshot": {
            "name": "snapshot",
            "title": "Airspace snapshot",
            "summary": "Every UAV, lease and pedestrian, and the metrics.",
            "contentType": "application/json",
            "payload": _ref(SCHEMAS + "SnapshotFrame"),
        },
        "diff": {
            "name": "diff",
            "title": "Airspace diff",
            "summary": "What changed in one tick; apply it to the state of the frame it names.",
            "description": "A diff applies to the frame of tick `after`, which the server makes "
            "the previous frame on this socket (never a diff over a frame the socket did not "
            "send). A client whose previous frame has another tick lost one: it ignores diffs, "
            f"sends a resync request and waits for the snapshot. See {PROTOCOL}.",
            "contentType": "application/json",
            "payload": _ref(SCHEMAS + "DiffFrame"),
        },
        "resync": {
            "name": "resync",
            "title": "Resync request",
            "summary": "The operator asks for a snapshot.",
            "contentType": "application/json",
            "payload": _ref(SCHEMAS + "ResyncRequest"),
            "examples": [{"name": "after a gap", "payload": {"type": RESYNC}}],
        },
    }


def _refusal() -> dict[str, Any]:
    """The error frame the UAV socket sends for a report with a string coordinate."""
    try:
        Telemetry.model_validate_json('{"position": [12.5, -3.5, "high"]}')
    except ValidationError as e:  # the fields named as api/uav_socket.py names them
        return json.loads(_error(422, [(".".join(map(str, x["loc"])), x["msg"]) for x in e.errors()]))
    raise AssertionError("a string coordinate passed validation")


def asyncapi_document() -> dict[str, Any]:
    """The document as a dict, keys in the order they are written."""
    tick_ms, lease_ticks = _default("tick_ms"), _default("lease_ticks")
    uav_pattern = get_args(UavId)[1].pattern
    security = [_ref("#/components/securitySchemes/bearer"), _ref("#/components/securitySchemes/accessToken")]
    info = (
        "The WebSocket side of the Pharos airspace server: a UAV posts telemetry and receives its "
        "exclusive-space lease every tick; an operator watches the whole airspace. Defaults: a tick "
        f"every {tick_ms:g} ms, a lease valid for {lease_ticks} tick periods, a UAV stale after "
        f"{_default('stale_ticks')} tick periods without telemetry (its lease becomes a contingency "
        f"volume grown by up to {_default('contingency_margin'):g} m), reports faster than "
        f"{_default('max_speed'):g} m/s refused. A report must lie inside the lease it names, "
        f"widened by {TOL:g} m (naming none: inside one of the UAV's {UNNAMED_DEPTH} newest); one "
        f"naming a lease older than the UAV's {HISTORY_DEPTH} newest is not checked. "
        f"Connections: a handshake must arrive whole within {_default('request_timeout'):g} s; the "
        f"server pings every {_default('ws_ping_interval'):g} s and closes a socket that leaves a ping "
        f"unanswered as long (1011); past {_default('max_connections_per_ip')} connections from one "
        "address the handshake is refused with HTTP 429. "
        f"What a client must do: {PROTOCOL}. The REST API is openapi/openapi.json."
    )
    uav_channel = {
        "address": "/v1/uavs/{uav_id}/ws",
        "title": "UAV socket",
        "description": "Telemetry in (one JSON Telemetry per text frame, at the tick rate), this "
        "UAV's lease out every tick. A refused message gets an error frame and the socket stays "
        f"open; an accepted one gets no answer. Past {BURST} messages in one tick a socket takes "
        "turns with the others (slowed, never dropped). Token: the UAV's own (scope uav) or admin.",
        "parameters": {"uav_id": {"description": f"The registered UAV's id, `{uav_pattern}`."}},
        "messages": {
            "telemetry": _ref("#/components/messages/telemetry"),
            "lease": _ref("#/components/messages/lease"),
            "error": _ref("#/components/messages/error"),
        },
        "bindings": _bindings(),
        "x-close-codes": _close_codes(UAV_CLOSE_CODES),
    }
    operator_channel = {
        "address": "/v1/airspace/ws",
        "title": "Operator stream",
        "description": "A snapshot first, then one diff per tick, each naming the frame it "
        "applies to. The client sends nothing but an occasional resync request (anything else is "
        "read and ignored). Token: scope operator or admin.",
        "messages": {
            "snapshot": _ref("#/components/messages/snapshot"),
            "diff": _ref("#/components/messages/diff"),
            "resync": _ref("#/components/messages/resync"),
        },
        "bindings": _bindings(),
        "x-close-codes": _close_codes(OPERATOR_CLOSE_CODES),
    }
    return {
        "asyncapi": "3.0.0",
        "info": {"title": "Pharos sockets", "version": VERSION, "description": info},
        "defaultContentType": "application/json",
        "servers": {
            "pharos": {
                "host": "{host}:{port}",
                "protocol": "ws",
                "description": "`pharos serve` (wss behind a TLS-terminating proxy).",
                "variables": {
                    "host": {"default": _default("host")},
                    "port": {"default": str(_default("port"))},
                },
                "security": security,
            }
        },
        "channels": {"uav": uav_channel, "operator": operator_channel},
        "operations": {
            "receiveTelemetry": {
                "action": "receive",
                "channel": _ref("#/channels/uav"),
                "summary": "The server takes a UAV's reports.",
                "messages": [_ref("#/channels/uav/messages/telemetry")],
                "reply": {
                    "channel": _ref("#/channels/uav"),
                    "messages": [_ref("#/channels/uav/messages/error")],
                },
            },
            "sendLease": {
                "action": "send",
                "channel": _ref("#/channels/uav"),
                "summary": "Every tick, the UAV's lease.",
                "messages": [_ref("#/channels/uav/messages/lease")],
            },
            "sendAirspace": {
                "action": "send",
                "channel": _ref("#/channels/operator"),
                "summary": "A snapshot, then one diff per tick.",
                "messages": [
                    _ref("#/channels/operator/messages/snapshot"),
                    _ref("#/channels/operator/messages/diff"),
                ],
            },
            "receiveResync": {
                "action": "receive",
                "channel": _ref("#/channels/operator"),
                "summary": "The server takes an operator's resync request.",
                "messages": [_ref("#/channels/operator/messages/resync")],
            },
        },
        "components": {
            "schemas": _schemas(),
            "messages": _messages(),
            "securitySchemes": {
                "bearer": {
                    "type": "http",
                    "scheme": "bearer",
                    "description": "`Authorization: Bearer <token>` on the upgrade request.",
                },
                "accessToken": {
                    "type": "httpApiKey",
                    "name": "access_token",
                    "in": "query",
                    "description": "`?access_token=<token>`, for clients that cannot set headers.",
                },
            },
        },
    }


class _Dumper(yaml.SafeDumper):
    """Block style for multi-line text, the document's own key order, no anchors."""

    def ignore_aliases(self, data: Any) -> bool:
        return True


def _text(dumper: yaml.SafeDumper, s: str) -> yaml.ScalarNode:
    return dumper.represent_scalar("tag:yaml.org,2002:str", s, style="|" if "\n" in s else None)


_Dumper.add_representer(str, _text)


def asyncapi_text() -> str:
    """The YAML of ``openapi/asyncapi.yaml``."""
    return yaml.dump(asyncapi_document(), Dumper=_Dumper, sort_keys=False, allow_unicode=True, width=100)
