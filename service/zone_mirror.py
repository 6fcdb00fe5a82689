"""What a zoned airspace's instance keeps of the whole airspace: the tokens every instance
shares (``SharedTokens``) and what it hears of every instance's UAVs (``Mirror``), for
``service.zoned.ZonedService``."""

from __future__ import annotations

import json
import time
from typing import Any

import numpy as np
from redis.exceptions import RedisClusterException, RedisError

from airspace.leases import Tiling

from .auth import Principal, Tokens, token_hash
from .constraints import ConstraintBook
from .engine import COMMAND_LABELS, UAV_COLUMNS
from .store.base import StoreError

#: a UAV row is dropped once the instance that reported it has ticked this many more times
#: without it (it left, or was handed to another instance, which reports it from then on); the
#: rows of an instance that stopped reporting stay: their zone has no owner, its UAVs hold
ROW_TICKS = 10
#: an instance is counted live while its last rows are at most this old (s)
LIVE_S = 2.0
#: how long a token unknown to the store is not looked up again (s)
UNKNOWN_TOKEN_S = 1.0

_COL = {name: i for i, name in enumerate(UAV_COLUMNS)}


class SharedTokens(Tokens):
    """The token registry of a zoned airspace: every record in the store's ``<prefix>tokens``
    hash (by the token's hash), so a token made by one instance opens every other. A token not
    known here yet is looked up there once (a miss is remembered for ``UNKNOWN_TOKEN_S``);
    revocations reach every instance on the control channel at once."""

    def __init__(self, bootstrap_admin: str | None, client, prefix: str, control: str) -> None:
        super().__init__(bootstrap_admin)
        self.client, self.key, self.control = client, prefix + "tokens", control
        self._unknown: dict[str, float] = {}

    def replace(self, records: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """The store's records, in place of those known here; returns those no longer there
        (revoked while this instance did not hear it)."""
        kept = {r["hash"] for r in records}
        gone = [r for h, r in list(self._by_hash.items()) if h not in kept]
        for rec in gone:
            self.forget_hash(rec["hash"])
        self.load({r["id"]: r for r in records})
        return gone

    def put(self, rec: dict[str, Any]) -> None:
        self.client.hset(self.key, rec["hash"], json.dumps(rec))

    def stored(self) -> list[dict[str, Any]]:
        """Every token's record, those made by other instances too."""
        return [json.loads(t) for t in self.client.hvals(self.key)]

    def drop(self, rec: dict[str, Any]) -> None:
        """Revoke a token here, in the store and on every other instance (each closes the
        sockets opened with it)."""
        self.forget_hash(rec["hash"])
        self.client.hdel(self.key, rec["hash"])
        self.client.publish(self.control, json.dumps({"type": "revoked", "hash": rec["hash"]}))

    def forget_hash(self, h: str) -> dict[str, Any] | None:
        rec = self._by_hash.pop(h, None)
        if rec is not None:
            self._by_id.pop(rec["id"], None)
        return rec

    def authenticate(self, token: str) -> Principal | None:
        who = super().authenticate(token)
        if who is not None:
            return who
        h, now = token_hash(token), time.monotonic()
        if self._unknown.get(h, 0.0) > now:
            return None
        try:
            text = self.client.hget(self.key, h)
        except (RedisError, RedisClusterException) as exc:  # (503: it may well be a good token)
            raise StoreError(f"looking the token up: {exc}") from exc
        if text is None:
            if len(self._unknown) > 10_000:
                self._unknown = {k: t for k, t in self._unknown.items() if t > now}
            self._unknown[h] = now + UNKNOWN_TOKEN_S
            return None
        rec = json.loads(text)
        self.load({rec["id"]: rec})
        return super().authenticate(token)


class Mirror:
    """The whole airspace as this instance hears it: each UAV's newest lease (``<prefix>leases``)
    and operator row (``<prefix>airspace``), each instance's last report, each zone's owner.
    Read by the operator stream as it reads an engine (``slot_of``, ``uav_columns``)."""

    def __init__(self, tiling: Tiling) -> None:
        self.tiling = tiling
        self.tick = 0
        #: the constraints every instance closes (the operator stream's), and the tick they last
        #: changed (a diff after it carries the list)
        self.constraint_book: ConstraintBook | None = None
        self.constraints_tick = 0
        #: the pedestrians every feed posted, through any instance: "feed/id" → (x, y, vx, vy, expires)
        self.humans: dict[str, tuple[float, float, float, float, float]] = {}
        #: uav → its newest lease (dict) and the zone that holds it (by the lease's target)
        self.leases: dict[str, dict] = {}
        self.zone_of: dict[str, str] = {}
        #: uav → (tick, instance, row, state, kind, time of the row)
        self.rows: dict[str, tuple[int, str, list, str, str, float]] = {}
        #: instance → (tick, unix time heard, zones, its metrics)
        self.instances: dict[str, tuple[int, float, list[str], dict]] = {}
        #: zone → instance holding it (None: nobody), read every ``OWNERS_EVERY_S``
        self.owners: dict[str, str | None] = {}
        self._order: list[str] = []

    def heard_leases(self, leases: list[dict]) -> list[dict]:
        """A tick's leases from one instance: those newer than what is known, which it returns."""
        fresh = []
        for lease in leases:
            uav = lease["uav_id"]
            held = self.leases.get(uav)
            if held is not None and held["tick"] > lease["tick"]:
                continue  # (an instance late with a tick another has sent a newer lease since)
            self.leases[uav] = lease
            far = self.tiling.world.cell_index(np.asarray(lease["target"], dtype=np.float64))
            self.zone_of[uav] = self.tiling.name(int(self.tiling.zone_of_cells(far)))
            self.tick = max(self.tick, int(lease["tick"]))
            fresh.append(lease)
        return fresh

    def heard_rows(self, m: dict) -> None:
        instance, tick, at = m["instance"], int(m["tick"]), float(m["time"])
        for uav, row, state, kind in zip(m["ids"], m["rows"], m["state"], m["kind"], strict=True):
            held = self.rows.get(uav)
            if held is None or held[0] <= tick:
                self.rows[uav] = (tick, instance, row, state, kind, at)
        gone = [u for u, r in self.rows.items() if r[1] == instance and r[0] <= tick - ROW_TICKS]
        for uav in gone:
            self.drop(uav)
        self.instances[instance] = (tick, time.time(), list(m["zones"]), m.get("metrics", {}))
        self.tick = max(self.tick, tick)

    def drop(self, uav: str) -> None:
        self.rows.pop(uav, None)
        self.leases.pop(uav, None)
        self.zone_of.pop(uav, None)

    def heard_pedestrians(self, feed: str, rows: list, ttl: float, at: float) -> None:
        for pid, x, y, vx, vy in rows:
            self.humans[f"{feed}/{pid}"] = (x, y, vx, vy, at + ttl)

    def expire_humans(self, now: float) -> None:
        for key in [k for k, h in self.humans.items() if h[4] <= now]:
            del self.humans[key]

    def live(self, now: float) -> dict[str, tuple[int, float, list[str], dict]]:
        return {k: v for k, v in self.instances.items() if now - v[1] <= LIVE_S}

    def unowned(self) -> list[str]:
        """Zones nobody holds now (the instance that held them let go, or its key lapsed)."""
        return sorted(z for z, who in self.owners.items() if who is None)

    def silent(self, now: float, after: float) -> dict[str, str]:
        """Zones whose owner has published nothing for ``after`` seconds (it may have died: its
        key lapses a TTL after its last commit), with that owner."""
        heard = {name: v[1] for name, v in self.instances.items()}
        return {z: who for z, who in sorted(self.owners.items())
                if who is not None and now - heard.get(who, 0.0) > after}  # fmt: skip

    # --- what the operator stream reads -------------------------------------------------------

    @property
    def slot_of(self) -> dict[str, int]:
        self._order = list(self.rows)
        return {u: i for i, u in enumerate(self._order)}

    def uav_columns(self, slots: np.ndarray, now: float) -> tuple[np.ndarray, list[str], list[str]]:
        picked = [self.rows[self._order[i]] for i in slots.tolist()]
        m = np.array([[np.nan if v is None else v for v in r[2]] for r in picked], dtype=np.float64)
        m = m.reshape(len(picked), len(UAV_COLUMNS))
        if len(picked):  # (the ages as of now: the rows were made when their tick ran)
            m[:, _COL["telemetry_age"]] += np.round([now - r[5] for r in picked], 2)
        return m, [r[3] for r in picked], [r[4] for r in picked]

    def uav_view(self, uav: str, record: dict, now: float) -> dict:
        """``UavView`` of one UAV from its row, its lease and its registry record."""
        r = self.rows.get(uav)
        row = r[2] if r is not None else [None] * len(UAV_COLUMNS)

        def vec(name: str) -> list[float] | None:
            i = _COL[name]
            return None if row[i] is None else [float(v) for v in row[i : i + 3]]

        lease = self.leases.get(uav)
        age = row[_COL["telemetry_age"]]
        return {
            "id": uav,
            "state": r[3] if r is not None else "pending",
            "position": vec("x"),
            "velocity": vec("vx"),
            "destination": vec("dest_x") if r is not None else record.get("destination"),
            "telemetry_age": None if age is None or row[0] is None else round(age + now - r[5], 3),
            "lease": None if lease is None else {k: v for k, v in lease.items() if k != "type"},
            "violations": int(row[_COL["violations"]] or 0),
            "priority": int(record.get("priority", 0)),
            "emergency": bool(record.get("emergency", False)),
            "command": COMMAND_LABELS[record.get("command", 0)],
        }
