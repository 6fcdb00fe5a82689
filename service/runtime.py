"""The running service: engine + store + tokens + connections, and the tick loop that ties them.

One tick: ``engine.step`` (observe → policy → shield → leases) → ``store.commit_tick`` (leases are
durable before anyone sees them) → every UAV socket gets its lease, every operator socket a diff.
Sockets are fed through one-slot mailboxes: a slow client skips to the newest lease instead of
queueing old ones or holding up the tick.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import logging
import math
import secrets
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from airspace.geodesy import EnuFrame
from airspace.leases import KIND_LABELS, STATE_LABELS, LeaseKind
from airspace.osm import load_map
from airspace.policy import load_policy
from airspace.scenario import load_scenario
from airspace.world import World

from . import actions
from .auth import Tokens
from .engine import Engine
from .settings import Settings
from .store import LeaderLost, Store, open_store

log = logging.getLogger("pharos.service")


def load_world(path: Path) -> World:
    """A ``pharos.map/1`` or ``pharos.scenario/1`` file's world."""
    head = json.loads(Path(path).read_text())
    fmt = head.get("format") if isinstance(head, dict) else None
    if fmt == "pharos.scenario/1":
        return load_scenario(path).to_world()
    return load_map(path)


class RawFrames:
    """Text frames written straight to the transport of one uvicorn ``websockets-sansio`` socket.

    The fan-out writes ~10^4 lease frames a second; through the ASGI ``send`` each costs a
    coroutine, an event wait, a websockets ``Frame`` and its serialisation (~9 µs of Python on top
    of the ~4 µs system call). A server-to-client text frame is just a 2–10 byte header and the
    UTF-8 text (RFC 6455 §5.2: FIN, opcode 1, no mask), so it is built here and written whole,
    between any of the server's own frames (pings, closes). A connection with permessage-deflate
    still reads it: a frame without RSV1 is an uncompressed message (RFC 7692 §6), and the
    compressor's context never sees it.
    """

    __slots__ = ("conn", "open", "proto", "transport")

    def __init__(self, proto) -> None:
        from websockets.protocol import State

        self.proto = proto
        self.conn = proto.conn
        self.transport = proto.transport
        self.open = State.OPEN

    @classmethod
    def of(cls, send) -> RawFrames | None:
        """For the ``send`` of a uvicorn sansio socket, None for anything else."""
        proto = getattr(send, "__self__", None)
        needed = ("conn", "transport", "writable", "close_sent", "disconnected")
        if proto is None or not all(hasattr(proto, a) for a in needed) or proto.transport is None:
            return None
        if not hasattr(proto.conn, "state"):
            return None
        return cls(proto)

    def write(self, text: str) -> bool:
        """Write one text frame now; False (nothing written) when the socket is paused by a slow
        reader, closing or gone."""
        p = self.proto
        if p.disconnected or p.close_sent or not p.writable.is_set() or self.conn.state is not self.open:
            return False
        data = text.encode()
        n = len(data)
        if n < 126:
            head = bytes((0x81, n))
        elif n < 65536:
            head = b"\x81\x7e" + n.to_bytes(2, "big")
        else:
            head = b"\x81\x7f" + n.to_bytes(8, "big")
        try:
            self.transport.write(head + data)
        except (OSError, RuntimeError):
            return False  # the connection is going away: the sender task finds out and ends
        return True


class Mailbox:
    """The newest message for one socket, and a flag that there is one."""

    __slots__ = ("busy", "closing", "event", "latest", "raw", "send", "tick", "token_id")

    def __init__(self, token_id: str = "", send=None) -> None:
        self.event = asyncio.Event()
        self.latest: str | None = None
        self.tick = -1
        self.token_id = token_id
        self.closing: tuple[int, str] | None = None
        #: the raw ASGI send of a uvicorn ``websockets-sansio`` socket, for ``try_send``
        self.send = send
        self.raw = RawFrames.of(send) if send is not None else None
        #: its sender task is sending (or has a message waiting): keep to the mailbox, in order
        self.busy = False

    def try_send(self, text: str) -> bool:
        """Send at once, without a task switch, if the socket takes it right away.

        uvicorn's sansio ``send`` writes to the transport synchronously unless the transport is
        paused (a slow reader), in which case it suspends at its very first ``await``, before
        doing anything. So: run the coroutine one step; if it finished, the frame is written; if
        it suspended, close it (nothing was sent) and let the mailbox carry the message.
        (With ``RawFrames`` for the socket, the frame is written straight to the transport.)"""
        if self.raw is not None:
            return self.raw.write(text)
        coro = self.send({"type": "websocket.send", "text": text})
        try:
            coro.send(None)
        except StopIteration:
            return True
        except Exception:
            return False  # a closed socket: the sender task finds out and ends
        coro.close()
        return False

    def put(self, text: str) -> None:
        self.latest = text
        self.busy = True
        self.event.set()

    def close(self, code: int, reason: str) -> None:
        """Ask the socket's sender to close it (deregistered UAV, revoked token)."""
        self.closing = (code, reason)
        self.event.set()

    async def get(self) -> str | None:
        """The newest message, or None once the socket is to be closed (see ``closing``)."""
        self.busy = False
        await self.event.wait()
        self.busy = True
        self.event.clear()
        if self.closing is not None:
            return None
        text, self.latest = self.latest, None
        assert text is not None
        return text


UAV_FIELDS = (
    "x y z vx vy vz min_x min_y min_z max_x max_y max_z version dest_x dest_y dest_z telemetry_age violations"
).split()
ROW_AGE = UAV_FIELDS.index("telemetry_age")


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
        self.uav_boxes: dict[int, set[Mailbox]] = {}
        self.operator_boxes: set[Mailbox] = set()
        self.instance = secrets.token_hex(6)
        #: telemetry accepted since the last commit that persisted it (``actions.ingest``):
        #: id → (position, velocity, t, received_at)
        self.pending_telemetry: dict[str, tuple[list[float], list[float], float, float]] = {}
        #: (tick, time, tick ms, step ms, UAVs, h.f., entropy, conflicts, telemetry so far, fan-out
        #: ms), 10 minutes
        self.history: deque[tuple] = deque(maxlen=int(600_000 / settings.tick_ms))
        self.ready = False
        self.last_tick_at = 0.0
        self.last_fanout_ms = 0.0
        self.last_prepare_ms = 0.0
        self._tasks: list[asyncio.Task] = []
        self._stopping = False
        #: the loop time the next tick is due: once it has come, socket handlers wait for the tick
        #: (``tick_passed``) instead of taking their turn before it
        self.tick_due = math.inf
        self._gate: asyncio.Future | None = None
        self._op_prev: dict[str, tuple] = {}
        self._op_humans: list | None = None

    # --- life cycle ----------------------------------------------------------------------------

    async def start(self) -> None:
        await self.store.open()
        ttl = self._leader_ttl_ms()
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
        self._tasks.append(asyncio.create_task(self._tick_loop(), name="pharos-tick"))
        if self.settings.insecure_no_auth:
            self._tasks.append(asyncio.create_task(self._insecure_warning(), name="pharos-insecure"))
        self.ready = True

    async def stop(self) -> None:
        self.ready = False
        self._stopping = True  # the tick loop also ends on this, should a cancellation get lost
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

    def _leader_ttl_ms(self) -> int:
        return int(max(3000, 20 * self.settings.tick_ms))

    async def _insecure_warning(self) -> None:
        while True:
            log.warning("--insecure-no-auth: every request is treated as admin; never run this in production")
            await asyncio.sleep(60)

    # --- the tick ------------------------------------------------------------------------------

    async def tick_passed(self) -> None:
        """Wait until the tick that is due has run (see ``tick_due``). Under a telemetry flood
        every socket has messages ready, and each turn of the event loop serves them all before a
        due timer's callback: at 1,000 sockets the flood phase of ``pharos bench service`` started
        ticks 120–750 ms late. Handlers that find the tick due step aside here instead."""
        if self._gate is None:
            self._gate = asyncio.get_running_loop().create_future()
        await self._gate

    def _open_gate(self, next_due: float) -> None:
        self.tick_due = next_due
        if self._gate is not None:
            self._gate.set_result(None)
            self._gate = None

    async def _tick_loop(self) -> None:
        try:
            await self._ticks()
        finally:  # no handler may wait for a tick that will not come
            self._open_gate(math.inf)

    async def _ticks(self) -> None:
        loop = asyncio.get_running_loop()
        period = self.settings.tick_ms / 1000.0
        e = self.engine
        due = loop.time()
        renew_every = max(1, int(round(1.0 / period)))
        while not self._stopping:
            start = loop.time()
            t0 = time.perf_counter()
            late = start - due
            if late > period:
                e.ticks_late += 1
                log.warning("tick %d started %.1f ms late (the event loop was busy)", e.tick + 1, late * 1e3)
            result, ready_at = None, None
            try:
                if e.tick % renew_every == 0 and not await self.store.acquire_leadership(
                    self.instance, self._leader_ttl_ms()
                ):
                    log.error("lost the leader key to another instance: this one stops ticking")
                    self.ready = False
                    return
                result = e.step(publish=False)
                await self._commit(result)
                e.publish(result)  # durable now: readers and sockets may see it
                ready_at = time.perf_counter()
                self._publish(result)
            except asyncio.CancelledError:
                raise
            except Exception:  # a failing tick is logged and retried next period, never silent
                log.exception("tick %d failed", e.tick)
                self.ready = False
            else:
                self.ready = True
            # the tick: decide, persist, make current; the fan-out (writing each UAV's frame) is
            # timed apart, and so is preparing the next tick; together they must fit in the period
            done = time.perf_counter()
            prepare_ms = 0.0
            if result is not None:
                try:
                    prepare_ms = e.prepare()
                except Exception:  # only a head start lost: the next tick searches itself
                    log.exception("preparing tick %d failed", e.tick + 1)
            took = time.perf_counter() - t0
            ms = ((ready_at or done) - t0) * 1e3
            fanout_ms = (done - ready_at) * 1e3 if ready_at is not None else 0.0
            e.last_tick_ms = ms
            self.last_fanout_ms = fanout_ms
            self.last_tick_at = time.time()
            e.tick_ms_history.append(ms)
            at = round(self.last_tick_at, 3)
            step_ms = round(result.compute_ms, 3) if result is not None else 0.0
            row = (
                e.tick,
                at,
                round(ms, 3),
                step_ms,
                len(e.slot_of),
                round(e.hf, 6),
                round(e.window.entropy()[0], 4),
                e.conflicts,
                e.telemetry_total,
                round(fanout_ms, 3),
                round(prepare_ms, 3),
            )
            self.history.append(row)
            self.last_prepare_ms = prepare_ms
            if took > period:
                e.ticks_overrun += 1
                log.warning("tick %d took %.1f ms + %.1f ms fan-out + %.1f ms preparing the next, "
                            "more than its %.0f ms period", e.tick, ms, fanout_ms, prepare_ms,
                            period * 1e3)  # fmt: skip
            # the next tick starts one period after this one started, never sooner, even after a
            # late tick: a lease issued now stays reserved for the lease_ticks periods it is valid
            due = max(due + period, start + period)
            self._open_gate(due)
            now = loop.time()
            await asyncio.sleep(due - now)

    async def _commit(self, result) -> None:
        e = self.engine
        # telemetry is persisted every telemetry_persist_ticks ticks (what a restart needs is the
        # registry and the leases; positions come back with the next reports anyway)
        taken: dict[str, tuple] = {}
        if self.store.persistent and result.tick % self.settings.telemetry_persist_ticks == 0:
            taken, self.pending_telemetry = self.pending_telemetry, {}  # later reports: the next commit
        elif not self.store.persistent:
            self.pending_telemetry.clear()
        telemetry = {
            uav_id: f'{{"position":{_fvec(p)},"velocity":{_fvec(v)},"t":{t!r},"received_at":{rx!r}}}'
            for uav_id, (p, v, t, rx) in taken.items()
        }
        leases = {u: t for u, t in zip(result.uav_ids, result.texts, strict=True)}
        pedestrians = None
        if e.humans_changed and self.store.persistent:
            pedestrians = {
                k: {"position": [h[0], h[1]], "velocity": [h[2], h[3]], "expires_at": h[4]}
                for k, h in e.humans.items()
            }
            e.humans_changed = False
        try:
            await self.store.commit_tick(result.tick, telemetry, leases, pedestrians)
        except Exception:
            for uav_id, report in taken.items():  # not persisted: the next commit tries again
                if uav_id in e.slot_of:
                    self.pending_telemetry.setdefault(uav_id, report)
            e.humans_changed = e.humans_changed or pedestrians is not None
            raise

    def _publish(self, result) -> None:
        """The fan-out: each new lease to its UAV's sockets, then the operators' frames."""
        boxes = self.uav_boxes
        if boxes:
            ids = self.engine.ids
            for slot, uav, text in zip(result.slots.tolist(), result.uav_ids, result.texts, strict=True):
                if ids[slot] == uav:
                    for box in boxes.get(slot, ()):
                        if box.send is None or box.busy or not box.try_send(text):
                            box.put(text)
        if self.operator_boxes:
            diff = self.operator_frame(diff=True)
            snapshot = None
            for box in self.operator_boxes:
                if box.tick == result.tick - 1:
                    box.put(diff)
                else:
                    if snapshot is None:
                        snapshot = self.operator_frame(diff=False)
                    box.put(snapshot)
                box.tick = result.tick
        else:
            self._op_prev.clear()

    def close_sockets(
        self, token_id: str | None = None, slot: int | None = None, *, code: int, reason: str
    ) -> None:
        """Close the sockets opened with a token, or those of one UAV."""
        boxes = list(self.operator_boxes) + [b for bs in self.uav_boxes.values() for b in bs]
        if slot is not None:
            boxes = list(self.uav_boxes.get(slot, ()))
        for box in boxes:
            if token_id is None or box.token_id == token_id:
                box.close(code, reason)

    # --- views ---------------------------------------------------------------------------------

    def operator_frame(self, diff: bool) -> str:
        """The operator stream's message for this tick: a full ``snapshot``, or a ``diff`` with
        the UAVs whose row changed since the previous tick's frame (telemetry age alone does not
        count) and the ids removed since. Only the tick's publish step builds diffs.

        ``uavs`` is columnar: ``id``, ``state``, ``kind`` lists and ``rows`` of ``UAV_FIELDS``
        numbers (null where unknown: no telemetry, no lease, no destination)."""
        e = self.engine
        now = time.time()
        ids = list(e.slot_of)
        slots = np.fromiter(e.slot_of.values(), dtype=np.int64, count=len(ids))
        m = self._uav_matrix(slots, now)
        state = [STATE_LABELS[x] for x in e.state[slots].tolist()]
        kind = [KIND_LABELS[x] for x in e.leases.kind[slots].tolist()]
        if diff:
            key = np.nan_to_num(np.delete(m, ROW_AGE, axis=1), nan=1e300).tolist()
            cur = {u: (st, k, *row) for u, st, k, row in zip(ids, state, kind, key, strict=True)}
            prev = self._op_prev
            pick = [i for i, u in enumerate(ids) if prev.get(u) != cur[u]]
            removed = [u for u in prev if u not in cur]
            self._op_prev = cur
        else:
            pick, removed = list(range(len(ids))), []
        rows = json.dumps(m[pick].tolist(), separators=(",", ":")).replace("NaN", "null")
        humans = json.dumps(
            [
                [k, round(h[0], 2), round(h[1], 2), round(h[2], 2), round(h[3], 2)]
                for k, h in e.humans.items()
            ],
            separators=(",", ":"),
        )
        head: dict[str, Any] = {
            "type": "diff" if diff else "snapshot",
            "tick": e.tick,
            "time": round(now, 3),
            "removed": removed,
            "metrics": self.metrics(),
        }
        if not diff:
            head["uav_fields"] = UAV_FIELDS
            head["human_fields"] = ["id", "x", "y", "vx", "vy"]
        uavs = json.dumps(
            {
                "id": [ids[i] for i in pick],
                "state": [state[i] for i in pick],
                "kind": [kind[i] for i in pick],
            },
            separators=(",", ":"),
        )
        return (
            json.dumps(head, separators=(",", ":"))[:-1]
            + f',"uavs":{uavs[:-1]},"rows":{rows}}},"humans":{humans}}}'
        )

    def _uav_matrix(self, slots: np.ndarray, now: float) -> np.ndarray:
        """(n, len(UAV_FIELDS)) numbers of the given slots, NaN where unknown."""
        e, leases = self.engine, self.engine.leases
        leased = (leases.kind[slots] != LeaseKind.NONE)[:, None]
        lo, hi = leases.metres(leases.lo[slots], leases.hi[slots])
        has_tel = ~np.isnan(e.tel_rx[slots])[:, None]
        return np.concatenate(
            [
                np.where(has_tel, np.round(e.pos[slots], 2), np.nan),
                np.where(has_tel, np.round(e.vel[slots], 2), np.nan),
                np.where(leased, lo, np.nan),
                np.where(leased, hi, np.nan),
                leases.version[slots, None].astype(np.float64),
                np.where(e.has_dest[slots, None], np.round(e.dest[slots], 2), np.nan),
                np.round(now - e.tel_rx[slots, None], 2),
                e.violations[slots, None].astype(np.float64),
            ],
            axis=1,
        )

    def metrics(self) -> dict[str, Any]:
        e = self.engine
        hist = np.array(e.tick_ms_history) if e.tick_ms_history else np.zeros(1)
        raw, norm = e.window.entropy()
        return {
            "tick": e.tick,
            "uavs": len(e.slot_of),
            "by_state": e.counts_by_state(),
            "humans": len(e.humans),
            "human_fear": round(e.hf, 6),
            "human_fear_avg": round(e.window.mean_fear(), 6),
            "spatial_entropy": round(raw, 4),
            "spatial_entropy_normalised": round(norm, 4),
            "window_ticks": len(e.window.keys),
            "conflicts": e.conflicts,
            "conflicts_total": e.conflicts_total,
            "violations_total": e.violations_total,
            "tick_ms": round(e.last_tick_ms, 3),
            "tick_ms_p50": round(float(np.percentile(hist, 50)), 3),
            "tick_ms_p99": round(float(np.percentile(hist, 99)), 3),
            "fanout_ms": round(self.last_fanout_ms, 3),
            "prepare_ms": round(self.last_prepare_ms, 3),
            "ticks_overrun": e.ticks_overrun,
            "ticks_late": e.ticks_late,
            "telemetry_total": e.telemetry_total,
            "telemetry_rejected": e.telemetry_rejected,
        }


def _fvec(v) -> str:
    return f"[{float(v[0])!r},{float(v[1])!r},{float(v[2])!r}]"
