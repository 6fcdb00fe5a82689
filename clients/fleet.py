"""``pharos fleet``: N simulated UAVs that fly only inside their leases, all in one event loop.

Each UAV registers at a free cell of the server's map with a destination, opens its socket, and
flies by the protocol's client rule (``airspace.leases.LeaseFollower``): it takes a newer lease only
from inside it and only if it can reach the target before the lease lapses, flies straight to the
target clamped to the box, and holds once the lease has lapsed. It reports position and velocity at
10 Hz naming the lease it flies, and gets a new destination when the server says it arrived (a
hover lease at its destination). The fleet checks itself by the protocol's compliance rule: every
reported position lies in the lease the report names.

It rides out an outage of the server: its requests and sockets retry, each UAV sends its
destination again once its socket is back (the intent may have been lost with the server), a UAV
the server no longer knows (a store wiped by the restart) is registered again where it is, and
the tick clock is learnt afresh. A server away for longer than ``give_up`` seconds ends the run
with ``TransportError``.

Operators' commands (hold, land, resume) need nothing of the fleet: the server's leases hold or
land its UAVs, the fleet flies them as any others, and the server keeps a command through a
destination sent again or a registration restored from its store. A held or landed UAV never
"arrives" (its hover lease is not at its destination), so it keeps its destination for when it
is resumed, and it is not lost. With ``echo``, each status line reads the UAVs' states and says
who became held, landing or landed (and who flies again), with the counts in the status line.

    report = run_fleet("http://127.0.0.1:8000", 50, admin_token, seconds=30)
    assert not report.violations
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import secrets
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from airspace.leases import SIM_MAX_SPEED, LeaseFollower, contains
from airspace.world import GeoOrigin, World

from .sdk import (
    APIError,
    AsyncPharosClient,
    AuthError,
    Conflict,
    Gone,
    Lease,
    MapView,
    NotFound,
    PharosError,
    Registration,
    TransportError,
    UavSocket,
    server_unavailable,
)
from .signals import stop_on_signals

Vec3 = tuple[float, float, float]
DEFAULT_PERIOD = 0.1  # seconds: the server's default tick, until leases show the real one
COMMANDED = ("held", "landing", "landed")  # the states of an operator's hold or land
SAID = 20  # state changes said one by one per status line (then a count)


@dataclass
class FleetConfig:
    """What ``run_fleet`` simulates."""

    server: str
    """Base URL of the Pharos server."""
    uavs: int
    """How many UAVs to fly."""
    token: str
    """Admin token (registers and deregisters the UAVs, sets their destinations)."""
    seconds: float | None = None
    """Stop after this long (None: until SIGINT/SIGTERM or the ``stop`` event)."""
    seed: int | None = None
    """Seed of start cells and destinations (None: a fresh one)."""
    keep: bool = False
    """Leave the UAVs registered at the end."""
    prefix: str = "sim"
    """UAV ids are ``{prefix}-{run}-{k}``, ``run`` a random tag of this run."""
    rate: float = 10.0
    """Telemetry reports per second per UAV."""
    radius: float = 40.0
    """New destinations are drawn within this many metres (at least ``min_trip`` away)."""
    min_trip: float = 5.0
    max_speed: float = SIM_MAX_SPEED
    """m/s: a UAV that got its lease late arrives late rather than fly faster than this (the
    server refuses reports faster than its max_speed, 20 m/s by default)."""
    status_every: float = 1.0
    """Seconds between status lines."""
    give_up: float = 60.0
    """Seconds the server may stay unreachable before the fleet stops with ``TransportError``."""


@dataclass(frozen=True)
class Violation:
    uav_id: str
    t: float
    position: Vec3
    lease_version: int
    """The lease the report names."""
    lease_tick: int
    lease_min: Vec3
    lease_max: Vec3

    def __str__(self) -> str:
        p = ", ".join(f"{v:.3f}" for v in self.position)
        return (
            f"violation: {self.uav_id} reported ({p}) at {self.t:.3f} outside the lease it names, version "
            f"{self.lease_version} of tick {self.lease_tick}: {list(self.lease_min)}–{list(self.lease_max)}"
        )


@dataclass
class FleetReport:
    uav_ids: list[str]
    seconds: float
    arrivals: int = 0
    leases: int = 0
    reports: int = 0
    holds: int = 0
    """Leases that lapsed without a newer one (the UAV held where it was)."""
    too_late: int = 0
    """Newer leases the follower did not take (late: the UAV was not inside yet, or could not
    reach the target before the lease lapsed): it kept to the one it had and went on naming it,
    so the server issued the lease again."""
    refused: list[str] = field(default_factory=list)
    """What the server refused: reports (its error messages) and new destinations."""
    violations: list[Violation] = field(default_factory=list)
    lost: dict[str, str] = field(default_factory=dict)
    """UAVs whose session ended early, and why."""
    reconnections: int = 0
    """Times a UAV's socket connected again after losing the server."""
    registered_again: int = 0
    """UAVs registered again because the server no longer knew them (its store was wiped)."""
    commanded: dict[str, str] = field(default_factory=dict)
    """UAVs held, landing or landed on an operator's command (as the last status line read them)."""
    latency: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))
    """Seconds from each lease's issue to its receipt (the newest 100,000)."""

    def latency_ms(self) -> tuple[float, float, float]:
        """Lease latency p50, p99 and max in milliseconds (zeros before the first lease)."""
        if not self.latency:
            return 0.0, 0.0, 0.0
        p50, p99, top = np.percentile(np.array(self.latency), [50, 99, 100]) * 1e3
        return float(p50), float(p99), float(top)

    def status(self, elapsed: float, leases_per_s: float) -> str:
        """One line: UAVs flying, arrivals, leases/s and their latency, reports, violations."""
        return (
            f"fleet {elapsed:6.1f} s: {len(self.uav_ids) - len(self.lost)} UAVs · {self.arrivals} arrivals · "
            f"{leases_per_s:.0f} leases/s (p99 {self.latency_ms()[1]:.0f} ms) · {self.reports} reports · "
            f"{len(self.violations)} violations"
            + (f" · {self.too_late} too late to fly" if self.too_late else "")
            + (f" · {len(self.refused)} refused" if self.refused else "")
            + "".join(f" · {n} {s}" for s in COMMANDED if (n := sum(v == s for v in self.commanded.values())))
            + (f" · {len(self.lost)} lost" if self.lost else "")
            + (f" · {self.reconnections} reconnections" if self.reconnections else "")
            + (f" · {self.registered_again} registered again" if self.registered_again else "")
        )


def world_from_map(view: MapView) -> World:
    """The ``World`` of the server's ``GET /v1/airspace/map``."""
    buildings = np.array([[b.min, b.max] for b in view.buildings], dtype=np.float64).reshape(-1, 2, 3)
    origin = None if view.origin is None else GeoOrigin(view.origin.lat, view.origin.lon, view.origin.alt)
    return World(view.min, view.max, view.cell, buildings, origin, [b.id for b in view.buildings])


class TickClock:
    """The server's tick period, from the gaps between consecutive leases: the shortest of the
    last few, because ticks are never closer than a period while a late one (a busy server, a
    store that hung) stretches a gap, and a period taken too long makes the UAV dawdle out of
    step with its leases, which it then refuses as too late. ``reset()`` after a reconnect: the
    server may have come back with another period."""

    def __init__(self, default: float = DEFAULT_PERIOD, window: int = 32):
        self.default = default
        self.gaps: deque[float] = deque(maxlen=window)
        self.period = default

    def observe(self, before: Lease, lease: Lease) -> None:
        ticks = lease.tick - before.tick
        if ticks > 0:
            gap = (lease.valid_from - before.valid_from) / ticks
            if 0.0 < gap < 10.0:
                self.gaps.append(gap)
                self.period = min(self.gaps)

    def reset(self) -> None:
        self.gaps.clear()
        self.period = self.default


class Destinations:
    """Destination-eligible cell centres of the world, drawn near a UAV, one UAV per cell."""

    def __init__(self, world: World, rng: np.random.Generator):
        self.rng = rng
        self.centres = world.cell_centre(world.key_to_index(world.destination_keys))  # (K, 3)
        self.taken: set[Vec3] = set()

    def draw(self, near: Vec3, radius: float, min_trip: float) -> Vec3:
        """A free cell centre between ``min_trip`` and ``radius`` metres from ``near``: random
        candidates first (cheap: this runs in the event loop), then every cell if none fits."""
        for pool in (self.rng.integers(0, len(self.centres), size=256), np.arange(len(self.centres))):
            d2 = np.sum((self.centres[pool] - np.asarray(near)) ** 2, axis=1)
            for k in pool[(d2 <= radius * radius) & (d2 >= min_trip * min_trip)]:
                c = tuple(float(v) for v in self.centres[k])
                if c not in self.taken:
                    self.taken.add(c)
                    return c
        raise RuntimeError(f"no free destination between {min_trip} and {radius} m of {near}")

    def release(self, c: Vec3 | None) -> None:
        self.taken.discard(c)


class SimUav:
    """One simulated UAV: a ``LeaseFollower`` and its reports.

    Leases and reports share one task, and every lease already received is offered to the
    follower before the next report goes out; each report names the lease it flies
    (``lease_version``), so a lease that arrives late only holds the UAV a tick longer, it never
    sends the server's plan ahead of it. A lease the follower does not take (the UAV is not inside
    it, or cannot reach its target before it lapses) is not flown nor named: the server issues it
    again with a fresh validity.

    After its socket reconnects it sends its destination again (the server that answered the
    last one may have died before keeping it); when the server no longer knows it (4401/4404
    after a store was wiped) it registers again where it is, with a fresh follower.
    """

    def __init__(self, fleet: Fleet, uav_id: str, token: str, start: Vec3, destination: Vec3, now: float):
        self.fleet, self.id, self.token = fleet, uav_id, token
        self.destination: Vec3 | None = destination
        self.follower = LeaseFollower(start, now, fleet.config.max_speed, fleet.clock.period)
        self.lapsed = False
        """The lease flown lapsed without a newer one (counted once in ``holds``)."""
        self.mission: asyncio.Task | None = None  # the destination being sent
        #: the last destination sent failed on a server that went away: sent again once it is back
        self.resend = False

    async def run(self, client: AsyncPharosClient) -> None:
        try:
            while True:
                try:
                    return await self.session(client)
                except Gone:
                    raise  # deregistered on purpose: not ours to undo
                except (AuthError, NotFound):
                    if not await self.register_again(client):
                        raise
        finally:
            if self.mission is not None:
                self.mission.cancel()

    async def register_again(self, client: AsyncPharosClient) -> bool:
        """Register again where it is if the server does not know it (any more); False if it does
        (then its token was revoked: the refusal stands)."""
        f = self.fleet
        try:
            await client.get_uav(self.id)
            return False
        except NotFound:
            pass
        now = time.time()
        here = self.follower.position(now)
        reg = await f.register(client, self.id, here, self.destination)
        self.token = reg.token
        self.follower = LeaseFollower(here, now, f.config.max_speed, f.clock.period)
        self.lapsed = False
        f.report.registered_again += 1
        return True

    async def session(self, client: AsyncPharosClient) -> None:
        """One socket session: reports at ``rate`` Hz, leases offered as they come."""
        f = self.fleet
        loop = asyncio.get_running_loop()
        period = 1.0 / f.config.rate
        due = loop.time() + f.rng.random() * period  # each UAV reports on its own phase
        async with client.uav_socket(self.id, token=self.token) as socket:
            reconnections = 0
            while True:
                if socket.reconnections != reconnections:
                    reconnections = socket.reconnections
                    self.reconnected(client)
                if self.resend and (self.mission is None or self.mission.done()):
                    # (a PUT that was on its way when the server went, and failed after the socket
                    # was back: else the UAV hovers at its old destination, leased the same lease)
                    self.resend = False
                    self.send_destination(client)
                try:
                    lease = await socket.next_lease(timeout=max(0.0, due - loop.time()))
                except TimeoutError:
                    if socket.pending:
                        continue  # queued while the timeout fired: offer it first
                    await self.report(socket, time.time())
                    due = max(due + period, loop.time())  # after a stall, carry on, no burst
                    continue
                except APIError as e:
                    if socket.failure is not None:
                        raise  # the session is over (deregistered, token revoked, ...)
                    f.report.refused.append(f"{self.id}: {e}")
                    continue
                self.on_lease(lease, client, time.time())

    def reconnected(self, client: AsyncPharosClient) -> None:
        """Back on the socket after an outage: the server's tick clock is learnt afresh, and the
        destination is sent again (unless one is on its way)."""
        f = self.fleet
        f.report.reconnections += 1
        f.clock.reset()
        self.follower.period = f.clock.period
        if self.destination is not None and (self.mission is None or self.mission.done()):
            self.send_destination(client)

    def send_destination(self, client: AsyncPharosClient) -> None:
        sent = self.destination
        self.mission = asyncio.create_task(client.set_destination(self.id, sent))
        self.mission.add_done_callback(lambda task: self._mission_sent(task, sent))

    def on_lease(self, lease: Lease, client: AsyncPharosClient | None, now: float) -> None:
        f, follower = self.fleet, self.follower
        f.report.leases += 1
        f.report.latency.append(now - lease.issued_at)
        if follower.lease is not None:
            f.clock.observe(follower.lease, lease)
        follower.period = f.clock.period
        refused = follower.refused
        if not follower.offer(lease, now):
            f.report.too_late += follower.refused - refused  # 0 for a copy of the one it flies
            return
        self.lapsed = False
        arrived = (
            lease.action == "hover" and self.destination is not None and _same(lease.target, self.destination)
        )
        if arrived and (self.mission is None or self.mission.done()):
            f.report.arrivals += 1
            f.destinations.release(self.destination)
            self.destination = f.destinations.draw(lease.target, f.config.radius, f.config.min_trip)
            self.send_destination(client)

    def _mission_sent(self, task: asyncio.Task, sent: Vec3) -> None:
        if task.cancelled():
            return
        e = task.exception()
        if e is None:
            if not _same(task.result().destination or (math.nan,) * 3, sent):
                self.fleet.report.refused.append(f"{self.id}: destination {sent}: the server has another")
        elif server_unavailable(e):
            self.fleet.server_gone(e)
            self.resend = True
        elif not isinstance(e, NotFound) or isinstance(e, Gone):  # (unknown: registered again with it)
            self.fleet.report.refused.append(f"{self.id}: destination {sent}: {e}")

    async def report(self, socket: UavSocket, now: float) -> None:
        f, follower = self.fleet, self.follower
        lease = follower.lease
        if lease is not None and now > lease.valid_until and not self.lapsed:
            self.lapsed = True  # no newer lease taken in time: the follower holds (inside this one)
            f.report.holds += 1
        position = follower.position(now)
        self.check(position, now)
        # the lease it flies: the server plans its next move only once it knows the UAV has it
        await socket.send_telemetry(
            position, velocity=follower.velocity(now), t=now, lease_version=follower.version
        )
        f.report.reports += 1

    def check(self, p: Vec3, now: float) -> None:
        """The protocol's compliance rule on the report about to go out: inside the lease it names."""
        lease = self.follower.lease
        if lease is None or contains(np.asarray(lease.min), np.asarray(lease.max), np.asarray(p)):
            return
        self.fleet.violation(Violation(self.id, now, p, lease.version, lease.tick, lease.min, lease.max))


def _same(a: Sequence[float], b: Sequence[float]) -> bool:
    return all(abs(a[i] - b[i]) < 1e-6 for i in range(3))


class Fleet:
    def __init__(self, config: FleetConfig, echo: Callable[[str], None] | None):
        self.config, self.echo = config, echo
        seed = config.seed if config.seed is not None else secrets.randbits(32)
        self.rng = np.random.default_rng(seed)
        self.clock = TickClock()
        self.report = FleetReport([], 0.0)
        self.destinations: Destinations | None = None
        self.uavs: dict[str, SimUav] = {}
        """The UAVs flying, by id."""
        self.gone: PharosError | None = None
        """Why the fleet stopped early: the server unreachable for ``give_up`` seconds."""
        self._stop: asyncio.Event | None = None

    def server_gone(self, e: PharosError) -> None:
        """The server stayed away past the give-up time: the fleet stops."""
        if self.gone is None:
            self.gone = e
            if self._stop is not None:
                self._stop.set()

    async def register(
        self, admin: AsyncPharosClient, uav_id: str, position: Vec3, destination: Vec3 | None
    ) -> Registration:
        """Register a UAV, riding out an outage: a registration is never resent by the SDK once it
        may have arrived, so it is resent here, and a 409 for this run's own id after such an
        attempt means that attempt registered it (its token lost with the answer): deregister
        and register again."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.config.give_up
        unanswered = False
        while True:
            try:
                return await admin.register_uav(uav_id, position=position, destination=destination)
            except Conflict as conflict:
                if not unanswered:
                    raise
                try:
                    await admin.get_uav(uav_id)
                except NotFound:
                    raise conflict from None  # not ours: the airspace is full
                await admin.deregister_uav(uav_id)
            except PharosError as e:
                if not server_unavailable(e) or loop.time() >= deadline:
                    raise
                unanswered = True
                await asyncio.sleep(min(1.0, max(0.0, deadline - loop.time())))

    def violation(self, v: Violation) -> None:
        self.report.violations.append(v)
        if self.echo is not None and len(self.report.violations) <= 20:
            self.echo(str(v))

    async def fly(self, stop: asyncio.Event) -> FleetReport:
        """Fly until ``stop``; ``TransportError`` when the server stayed away past ``give_up``."""
        self._stop = stop
        try:
            report = await self._fly(stop)
        except PharosError as e:
            if not server_unavailable(e):
                raise
            self.server_gone(e)
        if self.gone is not None:
            n = len(self.report.uav_ids)
            left = f"; {n} UAVs left registered" if n and not self.config.keep else ""
            raise TransportError(
                f"no answer from {self.config.server} for {self.config.give_up:g} s, giving up{left} "
                f"({self.gone})"
            ) from self.gone
        return report

    async def _fly(self, stop: asyncio.Event) -> FleetReport:
        c, report = self.config, self.report
        async with AsyncPharosClient(c.server, c.token, give_up=c.give_up) as admin:
            view, others = await admin.map(), await admin.list_uavs()
            # grids of the whole map: built off the event loop, which may be flying other things
            world = await asyncio.to_thread(world_from_map, view)
            self.destinations = await asyncio.to_thread(Destinations, world, self.rng)
            starts = await asyncio.to_thread(self._free_starts, world, others, c.uavs)
            run = secrets.token_hex(2)
            gate = asyncio.Semaphore(16)

            async def register(k: int, start: Vec3) -> None:
                destination = self.destinations.draw(start, c.radius, c.min_trip)
                uav_id = f"{c.prefix}-{run}-{k:03d}"
                report.uav_ids.append(uav_id)  # before asking: an interrupted request may have done it
                async with gate:
                    reg = await self.register(admin, uav_id, start, destination)
                self.uavs[uav_id] = SimUav(self, uav_id, reg.token, start, destination, time.time())

            tasks: dict[str, asyncio.Task] = {}
            t0 = time.monotonic()
            try:
                registering = [asyncio.create_task(register(k, start)) for k, start in enumerate(starts)]
                try:
                    await asyncio.gather(*registering)
                except BaseException:  # one failed: the others stop, and the error is the first one
                    for task in registering:
                        task.cancel()
                    await asyncio.gather(*registering, return_exceptions=True)
                    raise
                for uav in self.uavs.values():
                    tasks[uav.id] = task = asyncio.create_task(uav.run(admin), name=f"uav {uav.id}")
                    task.add_done_callback(lambda t, u=uav.id: self._ended(u, t))
                await self._monitor(stop, t0)
            except PharosError as e:
                if server_unavailable(e):
                    self.server_gone(e)  # (and no deregistration: nobody would answer it)
                raise
            finally:
                for task in tasks.values():
                    task.cancel()
                await asyncio.gather(*tasks.values(), return_exceptions=True)
                report.seconds = time.monotonic() - t0
                if not c.keep and self.gone is None:
                    await asyncio.gather(*(self._deregister(admin, u) for u in report.uav_ids))
        if self.echo is not None:
            self.echo(report.status(report.seconds, report.leases / max(report.seconds, 1e-9)))
            for line in report.refused[:10]:
                self.echo(f"refused: {line}")
            if len(report.violations) > 20:
                self.echo(f"... {len(report.violations) - 20} more violations")
        return report

    async def _commanded(self, client: AsyncPharosClient) -> None:
        """Read the UAVs' states; say who became held, landing or landed, or flies again."""
        try:
            uavs = await asyncio.wait_for(client.list_uavs(), self.config.status_every)
        except (PharosError, TimeoutError):
            return  # (an outage is the UAVs' to ride out; the next status line reads again)
        ours, before = set(self.uavs), self.report.commanded
        now = {u.id: u.state for u in uavs if u.id in ours and u.state in COMMANDED}
        changes = [f"{u}: {s}" for u, s in sorted(now.items()) if before.get(u) != s]
        changes += [f"{u}: flies again" for u in sorted(set(before) - set(now))]
        self.report.commanded = now
        for line in changes[:SAID]:
            self.echo(line)
        if len(changes) > SAID:
            self.echo(f"... {len(changes) - SAID} more UAVs changed state")

    async def _monitor(self, stop: asyncio.Event, t0: float) -> None:
        c, report = self.config, self.report
        last_t, last_leases = time.monotonic(), report.leases
        states = None
        if self.echo is not None:  # (its own client: a state read never waits out an outage)
            states = AsyncPharosClient(c.server, c.token, timeout=c.status_every, retries=0, give_up=0)
        try:
            await self._watch(stop, t0, states, last_t, last_leases)
        finally:
            if states is not None:
                await states.aclose()

    async def _watch(self, stop, t0, states, last_t, last_leases) -> None:
        c, report = self.config, self.report
        while not stop.is_set():
            timeout = c.status_every
            if c.seconds is not None:
                timeout = min(timeout, c.seconds - (time.monotonic() - t0))
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), max(timeout, 0.0))
            now = time.monotonic()
            if self.echo is not None and now - last_t >= c.status_every * 0.999:
                if states is not None:
                    await self._commanded(states)
                self.echo(report.status(now - t0, (report.leases - last_leases) / (now - last_t)))
                last_t, last_leases = now, report.leases
            if c.seconds is not None and now - t0 >= c.seconds:
                return

    def _free_starts(self, world: World, others: list, n: int) -> list[Vec3]:
        """n distinct destination-eligible cell centres that no other UAV is in or holds."""
        held: set[tuple[int, int, int]] = set()
        for u in others:
            if u.position is not None:
                held.add(tuple(int(v) for v in world.cell_index(np.array(u.position))))
            if u.lease is not None:
                lo = world.cell_index(np.array(u.lease.min) + world.cell / 2)
                hi = world.cell_index(np.array(u.lease.max) - world.cell / 2)
                held.update(_cells(lo, hi))
        starts: list[Vec3] = []
        for index in world.key_to_index(self.rng.permutation(world.destination_keys)):
            if tuple(int(v) for v in index) not in held:
                starts.append(tuple(float(v) for v in world.cell_centre(index)))
                if len(starts) == n:
                    return starts
        raise RuntimeError(f"the map has only {len(starts)} free cells for {n} UAVs")

    def _ended(self, uav_id: str, task: asyncio.Task) -> None:
        if not task.cancelled() and task.exception() is not None:
            e = task.exception()
            if server_unavailable(e):
                self.server_gone(e)
                return
            self.report.lost[uav_id] = f"{type(e).__name__}: {e}"
            if self.echo is not None:
                self.echo(f"lost: {uav_id}: {type(e).__name__}: {e}")

    async def _deregister(self, admin: AsyncPharosClient, uav_id: str) -> None:
        with contextlib.suppress(NotFound):
            await admin.deregister_uav(uav_id)


def _cells(lo: np.ndarray, hi: np.ndarray) -> list[tuple[int, int, int]]:
    """Cell indices of the box [lo, hi] (inclusive)."""
    return [
        (x, y, z)
        for x in range(int(lo[0]), int(hi[0]) + 1)
        for y in range(int(lo[1]), int(hi[1]) + 1)
        for z in range(int(lo[2]), int(hi[2]) + 1)
    ]


async def fly_fleet(
    config: FleetConfig, *, stop: asyncio.Event | None = None, echo: Callable[[str], None] | None = print
) -> FleetReport:
    """Fly a fleet in the running event loop until ``config.seconds`` pass or ``stop`` is set;
    SIGINT/SIGTERM set it too when this runs in the main thread."""
    stop = stop or asyncio.Event()
    with stop_on_signals(stop.set):
        return await Fleet(config, echo).fly(stop)


def run_fleet(
    server: str, uavs: int, token: str, *, echo: Callable[[str], None] | None = print, **options
) -> FleetReport:
    """Fly ``uavs`` simulated UAVs against ``server`` (admin ``token``) in a new event loop
    (uvloop when installed); ``options`` are the other ``FleetConfig`` fields."""
    config = FleetConfig(server=server, uavs=uavs, token=token, **options)
    with asyncio.Runner(loop_factory=_loop_factory()) as runner:
        return runner.run(fly_fleet(config, echo=echo))


def _loop_factory() -> Callable[[], asyncio.AbstractEventLoop] | None:
    try:
        import uvloop
    except ImportError:
        return None
    return uvloop.new_event_loop
