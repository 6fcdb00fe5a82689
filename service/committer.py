"""The tick's writes to the store, off the tick's critical path.

The tick hands each tick's ``Commit`` to ``Committer.submit`` and, while the store answers,
waits (briefly) for it to be durable before the leases go out. A store that fails or hangs
does not hold the tick: what queued up is kept, merged, and written by the writer thread as soon
as the store answers again (the lease log stays continuous). Every successful commit also renews
the leader key (``Fence``), so ``may_issue`` can tell how long this instance may still issue
leases from memory: no other instance can take over before the key lapses, and a lease issued
now must lapse before then too. A wiped store (Redis restarted empty) is rewritten with the
registry. Another instance's newer epoch (``LeaderLost``) stops the writer for good.

The in-process store writes inline (it cannot fail, and its data is the loop's own).
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future

from .store import Commit, Fence, LeaderLost, Store, StoreWiped

log = logging.getLogger("pharos.service")

#: how often an outage is summarised in the log while it lasts
SUMMARY_EVERY_S = 10.0


class Committer:
    """``submit`` queues a commit and returns a future that is done once it is durable (or with
    the error of the attempt that failed; the commit itself stays queued for the next one)."""

    def __init__(
        self,
        store: Store,
        fence: Fence,
        issue_window_s: float,
        registry: Callable[[], Commit],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``issue_window_s``: how long after the last successful commit leases may still be
        issued (the leader key's TTL less a lease's validity). ``registry``: a commit of the whole state a
        wiped store needs again (UAV and token records, the pedestrians), built on the event loop."""
        self.store, self.fence, self.issue_window_s = store, fence, issue_window_s
        self._registry, self._clock = registry, clock
        self._loop: asyncio.AbstractEventLoop | None = None
        self._cond = threading.Condition()
        self._queued: Commit | None = None
        self._waiters: list[Future] = []
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._inflight: Future | None = None  # done when the write being tried is over
        self._forgotten: set[str] = set()  # UAVs deregistered while it was tried
        #: monotonic time the last successful commit was sent (the key was renewed no earlier)
        self.renewed_at = clock()
        #: set once another instance took the lead: nothing more is written, ever
        self.lost: LeaderLost | None = None
        #: the current outage: wall time it started, its first error, and attempts since
        self.failing_since: float | None = None
        self.error: str | None = None
        self.failures = 0
        self.queued_ticks = 0
        self._last_summary = 0.0
        self.outages_total = 0

    # --- the event loop's side ------------------------------------------------------------------

    def start(self, renewed_at: float | None = None) -> None:
        """``renewed_at``: when (this clock) the request that took the leader key was sent."""
        self._loop = asyncio.get_running_loop()
        self.renewed_at = self._clock() if renewed_at is None else renewed_at
        if self.store.persistent:
            self._thread = threading.Thread(target=self._run, name="pharos-store-writer", daemon=True)
            self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the writer; what is still queued is written first if the store answers in time."""
        with self._cond:
            self._stopping = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def healthy(self) -> bool:
        """The last commit went through (or none failed yet)."""
        return self.failing_since is None and self.lost is None

    def may_issue(self) -> bool:
        """Whether a lease issued now lapses before another instance could take over."""
        return self.lost is None and self._clock() - self.renewed_at < self.issue_window_s

    def submit(self, commit: Commit) -> Future:
        """A ``concurrent.futures.Future``: the tick blocks on it (briefly: awaiting it would let
        the loop parse a round of every socket's frames first, and the tick's leases wait for
        that); ``asyncio.wrap_future`` awaits it."""
        assert self._loop is not None, "Committer.start() first"
        done: Future = Future()
        if self._thread is None:  # the in-process store: written now, on the loop
            self.store.write(commit, self.fence)
            self.renewed_at = self._clock()
            done.set_result(None)
            return done
        with self._cond:
            if self._queued is None:
                self._queued = commit
            else:
                self._queued.merge(commit)
            self.queued_ticks += len(commit.log)
            self._waiters.append(done)
            self._cond.notify()
        return done

    # --- the writer thread ----------------------------------------------------------------------

    def _run(self) -> None:
        backoff = 0.0
        while True:
            with self._cond:
                while self._queued is None and not self._stopping:
                    self._cond.wait()
                if self._queued is None or (self._stopping and backoff):
                    return  # stopping: nothing queued, or the store is away
                commit, self._queued = self._queued, None
                waiters, self._waiters = self._waiters, []
                ticks, self.queued_ticks = self.queued_ticks, 0
                inflight = self._inflight = Future()
            try:
                backoff = self._attempt(commit, waiters, ticks, backoff)
            finally:
                with self._cond:
                    self._forgotten.clear()
                    self._inflight = None
                inflight.set_result(None)
            if self.lost is not None:
                return

    def _attempt(self, commit: Commit, waiters: list[Future], ticks: int, backoff: float) -> float:
        """One try at writing ``commit``; the backoff before the next."""
        sent = self._clock()
        try:
            self.store.write(commit, self.fence)
        except StoreWiped:
            try:
                commit.merge(self._registry_from_loop())
            except Exception as exc:  # (the loop busy past the timeout, or stopping): try again
                self._failed(exc)
                self._requeue(commit, waiters, ticks, error=exc)
                return self._pause(backoff)
            self._requeue(commit, waiters, ticks)
            log.warning("the store is empty (restarted without its data?): writing the whole state again")
            return backoff
        except LeaderLost as exc:
            self.lost = exc
            self._resolve(waiters, exc)
            log.error("%s: this instance stops issuing leases", exc)
            return backoff
        except Exception as exc:  # (StoreError, or anything the client raised)
            self._failed(exc)
            self._requeue(commit, waiters, ticks, error=exc)
            return self._pause(backoff)
        self.renewed_at = sent
        self._recovered(len(commit.log))
        self._resolve(waiters, None)
        return 0.0

    def forget(self, uav_id: str) -> Future:
        """A deregistered UAV: dropped from what is queued (a later write must not put its lease
        or telemetry back). The future is done once no write that may still hold it is in flight:
        then its records may be deleted from the store."""
        with self._cond:
            if self._queued is not None:
                self._queued.leases.pop(uav_id, None)
                self._queued.telemetry.pop(uav_id, None)
            if self._inflight is not None:
                self._forgotten.add(uav_id)  # (if that write fails, its retry leaves it out)
                return self._inflight
        done: Future = Future()
        done.set_result(None)
        return done

    def _pause(self, backoff: float) -> float:
        """Wait before the next attempt (0.05 s, doubling to 0.5 s; a stop cuts it short)."""
        backoff = min(0.5, max(0.05, backoff * 2))
        with self._cond:
            self._cond.wait_for(lambda: self._stopping, timeout=backoff)
        return backoff

    def _requeue(
        self, commit: Commit, waiters: list[Future], ticks: int, error: Exception | None = None
    ) -> None:
        """Put a commit that did not go through back in front of what queued meanwhile (less the
        UAVs deregistered since it was taken)."""
        with self._cond:
            for uav_id in self._forgotten:
                commit.leases.pop(uav_id, None)
                commit.telemetry.pop(uav_id, None)
            if self._queued is not None:
                commit.merge(self._queued)
            self._queued = commit
            self.queued_ticks += ticks
            if error is None:
                self._waiters = waiters + self._waiters
        if error is not None:
            self._resolve(waiters, error)

    @staticmethod
    def _resolve(waiters: list[Future], error: Exception | None) -> None:
        for w in waiters:
            if not w.done():
                w.set_exception(error) if error is not None else w.set_result(None)

    def _registry_from_loop(self) -> Commit:
        async def build() -> Commit:
            return self._registry()

        fut: Future = asyncio.run_coroutine_threadsafe(build(), self._loop)
        return fut.result(timeout=10)

    # --- the log: an outage is one line when it starts, a summary every 10 s, one at its end ----

    def _failed(self, exc: Exception) -> None:
        now = time.time()
        self.failures += 1
        if self.failing_since is None:
            self.failing_since, self.error, self._last_summary = now, str(exc), now
            self.outages_total += 1
            log.error(
                "store unreachable: %s; leases go on from memory for up to %.1f s (until the leader "
                "key could lapse), then UAVs hold their last ones; every tick is kept and written when "
                "it returns",
                exc, self.issue_window_s,
            )  # fmt: skip
        elif now - self._last_summary >= SUMMARY_EVERY_S:
            self._last_summary = now
            log.error(
                "store unreachable for %.0f s (%d attempts; %d ticks queued): %s",
                now - self.failing_since, self.failures, self.queued_ticks, exc,
            )  # fmt: skip

    def _recovered(self, ticks: int) -> None:
        if self.failing_since is None:
            return
        log.warning(
            "store reachable again after %.1f s: wrote the %d queued tick(s) (%d attempts failed)",
            time.time() - self.failing_since, ticks, self.failures,
        )  # fmt: skip
        self.failing_since, self.error, self.failures = None, None, 0
