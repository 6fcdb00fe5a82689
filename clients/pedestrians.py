"""``pharos pedestrians``: a simulated crowdsourced pedestrian feed. M people walk the map's
footprint by the core's motion model (``airspace.humans``) and are posted to the server in
batches at ``rate`` Hz, each with a TTL of a few periods.

    report = run_pedestrians("http://127.0.0.1:8000", 200, admin_token, seconds=10)
"""

from __future__ import annotations

import asyncio
import contextlib
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from airspace.humans import TURN_PROBABILITY, draw_velocities, step_humans
from airspace.params import DEFAULT_PARAMS

from .sdk import (
    AsyncPharosClient,
    AuthError,
    Forbidden,
    NotFound,
    PharosError,
    TransportError,
    server_unavailable,
)
from .signals import stop_on_signals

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
    give_up: float = 60.0
    """Seconds without a batch getting through before the feed stops with ``TransportError``."""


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
    """Batches that did not get through (the feed carries on, for ``give_up`` seconds)."""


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
    (SIGINT/SIGTERM set it too when this runs in the main thread); ``TransportError`` once no
    batch got through for ``give_up`` seconds."""
    stop = stop or asyncio.Event()
    try:
        with stop_on_signals(stop.set):
            return await _walk(config, stop, echo or (lambda line: None))
    except PharosError as e:
        if not server_unavailable(e):
            raise
        raise TransportError(
            f"no answer from {config.server} for {config.give_up:g} s, giving up ({e})"
        ) from e


async def _walk(c: PedestrianConfig, stop: asyncio.Event, echo: Callable[[str], None]) -> PedestrianReport:
    report = PedestrianReport()
    period = 1.0 / c.rate
    ttl = c.ttl if c.ttl is not None else min(3 * period, 60.0)
    rng = np.random.default_rng(c.seed if c.seed is not None else secrets.randbits(32))
    loop = asyncio.get_running_loop()
    async with AsyncPharosClient(c.server, c.token, give_up=c.give_up) as client:
        view = await client.map()
        crowd = Crowd(rng, c.count, np.array(view.min[:2]), np.array(view.max[:2]))
        feed = await _feed(client, report, ttl)
        t0 = last = time.monotonic()
        last_status = t0
        failing_since: float | None = None  # the first batch of a run that did not get through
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
                    if failing_since is not None:
                        echo(f"pedestrians: posting again after {time.monotonic() - failing_since:.1f} s")
                        failing_since = None
                except AuthError:
                    if report.feed_token_id is None:
                        raise
                    echo("pedestrians: the server does not know the feed token (a wiped store?): a new one")
                    await feed.aclose()
                    feed = await _feed(client, report, ttl)
                except PharosError as e:
                    if not server_unavailable(e):
                        raise
                    report.errors.append(str(e))
                    if failing_since is None:
                        failing_since = now
                        echo(f"pedestrians: batch not posted: {e}; trying on")
                    elif time.monotonic() - failing_since >= c.give_up:
                        raise
                if now - last_status >= c.status_every:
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
            await feed.aclose()
            if report.feed_token_id is not None and failing_since is None:  # (nobody to ask otherwise)
                with contextlib.suppress(NotFound):
                    await client.revoke_token(report.feed_token_id)
    return report


async def _feed(client: AsyncPharosClient, report: PedestrianReport, ttl: float) -> AsyncPharosClient:
    """The client that posts the batches: with a feed token made for the run if the run's token
    can make one (an admin's), else with the run's own. A batch is retried for as long as it would
    live on the server, no longer: the next one is fresher."""
    try:
        created = await client.create_token("feed", name="pharos pedestrians")
    except Forbidden:
        token = client.token  # not an admin token: take it for a feed token
    else:
        report.feed_token_id, token = created.id, created.token
    return AsyncPharosClient(client.base_url, token, timeout=client.timeout, give_up=ttl)


def run_pedestrians(
    server: str, count: int, token: str, *, echo: Callable[[str], None] | None = print, **options
) -> PedestrianReport:
    """Run the feed in a new event loop; ``options`` are the other ``PedestrianConfig`` fields."""
    config = PedestrianConfig(server=server, count=count, token=token, **options)
    return asyncio.run(walk_pedestrians(config, echo=echo))
