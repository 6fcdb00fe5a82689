"""The store off the tick's path (``service.committer``, ``service.ticker``), against a store
that fails, hangs, comes back empty or fences the instance off on command. The issue window is
a clock the test turns, never waited for; the waits only bound a hang."""

from __future__ import annotations

import asyncio
import json
import threading
import time

import numpy as np
import pytest

from airspace.osm import load_map
from airspace.policy import load_policy
from service.committer import Committer
from service.engine import Engine
from service.settings import DEFAULT_MAP, DEFAULT_MODEL, Settings
from service.store import Commit, Fence, LeaderLost, StoreError, StoreWiped
from service.ticker import Ticker

WORLD = load_map(DEFAULT_MAP)
POLICY = load_policy(DEFAULT_MODEL)
WAIT = 20.0


class ScriptedStore:
    """A persistent store whose ``write`` does what ``mode`` says: "ok", "fail", "hang" (until
    ``release`` is set), "wiped" (until a commit carries the registry) or "lost"."""

    name, persistent = "scripted", True

    def __init__(self) -> None:
        self.mode = "ok"
        self.release = threading.Event()
        self.written: list[Commit] = []
        self.attempts = 0

    def write(self, commit: Commit, fence: Fence | None) -> None:
        self.attempts += 1
        if self.mode == "fail":
            raise StoreError("scripted: unreachable")
        if self.mode == "hang":
            self.release.wait(WAIT)
            raise StoreError("scripted: timed out")
        if self.mode == "wiped":
            if commit.registry is None:
                raise StoreWiped("scripted: empty")
            self.mode = "ok"
        if self.mode == "lost":
            raise LeaderLost("scripted: another instance took the lead")
        self.written.append(commit)


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


async def until(check, what: str) -> None:
    deadline = time.monotonic() + WAIT
    while not check():
        assert time.monotonic() < deadline, f"no {what} in {WAIT} s"
        await asyncio.sleep(0.005)


def ticks_written(store: ScriptedStore) -> list[int]:
    return [t for c in store.written for t, _ in c.log]


def test_failed_commits_are_kept_merged_and_written_in_order_when_the_store_returns():
    async def main() -> None:
        store, clock = ScriptedStore(), Clock()
        c = Committer(store, Fence("a", 1, 3000), 2.7, lambda: Commit(registry=({}, {})), clock=clock)
        c.start()
        try:
            await asyncio.wrap_future(c.submit(Commit.of_tick(1, {}, {"u": {"v": 1}}, None)))
            assert c.healthy and ticks_written(store) == [1]
            store.mode = "fail"
            failed = [c.submit(Commit.of_tick(t, {}, {"u": {"v": t}}, None)) for t in (2, 3, 4)]
            for f in failed:
                with pytest.raises(StoreError):
                    await asyncio.wait_for(asyncio.wrap_future(f), WAIT)
            assert not c.healthy and c.failing_since is not None
            clock.now += 1.0
            assert c.may_issue()  # 1 s since the last success: inside the 2.7 s window
            clock.now += 2.0
            assert not c.may_issue()
            store.mode = "ok"
            await asyncio.wait_for(
                asyncio.wrap_future(c.submit(Commit.of_tick(5, {}, {"u": {"v": 5}}, None))), WAIT
            )
            await until(lambda: c.healthy, "recovery")
            assert ticks_written(store) == [1, 2, 3, 4, 5]  # each tick once, in order
            assert json.loads(store.written[-1].leases["u"]) == {"v": 5}
            assert c.may_issue() and c.renewed_at == clock.now
        finally:
            c.stop()

    asyncio.run(main())


def test_a_hung_write_keeps_what_queues_behind_it():
    async def main() -> None:
        store = ScriptedStore()
        c = Committer(store, Fence("a", 1, 3000), 2.7, lambda: Commit(registry=({}, {})))
        c.start()
        try:
            store.mode = "hang"
            pending = c.submit(Commit.of_tick(1, {}, {}, None))
            turns = 0
            deadline = time.monotonic() + 0.5
            while time.monotonic() < deadline:  # the loop keeps turning while the write hangs
                await asyncio.sleep(0.01)
                turns += 1
            assert turns >= 10 and not pending.done()
            later = c.submit(Commit.of_tick(2, {}, {}, None))  # queued behind the hung write
            store.mode = "ok"
            store.release.set()
            with pytest.raises(StoreError):
                await asyncio.wait_for(asyncio.wrap_future(pending), WAIT)
            await asyncio.wait_for(asyncio.wrap_future(later), WAIT)
            await until(lambda: ticks_written(store) == [1, 2], "the retry")
        finally:
            store.release.set()
            c.stop()

    asyncio.run(main())


def test_a_wiped_store_gets_the_registry_from_the_loop():
    async def main() -> None:
        store = ScriptedStore()
        loop_thread = []

        def registry():
            loop_thread.append(threading.current_thread())
            return Commit(registry=({"u": '{"id":"u"}'}, {"t": '{"id":"t"}'}), pedestrians="{}")

        c = Committer(store, Fence("a", 1, 3000), 2.7, registry)
        c.start()
        try:
            store.mode = "wiped"
            await asyncio.wait_for(
                asyncio.wrap_future(c.submit(Commit.of_tick(1, {}, {"u": {"v": 1}}, None))), WAIT
            )
            assert store.written[0].registry == ({"u": '{"id":"u"}'}, {"t": '{"id":"t"}'})
            assert store.written[0].pedestrians == "{}" and [t for t, _ in store.written[0].log] == [1]
            assert loop_thread == [threading.main_thread()]
        finally:
            c.stop()

    asyncio.run(main())


def test_fenced_off_it_writes_nothing_more_and_issues_nothing():
    async def main() -> None:
        store = ScriptedStore()
        c = Committer(store, Fence("a", 1, 3000), 2.7, lambda: Commit(registry=({}, {})))
        c.start()
        try:
            store.mode = "lost"
            with pytest.raises(LeaderLost):
                await asyncio.wait_for(asyncio.wrap_future(c.submit(Commit.of_tick(1, {}, {}, None))), WAIT)
            assert c.lost is not None and not c.may_issue() and not c.healthy
        finally:
            c.stop()

    asyncio.run(main())


def test_ticker_issues_from_memory_for_the_window_then_holds_then_resumes():
    """The tick's view: leases go out while the store fails, until the issue window since the
    last success has passed (the clock the test turns); then no lease and the tick count stands
    still; once the store answers, leases again, and every tick issued is in the store once."""

    async def main() -> None:
        settings = Settings(insecure_no_auth=True, tick_ms=20)
        engine = Engine(WORLD, POLICY, tick_ms=20)
        cell = WORLD.sample_cells(np.random.default_rng(1), 1, destinations=False)[0]
        engine.register("u")
        store, clock = ScriptedStore(), Clock()
        c = Committer(
            store,
            Fence("a", 1, 3000),
            Ticker.issue_window_s(settings),
            lambda: Commit(registry=({}, {})),
            clock=clock,
        )
        fanned: list[int] = []
        ticker = Ticker(settings, engine, c, lambda r: fanned.append(r.tick))
        c.start()
        task = asyncio.create_task(ticker.run())

        def report() -> None:
            engine.ingest("u", WORLD.cell_centre(np.asarray(cell)).tolist(), [0.0, 0.0, 0.0], None)

        try:
            report()
            await until(lambda: len(fanned) >= 3, "leases")
            store.mode = "fail"
            await until(lambda: not c.healthy, "the outage")
            n = len(fanned)
            await until(lambda: len(fanned) >= n + 3, "leases from memory")
            clock.now += ticker.committer.issue_window_s + 0.1
            await until(lambda: ticker.ticks_held >= 3, "holding")
            held_at = len(fanned), engine.tick
            await until(lambda: ticker.ticks_held >= 6, "more holding")
            report()
            assert (len(fanned), engine.tick) == held_at  # nothing issued, no tick counted
            store.mode = "ok"
            await until(lambda: len(fanned) >= held_at[0] + 3, "leases again")
            await until(
                lambda: c.healthy and store.written and ticks_written(store)[-1] >= fanned[-3], "commits"
            )
            written = ticks_written(store)
            assert written == sorted(set(written))  # every tick once, in order
            assert set(fanned[:-3]) <= set(written)
        finally:
            ticker.stopping = True
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            c.stop()

    asyncio.run(main())


def test_a_deregistered_uav_is_not_written_back():
    """Deregistered while a write holding its lease is in flight: the deletion waits for that
    write, and the retry of a failed one (and what was queued) leaves the UAV out."""

    async def main() -> None:
        store = ScriptedStore()
        c = Committer(store, Fence("a", 1, 3000), 2.7, lambda: Commit(registry=({}, {})))
        c.start()
        try:
            store.mode = "hang"
            first = c.submit(Commit.of_tick(1, {"u": {"t": 1}}, {"u": {"v": 1}, "w": {"v": 1}}, None))
            await until(lambda: store.attempts == 1, "the write in flight")
            c.submit(Commit.of_tick(2, {}, {"u": {"v": 2}, "w": {"v": 2}}, None))  # queued behind it
            gone = c.forget("u")
            assert not gone.done()  # the deletion must wait for the write in flight
            store.mode = "ok"
            store.release.set()
            await asyncio.wait_for(asyncio.wrap_future(gone), WAIT)
            with pytest.raises(StoreError):
                await asyncio.wait_for(asyncio.wrap_future(first), WAIT)
            await until(lambda: ticks_written(store) == [1, 2], "the retry")
            assert all("u" not in w.leases and "u" not in w.telemetry for w in store.written)
            assert json.loads(store.written[-1].leases["w"]) == {"v": 2}
            assert c.forget("u").done()  # nothing in flight now
        finally:
            store.release.set()
            c.stop()

    asyncio.run(main())


def test_a_hung_store_holds_the_event_loop_for_half_a_tick_at_most():
    """The tick blocks on its commit (``Committer.submit``) for commit_wait at most, and not at
    all while the last one has not made it: with the store hung, the loop keeps turning and the
    leases keep going out. (Blocking without the bound would stall the loop for the whole hang.)"""

    async def main() -> None:
        settings = Settings(insecure_no_auth=True, tick_ms=100)
        engine = Engine(WORLD, POLICY)
        cell = WORLD.sample_cells(np.random.default_rng(2), 1, destinations=False)[0]
        engine.register("u")
        engine.ingest("u", WORLD.cell_centre(np.asarray(cell)).tolist(), [0.0, 0.0, 0.0], None)
        store = ScriptedStore()
        c = Committer(store, Fence("a", 1, 3000), Ticker.issue_window_s(settings), lambda: Commit())
        fanned: list[int] = []
        ticker = Ticker(settings, engine, c, lambda r: fanned.append(r.tick))
        c.start()
        task = asyncio.create_task(ticker.run())
        try:
            await until(lambda: len(fanned) >= 2, "leases")
            store.mode = "hang"
            n, worst, last = len(fanned), 0.0, time.monotonic()
            deadline = last + 1.5
            while time.monotonic() < deadline:
                await asyncio.sleep(0.001)
                now = time.monotonic()
                worst, last = max(worst, now - last), now
            assert len(fanned) >= n + 3, "leases stopped while the store hung"
            assert worst < 0.5 + ticker.commit_wait, f"the loop stood still for {worst:.2f} s"
        finally:
            store.release.set()
            ticker.stopping = True
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            c.stop()

    asyncio.run(main())
