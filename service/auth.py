"""Bearer tokens with scopes. Only SHA-256 hashes of tokens are kept (in memory and in the store);
a token is shown once, when it is created, and never logged.

Scopes: ``uav`` (bound to one UAV: write its telemetry and destination, read its lease),
``feed`` (post pedestrians), ``operator`` (read everything), ``admin`` (everything, incl. UAVs and
tokens).
"""

from __future__ import annotations

import hashlib
import secrets
import time
from dataclasses import dataclass
from typing import Any

TOKEN_PREFIX = "pharos_"


@dataclass(frozen=True)
class Principal:
    scope: str
    uav_id: str | None
    token_id: str

    def can_read(self) -> bool:
        return self.scope in ("operator", "admin")

    def is_uav(self, uav_id: str) -> bool:
        return self.scope == "admin" or (self.scope == "uav" and self.uav_id == uav_id)


ADMIN_BOOTSTRAP = Principal("admin", None, "bootstrap")
INSECURE = Principal("admin", None, "insecure-no-auth")


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8", "surrogatepass")).hexdigest()


def new_token() -> str:
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


class Tokens:
    """The token registry: hash → record (no secret is ever stored)."""

    def __init__(self, bootstrap_admin: str | None = None) -> None:
        self._by_hash: dict[str, dict[str, Any]] = {}
        self._by_id: dict[str, dict[str, Any]] = {}
        self._bootstrap = token_hash(bootstrap_admin) if bootstrap_admin else None

    def load(self, records: dict[str, dict[str, Any]]) -> None:
        for rec in records.values():
            self._by_hash[rec["hash"]] = rec
            self._by_id[rec["id"]] = rec

    def create(self, scope: str, uav_id: str | None = None, name: str = "") -> tuple[str, dict[str, Any]]:
        """A new token and its record (the record is what the store keeps)."""
        token = new_token()
        rec = {
            "id": "tok_" + secrets.token_hex(8),
            "hash": token_hash(token),
            "scope": scope,
            "uav_id": uav_id,
            "name": name,
            "created_at": round(time.time(), 3),
        }
        self._by_hash[rec["hash"]] = rec
        self._by_id[rec["id"]] = rec
        return token, rec

    def revoke(self, token_id: str) -> dict[str, Any] | None:
        rec = self._by_id.pop(token_id, None)
        if rec is not None:
            self._by_hash.pop(rec["hash"], None)
        return rec

    def of_uav(self, uav_id: str) -> list[str]:
        return [r["id"] for r in self._by_id.values() if r["uav_id"] == uav_id]

    def records(self) -> list[dict[str, Any]]:
        return list(self._by_id.values())

    def get(self, token_id: str) -> dict[str, Any] | None:
        return self._by_id.get(token_id)

    def authenticate(self, token: str) -> Principal | None:
        h = token_hash(token)
        if self._bootstrap is not None and secrets.compare_digest(h, self._bootstrap):
            return ADMIN_BOOTSTRAP
        rec = self._by_hash.get(h)
        if rec is None:
            return None
        return Principal(rec["scope"], rec["uav_id"], rec["id"])
