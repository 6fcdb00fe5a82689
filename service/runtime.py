"""The running service: map, model, engine, store and tokens, wired to the tick loop
(``ticker``), the sockets' mailboxes (``sockets``) and the operator stream (``operators``); what
requests do to it is in ``actions``."""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import logging
import secrets
import socket
import time

from airspace.geodesy import EnuFrame
from airspace.policy import load_policy
from airspace.world import World

from . import actions, startup
from .auth import Tokens
from .committer import Committer
from .constraints import ConstraintBook
from .engine import Engine, TickResult
from .operator_stream import OperatorStream
from .settings import Settings
from .sockets import Sockets
from .startup import load_world
from .store import Commit, Fence, LeaderLost, Store, open_store
from .ticker import Ticker

log = logging.getLogger("pharos.service")


class Service:
    def __init__(self, settings: Settings, world: World | None = None):
        self.settings = settings
        self.world = world if world is not None else load_world(settings.map)
        self.frame = EnuFrame(self.world.origin) if self.world.origin is not None else None
        self.policy = load_policy(settings.model, threads=settings.intra_op_threads)
        self.engine = Engine(
            self.world,
            self.policy,
            tick_ms=settings.tick_ms,
            lease_ticks=settings.lease_ticks,
            stale_ticks=settings.stale_ticks,
            contingency_margin=settings.contingency_margin,
            max_speed=settings.max_speed,
            max_uavs=settings.max_uavs,
            max_pedestrians=settings.max_pedestrians,
            pedestrian_ttl_max=settings.pedestrian_ttl_max,
            route=settings.route,
        )
        self.constraints = ConstraintBook(self.world)
        self.engine.constraint_book = self.constraints
        self.store: Store = open_store(
            settings.redis_url, settings.redis_prefix, settings.lease_log_max, settings.redis_commit_timeout
        )
        self.tokens = Tokens(settings.admin_token)
        # (its name in the leader key: a restart on the same host and port is the same instance)
        self.instance = settings.instance_id or (
            f"{socket.gethostname()}:{settings.port}"
            if settings.port
            else f"{socket.gethostname()}:{secrets.token_hex(4)}"
        )
        self.sockets = Sockets()
        self.ttl_ms = Ticker.leader_ttl_ms(settings)
        # (the fence gets its epoch in ``start``, when the leader key is taken)
        self.committer = Committer(
            self.store, Fence(self.instance, 0, self.ttl_ms), Ticker.issue_window_s(settings), self._registry
        )
        self.ticker = Ticker(settings, self.engine, self.committer, self._fan_out, self._deposed)
        self.operators = OperatorStream(self.engine, self.ticker.metrics)
        self._tasks: list[asyncio.Task] = []
        self._started = False

    zoned = False

    def readiness(self) -> dict:
        """``/readyz``'s answer while ``ready``."""
        return {"status": "ready", "tick": self.engine.tick, "store": self.store.name}

    @property
    def ready(self) -> bool:
        """Started, its last tick ran (as this airspace's leader), and the store answers."""
        return self._started and self.ticker.healthy and self.committer.healthy

    def not_ready(self) -> str:
        """Why ``ready`` is False, in words (``/readyz``)."""
        c = self.committer
        if not self._started:
            return "not ready: starting"
        if c.lost is not None:
            return f"not ready: another instance leads this airspace ({c.lost})"
        if c.failing_since is not None:
            since = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(c.failing_since))
            flowing = "leases flow from memory" if c.may_issue() else "no leases: UAVs hold their last"
            return f"degraded: store unreachable since {since} ({c.error}); {flowing}"
        return "not ready: the last tick failed (see the log)"

    def _registry(self) -> Commit:
        """What a wiped store needs besides the queued ticks: every UAV's, token's and constraint's
        record and the pedestrians (the writer thread asks; this runs on the event loop)."""
        e = self.engine
        uavs = {
            uav_id: json.dumps(actions.registry_record(self, slot, int(e.mission_tick[slot])))
            for uav_id, slot in e.slot_of.items()
        }
        tokens = {r["id"]: json.dumps(r) for r in self.tokens.records()}
        constraints = {c: json.dumps(entry.record) for c, entry in self.constraints.entries.items()}
        return Commit(
            registry=(uavs, tokens), constraints=constraints, pedestrians=json.dumps(e.pedestrian_records())
        )

    def _deposed(self) -> None:
        """Another instance took the lead: its UAVs' sockets close, so they reconnect to it."""
        for slot in list(self.engine.slot_of.values()):
            self.sockets.close_uav(slot, code=1012, reason="this instance no longer leads the airspace")

    def _fan_out(self, result: TickResult) -> None:
        """A tick's leases, durable now: each to its UAV's sockets, then the operators' frames."""
        self.sockets.deliver(result, self.engine.slot_of)
        self.operators.publish(result.tick, self.sockets.operators)

    # --- life cycle ----------------------------------------------------------------------------

    async def start(self) -> None:
        await self.store.open()
        ttl = self.ttl_ms
        # a predecessor that died without letting go holds the key until it lapses: wait that out
        deadline = time.monotonic() + 1.5 * ttl / 1000
        while True:
            asked = time.monotonic()  # (the key's TTL runs from no earlier than this)
            if (
                got := await self.store.acquire_leadership(self.instance, ttl)
            ) or time.monotonic() > deadline:
                break
            log.warning("the leader key is held by another instance; waiting up to %.0f s", 1.5 * ttl / 1000)
            await asyncio.sleep(0.5)
        if not got:
            await self.store.close()
            raise LeaderLost(
                "another Pharos instance is ticking this airspace (it holds the leader key in the store); "
                "stop it first or give this one another --redis-url / PHAROS_REDIS_PREFIX"
            )
        self.committer.fence = Fence(self.instance, got, ttl)
        await actions.restore(self)
        # latency: what is loaded now (map grids, model, restored state) is never garbage; keep the
        # collector from rescanning it, and collect the young generation less often (each tick
        # allocates ~10^4 short-lived objects; a full pass over 10^5+ live ones costs 10–100 ms)
        startup.freeze_heap()
        gc.set_threshold(*self.settings.gc_threshold)
        gc.enable()  # (``pharos serve`` turns it off while it starts)
        self.committer.start(renewed_at=asked)
        self._tasks.append(asyncio.create_task(self.ticker.run(), name="pharos-tick"))
        if self.settings.insecure_no_auth:
            self._tasks.append(asyncio.create_task(self._insecure_warning(), name="pharos-insecure"))
        self._started = True

    async def stop(self) -> None:
        self._started = False
        self.ticker.stopping = True  # the loop also ends on this, should a cancellation get lost
        for _ in range(10):  # redis-py can swallow a cancellation mid-command: cancel again
            pending = [t for t in self._tasks if not t.done()]
            if not pending:
                break
            for task in pending:
                task.cancel()
            await asyncio.wait(pending, timeout=0.5)
        for task in self._tasks:
            if task.done() and not task.cancelled() and task.exception() is not None:
                log.error("%s ended with %r", task.get_name(), task.exception())
        self.committer.stop()  # what is still queued goes first, if the store answers
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self.store.release_leadership(self.instance), 2)
        await self.store.close()

    async def _insecure_warning(self) -> None:
        while True:
            log.warning("--insecure-no-auth: every request is treated as admin; never run this in production")
            await asyncio.sleep(60)
