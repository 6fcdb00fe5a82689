"""``pharos pedestrians``: a simulated crowdsourced pedestrian feed. M people walk the map's
footprint by the core's motion model (``airspace.humans``) and are posted to the server in
batches at ``rate`` Hz, each with a TTL of a few periods.

    report = run_pedestrians("http://127.0.0.1:8000", 200, admin_token, seconds=10)
"""

from __future__ import annotations

import asyncio
import contextlib
import secrets
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from airspace.humans import TURN_PROBABILITY, draw_velocities, step_humans
from airspace.params import DEFAULT_PARAMS

from .sdk import AsyncPharosClient, Forbidden, NotFound, TransportError

MAX_BATCH = 5000  # pedestrians per request: well under the server's 10,000 and its 1 MB body limit


@dataclass
class PedestrianConfig:
    """What ``run_pedestrians`` simulates."""

    server: str
    """Base URL of the Pharos server."""
    count: int
    """How many pedestrians walk."""
    token: str
    """A feed token, or an admin token (a feed token is then created for the run and revoked after)."""
    rate: float = 2.0
    """Batches per second."""
    ttl: float | None = None
    """Seconds each report lives on the server (default: three periods)."""
    seconds: float | None = None
    """Stop after this long (None: until SIGINT/SIGTERM or the ``stop`` event)."""
    seed: int | None = None
    prefix: str = "ped"
    """Pedestrian ids are ``{prefix}-{k}`` (the server keys them by feed as well)."""
    status_every: float = 1.0


@dataclass
class PedestrianReport:
    seconds: float = 0.0
    batches: int = 0
    posted: int = 0
    """Pedestrian reports the server accepted."""
    live: int = 0
    """Live pedestrians on the server after the last batch (all feeds)."""
    feed_token_id: str | None = None
    """The feed token created for the run (revoked at its end), if one was."""
    errors: list[str] = field(default_factory=list)
    """Batches that did not get through (the feed carries on)."""


class Crowd:
    """M pedestrians on the ground box ``[lo, hi)``: positions, velocities (M, 2)."""

    def __init__(self, rng: np.random.Generator, count: int, lo: np.ndarray, hi: np.ndarray):
        self.rng = rng
        # the server's footprint is half-open ([min, max) on x and y): keep clear of the max edge
        self.lo, self.hi = lo, np.nextafter(hi, -np.inf)
        self.positions = rng.uniform(self.lo, self.hi, size=(count, 2))
        self.velocities = draw_velocities(rng, (count,))

    def step(self, dt: float) -> None:
        """Advance by ``dt`` seconds; the core's turn probability is per step of its Δt."""
        turn = 1.0 - (1.0 - TURN_PROBABILITY) ** (dt / DEFAULT_PARAMS.dt)
        self.positions, self.velocities = step_humans(
            self.rng, self.positions, self.velocities, self.lo, self.hi, dt, turn_probability=turn
        )

    def batch(self, prefix: str) -> list[dict]:
        p, v = np.round(self.positions, 2), np.round(self.velocities, 2)
        p = np.minimum(p, self.hi)  # rounding must not push anyone onto the max edge
        return [
            {"id": f"{prefix}-{k}", "position": (x, y), "velocity": (vx, vy)}
            for k, ((x, y), (vx, vy)) in enumerate(zip(p.tolist(), v.tolist(), strict=True))
        ]


async def walk_pedestrians(
    config: PedestrianConfig, *, stop: asyncio.Event | None = None, echo: Callable[[str], None] | None = print
) -> PedestrianReport:
    """Run the feed in the running event loop until ``config.seconds`` pass or ``stop`` is set
    (SIGINT/SIGTERM set it too when this runs in the main thread)."""
    stop = stop or asyncio.Event()
    c, report = config, PedestrianReport()
    period = 1.0 / c.rate
    ttl = c.ttl if c.ttl is not None else min(3 * period, 60.0)
    rng = np.random.default_rng(c.seed if c.seed is not None else secrets.randbits(32))
    loop = asyncio.get_running_loop()
    signals = (signal.SIGINT, signal.SIGTERM) if threading.current_thread() is threading.main_thread() else ()
    for sig in signals:
        loop.add_signal_handler(sig, stop.set)
    async with AsyncPharosClient(c.server, c.token) as client:
        view = await client.map()
        crowd = Crowd(rng, c.count, np.array(view.min[:2]), np.array(view.max[:2]))
        try:
            created = await client.create_token("feed", name="pharos pedestrians")
        except Forbidden:
            feed = client  # not an admin token: take it for a feed token
        else:
            report.feed_token_id = created.id
            feed = client.with_token(created.token)
        t0 = last = time.monotonic()
        last_status = t0
        due = loop.time()
        try:
            while not stop.is_set():
                now = time.monotonic()
                crowd.step(now - last)
                last = now
                people = crowd.batch(c.prefix)
                try:
                    for i in range(0, len(people), MAX_BATCH):
                        accepted = await feed.post_pedestrians(people[i : i + MAX_BATCH], ttl=ttl)
                        report.posted += accepted.accepted
                        report.live = accepted.total
                    report.batches += 1
                except TransportError as e:
                    report.errors.append(str(e))
                    if echo is not None:
                        echo(f"pedestrians: batch not posted: {e}")
                if echo is not None and now - last_status >= c.status_every:
                    echo(
                        f"pedestrians {now - t0:6.1f} s: {c.count} walking · {report.batches} batches · "
                        f"{report.live} live on the server"
                    )
                    last_status = now
                if c.seconds is not None and now - t0 >= c.seconds:
                    break
                due = max(due + period, loop.time())
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), max(0.0, due - loop.time()))
        finally:
            report.seconds = time.monotonic() - t0
            for sig in signals:
                loop.remove_signal_handler(sig)
            if feed is not client:
                await feed.aclose()
                with contextlib.suppress(NotFound):
                    await client.revoke_token(report.feed_token_id)
    return report


def run_pedestrians(
    server: str, count: int, token: str, *, echo: Callable[[str], None] | None = print, **options
) -> PedestrianReport:
    """Run the feed in a new event loop; ``options`` are the other ``PedestrianConfig`` fields."""
    config = PedestrianConfig(server=server, count=count, token=token, **options)
    return asyncio.run(walk_pedestrians(config, echo=echo))
