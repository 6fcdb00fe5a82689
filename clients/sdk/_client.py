"""The two clients (sync ``PharosClient``, async ``AsyncPharosClient``) and the UAV socket.

Every REST resource is described once, as a ``_Call`` (method, path, body, how to parse the
answer, whether it is safe to send twice); the clients only differ in how they wait.

Retries (exponential backoff ``backoff · 2^k`` with jitter, at most ``MAX_DELAY`` apart, at least
the ``Retry-After`` a 503 asks for, until ``give_up`` seconds have passed or ``retries`` extra
attempts were made) happen only on transient failures, so that a client rides out a restart or
an outage of the server's store:

* the connection could not be made (refused, connect timeout, pool timeout): the request never
  left, so any request is retried;
* read/write timeouts, a connection dropped mid-request, and 502/503/504: retried only when the
  request is safe to send twice — GET/PUT/DELETE, pedestrian batches (re-posting refreshes the
  same ids), and telemetry, because the SDK always stamps it with ``t`` (the fix's time; the
  local clock unless given): a copy is the same report, and the server refuses reports older than
  the newest with 409. Registering a UAV and creating a token are never resent once they may have
  reached the server (a second copy would register twice or mint a second token).

A retried DELETE that gets 404 counts as done (the first attempt did it). 4xx are never retried.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import random
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, TypeVar
from urllib.parse import quote

import httpx
import pydantic
from websockets.asyncio.client import ClientConnection
from websockets.asyncio.client import connect as ws_connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus
from websockets.sync.client import connect as ws_connect_sync

from ._exceptions import (
    APIError,
    FieldError,
    PharosError,
    TransportError,
    api_error,
    api_error_from_body,
)
from ._models import (
    Airspace,
    AuditEntry,
    Bounds,
    Box,
    CommandDone,
    Constraint,
    ConstraintVolume4D,
    GeoPoint,
    Health,
    Human,
    LatLon,
    Lease,
    LeaseLogEntry,
    MapView,
    Metrics,
    MetricsHistory,
    Pedestrian,
    PedestriansAccepted,
    Readiness,
    Registration,
    Token,
    TokenCreated,
    Uav,
    Volume4D,
)

T = TypeVar("T")
Place = Sequence[float] | GeoPoint
"""Where something is: ENU metres ``(x, y, z)`` of the map, or a WGS84 ``GeoPoint``."""
BoxLike = Box | Bounds | Mapping[str, Sequence[float]] | tuple[Sequence[float], Sequence[float]]
"""An ENU box: a ``Box`` (or ``Bounds``), ``{"min": [x, y, z], "max": [x, y, z]}``, or ``(min, max)``."""
When = datetime | str
"""A time: an aware ``datetime`` (sent in UTC), or an RFC 3339 string as it is."""

RETRY_STATUSES = frozenset({502, 503, 504})  # (server_unavailable names the same)
MAX_DELAY = 2.0  # seconds, the longest backoff: a client is back within it once the server is
MAX_RETRY_AFTER = 10.0  # seconds, the longest Retry-After honoured
GIVE_UP = 60.0  # seconds without an answer after which a request (or a socket) fails
USER_AGENT = "pharos-sdk/0.1"


# --- request descriptions ----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Call:
    method: str
    path: str
    parse: Callable[[int, bytes], Any] | None = None
    """(status, body) → result; None for answers without a body."""
    json: Any = None
    params: Mapping[str, Any] | None = None
    resend: bool = True
    """Safe to send again after it may have reached the server."""
    answers: frozenset[int] = frozenset()
    """Error statuses that are this call's answer (parsed, never retried)."""


def _model(cls: type[T]) -> Callable[[int, bytes], T]:
    return lambda status, body: cls.model_validate_json(body)


def _list_of(cls: type[T]) -> Callable[[int, bytes], list[T]]:
    adapter = pydantic.TypeAdapter(list[cls])
    return lambda status, body: adapter.validate_json(body)


def _items(key: str, cls: type[T]) -> Callable[[int, bytes], list[T]]:
    """The list under ``key`` of a ``{key: [...]}`` answer."""
    adapter = pydantic.TypeAdapter(list[cls])
    return lambda status, body: adapter.validate_python(json.loads(body)[key])


def _volume4d_list(status: int, body: bytes) -> list[ConstraintVolume4D]:
    doc = json.loads(body)
    if isinstance(doc, dict):  # (one Volume4D, or the list under one key)
        doc = [doc] if "volume" in doc else next((v for v in doc.values() if isinstance(v, list)), [])
    return pydantic.TypeAdapter(list[ConstraintVolume4D]).validate_python(doc)


def _readiness(status: int, body: bytes) -> Readiness:
    if status == 200:
        doc = json.loads(body)
        return Readiness(ready=True, tick=doc.get("tick"), store=doc.get("store"))
    return Readiness(ready=False, reason=api_error_from_body(status, body).error)


def _numbers(values: Sequence[float], n: int, what: str) -> list[float]:
    """Finite floats, ``n`` of them: anything else is the caller's bug, raised before sending."""
    v = [float(x) for x in values]
    if len(v) != n or not all(math.isfinite(x) for x in v):
        raise ValueError(f"{what} must be {n} finite numbers, got {list(values)!r}")
    return v


def _place(where: Place, what: str) -> dict[str, Any]:
    if isinstance(where, GeoPoint):
        return {"geodetic": where.model_dump()}
    return {"position": _numbers(where, 3, f"{what} (ENU metres, or a GeoPoint)")}


def _telemetry(
    position: Place, velocity: Sequence[float], t: float | None, lease_version: int | None = None
) -> dict[str, Any]:
    body = {
        **_place(position, "position"),
        "velocity": _numbers(velocity, 3, "velocity"),
        "t": time.time() if t is None else _numbers([t], 1, "t")[0],
    }
    if lease_version is not None:
        if isinstance(lease_version, bool) or not isinstance(lease_version, int) or lease_version < 0:
            raise ValueError(f"lease_version must be a lease's version (an int >= 0), not {lease_version!r}")
        body["lease_version"] = lease_version
    return body


def _box(box: BoxLike) -> dict[str, list[float]]:
    if isinstance(box, (Box, Bounds)):
        lo, hi = box.min, box.max
    elif isinstance(box, Mapping):
        if set(box) != {"min", "max"}:
            raise ValueError(f'box must be {{"min": [x, y, z], "max": [x, y, z]}}, got {box!r}')
        lo, hi = box["min"], box["max"]
    else:
        try:
            lo, hi = box
        except (TypeError, ValueError):
            raise ValueError(f"box must be (min, max) ENU corners, got {box!r}") from None
    return {"min": _numbers(lo, 3, "box min"), "max": _numbers(hi, 3, "box max")}


def _polygon(polygon: Iterable[Sequence[float] | LatLon | GeoPoint]) -> list[list[float]]:
    out = []
    for i, v in enumerate(polygon):
        if isinstance(v, (LatLon, GeoPoint)):
            v = (v.lat, v.lon)
        out.append(_numbers(v, 2, f"polygon vertex {i} (lat°, lon°)"))
    return out


def _when(t: When | None, what: str) -> str | None:
    if t is None or isinstance(t, str):
        return t
    if not isinstance(t, datetime):
        raise ValueError(f"{what} must be an aware datetime or an RFC 3339 string, got {t!r}")
    if t.tzinfo is None or t.utcoffset() is None:
        raise ValueError(f"{what} must be an aware datetime (with a tzinfo, e.g. UTC), got {t!r}")
    return t.astimezone(UTC).isoformat().replace("+00:00", "Z")


def _constraint(
    constraint_id: str,
    box: BoxLike | None,
    polygon: Iterable[Sequence[float] | LatLon | GeoPoint] | None,
    altitude: Sequence[float] | None,
    start: When | None,
    end: When | None,
    reason: str,
) -> dict[str, Any]:
    """The body of POST /v1/constraints; a call that cannot be right is refused before sending
    (the server checks the geometry, the times and the lengths, 422 naming the field)."""
    if (box is None) == (polygon is None):
        raise ValueError("give exactly one of box (ENU) and polygon (WGS84, with altitude)")
    if box is not None:
        if altitude is not None:
            raise ValueError("altitude goes with a polygon; a box has its own z")
        volume: dict[str, Any] = {"box": _box(box)}
    else:
        if altitude is None:
            raise ValueError("a polygon needs its altitude band (lower, upper), metres above the ellipsoid")
        volume = {"polygon": _polygon(polygon), "altitude": _numbers(altitude, 2, "altitude")}
    body: dict[str, Any] = {"id": constraint_id, "volume": volume, "reason": reason}
    for name, t in (("start", start), ("end", end)):
        if (value := _when(t, name)) is not None:
            body[name] = value
    return body


def _command(
    command: str, uavs: Iterable[str] | None, box: BoxLike | None, everyone: bool, reason: str
) -> dict[str, Any]:
    """The body of POST /v1/commands: exactly one of ``uavs``, ``box`` and ``all`` (else
    ValueError before sending; the server checks the command and the ids: 422, 404)."""
    if isinstance(uavs, str):
        raise ValueError(f"uavs must be a list of UAV ids, not one string ({uavs!r}): uavs=[{uavs!r}]")
    if sum((uavs is not None, box is not None, bool(everyone))) != 1:
        raise ValueError("give exactly one of uavs (a list of ids), box (a zone, ENU metres) or all=True")
    body: dict[str, Any] = {"command": command, "reason": reason}
    if uavs is not None:
        body["uavs"] = list(uavs)
    elif box is not None:
        body["box"] = _box(box)
    else:
        body["all"] = True
    return body


def _pedestrian(p: Pedestrian | Mapping[str, Any]) -> dict[str, Any]:
    if not isinstance(p, Pedestrian):
        p = Pedestrian.model_validate(p)
    return p.model_dump(exclude_none=True)


def _uav(uav_id: str) -> str:
    return "/v1/uavs/" + quote(uav_id, safe="")


def _constraint_path(constraint_id: str) -> str:
    return "/v1/constraints/" + quote(constraint_id, safe="")


class _Calls:
    """Every REST resource of the protocol, once."""

    @staticmethod
    def register_uav(
        uav_id: str, position: Place | None, destination: Place | None, priority: int | None = None
    ) -> _Call:
        body: dict[str, Any] = {"id": uav_id}
        if priority is not None:
            body["priority"] = priority
        if position is not None:
            body["position"] = _place(position, "position")
        if destination is not None:
            body["destination"] = _place(destination, "destination")
        return _Call("POST", "/v1/uavs", _model(Registration), body, resend=False)

    @staticmethod
    def command(command: str, uavs, box, everyone: bool, reason: str) -> _Call:
        # (the same command again leaves the same state: safe to resend; the audit may show it twice)
        body = _command(command, uavs, box, everyone, reason)
        return _Call("POST", "/v1/commands", _model(CommandDone), body)

    @staticmethod
    def set_priority(uav_id: str, priority: int) -> _Call:
        return _Call("PUT", _uav(uav_id) + "/priority", _model(Uav), {"priority": priority})

    @staticmethod
    def declare_emergency(uav_id: str, reason: str) -> _Call:
        return _Call("POST", _uav(uav_id) + "/emergency", _model(Uav), {"reason": reason})

    @staticmethod
    def end_emergency(uav_id: str) -> _Call:
        return _Call("DELETE", _uav(uav_id) + "/emergency", _model(Uav))

    @staticmethod
    def deregister_uav(uav_id: str) -> _Call:
        return _Call("DELETE", _uav(uav_id))

    @staticmethod
    def list_uavs() -> _Call:
        return _Call("GET", "/v1/uavs", _list_of(Uav))

    @staticmethod
    def get_uav(uav_id: str) -> _Call:
        return _Call("GET", _uav(uav_id), _model(Uav))

    @staticmethod
    def send_telemetry(
        uav_id: str, position: Place, velocity: Sequence[float], t: float | None, lease_version: int | None
    ) -> _Call:
        return _Call(
            "POST", _uav(uav_id) + "/telemetry", None, _telemetry(position, velocity, t, lease_version)
        )

    @staticmethod
    def set_destination(uav_id: str, destination: Place) -> _Call:
        return _Call("PUT", _uav(uav_id) + "/destination", _model(Uav), _place(destination, "destination"))

    @staticmethod
    def clear_destination(uav_id: str) -> _Call:
        return _Call("DELETE", _uav(uav_id) + "/destination", _model(Uav))

    @staticmethod
    def lease(uav_id: str) -> _Call:
        return _Call("GET", _uav(uav_id) + "/lease", _model(Lease))

    @staticmethod
    def lease_volume4d(uav_id: str) -> _Call:
        return _Call("GET", _uav(uav_id) + "/lease/volume4d", _model(Volume4D))

    @staticmethod
    def post_pedestrians(pedestrians: Iterable[Pedestrian | Mapping[str, Any]], ttl: float) -> _Call:
        body = {"pedestrians": [_pedestrian(p) for p in pedestrians], "ttl": float(ttl)}
        return _Call("POST", "/v1/pedestrians", _model(PedestriansAccepted), body)

    @staticmethod
    def list_pedestrians() -> _Call:
        return _Call("GET", "/v1/pedestrians", _list_of(Human))

    @staticmethod
    def airspace() -> _Call:
        return _Call("GET", "/v1/airspace", _model(Airspace))

    @staticmethod
    def map() -> _Call:
        return _Call("GET", "/v1/airspace/map", _model(MapView))

    @staticmethod
    def metrics() -> _Call:
        return _Call("GET", "/v1/metrics", _model(Metrics))

    @staticmethod
    def metrics_history() -> _Call:
        return _Call("GET", "/v1/metrics/history", _model(MetricsHistory))

    @staticmethod
    def lease_log(count: int) -> _Call:
        return _Call("GET", "/v1/leases/log", _list_of(LeaseLogEntry), params={"count": int(count)})

    @staticmethod
    def create_token(scope: str, uav_id: str | None, name: str) -> _Call:
        body = {"scope": scope, "name": name} | ({"uav_id": uav_id} if uav_id is not None else {})
        return _Call("POST", "/v1/tokens", _model(TokenCreated), body, resend=False)

    @staticmethod
    def list_tokens() -> _Call:
        return _Call("GET", "/v1/tokens", _list_of(Token))

    @staticmethod
    def revoke_token(token_id: str) -> _Call:
        return _Call("DELETE", "/v1/tokens/" + quote(token_id, safe=""))

    @staticmethod
    def create_constraint(constraint_id: str, box, polygon, altitude, start, end, reason: str) -> _Call:
        body = _constraint(constraint_id, box, polygon, altitude, start, end, reason)
        return _Call("POST", "/v1/constraints", _model(Constraint), body, resend=False)

    @staticmethod
    def constraints() -> _Call:
        return _Call("GET", "/v1/constraints", _items("constraints", Constraint))

    @staticmethod
    def constraint(constraint_id: str) -> _Call:
        return _Call("GET", _constraint_path(constraint_id), _model(Constraint))

    @staticmethod
    def delete_constraint(constraint_id: str) -> _Call:
        return _Call("DELETE", _constraint_path(constraint_id), _model(Constraint))

    @staticmethod
    def constraint_volume4d(constraint_id: str) -> _Call:
        return _Call("GET", _constraint_path(constraint_id) + "/volume4d", _volume4d_list)

    @staticmethod
    def audit(count: int) -> _Call:
        return _Call("GET", "/v1/audit", _items("entries", AuditEntry), params={"count": int(count)})

    @staticmethod
    def healthz() -> _Call:
        return _Call("GET", "/healthz", _model(Health))

    @staticmethod
    def readyz() -> _Call:
        return _Call("GET", "/readyz", _readiness, answers=frozenset({503}))

    @staticmethod
    def prometheus() -> _Call:
        return _Call("GET", "/metrics", lambda status, body: body.decode())


# --- the retry policy ----------------------------------------------------------------------------

# the request certainly did not reach the server
_NOT_SENT = (httpx.ConnectError, httpx.ConnectTimeout, httpx.PoolTimeout)


class _Retry:
    """The retry policy: jittered exponential backoff, up to ``retries`` extra attempts (None: no
    count) and for at most ``give_up`` seconds from the first attempt (None: no time limit).
    ``clock`` and ``rng`` are injectable so that tests can run it on a fake clock."""

    def __init__(
        self,
        retries: int | None,
        backoff: float,
        give_up: float | None,
        *,
        clock: Callable[[], float] = time.monotonic,
        rng: random.Random | None = None,
    ):
        if (retries is not None and retries < 0) or backoff < 0 or (give_up is not None and give_up < 0):
            raise ValueError("retries, backoff and give_up must not be negative")
        self.retries, self.backoff, self.give_up = retries, backoff, give_up
        self.clock, self._rng = clock, rng or random.Random()

    def delay(self, attempt: int) -> float:
        """Backoff before retry ``attempt`` (0-based): ``backoff · 2^attempt`` up to ``MAX_DELAY``,
        jittered to its upper half so that many clients do not come back in step."""
        base = min(self.backoff * 2.0 ** min(attempt, 64), MAX_DELAY)
        return self._rng.uniform(base / 2, base)

    def counting(self, retries: int | None) -> _Retry:
        """The same policy with another count (a socket's ``reconnects``)."""
        return _Retry(retries, self.backoff, self.give_up, clock=self.clock, rng=self._rng)

    def tries(self) -> _Tries:
        """The bookkeeping of one request (or one socket's run of failed connects), from now."""
        return _Tries(self, self.clock())


class _Tries:
    """One request's attempts under a ``_Retry``: how many failed, and since when."""

    __slots__ = ("attempt", "policy", "started")

    def __init__(self, policy: _Retry, started: float):
        self.policy, self.started, self.attempt = policy, started, 0

    def next_wait(self, at_least: float = 0.0) -> float | None:
        """Seconds to wait before the next attempt, counting this failed one; None: give up.
        Never past the give-up time: the last attempt is made at it."""
        p, failed = self.policy, self.attempt
        self.attempt += 1
        if p.retries is not None and failed >= p.retries:
            return None
        wait = max(p.delay(failed), at_least)
        if p.give_up is not None:
            left = self.started + p.give_up - p.clock()
            if left <= 0:
                return None
            wait = min(wait, left)
        return wait

    def elapsed(self) -> float:
        return self.policy.clock() - self.started

    def after_error(self, call: _Call, exc: httpx.TransportError) -> float:
        """Seconds to wait before trying again, or raise ``TransportError``."""
        again = call.resend or isinstance(exc, _NOT_SENT)
        wait = self.next_wait() if again else None
        if wait is None:
            self.attempt += not again  # (next_wait counted it otherwise)
            why = "" if again else " (not resent: it may have reached the server)"
            raise TransportError(
                f"{call.method} {call.path}: no answer after {self.attempt} attempts in "
                f"{self.elapsed():.1f} s: {type(exc).__name__}: {exc}{why}",
                attempts=self.attempt,
            ) from exc
        return wait

    def after_status(self, call: _Call, response: httpx.Response) -> float | None:
        """Seconds to wait before trying again (at least the ``Retry-After`` the server asked
        for), or None: this response is the answer."""
        status = response.status_code
        if status not in RETRY_STATUSES or status in call.answers or not call.resend:
            return None
        asked = 0.0
        with contextlib.suppress(ValueError):
            asked = min(max(float(response.headers.get("retry-after", "")), 0.0), MAX_RETRY_AFTER)
        return self.next_wait(at_least=asked)


def _result(call: _Call, attempt: int, response: httpx.Response) -> Any:
    status = response.status_code
    if status < 300 or status in call.answers:
        return call.parse(status, response.content) if call.parse is not None else None
    if status == 404 and call.method == "DELETE" and attempt > 0:
        return None  # an earlier attempt deleted it
    raise api_error_from_body(status, response.content, response.reason_phrase)


# --- the clients -------------------------------------------------------------------------------------


class _Base:
    def __init__(
        self,
        base_url: str,
        token: str | None,
        timeout: float,
        retries: int | None,
        backoff: float,
        give_up: float | None,
    ):
        self.base_url = base_url.rstrip("/")
        self.token = token
        self.timeout = timeout
        self._retry = _Retry(retries, backoff, give_up)
        self.retries, self.backoff, self.give_up = retries, backoff, give_up

    def _settings(self) -> dict[str, Any]:
        return {"timeout": self.timeout, "retries": self.retries, "backoff": self.backoff,
                "give_up": self.give_up}  # fmt: skip

    def _headers(self, token: str | None = None) -> dict[str, str]:
        token = token if token is not None else self.token
        headers = {"User-Agent": USER_AGENT}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        return headers

    def _ws_url(self, uav_id: str) -> str:
        if self.base_url.startswith("https://"):
            return "wss://" + self.base_url[len("https://") :] + _uav(uav_id) + "/ws"
        if self.base_url.startswith("http://"):
            return "ws://" + self.base_url[len("http://") :] + _uav(uav_id) + "/ws"
        raise ValueError(f"base_url must start with http:// or https://, got {self.base_url!r}")


class PharosClient(_Base):
    """Synchronous client of a Pharos server (REST, and the lease stream of a UAV).

        client = PharosClient("http://127.0.0.1:8000", token)
        lease = client.lease("u1")

    ``token`` is the bearer token (admin, operator, feed, or a UAV's own); ``timeout`` seconds per
    request. Transient failures are retried with ``backoff · 2^k`` s between attempts (see the
    module docstring for exactly which) until ``give_up`` seconds have passed (None: forever) or
    ``retries`` extra attempts were made (None: no count), then raised (``TransportError``, or
    the last ``ServerError``). Close it (or use ``with``) when done.
    """

    def __init__(
        self,
        base_url: str,
        token: str | None = None,
        *,
        timeout: float = 5.0,
        retries: int | None = None,
        backoff: float = 0.2,
        give_up: float | None = GIVE_UP,
        transport: httpx.BaseTransport | None = None,
    ):
        super().__init__(base_url, token, timeout, retries, backoff, give_up)
        self._transport = transport
        self._http = httpx.Client(
            base_url=self.base_url, headers=self._headers(), timeout=timeout, transport=transport
        )

    def with_token(self, token: str | None) -> PharosClient:
        """A new client for the same server and settings, with another token."""
        return PharosClient(self.base_url, token, **self._settings(), transport=self._transport)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> PharosClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _send(self, call: _Call) -> Any:
        tries = self._retry.tries()
        while True:
            try:
                response = self._http.request(call.method, call.path, json=call.json, params=call.params)
            except httpx.TransportError as exc:
                wait = tries.after_error(call, exc)
            else:
                wait = tries.after_status(call, response)
                if wait is None:
                    return _result(call, tries.attempt, response)
            time.sleep(wait)

    # UAVs
    def register_uav(
        self,
        uav_id: str,
        *,
        position: Place | None = None,
        destination: Place | None = None,
        priority: int | None = None,
    ) -> Registration:
        """Register a UAV (admin). Give ``position`` (where it is, e.g. its pad) so that its cell
        is reserved from now on; ``priority`` its right of way (ASTM F3548, 0–1000, higher wins;
        None: the server's 0). The result carries the UAV's own token, shown only this once.

            reg = client.register_uav("u1", position=(0, 0, 30.5), priority=5); reg.token"""
        return self._send(_Calls.register_uav(uav_id, position, destination, priority))

    def deregister_uav(self, uav_id: str) -> None:
        """Deregister a UAV and revoke its tokens (admin); its socket closes with 4410."""
        self._send(_Calls.deregister_uav(uav_id))

    def list_uavs(self) -> list[Uav]:
        return self._send(_Calls.list_uavs())

    def get_uav(self, uav_id: str) -> Uav:
        return self._send(_Calls.get_uav(uav_id))

    def send_telemetry(
        self,
        uav_id: str,
        position: Place,
        *,
        velocity: Sequence[float] = (0.0, 0.0, 0.0),
        t: float | None = None,
        lease_version: int | None = None,
    ) -> None:
        """Report a position (ENU metres, or a ``GeoPoint``) and ENU velocity (m/s). ``t`` is the
        fix's unix time, the local clock's now if not given (which makes a resend safe).
        ``lease_version``: the newest lease the UAV has received (0: none yet); recommended, so
        the server plans its next move only once it has the current lease."""
        self._send(_Calls.send_telemetry(uav_id, position, velocity, t, lease_version))

    def set_destination(self, uav_id: str, destination: Place) -> Uav:
        """Send the UAV to a destination (it snaps to the centre of the cell that holds it)."""
        return self._send(_Calls.set_destination(uav_id, destination))

    def clear_destination(self, uav_id: str) -> Uav:
        """No destination: the UAV holds where it is."""
        return self._send(_Calls.clear_destination(uav_id))

    def lease(self, uav_id: str) -> Lease:
        """The UAV's current lease (NotFound before its first telemetry)."""
        return self._send(_Calls.lease(uav_id))

    def lease_volume4d(self, uav_id: str) -> Volume4D:
        """The current lease as an ASTM F3548 Volume4D (Conflict on a map without a geodetic origin)."""
        return self._send(_Calls.lease_volume4d(uav_id))

    def leases(
        self, uav_id: str, *, token: str | None = None, reconnects: int | None = None
    ) -> Iterator[Lease]:
        """The UAV's leases in the order the server issues them (one per tick), over its socket.

            for lease in client.leases("u1"):
                fly_to(lease.target)

        On a lost connection it reconnects with backoff, giving up with ``TransportError`` once it
        has had no lease for ``give_up`` seconds, or after ``reconnects`` failed attempts in a row
        (None: no count). Auth refusals are not retried: close code 4401 raises AuthError, 4403
        Forbidden, 4404 NotFound, 4410 Gone.
        """
        url, headers = self._ws_url(uav_id), self._headers(token)
        policy, tries, last = self._retry.counting(reconnects), None, None
        while True:
            try:
                ws = ws_connect_sync(
                    url, additional_headers=headers, open_timeout=self.timeout, compression=None,
                    user_agent_header=USER_AGENT,
                )  # fmt: skip
            except (OSError, TimeoutError, InvalidHandshake) as exc:
                _raise_if_refused(exc)
                cause: BaseException = exc
            else:
                with ws:
                    try:
                        while True:
                            lease = _message(ws.recv())
                            if isinstance(lease, Lease) and lease != last:
                                tries, last = None, lease
                                yield lease
                    except ConnectionClosed as exc:
                        _raise_if_refused(exc)
                        cause = exc
            tries = tries or policy.tries()
            wait = tries.next_wait()
            if wait is None:
                raise _socket_lost(f"lease socket of {uav_id}", tries, cause) from cause
            time.sleep(wait)

    # pedestrians
    def post_pedestrians(
        self, pedestrians: Iterable[Pedestrian | Mapping[str, Any]], *, ttl: float = 5.0
    ) -> PedestriansAccepted:
        """Post a batch of pedestrians (feed or admin token); each lives ``ttl`` seconds unless
        reported again."""
        return self._send(_Calls.post_pedestrians(pedestrians, ttl))

    def list_pedestrians(self) -> list[Human]:
        return self._send(_Calls.list_pedestrians())

    # airspace
    def airspace(self) -> Airspace:
        """Snapshot of the airspace: every UAV with its lease, the pedestrians, the metrics."""
        return self._send(_Calls.airspace())

    def map(self) -> MapView:
        """The static map: world box, cell edge, geodetic origin, buildings."""
        return self._send(_Calls.map())

    def metrics(self) -> Metrics:
        return self._send(_Calls.metrics())

    def metrics_history(self) -> MetricsHistory:
        return self._send(_Calls.metrics_history())

    def lease_log(self, count: int = 10) -> list[LeaseLogEntry]:
        """The newest ``count`` (≤ 100) ticks of the append-only lease log, oldest first."""
        return self._send(_Calls.lease_log(count))

    # tokens
    def create_token(self, scope: str, *, uav_id: str | None = None, name: str = "") -> TokenCreated:
        """Create a token (admin): scope ``uav`` (with ``uav_id``), ``feed``, ``operator`` or ``admin``."""
        return self._send(_Calls.create_token(scope, uav_id, name))

    def list_tokens(self) -> list[Token]:
        return self._send(_Calls.list_tokens())

    def revoke_token(self, token_id: str) -> None:
        """Revoke a token; sockets opened with it close with 4401."""
        self._send(_Calls.revoke_token(token_id))

    # constraints (restricted volumes) and the audit log
    def create_constraint(
        self,
        constraint_id: str,
        *,
        box: BoxLike | None = None,
        polygon: Iterable[Sequence[float] | LatLon | GeoPoint] | None = None,
        altitude: Sequence[float] | None = None,
        start: When | None = None,
        end: When | None = None,
        reason: str,
    ) -> Constraint:
        """Close a volume of the airspace (operator or admin token): an ENU ``box`` ``(min, max)``,
        or a WGS84 ``polygon`` of ``(lat°, lon°)`` with its ``altitude`` band ``(lower, upper)``
        (metres above the ellipsoid). From ``start`` (None: now) to ``end`` (None: until deleted).

            c = client.create_constraint("crane-1", box=((10, 0, 0), (30, 20, 60)),
                                         reason="crane lift on Aleksanterinkatu")
            c.cells, c.active, c.geo.outline   # the cells it closes, whether it holds now, WGS84

        Conflict (409) when the id is taken; ValidationFailed (422) naming the field for a bad
        volume or time (``e.fields``); ValueError before sending for neither or both of box and
        polygon, a polygon without altitude, or a naive datetime. Never resent once it may have
        reached the server (a second copy would be refused as a duplicate)."""
        return self._send(_Calls.create_constraint(constraint_id, box, polygon, altitude, start, end, reason))

    def constraints(self) -> list[Constraint]:
        """The active and future constraints (any token; expired ones drop out).

        active = [c.id for c in client.constraints() if c.active]"""
        return self._send(_Calls.constraints())

    def constraint(self, constraint_id: str) -> Constraint:
        """One constraint (any token); NotFound for an unknown id.

        client.constraint("crane-1").reason"""
        return self._send(_Calls.constraint(constraint_id))

    def delete_constraint(self, constraint_id: str) -> Constraint | None:
        """Reopen the volume (operator or admin): the constraint as it was; NotFound for an
        unknown id. None if a retried request found it gone (the first attempt deleted it).

        client.delete_constraint("crane-1")"""
        return self._send(_Calls.delete_constraint(constraint_id))

    def constraint_volume4d(self, constraint_id: str) -> list[ConstraintVolume4D]:
        """The constraint as ASTM F3548 Volume4Ds (its reference shape, WGS84; without an end, the
        server gives a horizon that moves on); NotFound for an unknown id or a map without a
        geodetic origin.

        v = client.constraint_volume4d("crane-1")[0]; v.volume.outline_polygon.vertices"""
        return self._send(_Calls.constraint_volume4d(constraint_id))

    def audit(self, count: int = 100) -> list[AuditEntry]:
        """The newest ``count`` (1..1000) entries of the audit log, newest first (operator or admin).

        for e in client.audit(10): print(e.at, e.by, e.action, e.target)"""
        return self._send(_Calls.audit(count))

    # operators' controls: commands, priority, emergencies
    def command(
        self,
        command: str,
        *,
        uavs: Iterable[str] | None = None,
        box: BoxLike | None = None,
        all: bool = False,
        reason: str = "",
    ) -> CommandDone:
        """An operator's command (operator or admin token): ``hold`` (leases keep each UAV where it
        is: state ``held``), ``land`` (straight down to the ground or the roof below: ``landing``,
        then ``landed``) or ``resume`` (back to its mission), for the UAVs listed in ``uavs``,
        every UAV whose position lies in ``box`` (ENU metres: a zone), or ``all``: exactly one of
        the three (ValueError before sending otherwise). Returns the UAVs it now applies to.

            client.command("hold", box=((-50, -50, 0), (50, 50, 120)), reason="police helicopter")
            client.command("land", uavs=["u1", "u2"]); client.command("resume", all=True)

        Forbidden (403) for a UAV's or feed token; NotFound (404) for an unknown listed id
        (nothing changed); ValidationFailed (422) for an unknown command. Every command is in the
        audit log (``command.hold``, ...) with the token that gave it."""
        return self._send(_Calls.command(command, uavs, box, all, reason))

    def set_priority(self, uav_id: str, priority: int) -> Uav:
        """Set the UAV's right of way (operator or admin token): an ASTM F3548 priority, 0–1000,
        higher wins (a UAV is never pushed aside by one of lower priority). ValidationFailed (422)
        outside 0–1000, Forbidden for a UAV's own token, NotFound for an unknown UAV.

            client.set_priority("u1", 7).priority   # 7"""
        return self._send(_Calls.set_priority(uav_id, priority))

    def declare_emergency(self, uav_id: str, reason: str) -> Uav:
        """Declare the UAV's emergency (its own token, an operator's or admin): it is planned
        first, ahead of every priority, and its way ahead is cleared. ``reason`` (1–500 chars)
        goes to the audit log. Forbidden for another UAV's token.

            client.declare_emergency("u1", "low battery").emergency   # True"""
        return self._send(_Calls.declare_emergency(uav_id, reason))

    def end_emergency(self, uav_id: str) -> Uav:
        """End the UAV's emergency (its own token, an operator's or admin).

        client.end_emergency("u1").emergency   # False"""
        return self._send(_Calls.end_emergency(uav_id))

    # health
    def healthz(self) -> Health:
        return self._send(_Calls.healthz())

    def readyz(self) -> Readiness:
        """Whether the server ticks (``ready`` False on its 503, which is not retried)."""
        return self._send(_Calls.readyz())

    def prometheus(self) -> str:
        """The Prometheus exposition text of ``GET /metrics``."""
        return self._send(_Calls.prometheus())


class AsyncPharosClient(_Base):
    """Asynchronous client of a Pharos server: the REST resources, and UAV sockets that both send
    telemetry and receive leases.

        async with AsyncPharosClient("http://127.0.0.1:8000", token) as client:
            lease = await client.lease("u1")

    Same arguments and retry rules as ``PharosClient``.
    """

    def __init__(
        self,
        base_url: str,
        token: str | None = None,
        *,
        timeout: float = 5.0,
        retries: int | None = None,
        backoff: float = 0.2,
        give_up: float | None = GIVE_UP,
        transport: httpx.AsyncBaseTransport | None = None,
    ):
        super().__init__(base_url, token, timeout, retries, backoff, give_up)
        self._transport = transport
        self._http = httpx.AsyncClient(
            base_url=self.base_url, headers=self._headers(), timeout=timeout, transport=transport
        )

    def with_token(self, token: str | None) -> AsyncPharosClient:
        """A new client for the same server and settings, with another token."""
        return AsyncPharosClient(self.base_url, token, **self._settings(), transport=self._transport)

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncPharosClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def _send(self, call: _Call) -> Any:
        tries = self._retry.tries()
        while True:
            try:
                response = await self._http.request(
                    call.method, call.path, json=call.json, params=call.params
                )
            except httpx.TransportError as exc:
                wait = tries.after_error(call, exc)
            else:
                wait = tries.after_status(call, response)
                if wait is None:
                    return _result(call, tries.attempt, response)
            await asyncio.sleep(wait)

    # UAVs (see PharosClient for each method's documentation)
    async def register_uav(
        self,
        uav_id: str,
        *,
        position: Place | None = None,
        destination: Place | None = None,
        priority: int | None = None,
    ) -> Registration:
        return await self._send(_Calls.register_uav(uav_id, position, destination, priority))

    async def deregister_uav(self, uav_id: str) -> None:
        await self._send(_Calls.deregister_uav(uav_id))

    async def list_uavs(self) -> list[Uav]:
        return await self._send(_Calls.list_uavs())

    async def get_uav(self, uav_id: str) -> Uav:
        return await self._send(_Calls.get_uav(uav_id))

    async def send_telemetry(
        self,
        uav_id: str,
        position: Place,
        *,
        velocity: Sequence[float] = (0.0, 0.0, 0.0),
        t: float | None = None,
        lease_version: int | None = None,
    ) -> None:
        await self._send(_Calls.send_telemetry(uav_id, position, velocity, t, lease_version))

    async def set_destination(self, uav_id: str, destination: Place) -> Uav:
        return await self._send(_Calls.set_destination(uav_id, destination))

    async def clear_destination(self, uav_id: str) -> Uav:
        return await self._send(_Calls.clear_destination(uav_id))

    async def lease(self, uav_id: str) -> Lease:
        return await self._send(_Calls.lease(uav_id))

    async def lease_volume4d(self, uav_id: str) -> Volume4D:
        return await self._send(_Calls.lease_volume4d(uav_id))

    def uav_socket(
        self, uav_id: str, *, token: str | None = None, reconnects: int | None = None
    ) -> UavSocket:
        """A UAV's socket: send telemetry, receive leases; reconnects on its own (see UavSocket).

        ``token`` defaults to this client's (a UAV's own token, or admin)."""
        return UavSocket(
            self._ws_url(uav_id), self._headers(token), open_timeout=self.timeout,
            retry=self._retry.counting(reconnects),
        )  # fmt: skip

    async def leases(
        self, uav_id: str, *, token: str | None = None, reconnects: int | None = None
    ) -> AsyncIterator[Lease]:
        """The UAV's leases in order, reconnecting like ``PharosClient.leases``.

        async for lease in client.leases("u1"):
            fly_to(lease.target)
        """
        async with self.uav_socket(uav_id, token=token, reconnects=reconnects) as socket:
            while True:
                yield await socket.next_lease()

    # pedestrians
    async def post_pedestrians(
        self, pedestrians: Iterable[Pedestrian | Mapping[str, Any]], *, ttl: float = 5.0
    ) -> PedestriansAccepted:
        return await self._send(_Calls.post_pedestrians(pedestrians, ttl))

    async def list_pedestrians(self) -> list[Human]:
        return await self._send(_Calls.list_pedestrians())

    # airspace
    async def airspace(self) -> Airspace:
        return await self._send(_Calls.airspace())

    async def map(self) -> MapView:
        return await self._send(_Calls.map())

    async def metrics(self) -> Metrics:
        return await self._send(_Calls.metrics())

    async def metrics_history(self) -> MetricsHistory:
        return await self._send(_Calls.metrics_history())

    async def lease_log(self, count: int = 10) -> list[LeaseLogEntry]:
        return await self._send(_Calls.lease_log(count))

    # tokens
    async def create_token(self, scope: str, *, uav_id: str | None = None, name: str = "") -> TokenCreated:
        return await self._send(_Calls.create_token(scope, uav_id, name))

    async def list_tokens(self) -> list[Token]:
        return await self._send(_Calls.list_tokens())

    async def revoke_token(self, token_id: str) -> None:
        await self._send(_Calls.revoke_token(token_id))

    # constraints and the audit log (see PharosClient for each method's documentation)
    async def create_constraint(
        self,
        constraint_id: str,
        *,
        box: BoxLike | None = None,
        polygon: Iterable[Sequence[float] | LatLon | GeoPoint] | None = None,
        altitude: Sequence[float] | None = None,
        start: When | None = None,
        end: When | None = None,
        reason: str,
    ) -> Constraint:
        """Close a volume (operator or admin), like ``PharosClient.create_constraint``.

        c = await client.create_constraint("crane-1", box=((10, 0, 0), (30, 20, 60)), reason="crane")
        """
        return await self._send(
            _Calls.create_constraint(constraint_id, box, polygon, altitude, start, end, reason)
        )

    async def constraints(self) -> list[Constraint]:
        """The active and future constraints: ``[c.id for c in await client.constraints()]``."""
        return await self._send(_Calls.constraints())

    async def constraint(self, constraint_id: str) -> Constraint:
        return await self._send(_Calls.constraint(constraint_id))

    async def delete_constraint(self, constraint_id: str) -> Constraint | None:
        return await self._send(_Calls.delete_constraint(constraint_id))

    async def constraint_volume4d(self, constraint_id: str) -> list[ConstraintVolume4D]:
        return await self._send(_Calls.constraint_volume4d(constraint_id))

    async def audit(self, count: int = 100) -> list[AuditEntry]:
        """The newest audit entries, newest first: ``(await client.audit(10))[0].action``."""
        return await self._send(_Calls.audit(count))

    # operators' controls (see PharosClient for each method's documentation)
    async def command(
        self,
        command: str,
        *,
        uavs: Iterable[str] | None = None,
        box: BoxLike | None = None,
        all: bool = False,
        reason: str = "",
    ) -> CommandDone:
        """Hold, land or resume UAVs (operator or admin), like ``PharosClient.command``.

        done = await client.command("land", uavs=["u1"], reason="battery"); done.uavs
        """
        return await self._send(_Calls.command(command, uavs, box, all, reason))

    async def set_priority(self, uav_id: str, priority: int) -> Uav:
        """``(await client.set_priority("u1", 7)).priority``"""
        return await self._send(_Calls.set_priority(uav_id, priority))

    async def declare_emergency(self, uav_id: str, reason: str) -> Uav:
        """``await client.declare_emergency("u1", "low battery")`` (own, operator or admin token)"""
        return await self._send(_Calls.declare_emergency(uav_id, reason))

    async def end_emergency(self, uav_id: str) -> Uav:
        """``await client.end_emergency("u1")``"""
        return await self._send(_Calls.end_emergency(uav_id))

    # health
    async def healthz(self) -> Health:
        return await self._send(_Calls.healthz())

    async def readyz(self) -> Readiness:
        return await self._send(_Calls.readyz())

    async def prometheus(self) -> str:
        return await self._send(_Calls.prometheus())


# --- sockets -------------------------------------------------------------------------------------


def _refusal(exc: BaseException) -> APIError | None:
    """The API error behind a socket failure, if it is one (4xxx close code, 4xx handshake)."""
    if isinstance(exc, ConnectionClosed) and exc.rcvd is not None and 4000 <= exc.rcvd.code < 5000:
        return api_error(exc.rcvd.code - 4000, exc.rcvd.reason or f"socket closed with {exc.rcvd.code}")
    if isinstance(exc, InvalidStatus) and 400 <= exc.response.status_code < 500:
        r = exc.response
        return api_error_from_body(r.status_code, r.body or b"", r.reason_phrase)
    return None


def _socket_lost(what: str, tries: _Tries, cause: BaseException) -> TransportError:
    return TransportError(
        f"{what}: no connection after {tries.attempt} attempts in {tries.elapsed():.1f} s: "
        f"{type(cause).__name__}: {cause}",
        attempts=tries.attempt,
    )


def _raise_if_refused(exc: BaseException) -> None:
    if (refused := _refusal(exc)) is not None:
        raise refused from exc


def _message(text: str | bytes) -> Lease | APIError | None:
    """A socket message: a lease, a refused report (as its APIError), or None (anything else)."""
    doc = json.loads(text)
    kind = doc.get("type") if isinstance(doc, dict) else None
    if kind == "lease":
        return Lease.model_validate(doc)
    if kind == "error":
        detail = [
            FieldError(str(d.get("field", "")), str(d.get("message", ""))) for d in doc.get("detail", [])
        ]
        status = int(doc.get("status", 422))
        return api_error(status, "telemetry refused: " + ", ".join(d.message for d in detail), detail)
    return None


class UavSocket:
    """One UAV's socket session: send telemetry, receive its leases (one per tick).

        async with client.uav_socket("u1", token=uav_token) as s:
            await s.send_telemetry((0.0, 0.0, 30.5)); lease = await s.next_lease()

    A background reader queues the leases in order (``latest`` is the newest; a UAV should act
    on the newest, and ``pending`` tells how many are queued behind the one in hand). Past
    ``backlog`` unread leases the oldest are dropped and counted in ``skipped``. When the
    connection drops it reconnects with backoff, and the lease the server repeats on a new
    connection is not returned twice (``reconnections`` counts the new connections: a client
    that keeps any estimate of the server's timing starts it afresh). Once it has had no
    connection for the client's ``give_up`` seconds, or after ``reconnects`` failed attempts in
    a row, the session fails with ``TransportError``. Close codes 4401/4403/4404/4410 end it with
    AuthError, Forbidden, NotFound or Gone, raised by the next ``next_lease`` or
    ``send_telemetry``.
    """

    def __init__(
        self,
        url: str,
        headers: dict[str, str],
        *,
        open_timeout: float,
        retry: _Retry,
        backlog: int = 16,
    ):
        self._url, self._headers = url, headers
        self._open_timeout, self._retry = open_timeout, retry
        self._ws: ClientConnection | None = None
        self._open = asyncio.Event()  # set while connected
        self._wake = asyncio.Event()  # set on a new lease, a refused report, or the end
        self._latest: Lease | None = None
        self._queue: deque[Lease] = deque()
        self._backlog = backlog
        self._refused: deque[APIError] = deque()
        self._failed: PharosError | None = None
        self._reader: asyncio.Task | None = None
        self.reconnections = 0
        """Times the session connected again after losing its connection."""
        self.skipped = 0
        """Leases dropped unread because more than ``backlog`` were waiting."""

    async def __aenter__(self) -> UavSocket:
        self._reader = asyncio.create_task(self._run(), name=f"pharos-socket {self._url}")
        await self._until_open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        if self._reader is not None:
            self._reader.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._reader
        if self._ws is not None:
            with contextlib.suppress(Exception):
                await self._ws.close()
        if self._failed is None:
            self._failed = PharosError("the socket session is closed")
        self._wake.set()

    @property
    def latest(self) -> Lease | None:
        """The newest lease received (it may have expired: check ``valid_until``)."""
        return self._latest

    @property
    def failure(self) -> PharosError | None:
        """Why the session ended (None while it is live)."""
        return self._failed

    @property
    def pending(self) -> int:
        """Leases received and not yet returned by ``next_lease``."""
        return len(self._queue)

    async def next_lease(self, timeout: float | None = None) -> Lease:
        """The next lease in the order the server issued them, waiting for one (``TimeoutError``
        after ``timeout`` seconds). A report the server refused is raised here first
        (ValidationFailed, Conflict, ...; the session goes on)."""
        async with asyncio.timeout(timeout):
            while True:
                if self._refused:
                    raise self._refused.popleft()
                if self._queue:
                    return self._queue.popleft()
                if self._failed is not None:
                    raise self._failed
                self._wake.clear()
                await self._wake.wait()

    async def send_telemetry(
        self,
        position: Place,
        *,
        velocity: Sequence[float] = (0.0, 0.0, 0.0),
        t: float | None = None,
        lease_version: int | None = None,
    ) -> None:
        """Report a position and velocity (``t`` stamped now if not given) and the newest lease
        received (``lease_version``, recommended). While the connection is down this waits for
        the reconnect and sends then; the server's verdict on a bad report comes back through
        ``next_lease``."""
        text = json.dumps(_telemetry(position, velocity, t, lease_version))
        while True:
            ws = await self._until_open()
            try:
                await ws.send(text)
                return
            except ConnectionClosed:
                if self._ws is ws:
                    self._open.clear()  # the reader sees it too and reconnects
                await asyncio.sleep(0)

    async def _until_open(self) -> ClientConnection:
        while True:
            if self._failed is not None:
                raise self._failed
            if self._open.is_set() and self._ws is not None:
                return self._ws
            waiter = asyncio.create_task(self._open.wait())
            try:
                await asyncio.wait({waiter, self._reader}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                waiter.cancel()

    async def _run(self) -> None:
        try:
            await self._serve()
        except Exception as exc:  # a malformed message: the protocol is broken, say so
            error = PharosError(f"{self._url}: the socket reader failed: {type(exc).__name__}: {exc}")
            error.__cause__ = exc
            self._finish(error)

    async def _serve(self) -> None:
        tries: _Tries | None = None  # since the connection was lost
        connected_before = False
        while True:
            try:
                ws = await ws_connect(
                    self._url, additional_headers=self._headers, open_timeout=self._open_timeout,
                    compression=None, user_agent_header=USER_AGENT, max_queue=None,
                )  # fmt: skip
            except (OSError, TimeoutError, InvalidHandshake) as exc:
                cause: BaseException = exc
                if self._stop_on(exc):
                    return
            else:
                self._ws = ws
                self._open.set()
                if connected_before:
                    self.reconnections += 1
                connected_before = True
                try:
                    while True:
                        msg = _message(await ws.recv())
                        if isinstance(msg, Lease):
                            tries = None
                            if msg != self._latest:  # (a new connection starts with the current one)
                                self._latest = msg
                                self._queue.append(msg)
                                if len(self._queue) > self._backlog:
                                    self._queue.popleft()
                                    self.skipped += 1
                                self._wake.set()
                        elif isinstance(msg, APIError):
                            self._refused.append(msg)
                            self._wake.set()
                except ConnectionClosed as exc:
                    cause = exc
                    if self._stop_on(exc):
                        return
                finally:
                    self._open.clear()
            tries = tries or self._retry.tries()
            wait = tries.next_wait()
            if wait is None:
                error = _socket_lost(self._url, tries, cause)
                error.__cause__ = cause
                self._finish(error)
                return
            await asyncio.sleep(wait)

    def _stop_on(self, exc: BaseException) -> bool:
        refused = _refusal(exc)
        if refused is not None:
            refused.__cause__ = exc
            self._finish(refused)
        return refused is not None

    def _finish(self, error: PharosError) -> None:
        self._failed = error
        self._open.clear()
        self._wake.set()
