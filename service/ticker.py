"""The tick loop: every period ``engine.step`` (observe → policy → shield → leases), then the
commit (``Committer``: while the store answers, leases are durable before anyone sees them; while
it does not, they go out from memory for as long as no other instance could take over, then UAVs
hold their last ones), then the fan-out; and the timing of each tick, kept for the metrics and
their 10-minute history."""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import json
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from .committer import SUMMARY_EVERY_S, Committer
from .engine import Engine, Persisting, TickResult
from .settings import Settings
from .store import Commit

log = logging.getLogger("pharos.service")

#: the columns of ``Ticker.history`` (and of ``GET /v1/metrics/history``)
HISTORY_FIELDS = ("tick", "time", "tick_ms", "step_ms", "uavs", "human_fear", "spatial_entropy", "conflicts",
                  "telemetry_total", "fanout_ms", "prepare_ms")  # fmt: skip


class Ticker:
    """Runs the ticks while this instance holds the leader key. ``fan_out(result)`` delivers a
    tick's leases (once the store has them, while it answers); ``deposed()`` is called once if
    another instance took the lead."""

    def __init__(
        self,
        settings: Settings,
        engine: Engine,
        committer: Committer,
        fan_out: Callable[[TickResult], None],
        deposed: Callable[[], None] = lambda: None,
    ) -> None:
        self.settings, self.engine, self.committer = settings, engine, committer
        self.fan_out, self.deposed = fan_out, deposed
        self.persistent = committer.store.persistent
        self._humans_saved = -1  # the engine's humans_version the store has
        self.period = settings.tick_ms / 1000.0
        #: telemetry accepted since the last commit that persisted it (``actions.ingest``):
        #: id → (position, velocity, t, received_at)
        self.pending_telemetry: dict[str, tuple[list[float], list[float], float, float]] = {}
        #: one row of ``HISTORY_FIELDS`` per tick, 10 minutes
        self.history: deque[tuple] = deque(maxlen=int(600_000 / settings.tick_ms))
        #: tick durations over the engine's metrics window, for the percentiles
        self.tick_ms: deque[float] = deque(maxlen=engine.window.size)
        self.last_tick_ms = 0.0
        self.last_fanout_ms = 0.0
        self.last_prepare_ms = 0.0
        self.last_tick_at = 0.0
        self.ticks_overrun = 0
        self.ticks_late = 0
        # each counted every tick; logged when they start, every 10 s while they last, and at the end
        self.late, self.overrun = Persisting(), Persisting()
        self._worst_late = 0.0
        self.failed = Persisting()
        #: the last tick ran (False after a failed tick, or once another instance took the lead)
        self.healthy = True
        #: no leases go out: the store has been away too long (``Committer.may_issue``)
        self.holding = Persisting(every=SUMMARY_EVERY_S, quiet=0.0)  # (its end: the first tick that issues)
        self.ticks_held = 0
        #: how long a tick waits for its commit while the store answers (then its leases go out
        #: anyway, from memory: durable a moment later, or queued if the store has gone)
        self.commit_wait = min(0.5 * self.period, settings.redis_commit_timeout)
        self.slow_commits = Persisting()
        self.commits_not_durable = 0
        self._last_commit: concurrent.futures.Future = concurrent.futures.Future()
        self._last_commit.set_result(None)
        self.stopping = False
        #: the loop time the next tick is due: once it has come, socket handlers wait for the tick
        #: (``passed``) instead of taking their turn before it
        self.tick_due = math.inf
        self._gate: asyncio.Future | None = None

    @staticmethod
    def leader_ttl_ms(settings: Settings) -> int:
        return int(max(3000, 20 * settings.tick_ms))

    @staticmethod
    def issue_window_s(settings: Settings) -> float:
        """How long after its last successful commit an instance may still issue leases: until
        the leader key could lapse, less a lease's validity (each lease issued lapses first)."""
        return Ticker.leader_ttl_ms(settings) / 1000 - (settings.lease_ticks + 1) * settings.tick_ms / 1000

    # --- the gate ------------------------------------------------------------------------------

    async def passed(self) -> None:
        """Wait until the tick that is due has run (see ``tick_due``). Under a telemetry flood
        every socket has messages ready, and each turn of the event loop serves them all before a
        due timer's callback: at 1,000 sockets the flood phase of ``pharos bench service`` started
        ticks 120–750 ms late. Handlers that find the tick due step aside here instead."""
        if self._gate is None:
            self._gate = asyncio.get_running_loop().create_future()
        await self._gate

    def open_gate(self, next_due: float) -> None:
        self.tick_due = next_due
        if self._gate is not None:
            self._gate.set_result(None)
            self._gate = None

    # --- the loop ------------------------------------------------------------------------------

    async def run(self) -> None:
        try:
            await self._ticks()
        finally:  # no handler may wait for a tick that will not come
            self.open_gate(math.inf)

    async def _ticks(self) -> None:
        loop = asyncio.get_running_loop()
        period = self.period
        e, c = self.engine, self.committer
        due = loop.time()
        while not self.stopping:
            start = loop.time()
            t0 = time.perf_counter()
            late = start - due
            if late > period:
                self.ticks_late += 1
            self._log_late(late, period)
            if c.lost is not None:  # (the committer logged it)
                self.healthy = False
                self.deposed()
                return
            result, ready_at = None, None
            try:
                if self._hold(c.may_issue()):
                    c.submit(Commit(tick=e.tick))  # the writer keeps trying (it also renews the key)
                else:
                    if self.settings.release_after:
                        self._release(time.time())
                    result = e.step(publish=False)
                    done = c.submit(self._commit_of(result))
                    # while the store answers, and the last tick's commit made it: wait for this one
                    # blocking the loop (see Committer.submit) for commit_wait at most, and only
                    # if the last tick's commit made it: a store that answers slowly costs every
                    # other tick commit_wait, and those leases go out before they are durable
                    waited = c.healthy and self._last_commit.done()
                    if waited:
                        with contextlib.suppress(Exception):  # (the committer logs what failed)
                            done.result(timeout=self.commit_wait)
                    self._log_slow_commit(waited and not done.done() and c.healthy)
                    self._last_commit = done
                    if c.lost is None:  # never a lease from an instance another has deposed
                        e.publish(result)  # durable (or the store is away): readers and sockets may see it
                        ready_at = time.perf_counter()
                        self.fan_out(result)
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # a failing tick is logged and retried next period, never silent
                self._log_failed(exc)
                self.healthy = False
            else:
                self.healthy = True
                self._log_failed(None)
            # the tick: decide, persist, make current; the fan-out (writing each UAV's frame) is
            # timed apart, and so is preparing the next tick; together they must fit in the period
            done_at = time.perf_counter()
            prepare_ms = 0.0
            if result is not None:
                try:
                    prepare_ms = e.prepare()
                except Exception:  # only a head start lost: the next tick searches itself
                    log.exception("preparing tick %d failed", e.tick + 1)
            took = time.perf_counter() - t0
            self._record(result, t0, ready_at, done_at, prepare_ms)
            if took > period:
                self.ticks_overrun += 1
            self._log_overrun(took, period, prepare_ms)
            # the next tick starts one period after this one started, never sooner, even after a
            # late tick: a lease issued now stays reserved for the lease_ticks periods it is valid
            due = max(due + period, start + period)
            self.open_gate(due)
            await asyncio.sleep(due - loop.time())

    def _hold(self, may_issue: bool) -> bool:
        """Whether this tick issues nothing (the store has been away for the whole issue window):
        logged when it starts, every 10 s while it lasts, and when leases flow again."""
        p, tick = self.holding, self.engine.tick
        if not may_issue:
            self.ticks_held += 1
        match p.seen(time.time(), tick, not may_issue):
            case "start":
                log.error("no leases after tick %d: the store has been unreachable for the %.1f s an "
                          "instance may issue from memory; UAVs hold their last leases until it returns",
                          tick, self.committer.issue_window_s)  # fmt: skip
            case "still":
                log.error("still no leases since tick %d (%d ticks held): the store is unreachable",
                          p.first_tick, p.ticks)  # fmt: skip
            case "end":
                log.warning("leases again from tick %d (held %d ticks)", tick + 1, p.ticks)
        return not may_issue

    def _log_slow_commit(self, slow: bool) -> None:
        """Ticks whose leases went out before their commit was durable, logged as late ones are."""
        p, tick = self.slow_commits, self.engine.tick
        if slow:
            self.commits_not_durable += 1
        match p.seen(time.time(), tick, slow):
            case "start":
                log.warning("tick %d's commit took longer than %.0f ms: its leases went out before they "
                            "were durable (the store is slow)", tick, self.commit_wait * 1e3)  # fmt: skip
            case "still":
                log.warning("%d ticks' leases went out before they were durable since tick %d (the store "
                            "is slow)", p.ticks, p.first_tick)  # fmt: skip
            case "end":
                log.info("commits in time again since tick %d", tick)

    def _log_failed(self, exc: Exception | None) -> None:
        """A failing tick: its traceback once, then a line every 10 s while ticks keep failing."""
        p, tick = self.failed, self.engine.tick
        match p.seen(time.time(), tick, exc is not None):
            case "start":
                log.error("tick %d failed", tick, exc_info=exc)
            case "still":
                log.error("%d ticks failed since tick %d, the last: %r", p.ticks, p.first_tick, exc)
            case "end":
                log.warning("ticks run again since tick %d (%d failed from tick %d)",
                            tick, p.ticks, p.first_tick)  # fmt: skip

    def _log_late(self, late: float, period: float) -> None:
        """Late ticks: the first of an episode, a summary every 10 s, its end (all counted)."""
        p, tick = self.late, self.engine.tick + 1
        if late > period:
            self._worst_late = max(late, self._worst_late) if p.active else late
        match p.seen(time.time(), tick, late > period):
            case "start":
                log.warning("tick %d started %.1f ms late (the event loop was busy)", tick, late * 1e3)
            case "still":
                log.warning("%d ticks started late since tick %d, the worst by %.1f ms (the loop is busy)",
                            p.ticks, p.first_tick, self._worst_late * 1e3)  # fmt: skip
            case "end":
                log.info("ticks on time again since tick %d (%d late from tick %d, the worst by %.1f ms)",
                         p.last_tick + 1, p.ticks, p.first_tick, self._worst_late * 1e3)  # fmt: skip

    def _log_overrun(self, took: float, period: float, prepare_ms: float) -> None:
        """Ticks longer than their period, logged as late ones are."""
        p, tick = self.overrun, self.engine.tick
        match p.seen(time.time(), tick, took > period):
            case "start":
                log.warning("tick %d took %.1f ms + %.1f ms fan-out + %.1f ms preparing the next, "
                            "more than its %.0f ms period", tick, self.last_tick_ms, self.last_fanout_ms,
                            prepare_ms, period * 1e3)  # fmt: skip
            case "still":
                log.warning("%d ticks took longer than their %.0f ms period since tick %d (last %.1f ms)",
                            p.ticks, period * 1e3, p.first_tick, took * 1e3)  # fmt: skip
            case "end":
                log.info("ticks fit their period again since tick %d (%d overran from tick %d)",
                         p.last_tick + 1, p.ticks, p.first_tick)  # fmt: skip

    def _release(self, now: float) -> None:
        """Free the space of UAVs silent for longer than ``release_after`` (one log line a tick)."""
        released = self.engine.release_silent(now, self.settings.release_after)
        if released:
            names = ", ".join(released[:10]) + (
                f" and {len(released) - 10} more" if len(released) > 10 else ""
            )
            log.warning(
                "released %d UAV(s) silent for more than %g s, their space is free (each stays registered "
                "and starts again with its next report): %s",
                len(released), self.settings.release_after, names,
            )  # fmt: skip

    def _record(
        self, result: TickResult | None, t0: float, ready_at: float | None, done: float, prepare_ms: float
    ) -> None:
        """Keep a tick's timing: the last values, the window for percentiles, the history row."""
        e = self.engine
        ms = ((ready_at or done) - t0) * 1e3
        fanout_ms = (done - ready_at) * 1e3 if ready_at is not None else 0.0
        self.last_tick_ms, self.last_fanout_ms, self.last_prepare_ms = ms, fanout_ms, prepare_ms
        self.last_tick_at = time.time()
        self.tick_ms.append(ms)
        self.history.append(
            (
                e.tick,
                round(self.last_tick_at, 3),
                round(ms, 3),
                round(result.compute_ms, 3) if result is not None else 0.0,
                len(e.slot_of),
                round(e.hf, 6),
                round(e.window.entropy()[0], 4),
                e.conflicts,
                e.telemetry_total,
                round(fanout_ms, 3),
                round(prepare_ms, 3),
            )
        )

    def _commit_of(self, result: TickResult) -> Commit:
        """The tick's writes: every lease issued, its log entry, the pedestrians if they changed,
        and (every telemetry_persist_ticks ticks) the telemetry accepted since the last such
        commit (what a restart needs is the registry and the leases; positions come back with
        the next reports anyway). The in-process store gets only leases and the log."""
        e = self.engine
        commit = Commit(
            tick=result.tick,
            leases=dict(zip(result.uav_ids, result.texts, strict=True)),
            log=[(result.tick, "[" + ",".join(result.texts) + "]")],
        )
        if not self.persistent:
            return commit
        if result.tick % self.settings.telemetry_persist_ticks == 0:
            taken, self.pending_telemetry = self.pending_telemetry, {}  # later reports: the next commit
            commit.telemetry = {
                uav_id: f'{{"position":{_fvec(p)},"velocity":{_fvec(v)},"t":{t!r},"received_at":{rx!r}}}'
                for uav_id, (p, v, t, rx) in taken.items()
            }
        if e.humans_version != self._humans_saved:
            commit.pedestrians = json.dumps(e.pedestrian_records(), separators=(",", ":"))
            self._humans_saved = e.humans_version
        return commit

    # --- metrics -------------------------------------------------------------------------------

    def metrics(self) -> dict[str, Any]:
        """The live metrics (``GET /v1/metrics``, operator frames, Prometheus)."""
        e = self.engine
        hist = np.array(self.tick_ms) if self.tick_ms else np.zeros(1)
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
            "tick_ms": round(self.last_tick_ms, 3),
            "tick_ms_p50": round(float(np.percentile(hist, 50)), 3),
            "tick_ms_p99": round(float(np.percentile(hist, 99)), 3),
            "fanout_ms": round(self.last_fanout_ms, 3),
            "prepare_ms": round(self.last_prepare_ms, 3),
            "ticks_overrun": self.ticks_overrun,
            "ticks_late": self.ticks_late,
            "telemetry_total": e.telemetry_total,
            "telemetry_rejected": e.telemetry_rejected,
            "store_reachable": self.committer.healthy,
            "store_outages_total": self.committer.outages_total,
            "store_queued_ticks": self.committer.queued_ticks,
            "ticks_held": self.ticks_held,
            "commits_not_durable": self.commits_not_durable,
        }


def _fvec(v: list[float]) -> str:
    return f"[{float(v[0])!r},{float(v[1])!r},{float(v[2])!r}]"
