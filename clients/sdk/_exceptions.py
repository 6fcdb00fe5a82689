"""Every error the SDK raises, in one hierarchy: catch ``PharosError`` for all of them.

PharosError
├── TransportError          the server could not be reached (after the retries)
└── APIError                the server answered with an error (status, error, detail)
    ├── AuthError           401: missing, unknown or revoked token (socket close 4401)
    ├── Forbidden           403: wrong scope, or another UAV's token (4403)
    ├── NotFound            404: unknown UAV, token or lease (4404)
    │   └── Gone            410: the UAV was deregistered while its socket was open (4410)
    ├── Conflict            409: already registered, out-of-order telemetry, no geodetic origin
    ├── PayloadTooLarge     413
    ├── ValidationFailed    422: ``fields`` names the inputs that were wrong
    └── ServerError         5xx
"""

from __future__ import annotations

import json
from dataclasses import dataclass


class PharosError(Exception):
    """Base of every error the SDK raises."""


class TransportError(PharosError):
    """No answer from the server: connection refused or reset, a timeout, a broken socket, after
    ``attempts`` tries (the last cause is chained as ``__cause__``)."""

    def __init__(self, message: str, *, attempts: int = 1):
        super().__init__(message)
        self.attempts = attempts


@dataclass(frozen=True)
class FieldError:
    """One wrong input: its dotted path in the request (``"position.0"``) and what is wrong."""

    field: str
    message: str


class APIError(PharosError):
    """The server refused the request: HTTP ``status``, its one-line ``error`` and the ``detail``
    list of wrong fields (possibly empty).

        try: client.send_telemetry("u1", (0.0, 0.0, 900.0))
        except ValidationFailed as e: print(e.fields)   # ['position']
    """

    status = 0

    def __init__(self, status: int, error: str, detail: list[FieldError] | None = None):
        self.status = status
        self.error = error
        self.detail = list(detail or [])
        # (the server's error is often the one field's message: name the field, once)
        parts = [f"{d.field}: {d.message}" for d in self.detail]
        if len(self.detail) == 1 and self.detail[0].message == error:
            super().__init__(f"{status}: {parts[0]}")
        else:
            super().__init__(f"{status}: {error}" + "".join(f"; {p}" for p in parts))

    @property
    def fields(self) -> list[str]:
        """The inputs the server named as wrong, e.g. ``["position.0"]``."""
        return [d.field for d in self.detail]


class AuthError(APIError):
    """401: no token, or an unknown or revoked one."""


class Forbidden(APIError):
    """403: the token's scope does not allow this, or it belongs to another UAV."""


class NotFound(APIError):
    """404: unknown UAV or token, or a UAV without a lease yet."""


class Gone(NotFound):
    """The UAV was deregistered (its socket closed with 4410)."""


class Conflict(APIError):
    """409: e.g. the id is already registered, or telemetry older than the last accepted report."""


class PayloadTooLarge(APIError):
    """413: the request body is larger than the server accepts."""


class ValidationFailed(APIError):
    """422: invalid input; ``fields`` lists the offending inputs."""


class ServerError(APIError):
    """5xx: the server (or a proxy in front of it) failed."""


def server_unavailable(e: BaseException) -> bool:
    """Whether ``e`` says that the server is away, not that it refused: no answer
    (``TransportError``), or 502/503/504 (a restart, a store outage) after the retries.

        except PharosError as e:
            if not server_unavailable(e): raise
    """
    return isinstance(e, TransportError) or (isinstance(e, ServerError) and e.status in (502, 503, 504))


_BY_STATUS: dict[int, type[APIError]] = {
    401: AuthError,
    403: Forbidden,
    404: NotFound,
    409: Conflict,
    410: Gone,
    413: PayloadTooLarge,
    422: ValidationFailed,
}


def api_error(status: int, error: str, detail: list[FieldError] | None = None) -> APIError:
    """The exception for an HTTP status (or a socket close code 4000 + status)."""
    cls = _BY_STATUS.get(status) or (ServerError if status >= 500 else APIError)
    return cls(status, error, detail)


def api_error_from_body(status: int, body: bytes, reason: str = "") -> APIError:
    """Parse the server's ``{"error", "detail": [{"field", "message"}]}`` (or whatever a proxy sent)."""
    try:
        doc = json.loads(body)
    except ValueError:
        doc = None
    if isinstance(doc, dict) and isinstance(doc.get("error"), str):
        items = doc.get("detail") if isinstance(doc.get("detail"), list) else []
        detail = [
            FieldError(str(d.get("field", "")), str(d.get("message", "")))
            for d in items
            if isinstance(d, dict)
        ]
        return api_error(status, doc["error"], detail)
    text = body.decode("utf-8", "replace").strip()[:200]
    return api_error(status, text or reason or f"HTTP {status}")
