"""``pharos serve --zone-size M``: one of any number of instances sharing a zoned airspace on a
Redis (single or Cluster). Each instance

- ticks its share of the zones (``ZoneNode`` in a thread of its own: fenced commits, failover);
- serves any UAV, whichever zone it is in and whichever instance ticks it: what a UAV sends
  (registration, telemetry, destination, deregistration) goes into the inbox of the zone that
  holds it, and every tick's leases come back to every instance on ``<prefix>leases``, from where
  each instance hands them to the UAV sockets connected to it (``ZonedService``);
- serves operators the whole airspace: each owner publishes its UAVs' rows on
  ``<prefix>airspace`` every tick, and every instance keeps the newest of them (``Mirror``),
  with who owns each zone, so any instance answers ``/v1/airspace``, the metrics, the operator
  stream and the dashboard, and shows a zone nobody ticks.

Tokens and the UAV registry live in the store (``SharedTokens``, ``<prefix>uavs``), so a token
made by one instance opens every other. Pedestrian batches and constraints go to every instance
on channels, and each puts them into its engine at its next tick (``ZoneNode.jobs``); operators'
controls go to each UAV's zone, as its other messages do. docs/protocol.md, "Any instance serves
anyone", has the whole design.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import socket
import threading
import time
from collections import deque
from typing import Any

import numpy as np
from redis.exceptions import RedisClusterException, RedisError

from airspace.geodesy import EnuFrame
from airspace.leases import Tiling
from airspace.policy import load_policy
from airspace.world import World

from . import actions, constraints
from .auth import Principal
from .constraints import ConstraintBook, audit_entry
from .engine import EngineError, in_box
from .operator_stream import OperatorStream
from .schemas import (
    CommandIn,
    ConstraintCreate,
    Destination,
    PedestrianBatch,
    Telemetry,
    TokenCreate,
    UavCreate,
)
from .settings import Settings
from .sockets import Mailbox, Sockets
from .startup import load_world
from .store.base import AUDIT_MAX, StoreError
from .store.zones import RedisZones, _text
from .zone_mirror import Mirror, SharedTokens
from .zone_node import TICK_EPOCH, ZoneNode, agree, airspace_channel, airspace_tick, leases_channel
from .zone_owner import ZoneOwner

log = logging.getLogger("pharos.service")

#: a zone's owner is "silent" once it has published nothing for this many ticks
SILENT_TICKS = 5
#: how often the zones' owners are read (s)
OWNERS_EVERY_S = 0.5
#: UAV messages that wait for the store at most (a store away longer drops the oldest)
OUTBOX_MAX = 100_000
#: how often an instance reads again what the channels tell it (tokens, constraints, the
#: registry, pedestrians), and does at once after it subscribed again: pub/sub delivers a
#: message at most once, and not to a subscriber that was away (s)
RESYNC_S = 30.0
#: how long a REST report waits for the store to take it (s), then 503
REPORT_WAIT_S = 5.0


#: register a UAV: its record under its id unless taken (0) or the airspace is full (-1)
_REGISTER = """
if redis.call('HLEN', KEYS[1]) >= tonumber(ARGV[3]) then return -1 end
return redis.call('HSETNX', KEYS[1], ARGV[1], ARGV[2])
"""
#: change fields of registry records in one step (no instance's stale copy overwrites another's
#: change): ARGV[1] is {uav: {field: value}}; returns the records changed (a UAV gone: left out)
_MERGE = """
local changes, out = cjson.decode(ARGV[1]), {}
for uav, fields in pairs(changes) do
  local text = redis.call('HGET', KEYS[1], uav)
  if text then
    local rec = cjson.decode(text)
    for k, v in pairs(fields) do rec[k] = v end
    text = cjson.encode(rec)
    redis.call('HSET', KEYS[1], uav, text)
    out[#out + 1] = text
  end
end
return out
"""


class ZonedService:
    """The running instance of a zoned airspace (see the module's docstring)."""

    zoned = True

    def __init__(self, settings: Settings, world: World | None = None) -> None:
        if settings.redis_url is None:
            raise SystemExit("--zone-size needs --redis-url: the instances of a zoned airspace share a Redis")
        self.settings = s = settings
        self.world = world if world is not None else load_world(s.map)
        self.frame = EnuFrame(self.world.origin) if self.world.origin is not None else None
        self.tiling = Tiling(self.world, s.zone_size)
        self.instance = s.instance_id or f"{socket.gethostname()}:{s.port}"
        self.prefix = s.redis_prefix
        self.period = s.tick_ms / 1000.0
        ttl = s.zone_ttl_ms
        # the tick thread's store answers within a fraction of the TTL (a store blip must not
        # hold a tick past its zones' lapse); the requests' waits as long as a commit may
        self.node_store = RedisZones.from_url(s.redis_url, self.prefix, timeout=min(0.5, ttl / 2000))
        self.store = RedisZones.from_url(s.redis_url, self.prefix, timeout=s.redis_commit_timeout)
        self.client = self.store.client
        self.owner = ZoneOwner(
            self.instance, self.world, load_policy(s.model, threads=s.intra_op_threads), self.tiling,
            self.node_store, ttl_ms=ttl, tick_ms=s.tick_ms, lease_ticks=s.lease_ticks,
            stale_ticks=s.stale_ticks, contingency_margin=s.contingency_margin, max_speed=s.max_speed,
            max_uavs=s.max_uavs, max_pedestrians=s.max_pedestrians, pedestrian_ttl_max=s.pedestrian_ttl_max,
            route=s.route,
        )  # fmt: skip
        #: position checks only (world and buildings): its state is the tick thread's
        self.engine = self.owner.engine
        self.node = ZoneNode(self.owner, self.node_store, prefix=self.prefix, tick_ms=s.tick_ms, rows=True,
                             echo=log.info)  # fmt: skip
        self.control = self.prefix + "control"
        self.tokens = SharedTokens(s.admin_token, self.client, self.prefix, self.control)
        self.registry_key, self.placed_key = self.prefix + "uavs", self.prefix + "placed"
        self._register_script = self.client.register_script(_REGISTER)
        self._merge_script = self.client.register_script(_MERGE)
        self.audit_key, self.constraints_key = self.prefix + "audit", self.prefix + "constraints"
        #: the constraints as requests see them; the tick thread's engine has a book of its own
        self.constraints = ConstraintBook(self.world)
        self.engine.constraint_book = ConstraintBook(self.world)
        #: every live pedestrian ("feed/id" → [x, y, vx, vy, expires]: a new instance starts from
        #: it), and the channel each batch goes out on to every instance
        self.humans_key, self.pedestrians = self.prefix + "humans", self.prefix + "pedestrians"
        #: uav → its registry record (id, priority, destination, created_at), as far as known here
        self.registry: dict[str, dict] = {}
        #: uav → the zone its first message went to (until a lease names the zone that holds it)
        self.placed: dict[str, str] = {}
        #: uav → the newest report time posted through this instance
        self.last_t: dict[str, float] = {}
        self.mirror = Mirror(self.tiling)
        self.mirror.constraint_book = self.constraints
        self.sockets = Sockets()
        self.operators = OperatorStream(self.mirror, self.metrics)
        self.history: deque[tuple] = deque(maxlen=int(600_000 / s.tick_ms))
        self._outbox: dict[str, list[str]] = {}
        self._waiters: list[asyncio.Future] = []
        self._queued = 0
        self._posting: asyncio.Event | None = None  # (made on the loop, in start)
        self.posted_total = self.post_failures = self.dropped_total = 0
        self.bus_error: str | None = None
        self._stopping = False
        self._threads: list[threading.Thread] = []
        self._tasks: list[asyncio.Task] = []
        self._started = False

    # --- life cycle ---------------------------------------------------------------------------

    async def start(self) -> None:
        """Subscribe to the channels first, then read the state they change (so nothing said in
        between is missed), then tick."""
        s = self.settings
        await asyncio.to_thread(agree, self.store, s.map, self.world, self.tiling, s.tick_ms)
        self._loop = asyncio.get_running_loop()
        self._posting = asyncio.Event()
        self._subscribed = asyncio.Event()
        bus = threading.Thread(target=self._bus_thread, name="pharos-bus", daemon=True)
        bus.start()
        try:
            await asyncio.wait_for(self._subscribed.wait(), 10.0)
        except TimeoutError:
            self._stopping = True
            raise StoreError(f"the store's channels: not subscribed in 10 s ({self.bus_error})") from None
        await self._resync()  # (the tick thread has not started: its engine's books fill at its first tick)
        tick = threading.Thread(target=self._tick_thread, name="pharos-zones", daemon=True)
        tick.start()
        self._threads += [tick, bus]
        for coro, name in (
            (self._flush(), "pharos-post"),
            (self._frames(), "pharos-frames"),
            (self._read_owners(), "pharos-owners"),
            (self._sweep_humans(), "pharos-humans"),
            (self._resync_every(), "pharos-resync"),
        ):
            self._tasks.append(asyncio.create_task(coro, name=name))
        self._started = True
        log.info("zoned airspace: instance %s, %d zones of %g m, TTL %d ms", self.instance, self.tiling.count,
                 self.tiling.metres, s.zone_ttl_ms)  # fmt: skip

    def _read_state(self) -> dict[str, Any]:
        """(In a thread.) What the channels' messages change, as the store has it now."""
        c = self.client
        return {
            "tokens": self.tokens.stored(),
            "registry": {_text(k): json.loads(v) for k, v in c.hgetall(self.registry_key).items()},
            "placed": {_text(k): _text(v) for k, v in c.hgetall(self.placed_key).items()},
            "constraints": [json.loads(t) for t in c.hvals(self.constraints_key)],
            "humans": {_text(k): tuple(json.loads(v)) for k, v in c.hgetall(self.humans_key).items()},
        }

    async def _resync(self) -> None:
        """Read again what the channels tell (at start, after every new subscription, and every
        ``RESYNC_S``): what a lost message would have changed is changed now. A token revoked
        meanwhile closes its sockets, a UAV deregistered meanwhile its own."""
        try:
            state = await asyncio.to_thread(self._read_state)
        except (RedisError, RedisClusterException) as exc:
            raise StoreError(f"reading the airspace's state: {exc}") from exc
        for rec in self.tokens.replace(state["tokens"]):
            self.sockets.close_token(rec["id"], code=4401, reason="token revoked")
        self.registry, self.placed = state["registry"], state["placed"]
        for uav in [u for u in self.sockets.uavs if u not in self.registry]:
            self._heard_control({"type": "deregistered", "id": uav})
        stored = {r["id"]: r for r in state["constraints"]}
        for cid in [c for c in self.constraints.entries if c not in stored]:
            self._constraint_changed(None, cid)
        for cid, record in stored.items():
            if cid not in self.constraints.entries or self.constraints.entries[cid].record != record:
                self._constraint_changed(record, None)
        now = time.time()
        live = {k: h for k, h in state["humans"].items() if h[4] > now}
        self.mirror.humans.update(live)

        def into_engine(e) -> None:
            e.humans.update(live)
            e.humans_version += 1

        self.node.jobs.append(into_engine)

    async def _resync_every(self) -> None:
        while True:
            await asyncio.sleep(RESYNC_S)
            try:
                await self._resync()
            except StoreError as exc:
                log.warning("reading the airspace's state again failed (%s); next in %g s", exc, RESYNC_S)

    async def stop(self) -> None:
        self._started = False
        self._stopping = True
        for task in self._tasks:
            task.cancel()
        with contextlib.suppress(BaseException):
            await asyncio.gather(*self._tasks, return_exceptions=True)
        for t in self._threads:
            await asyncio.to_thread(t.join, 3.0)
        log.info("zoned airspace: instance %s stopped, its zones released: %s", self.instance,
                 json.dumps(self.node.stats()))  # fmt: skip
        self.node_store.close()
        self.store.close()

    def _tick_thread(self) -> None:
        try:
            self.node.run(lambda: self._stopping)
        except Exception:  # (a bug: nothing ticks here any more; /readyz says so)
            log.exception("the zone tick thread ended")

    def _bus_thread(self) -> None:
        """Hears the lease, airspace and control channels and hands each message to the loop."""
        channels = (
            leases_channel(self.prefix),
            airspace_channel(self.prefix),
            self.control,
            self.pedestrians,
        )
        heard = (self._heard_leases, self._heard_rows, self._heard_control, self._heard_pedestrians)
        handlers = dict(zip(channels, heard, strict=True))
        again = False
        while not self._stopping:
            pubsub = None
            try:
                pubsub = self.client.pubsub(ignore_subscribe_messages=True)
                pubsub.subscribe(*channels)
                pubsub.get_message(timeout=1.0)  # (the subscription's confirmation: subscribed now)
                self.bus_error = None
                if again:  # (what was said while it was away is lost: read it from the store)
                    asyncio.run_coroutine_threadsafe(self._resync(), self._loop)
                again = True
                self._loop.call_soon_threadsafe(self._subscribed.set)
                while not self._stopping:
                    m = pubsub.get_message(timeout=0.05)
                    if m is None or m["type"] != "message":
                        continue
                    try:
                        message = json.loads(m["data"])
                    except ValueError:
                        log.error("a message that is not JSON on %s, skipped", _text(m["channel"]))
                        continue
                    self._loop.call_soon_threadsafe(self._heard, handlers[_text(m["channel"])], message)
            except (RedisError, RedisClusterException, OSError) as exc:
                if self.bus_error is None:
                    log.warning("the store's channels are unreachable (%s); trying again", exc)
                self.bus_error = f"{type(exc).__name__}: {exc}"
                time.sleep(0.5)
            finally:
                if pubsub is not None:
                    with contextlib.suppress(Exception):
                        pubsub.close()

    # --- what is heard ------------------------------------------------------------------------

    @staticmethod
    def _heard(handler, message: dict) -> None:
        """A channel's message to its handler; one it cannot take is logged, not fatal."""
        try:
            handler(message)
        except Exception:
            log.exception("a message on the store's channels could not be taken: %.200s", message)

    def _heard_leases(self, m: dict) -> None:
        boxes = self.sockets.uavs
        for lease in self.mirror.heard_leases(m["leases"]):
            sockets = boxes.get(lease["uav_id"])
            if sockets:
                text = json.dumps(lease, separators=(",", ":"))
                for box in sockets:
                    if box.send is None or box.busy or not box.try_send(text):
                        box.put(text)

    def _heard_rows(self, m: dict) -> None:
        self.mirror.heard_rows(m)

    def _heard_control(self, m: dict) -> None:
        if m["type"] == "revoked":
            rec = self.tokens.forget_hash(m["hash"])
            if rec is not None:
                self.sockets.close_token(rec["id"], code=4401, reason="token revoked")
        elif m["type"] == "constraint":  # (created through some instance: every owner closes it)
            self._constraint_changed(m["record"], None)
        elif m["type"] == "constraint_deleted":
            self._constraint_changed(None, m["id"])
        elif m["type"] == "changed":  # (another instance changed these records: read them again)
            for uav in m["ids"]:
                self.registry.pop(uav, None)
        elif m["type"] == "deregistered":
            uav = m["id"]
            self.registry.pop(uav, None)
            self.placed.pop(uav, None)
            self.last_t.pop(uav, None)
            self.mirror.drop(uav)
            self.sockets.close_uav(uav, code=4410, reason=f"UAV {uav} deregistered")

    def _heard_pedestrians(self, m: dict) -> None:
        """A batch some instance accepted: into the view, and into the engine at its next tick."""
        feed, rows, ttl, at = m["feed"], m["rows"], m["ttl"], m["at"]
        self.mirror.heard_pedestrians(feed, rows, ttl, at)
        self.node.jobs.append(lambda e: e.add_pedestrians(feed, [tuple(r) for r in rows], ttl, now=at))

    async def add_pedestrians(self, feed: str, batch: PedestrianBatch) -> tuple[int, int]:
        """A feed's batch, checked here, then to every instance (and kept for those to come);
        returns (accepted, live pedestrians in all)."""
        rows = actions.pedestrian_rows(self, batch)
        self.engine.check_pedestrians(rows, batch.ttl)
        now = time.time()
        self.mirror.expire_humans(now)
        new = len({f"{feed}/{r[0]}" for r in rows} - self.mirror.humans.keys())
        most = self.settings.max_pedestrians
        if len(self.mirror.humans) + new > most:
            raise EngineError(
                422, "pedestrians", f"{new} new pedestrians would exceed max_pedestrians {most}"
            )
        kept = {f"{feed}/{pid}": json.dumps([x, y, vx, vy, now + batch.ttl]) for pid, x, y, vx, vy in rows}
        message = json.dumps({"feed": feed, "rows": rows, "ttl": batch.ttl, "at": now})

        def send() -> None:
            if kept:
                self.client.hset(self.humans_key, mapping=kept)
            self.client.publish(self.pedestrians, message)

        try:
            await asyncio.to_thread(send)
        except (RedisError, RedisClusterException) as exc:
            raise StoreError(f"posting pedestrians: {exc}") from exc
        self.mirror.heard_pedestrians(feed, rows, batch.ttl, now)
        return len(rows), len(self.mirror.humans)

    async def _sweep_humans(self) -> None:
        """Every 10 s, the expired pedestrians out of the store's list (any instance may)."""

        def sweep() -> None:
            now = time.time()
            gone = [k for k, v in self.client.hgetall(self.humans_key).items() if json.loads(v)[4] <= now]
            if gone:
                self.client.hdel(self.humans_key, *gone)

        while True:
            await asyncio.sleep(10.0)
            with contextlib.suppress(RedisError, RedisClusterException):
                await asyncio.to_thread(sweep)

    async def _read_owners(self) -> None:
        names = [self.tiling.name(z) for z in range(self.tiling.count)]
        while True:
            try:
                owners = await asyncio.to_thread(self.store.owners, names)
                self.mirror.owners = {z: (o.instance if o is not None else None) for z, o in owners.items()}
            except StoreError:  # (the store is away: /readyz says so through the tick thread)
                pass
            await asyncio.sleep(OWNERS_EVERY_S)

    async def _frames(self) -> None:
        """The operator frames, once a tick, a little after the tick's leases came in."""
        while True:
            now = time.time()
            tick = airspace_tick(now, self.period)
            await asyncio.sleep(max(0.0, TICK_EPOCH + (tick + 1.6) * self.period - now))
            try:
                self.mirror.expire_humans(time.time())
                m = self.metrics()
                row = (m["tick"], round(time.time(), 3), m["tick_ms"], m["step_ms"], m["uavs"],
                       m["human_fear"], 0.0, m["conflicts"], m["telemetry_total"], 0.0, 0.0)  # fmt: skip
                self.history.append(row)
                self.operators.publish(self.mirror.tick, self.sockets.operators)
            except Exception:  # (a bad row from some instance: the next frame tries again)
                log.exception("the operator frame of tick %d failed", tick)

    # --- what UAVs send -----------------------------------------------------------------------

    def _post(self, zone: str, message: dict) -> asyncio.Future:
        """Queue a message for a zone's inbox; the future is done once it is there (it fails if
        the store refused the batch: the message is kept and sent again with the next one)."""
        self._outbox.setdefault(zone, []).append(json.dumps(message, separators=(",", ":")))
        self._queued += 1
        done = self._loop.create_future()
        self._waiters.append(done)
        self._posting.set()
        return done

    async def _flush(self) -> None:
        """The queued messages to their inboxes, a batch at a time (one round trip per store node).
        A batch the store refuses goes back to the head of the queue, in order (a registration
        must not be lost: its UAV is placed in its zone already); past ``OUTBOX_MAX`` messages the
        oldest are dropped, and counted."""
        while True:
            await self._posting.wait()
            self._posting.clear()
            batch, self._outbox = self._outbox, {}
            waiters, self._waiters = self._waiters, []
            try:
                await asyncio.to_thread(self.store.post_many, batch)
            except Exception as exc:  # (the store's errors, and a bug: neither may end the queue)
                if not isinstance(exc, StoreError):
                    log.exception("posting UAV messages failed")
                    exc = StoreError(f"posting UAV messages: {type(exc).__name__}: {exc}")
                self.post_failures += 1
                for w in waiters:
                    if not w.done():
                        w.set_exception(exc)
                        w.exception()  # (read: a socket's report does not wait for its future)
                for zone, messages in self._outbox.items():
                    batch.setdefault(zone, []).extend(messages)
                self._outbox = batch
                while self._queued > OUTBOX_MAX:
                    longest = max(self._outbox, key=lambda z: len(self._outbox[z]))
                    self._outbox[longest].pop(0)
                    self._queued -= 1
                    self.dropped_total += 1
                await asyncio.sleep(0.1)
                self._posting.set()
                continue
            sent = sum(map(len, batch.values()))
            self._queued -= sent
            self.posted_total += sent
            for w in waiters:
                if not w.done():
                    w.set_result(None)

    async def _zone_for(self, uav: str, position: list[float] | None) -> tuple[str | None, bool]:
        """The zone a UAV's messages go to: the one whose leases hold it, else the one its first
        message went to; else, with ``position``, that position's, claimed in the store (one
        instance wins, the others use its zone). Second: whether this call placed it."""
        zone = self.mirror.zone_of.get(uav) or self.placed.get(uav)
        if zone is None and position is None:  # (placed through another instance, no lease yet?)
            try:
                found = await asyncio.to_thread(self.client.hget, self.placed_key, uav)
            except (RedisError, RedisClusterException) as exc:
                raise StoreError(f"finding UAV {uav}'s zone: {exc}") from exc
            zone = None if found is None else _text(found)
        if zone is not None or position is None:
            return zone, False
        here = self.tiling.name(int(self.tiling.zone_of_cells(self.world.cell_index(np.asarray(position)))))

        def claim() -> tuple[str, bool]:
            if self.client.hsetnx(self.placed_key, uav, here):
                return here, True
            return _text(self.client.hget(self.placed_key, uav) or here), False

        try:
            zone, won = await asyncio.to_thread(claim)
        except (RedisError, RedisClusterException) as exc:
            raise StoreError(f"placing UAV {uav}: {exc}") from exc
        self.placed[uav] = zone
        return zone, won

    async def record(self, uav: str) -> dict:
        """The UAV's registry record (404 if it is not registered)."""
        rec = self.registry.get(uav)
        if rec is None:
            try:
                text = await asyncio.to_thread(self.client.hget, self.registry_key, uav)
            except (RedisError, RedisClusterException) as exc:
                raise StoreError(f"reading UAV {uav}: {exc}") from exc
            if text is None:
                raise EngineError(404, "uav_id", f"unknown UAV {uav!r}")
            rec = self.registry[uav] = json.loads(text)
        return rec

    async def register(self, request: UavCreate) -> tuple[dict, str, str]:
        """A new UAV and its token; with ``position`` its zone's owner holds that cell from now on."""
        e = self.engine
        dest = here = None
        if request.destination is not None:
            where = request.destination
            dest = actions._enu(self, where.position, where.geodetic, "destination")
            e.check_open(e.check_position(dest, "destination.position"), "destination", self.constraints)
        if request.position is not None:
            here = actions._enu(self, request.position.position, request.position.geodetic, "position")
            e.check_position(here, "position.position")
        rec = {"id": request.id, "priority": request.priority, "destination": dest,
               "created_at": round(time.time(), 3)}  # fmt: skip
        limit = self.settings.max_uavs

        def claim() -> int:
            return int(
                self._register_script(keys=[self.registry_key], args=[request.id, json.dumps(rec), limit])
            )

        try:
            got = await asyncio.to_thread(claim)
        except (RedisError, RedisClusterException) as exc:
            raise StoreError(f"registering UAV {request.id}: {exc}") from exc
        if got < 0:
            raise EngineError(409, "id", f"the airspace already has max_uavs = {limit} UAVs")
        if got == 0:
            raise EngineError(409, "id", f"UAV {request.id!r} is already registered")
        token, trec = self.tokens.create("uav", request.id, name=f"uav {request.id}")
        try:
            await asyncio.to_thread(self.tokens.put, trec)
        except (RedisError, RedisClusterException) as exc:
            self.tokens.revoke(trec["id"])
            with contextlib.suppress(RedisError, RedisClusterException):
                await asyncio.to_thread(self.client.hdel, self.registry_key, request.id)
            raise StoreError(f"registering UAV {request.id}: {exc}") from exc
        self.registry[request.id] = rec
        if here is not None:  # (queued: the store has the registration already, a refused post is sent again)
            zone, _ = await self._zone_for(request.id, here)
            self._post(zone, self._registration(request.id, here, rec))
        log.info("registered UAV %s (token %s)", request.id, trec["id"])
        return self.mirror.uav_view(request.id, rec, time.time()), token, trec["id"]

    @staticmethod
    def _registration(uav: str, position: list[float], rec: dict) -> dict:
        """A UAV's first message to its zone: its record (the controls set before it flew too)."""
        return {"type": "register", "id": uav, "position": position, "destination": rec.get("destination"),
                "priority": rec.get("priority", 0), "emergency": rec.get("emergency", False),
                "command": rec.get("command", 0)}  # fmt: skip

    async def ingest(self, uav: str, report: Telemetry, wait: bool = True) -> None:
        """One telemetry report into the inbox of the UAV's zone (its first one registers it
        there); ``wait``: until the store has it (REST), or not (the UAV's socket)."""
        position = report.position
        if position is None:
            position = actions._enu(self, None, report.geodetic, "geodetic")
        now = time.time()
        t = self.engine.check_report(position, report.velocity, report.t, now)
        last = self.last_t.get(uav)
        if last is not None and t < last:
            raise EngineError(409, "t", f"t = {t} is older than the last accepted report ({last})")
        zone = self.mirror.zone_of.get(uav) or self.placed.get(uav)
        if zone is None:  # (its first report: registered, and not placed by another instance?)
            rec = await self.record(uav)
            zone, placed = await self._zone_for(uav, position)
            if placed:
                self._post(zone, self._registration(uav, position, rec))
        self.last_t[uav] = t
        report_m = {"type": "telemetry", "id": uav, "position": position, "velocity": report.velocity, "t": t,
                    "lease_version": report.lease_version}  # fmt: skip
        done = self._post(zone, report_m)
        if wait:
            try:
                await asyncio.wait_for(asyncio.shield(done), REPORT_WAIT_S)
            except TimeoutError:
                raise StoreError(f"the store did not take the report in {REPORT_WAIT_S:g} s") from None

    async def set_destination(self, uav: str, destination: Destination | None) -> dict:
        await self.record(uav)  # (404 before anything changes)
        point = None
        if destination is not None:
            point = actions._enu(self, destination.position, destination.geodetic, "geodetic")
            self.engine.check_open(
                self.engine.check_position(point, "position"), "destination", self.constraints
            )
        records = await self._store_records({uav: {"destination": point}})
        if uav not in records:
            raise EngineError(404, "uav_id", f"unknown UAV {uav!r}")
        zone, _ = await self._zone_for(uav, None)
        if zone is not None:  # (else its registration, with its first report, carries it; queued)
            self._post(zone, {"type": "destination", "id": uav, "position": point})
        return self.mirror.uav_view(uav, records[uav], time.time())

    async def deregister(self, uav: str) -> None:
        """Forget a UAV everywhere: its zone's owner frees its slot (its last lease stays
        reserved until it lapses), every instance closes its sockets (4410), its tokens go."""
        await self.record(uav)
        zone, _ = await self._zone_for(uav, None)

        def forget() -> None:
            # (the sockets first, as deregistered: the revocations then find none of them open)
            self.client.hdel(self.registry_key, uav)
            self.client.hdel(self.placed_key, uav)
            self.client.publish(self.control, json.dumps({"type": "deregistered", "id": uav}))
            for rec in self.tokens.stored():
                if rec.get("uav_id") == uav:
                    self.tokens.drop(rec)

        try:
            await asyncio.to_thread(forget)
        except (RedisError, RedisClusterException) as exc:
            raise StoreError(f"deregistering UAV {uav}: {exc}") from exc
        self._heard_control({"type": "deregistered", "id": uav})
        if zone is not None:  # (the store has forgotten it: its owner frees its slot; queued)
            self._post(zone, {"type": "deregister", "id": uav})
        log.info("deregistered UAV %s", uav)

    # --- operators' controls -------------------------------------------------------------------

    async def _store_records(self, changes: dict[str, dict], audit: dict | None = None) -> dict[str, dict]:
        """Fields of registry records changed here (uav → {field: value}), merged in the store in
        one step, with the ``audit`` entry if any (the same log as one instance keeps), and out
        of every other instance's cache; returns the records as the store has them now (a UAV
        deregistered meanwhile is not among them)."""
        changed = json.dumps({"type": "changed", "ids": list(changes)})

        def store() -> list:
            merged = (
                self._merge_script(keys=[self.registry_key], args=[json.dumps(changes)]) if changes else []
            )
            if audit is not None:
                self.client.lpush(self.audit_key, json.dumps(audit))
                self.client.ltrim(self.audit_key, 0, AUDIT_MAX - 1)
            self.client.publish(self.control, changed)
            return merged

        try:
            merged = await asyncio.to_thread(store)
        except (RedisError, RedisClusterException) as exc:
            raise StoreError(f"storing the UAVs' records: {exc}") from exc
        records = {r["id"]: r for r in (json.loads(t) for t in merged)}
        self.registry.update(records)
        return records

    async def _control(
        self, updates: dict[str, dict], messages: dict[str, dict], audit: dict
    ) -> dict[str, dict]:
        """New registry records (uav → fields to change) and the ``audit`` entry, then each
        placed UAV's message to its zone (an unplaced one's registration carries its record)."""
        records = await self._store_records(updates, audit)
        for uav, message in messages.items():
            zone, _ = await self._zone_for(uav, None)
            if zone is not None and uav in records:  # (queued: sent again if the store refuses)
                self._post(zone, message)
        return records  # (not the cache: the changed records' notice may have emptied it already)

    async def set_priority(self, uav: str, priority: int, who: Principal) -> dict:
        was = (await self.record(uav)).get("priority", 0)
        entry = audit_entry(who, "uav.priority", uav, time.time(), priority=priority, was=was)
        message = {"type": "priority", "id": uav, "priority": priority}
        records = await self._control({uav: {"priority": priority}}, {uav: message}, entry)
        return self._view_of(uav, records)

    async def set_emergency(self, uav: str, reason: str | None, who: Principal) -> dict:
        on = reason is not None
        entry = audit_entry(
            who, "uav.emergency" if on else "uav.emergency_end", uav, time.time(), reason=reason
        )
        records = await self._control(
            {uav: {"emergency": on}}, {uav: {"type": "emergency", "id": uav, "on": on}}, entry
        )
        if on:
            log.warning("UAV %s declared an emergency: %s", uav, reason)
        return self._view_of(uav, records)

    def _view_of(self, uav: str, records: dict[str, dict]) -> dict:
        if uav not in records:  # (deregistered meanwhile)
            raise EngineError(404, "uav_id", f"unknown UAV {uav!r}")
        return self.mirror.uav_view(uav, records[uav], time.time())

    async def command(self, request: CommandIn, who: Principal) -> list[str]:
        """Hold, land or resume for the UAVs listed, every UAV whose last position is in ``box``
        (as the owners last reported it), or all; returns the UAVs it applies to."""
        if request.all or request.box is not None:
            try:  # (every UAV registered, through any instance)
                registered = {_text(k) for k in await asyncio.to_thread(self.client.hkeys, self.registry_key)}
            except (RedisError, RedisClusterException) as exc:
                raise StoreError(f"reading the UAV registry: {exc}") from exc
        if request.all:
            uavs, target = sorted(registered), "all"
        elif request.box is not None:
            ids = [u for u in self.mirror.rows if u in registered]
            at = np.array([[np.nan if v is None else v for v in self.mirror.rows[u][2][:3]] for u in ids])
            lo, hi = np.asarray(request.box.min), np.asarray(request.box.max)
            uavs = sorted(
                u for u, inside in zip(ids, in_box(at.reshape(-1, 3), lo, hi), strict=True) if inside
            )
            target = f"box {request.box.min}–{request.box.max}"
        else:
            uavs, target = list(dict.fromkeys(request.uavs)), ",".join(request.uavs[:10])
            for uav in uavs:
                await self.record(uav)  # (404 for an unknown one, before anything changes)
        code = int(actions.COMMAND_CODES[request.command])
        entry = audit_entry(who, f"command.{request.command}", target, time.time(), uavs=uavs[:1000],
                            reason=request.reason)  # fmt: skip
        records = await self._control(
            {u: {"command": code} for u in uavs},
            {u: {"type": "command", "id": u, "command": code} for u in uavs},
            entry,
        )
        log.info("%s for %d UAV(s) through instance %s", request.command, len(records), self.instance)
        return [u for u in uavs if u in records]  # (not one deregistered meanwhile)

    async def audit(self, count: int) -> list[dict]:
        try:
            raw = await asyncio.to_thread(self.client.lrange, self.audit_key, 0, count - 1)
        except (RedisError, RedisClusterException) as exc:
            raise StoreError(f"reading the audit log: {exc}") from exc
        return [json.loads(x) for x in raw]

    # --- constraints ----------------------------------------------------------------------------

    def _constraint_changed(self, record: dict | None, gone: str | None) -> None:
        """A constraint created (``record``) or deleted (``gone``): into the requests' book now,
        into the engine's at its next tick (so every owner closes it from its next tick on)."""
        if record is not None:
            self.constraints.add(record)
            self.node.jobs.append(lambda e: e.constraint_book.add(record))
        else:
            self.constraints.remove(gone)
            self.node.jobs.append(lambda e: e.constraint_book.remove(gone))
        self.mirror.constraints_tick = self.mirror.tick + 1

    async def create_constraint(self, request: ConstraintCreate, who: Principal) -> dict[str, Any]:
        """As one instance does (``actions.create_constraint``), and then to every instance."""
        book, now = self.constraints, time.time()
        actions.check_new_constraint(book, request.id, now)
        book.pending.add(request.id)
        try:
            record = await asyncio.to_thread(constraints.check, request, self.world, self.frame, who, now)
            entry = audit_entry(who, "constraint.create", request.id, now, reason=request.reason)
            notice = json.dumps({"type": "constraint", "record": record})
            text = json.dumps(record)
            await self._write_constraint(
                lambda pipe: pipe.hset(self.constraints_key, request.id, text), entry, notice
            )
        finally:
            book.pending.discard(request.id)
        self._constraint_changed(record, None)
        log.info("constraint %s created by %s: %d cells", request.id, who.token_id, record["cells"])
        return book.view(book.entries[request.id], now)

    async def delete_constraint(self, constraint_id: str, who: Principal) -> dict[str, Any]:
        book, now = self.constraints, time.time()
        entry = actions.live_constraint(book, constraint_id, now)
        audit = audit_entry(who, "constraint.delete", constraint_id, now, reason=entry.record["reason"])
        notice = json.dumps({"type": "constraint_deleted", "id": constraint_id})
        book.pending.add(constraint_id)
        try:
            await self._write_constraint(
                lambda pipe: pipe.hdel(self.constraints_key, constraint_id), audit, notice
            )
        finally:
            book.pending.discard(constraint_id)
        self._constraint_changed(None, constraint_id)
        log.info("constraint %s deleted by %s", constraint_id, who.token_id)
        return book.view(entry, now)

    async def _write_constraint(self, change, audit: dict, notice: str) -> None:
        def write() -> None:
            pipe = self.client.pipeline(transaction=False)
            change(pipe)
            pipe.lpush(self.audit_key, json.dumps(audit))
            pipe.ltrim(self.audit_key, 0, AUDIT_MAX - 1)
            pipe.execute()
            self.client.publish(self.control, notice)

        try:
            await asyncio.to_thread(write)
        except (RedisError, RedisClusterException) as exc:
            raise StoreError(f"storing the constraint: {exc}") from exc

    # --- tokens ---------------------------------------------------------------------------------

    async def create_token(self, request: TokenCreate) -> tuple[str, dict[str, Any]]:
        """A new token (shown this once), in the store for every instance; a UAV token names a
        registered UAV (404 otherwise)."""
        if request.uav_id is not None:
            await self.record(request.uav_id)
        token, rec = self.tokens.create(request.scope, request.uav_id, request.name)
        try:
            await asyncio.to_thread(self.tokens.put, rec)
        except (RedisError, RedisClusterException) as exc:
            self.tokens.revoke(rec["id"])
            raise StoreError(f"storing the token: {exc}") from exc
        return token, rec

    async def token_records(self) -> list[dict[str, Any]]:
        try:
            return sorted(await asyncio.to_thread(self.tokens.stored), key=lambda r: r["created_at"])
        except (RedisError, RedisClusterException) as exc:
            raise StoreError(f"reading the tokens: {exc}") from exc

    async def revoke_token(self, token_id: str) -> None:
        rec = next((r for r in await self.token_records() if r["id"] == token_id), None)
        if rec is None:
            raise EngineError(404, "token_id", f"unknown token {token_id!r}")
        try:
            await asyncio.to_thread(self.tokens.drop, rec)
        except (RedisError, RedisClusterException) as exc:
            raise StoreError(f"revoking the token: {exc}") from exc
        self.sockets.close_token(token_id, code=4401, reason="token revoked")

    # --- what operators read ------------------------------------------------------------------

    def metrics(self) -> dict[str, Any]:
        """The airspace's metrics (``Metrics``), summed over the instances heard in the last
        ``LIVE_S``, with each zone's owner and this instance's own tick."""
        now = time.time()
        mirror, node = self.mirror, self.node
        live = mirror.live(now)
        part = [v[3] for v in live.values()]

        def total(name: str) -> int:
            return int(sum(p.get(name, 0) for p in part))

        states: dict[str, int] = {}
        for r in mirror.rows.values():
            states[r[3]] = states.get(r[3], 0) + 1
        recent = list(node.recent_ms) or [0.0]
        owners = mirror.owners
        return {
            "tick": mirror.tick, "uavs": len(mirror.rows), "by_state": states, "humans": len(mirror.humans),
            "human_fear": round(sum(p.get("human_fear", 0.0) for p in part), 6),
            "human_fear_avg": round(sum(p.get("human_fear_avg", 0.0) for p in part), 6),
            "spatial_entropy": 0.0, "spatial_entropy_normalised": 0.0, "window_ticks": 0,
            "conflicts": total("conflicts"), "conflicts_total": total("conflicts_total"),
            "violations_total": total("violations_total"),
            "tick_ms": round(node.last_tick_ms, 3), "tick_ms_p50": round(float(np.percentile(recent, 50)), 3),
            "tick_ms_p99": round(float(np.percentile(recent, 99)), 3), "step_ms": round(node.last_step_ms, 3),
            "fanout_ms": 0.0, "prepare_ms": 0.0, "ticks_overrun": node.late, "ticks_late": 0,
            "telemetry_total": total("telemetry_total"), "telemetry_rejected": total("telemetry_rejected"),
            "store_reachable": node.failing is None and self.bus_error is None,
            "store_outages_total": 0, "store_queued_ticks": 0, "ticks_held": 0, "commits_not_durable": 0,
            "zones": {
                "count": self.tiling.count, "metres": self.tiling.metres, "unowned": mirror.unowned(),
                "silent": mirror.silent(now, SILENT_TICKS * self.period),
                "owners": owners, "here": [self.tiling.name(z) for z in sorted(self.owner.tokens)],
            },
            "instances": {
                name: {"tick": v[0], "zones": len(v[2]), "age_s": round(now - v[1], 3), **v[3]}
                for name, v in sorted(live.items())
            },
            "instance": self.instance,
        }  # fmt: skip

    @property
    def ready(self) -> bool:
        return self._started and not self._reasons()

    def _reasons(self) -> list[str]:
        node, why = self.node, []
        if not self._threads or not self._threads[0].is_alive():
            why.append("the zone tick thread ended (see the log)")
        if len(self._threads) > 1 and not self._threads[1].is_alive():
            why.append("the thread hearing the store's channels ended (see the log)")
        ended = [t.get_name() for t in self._tasks if t.done()]
        if ended:
            why.append(f"{', '.join(ended)} ended (see the log)")
        elif not node.last_tick_at:
            why.append("starting: no tick yet")
        elif time.time() - node.last_tick_at > max(2.0, 5 * self.period):
            why.append("no tick for %.1f s" % (time.time() - node.last_tick_at))
        if node.failing is not None:
            since = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(node.failing))
            why.append(f"store unreachable since {since} ({node.error}): UAVs in its zones hold their leases")
        if self.bus_error is not None:
            why.append(f"the store's channels are unreachable ({self.bus_error}): no leases reach this "
                       "instance's sockets")  # fmt: skip
        return why

    def not_ready(self) -> str:
        if not self._started:
            return "not ready: starting"
        return "not ready: " + "; ".join(self._reasons())

    def readiness(self) -> dict[str, Any]:
        return {
            "status": "ready", "tick": self.node.last_tick, "store": self.store.where,
            "zones": [self.tiling.name(z) for z in sorted(self.owner.tokens)],
            "unowned": self.mirror.unowned(), "instance": self.instance,
        }  # fmt: skip


async def serve_socket(svc: ZonedService, uav_id: str, who: Principal, scope, receive, send) -> None:
    """The UAV socket on a zoned airspace: its telemetry into its zone's inbox, its leases out as
    every instance hears them (``/v1/uavs/{id}/ws``; the caller has authenticated it)."""
    from .api.uav_socket import BURST, _close, _error, _send_leases

    # (its mailbox first: a deregistration or revocation heard while the record is read closes it)
    box = Mailbox(who.token_id, send if svc.settings.ws == "websockets-sansio" else None)
    svc.sockets.add_uav(uav_id, box)
    try:
        await svc.record(uav_id)
    except (EngineError, StoreError) as e:
        svc.sockets.remove_uav(uav_id, box)
        if isinstance(e, EngineError):
            return await _close(send, 4404, e.message)
        return await _close(send, 1013, str(e))
    if box.closing is not None:
        svc.sockets.remove_uav(uav_id, box)
        return await _close(send, *box.closing)
    if (lease := svc.mirror.leases.get(uav_id)) is not None:
        box.put(json.dumps(lease, separators=(",", ":")))
    sender = asyncio.create_task(_send_leases(send, box))
    validate = Telemetry.model_validate_json
    from pydantic import ValidationError

    tick, count = -1, 0
    try:
        while True:
            message = await receive()
            if svc.mirror.tick != tick:
                tick, count = svc.mirror.tick, 0
            count += 1
            if count > BURST and count % 4 == 0:  # (a flood takes turns with the other sockets)
                await asyncio.sleep(0)
            if message["type"] != "websocket.receive":
                break
            text = message.get("text")
            if text is None:
                text = (message.get("bytes") or b"").decode("utf-8", "replace")
            try:
                await svc.ingest(uav_id, validate(text), wait=False)
            except ValidationError as e:
                errors = [(".".join(map(str, x["loc"])), x["msg"]) for x in e.errors()]
                await send({"type": "websocket.send", "text": _error(422, errors)})
            except EngineError as e:
                await send({"type": "websocket.send", "text": _error(e.status, [(e.field, e.message)])})
            except StoreError as e:
                await send({"type": "websocket.send", "text": _error(503, [("store", str(e))])})
            if box.closing is not None:
                break
    except OSError:
        pass
    finally:
        if box.closing is not None and not sender.done():
            with contextlib.suppress(Exception):
                await asyncio.wait_for(sender, 1.0)
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await sender
        svc.sockets.remove_uav(uav_id, box)
