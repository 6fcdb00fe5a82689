"""The load generator of ``pharos bench service``: N simulated UAVs in one process, each on its
own WebSocket (``loadgen.websocket``), reporting at 10 Hz and flying its leases by the client rule.

``loadgen.service_bench`` runs ``client_entry`` in each load-generator process: a spec file in
(server URL, UAVs with their tokens and starts, rate and phase lengths), a result file out.
"""

from __future__ import annotations

import asyncio
import json
import random
import time
from pathlib import Path

from airspace.leases import SIM_MAX_SPEED, LeaseFollower, LeaseMessage, Timing, contains_one, widened_one

from .websocket import HandshakeError, WebSocket, connect

# --- the load generator ----------------------------------------------------------------------

FLOOD_BURST = 20  # frames one UAV writes per turn when flat out, then it yields
MAX_ERRORS = 20
SLOTS = 100  # the ticker's send phases per period (1 ms apart at 10 Hz)

_scan = json.JSONDecoder().scan_once  # json.loads without its whitespace-skipping wrapper


class _Fleet:
    """What all simulated UAVs of this process share: counters, the phase, the send scheduler,
    and the messages received but not yet looked at.

    Checks are deferred: ``data_received`` only stamps and queues a lease, and the JSON work runs
    once the loop has read every socket that was ready. Otherwise the 1,000th socket of a tick
    would be stamped only after 999 leases had been parsed and checked, and the benchmark would
    report this process's own work as delivery latency."""

    def __init__(self, rate: float, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.period = 1.0 / rate
        self.latencies: list[float] = []
        self.outside = 0
        """Reports outside the lease they name (the protocol's compliance rule)."""
        self.refused = 0
        """Newer leases not flown by the client rule (the UAV not in them yet, or too late)."""
        self.missed = 0
        self.received = 0
        self.sent = 0
        self.errors: list[str] = []
        self.phase = "steady"  # → "flood" → "stop"
        self.pending: list[tuple[_Uav, str | bytes, float]] = []
        self.slots: list[list[_Uav]] = [[] for _ in range(SLOTS)]
        self.base = loop.time()
        self.next_slot = 0
        self.ticker: asyncio.TimerHandle | None = None

    def error(self, text: str) -> None:
        if len(self.errors) < MAX_ERRORS:
            self.errors.append(text)

    def received_message(self, uav: _Uav, message: str | bytes, now: float) -> None:
        if not self.pending:
            self.loop.call_soon(self._check_pending)
        self.pending.append((uav, message, now))

    def _check_pending(self) -> None:
        batch, self.pending = self.pending, []
        for uav, message, now in batch:
            uav.check(message, now)

    def schedule(self, uav: _Uav) -> None:
        """Steady reports for ``uav`` from a random phase of the period, as real UAVs' spread:
        one of ``SLOTS`` phases, all served by one timer. Measured at 1,000 UAVs: ~10% less CPU
        than a ``call_at`` per UAV and report (10,000 timer handles a second), ~25% less than a
        sleeping coroutine per UAV."""
        self.slots[random.randrange(SLOTS)].append(uav)
        if self.ticker is None:
            self.base = self.loop.time()
            self.next_slot = 0
            self.ticker = self.loop.call_at(self.base, self._tick)

    def _tick(self) -> None:
        """One timer for the whole fleet: every slot whose time has come (all of them since the
        last run, so a late wake-up catches up, as a late ``sleep`` did), then the next slot's."""
        self.ticker = None
        if self.phase != "steady":
            return
        # at least the slot this timer was set for: a timer may fire a little early (uvloop's
        # clock counts whole milliseconds), and waiting again for it would spin
        due = max(self.next_slot, int((self.loop.time() - self.base) / self.period * SLOTS))
        while self.next_slot <= due:
            now = time.time()
            for uav in self.slots[self.next_slot % SLOTS]:
                uav.report(now)
            self.next_slot += 1
        self.ticker = self.loop.call_at(self.base + self.next_slot * self.period / SLOTS, self._tick)

    def stop_steady(self) -> None:
        if self.ticker is not None:
            self.ticker.cancel()
            self.ticker = None


class _Uav:
    """One simulated UAV: reports its position at ``rate`` Hz (no coroutine of its own), and flies
    its leases by the protocol's client rule (``LeaseFollower``), so every report lies in the lease
    it names; that is checked too (``contains_one``, the core's compliance test)."""

    __slots__ = ("box", "encoded", "fleet", "flooding", "follower", "id", "payload", "tick", "token", "ws")

    def __init__(self, fleet: _Fleet, spec: dict, period: float) -> None:
        self.fleet = fleet
        self.id: str = spec["id"]
        self.token: str = spec["token"]
        self.follower = LeaseFollower(spec["start"], time.time(), SIM_MAX_SPEED, period)
        self.box: tuple[float, ...] | None = None  # the lease flown, widened by TOL, for ``contains_one``
        self.tick: int | None = None  # of the newest lease received
        self.ws: WebSocket | None = None
        self.payload: bytes | None = None  # the newest report, encoded
        self.encoded = 0.0  # when the payload's position was taken
        self.flooding = False

    async def run(self, url: str) -> None:
        """Connect, then join the send schedule."""
        f = self.fleet
        try:
            ws = await connect(
                f"{url}/v1/uavs/{self.id}/ws",
                {"Authorization": f"Bearer {self.token}"},
                lambda message, now: f.received_message(self, message, now),
            )
        except (OSError, HandshakeError, TimeoutError) as e:
            f.error(f"{self.id}: {str(e) or type(e).__name__}")
            return
        self.ws = ws
        ws.on_writable = self._writable
        ws.on_closed = self._closed
        if ws.closed.done():  # closed in the same breath as the 101 (Pharos's auth failures)
            self._closed(ws)
            return
        if f.phase == "stop":
            ws.close()
        elif f.phase == "flood":
            self.flood()
        else:
            f.schedule(self)

    def report(self, now: float | None = None) -> None:
        """One telemetry message, unless the socket is closed or its buffer full (a server that
        is not reading: skip the report rather than queue it): where the UAV is at ``now``, or,
        flat out (no ``now``), the last report again while it flies the same lease (inside it, so
        it still complies; encoding every one would cost the flood most of its rate)."""
        ws = self.ws
        if ws is None or ws.paused or ws.closed.done():
            return
        payload, f = self.payload, self.follower
        # where it is, and the lease it flies; a UAV holding since the last one: that one again
        if payload is None or (now is not None and self.encoded < f.holds_from):
            t = time.time() if now is None else now
            p, v = f.position(t), f.version
            if self.box is not None and not contains_one(self.box, *p):
                self.fleet.outside += 1
            payload = self.payload = f'{{"position":[{p[0]},{p[1]},{p[2]}],"lease_version":{v}}}'.encode()
            self.encoded = t
        ws.send_text(payload)
        self.fleet.sent += 1

    def flood(self) -> None:
        if not self.flooding:
            self.flooding = True
            self.fleet.loop.call_soon(self._burst)

    def _burst(self) -> None:
        """Flood phase: a burst of reports, then give the loop back (leases get read) and come
        again, until the transport says its buffer is full (``resume_writing`` restarts it)."""
        ws = self.ws
        if ws is None or ws.closed.done() or self.fleet.phase != "flood":
            self.flooding = False
            return
        for _ in range(FLOOD_BURST):
            if ws.paused:
                self.flooding = False
                return
            self.report()
        self.fleet.loop.call_soon(self._burst)

    def _writable(self) -> None:
        if self.fleet.phase == "flood" and not self.flooding:
            self.flooding = True
            self.fleet.loop.call_soon(self._burst)

    def stop(self) -> None:
        if self.ws is not None:
            self.ws.close()

    def _closed(self, ws: WebSocket) -> None:
        """Report a socket that ended before we asked it to (auth failure, deregistered, a
        protocol error, the server gone)."""
        if ws.error is not None:
            self.fleet.error(f"{self.id}: {ws.error}")
        elif ws.close_code is not None and not (self.fleet.phase == "stop" and ws.close_code == 1000):
            self.fleet.error(
                f"{self.id}: closed by the server with {ws.close_code} {ws.close_reason}".rstrip()
            )

    def check(self, message: str | bytes, now: float) -> None:
        """A message from the server, ``now`` being when its bytes arrived: count it, time it, and
        offer a lease to the follower (from then on the reports name it, if it took it)."""
        f = self.fleet
        text = message.decode() if isinstance(message, bytes) else message
        try:
            d = _scan(text, 0)[0]
        except (StopIteration, ValueError):
            d = None
        if not isinstance(d, dict) or d.get("type") != "lease":
            f.error(f"{self.id}: {text[:200]}")
            return
        f.received += 1
        f.latencies.append(now - d["issued_at"])
        if self.tick is not None and d["tick"] > self.tick + 1:
            f.missed += d["tick"] - self.tick - 1  # a slow socket gets only the newest lease
        self.tick = d["tick"]
        follower = self.follower
        if d["version"] <= follower.version:
            return  # the lease it flies, issued again (or a duplicate): nothing to do
        if follower.offer(LeaseMessage(d), now):  # (adopted when its bytes came)
            self.box = widened_one(d["min"], d["max"])
            self.payload = None
        else:
            f.refused += 1


async def client_main(spec: dict) -> dict:
    """The load generator: warm-up, ``seconds`` at ``rate`` Hz per UAV, ``flood_seconds`` flat out
    → per-phase counts and lease latencies, reports outside the lease they name, leases the client
    rule refused, ticks skipped, and errors. The warm-up starts once every socket is open;
    ``tick_ms`` (default ``Timing.tick_ms``) is the server's tick."""
    fleet = _Fleet(spec["rate"], asyncio.get_running_loop())
    period = spec.get("tick_ms", Timing.tick_ms) / 1000  # the server's tick: a lease is flown in one
    uavs = [_Uav(fleet, u, period) for u in spec["uavs"]]
    # every socket open (or refused) before the warm-up starts, however long that takes
    await asyncio.gather(*(u.run(spec["url"]) for u in uavs), return_exceptions=True)
    await asyncio.sleep(spec["warmup"])
    fleet.latencies.clear()
    t0, sent0, recv0 = time.time(), fleet.sent, fleet.received
    await asyncio.sleep(spec["seconds"])
    t1, sent1, recv1 = time.time(), fleet.sent, fleet.received
    steady = {
        "latencies": list(fleet.latencies),
        "sent": sent1 - sent0,
        "received": recv1 - recv0,
        "t": [t0, t1],
    }
    fleet.phase = "flood"
    fleet.stop_steady()
    for u in uavs:
        if u.ws is not None:
            u.flood()
    f0, fs0 = time.time(), fleet.sent
    await asyncio.sleep(spec["flood_seconds"])
    f1, fs1 = time.time(), fleet.sent
    fleet.phase = "stop"
    for u in uavs:
        u.stop()
    await asyncio.gather(*(u.ws.wait_closed() for u in uavs if u.ws is not None))
    return {
        "steady": steady,
        "flood": {"sent": fs1 - fs0, "t": [f0, f1]},
        "outside": fleet.outside,
        "refused": fleet.refused,
        "missed": fleet.missed,
        "errors": fleet.errors,
    }


def client_entry(spec_path: str, out_path: str) -> None:
    """Run ``client_main`` on the spec in ``spec_path`` (on uvloop when installed), write its
    result to ``out_path`` as JSON."""
    spec = json.loads(Path(spec_path).read_text())
    try:
        import uvloop

        uvloop.install()
    except ImportError:
        pass
    result = asyncio.run(client_main(spec))
    Path(out_path).write_text(json.dumps(result))
