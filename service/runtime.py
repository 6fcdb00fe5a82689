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
import time
from pathlib import Path

from airspace.geodesy import EnuFrame
from airspace.osm import load_map
from airspace.policy import load_policy
from airspace.scenario import load_scenario
from airspace.world import World

from . import actions
from .auth import Tokens
from .engine import Engine, TickResult
from .operator_stream import OperatorStream
from .settings import Settings
from .sockets import Sockets
from .store import LeaderLost, Store, open_store
from .ticker import Ticker

log = logging.getLogger("pharos.service")


def load_world(path: Path) -> World:
    """A ``pharos.map/1`` or ``pharos.scenario/1`` file's world."""
    head = json.loads(Path(path).read_text())
    fmt = head.get("format") if isinstance(head, dict) else None
    if fmt == "pharos.scenario/1":
        return load_scenario(path).to_world()
    return load_map(path)


class Service:
    def __init__(self, settings: Settings):
        self.settings = settings
        self.world = load_world(settings.map)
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
        )
        self.store: Store = open_store(
            settings.redis_url, settings.redis_prefix, settings.lease_log_max, settings.redis_commit_timeout
        )
        self.tokens = Tokens(settings.admin_token)
        self.instance = secrets.token_hex(6)
        self.sockets = Sockets()
        self.ticker = Ticker(settings, self.engine, self.store, self.instance, self._fan_out)
        self.operators = OperatorStream(self.engine, self.ticker.metrics)
        self._tasks: list[asyncio.Task] = []
        self._started = False

    @property
    def ready(self) -> bool:
        """Started, and its last tick ran (as this airspace's leader)."""
        return self._started and self.ticker.healthy

    def _fan_out(self, result: TickResult) -> None:
        """A tick's leases, durable now: each to its UAV's sockets, then the operators' frames."""
        self.sockets.deliver(result, self.engine.slot_of)
        self.operators.publish(result.tick, self.sockets.operators)

    # --- life cycle ----------------------------------------------------------------------------

    async def start(self) -> None:
        await self.store.open()
        ttl = self.ticker.leader_ttl_ms
        # a predecessor that died without letting go holds the key until it lapses: wait that out
        deadline = time.monotonic() + 1.5 * ttl / 1000
        while not (got := await self.store.acquire_leadership(self.instance, ttl)):
            if time.monotonic() > deadline:
                break
            log.warning("the leader key is held by another instance; waiting up to %.0f s", 1.5 * ttl / 1000)
            await asyncio.sleep(0.5)
        if not got:
            await self.store.close()
            raise LeaderLost(
                "another Pharos instance is ticking this airspace (it holds the leader key in the store); "
                "stop it first or give this one another --redis-url / PHAROS_REDIS_PREFIX"
            )
        await actions.restore(self)
        # latency: what is loaded now (map grids, model, restored state) is never garbage; keep the
        # collector from rescanning it, and collect the young generation less often (each tick
        # allocates ~10^4 short-lived objects; a full pass over 10^5+ live ones costs 10–100 ms)
        gc.collect()
        gc.freeze()
        gc.set_threshold(*self.settings.gc_threshold)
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
        with contextlib.suppress(Exception):
            await self.store.release_leadership(self.instance)
        await self.store.close()

    async def _insecure_warning(self) -> None:
        while True:
            log.warning("--insecure-no-auth: every request is treated as admin; never run this in production")
            await asyncio.sleep(60)
