"""``pharos uav``: fly one registered UAV from a terminal, as its own client would: its position
at 10 Hz over its socket by the protocol's client rule (``airspace.leases.LeaseFollower``), a line
for each lease it flies, and a word when it arrives. It keeps reporting until Ctrl-C, so the UAV
never goes stale while you look at it. It rides out an outage of the server (after a reconnect it
learns the tick clock afresh and sends ``--destination`` again until it has arrived) and exits
with ``TransportError`` once the server has been away for ``give_up`` seconds.

Operators' commands: it reads its state every second and says when it becomes ``held``,
``landing`` or ``landed`` (an operator's hold or land, which the leases carry out) and when it
flies again (resume). A held or landed UAV has not arrived: its destination stays.

    PHAROS_TOKEN=<the UAV's own token> pharos uav u1            # where it was registered
    PHAROS_TOKEN=... pharos uav u1 --position 0,0,30 --destination 40,20,30
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from airspace.leases import SIM_MAX_SPEED, LeaseFollower

from .fleet import TickClock
from .sdk import APIError, AsyncPharosClient, Lease, PharosError, TransportError
from .signals import stop_on_signals

Vec3 = tuple[float, float, float]
COMMANDED = ("held", "landing", "landed")
STATE_EVERY = 1.0  # seconds between reads of its state


@dataclass
class UavRun:
    """What ``fly_uav`` did."""

    reports: int = 0
    leases: int = 0
    """Leases flown (each a newer version than the one before)."""
    refused: int = 0
    """Newer leases not flown (not inside them yet, or too late to reach their target): the
    reports went on naming the one before, and the server issued it again."""
    arrivals: int = 0
    states: list[str] = field(default_factory=list)
    """Its states under an operator's command as they changed (``held``, ``landing``, ``landed``,
    and ``flying`` when resumed)."""


def lease_line(lease: Lease) -> str:
    """One lease as ``pharos uav`` prints it."""

    def v(p: Sequence[float]) -> str:
        return "(" + ", ".join(f"{x:g}" for x in p) + ")"

    return (
        f"tick {lease.tick} · v{lease.version} {lease.kind} {lease.action:>5} · {v(lease.min)}–{v(lease.max)}"
        f" → {v(lease.target)} · valid {max(lease.valid_until - lease.valid_from, 0):.1f} s"
    )


async def fly_uav(
    server: str,
    uav_id: str,
    token: str,
    *,
    position: Vec3 | None = None,
    destination: Vec3 | None = None,
    seconds: float | None = None,
    rate: float = 10.0,
    max_speed: float = SIM_MAX_SPEED,
    give_up: float = 60.0,
    stop: asyncio.Event | None = None,
    echo: Callable[[str], None] = print,
) -> UavRun:
    """Fly ``uav_id`` (registered already; ``token`` its own, or admin) from ``position`` (default:
    where the server has it) until ``seconds`` pass, ``stop`` is set or SIGINT/SIGTERM (in the main
    thread); with ``destination`` it is sent there first."""
    stop = stop or asyncio.Event()
    try:
        with stop_on_signals(stop.set):
            async with AsyncPharosClient(server, token, give_up=give_up) as client:
                return await _fly(client, uav_id, position, destination, seconds, rate, max_speed, stop, echo)
    except TransportError as e:
        raise TransportError(f"no answer from {server} for {give_up:g} s, giving up ({e})") from e


async def _fly(client, uav_id, position, destination, seconds, rate, max_speed, stop, echo) -> UavRun:
    view = await client.get_uav(uav_id)
    start = position or view.position
    if start is None:
        raise ValueError(
            f"UAV {uav_id} has no position (registered without one, or released after a silence): "
            "give --position"
        )
    if destination is not None:
        view = await client.set_destination(uav_id, destination)
    goal = view.destination
    echo(
        f"{uav_id}: from {tuple(start)} to {'nowhere (it holds: no destination)' if goal is None else goal}"
        f", reporting at {rate:g} Hz; Ctrl-C stops"
    )
    run, clock = UavRun(), TickClock()
    follower = LeaseFollower(start, time.time(), max_speed, clock.period)
    shown: tuple | None = None
    period = 1.0 / rate
    t0 = due = asyncio.get_running_loop().time()
    resend: asyncio.Task | None = None  # ``destination`` sent again after a reconnect
    watcher = asyncio.create_task(_watch_state(client, uav_id, view.state, run, echo))
    try:
        return await _follow(client, uav_id, start, destination, goal, seconds, rate, max_speed, stop,
                             echo, run, clock, follower, shown, period, t0, due, resend)  # fmt: skip
    finally:
        watcher.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await watcher


async def _watch_state(client, uav_id: str, state: str, run: UavRun, echo) -> None:
    """Say the UAV's changes into and out of an operator's hold or land."""
    commanded = state if state in COMMANDED else None
    while True:
        await asyncio.sleep(STATE_EVERY)
        try:
            state = (await asyncio.wait_for(client.get_uav(uav_id), STATE_EVERY * 5)).state
        except (PharosError, TimeoutError):
            continue  # (an outage: the socket rides it out and says so)
        now = state if state in COMMANDED else None
        if now != commanded:
            said = now or "flying"
            run.states.append(said)
            echo(f"{uav_id}: {said} (an operator's command)" if now else f"{uav_id}: flies again (resumed)")
            commanded = now


async def _follow(client, uav_id, start, destination, goal, seconds, rate, max_speed, stop, echo, run,
                  clock, follower, shown, period, t0, due, resend) -> UavRun:  # fmt: skip
    async with client.uav_socket(uav_id) as socket:
        reconnections = 0
        while not stop.is_set():
            if socket.reconnections != reconnections:  # back after an outage
                reconnections = socket.reconnections
                clock.reset()
                follower.period = clock.period
                if destination is not None and goal is not None and (resend is None or resend.done()):
                    resend = asyncio.create_task(client.set_destination(uav_id, destination))
            if resend is not None and resend.done():
                resend.result()  # (raises what the server said, or that it stayed away)
                resend = None
            loop_time = asyncio.get_running_loop().time()
            if seconds is not None and loop_time - t0 >= seconds:
                break
            try:
                lease = await socket.next_lease(timeout=max(0.0, due - loop_time))
            except TimeoutError:
                if socket.pending:
                    continue  # queued while the timeout fired: offer it first
                now = time.time()
                await socket.send_telemetry(
                    follower.position(now),
                    velocity=follower.velocity(now),
                    t=now,
                    lease_version=follower.version,
                )
                run.reports += 1
                due = max(due + period, asyncio.get_running_loop().time())
                continue
            except APIError as e:
                if socket.failure is not None:
                    raise
                echo(f"refused: {e}")
                continue
            if follower.lease is not None:
                clock.observe(follower.lease, lease)
            follower.period = clock.period
            refused = follower.refused
            if not follower.offer(lease, time.time()):
                run.refused += follower.refused - refused
                continue
            run.leases += 1
            key = (lease.kind, lease.min, lease.max, lease.target)
            if key != shown:  # a lease given again, unchanged but for its validity, is not news
                echo(lease_line(lease))
                shown = key
            if lease.action == "hover" and goal is not None and _same(lease.target, goal):
                run.arrivals += 1
                echo(f"{uav_id}: arrived at {tuple(goal)}; holding (PUT .../destination sends it on)")
                goal = None
    echo(f"{uav_id}: {run.reports} reports, {run.leases} leases flown, {run.refused} not flown (too late)")
    return run


def _same(a: Sequence[float], b: Sequence[float]) -> bool:
    return all(abs(a[i] - b[i]) < 1e-6 for i in range(3))


def run_uav(server: str, uav_id: str, token: str, **options) -> UavRun:
    """``fly_uav`` in a new event loop."""
    return asyncio.run(fly_uav(server, uav_id, token, **options))
