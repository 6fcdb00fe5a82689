"""A ``Fleet`` flying in a thread of its own, for tests that act on the server meanwhile."""

from __future__ import annotations

import asyncio
import threading

from clients.fleet import Fleet, FleetConfig, FleetReport, SimUav


class FleetThread(threading.Thread):
    """A ``Fleet`` flying in its own event loop until ``stop()``; its report readable meanwhile,
    its lines in ``lines``."""

    def __init__(self, config: FleetConfig):
        super().__init__(daemon=True)
        self.lines: list[str] = []
        self.fleet = Fleet(config, self.lines.append)
        self.result: FleetReport | None = None
        self.error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._halt: asyncio.Event | None = None
        self._running = threading.Event()

    def run(self) -> None:
        async def main() -> FleetReport:
            self._loop, self._halt = asyncio.get_running_loop(), asyncio.Event()
            self._running.set()
            return await self.fleet.fly(self._halt)

        try:
            self.result = asyncio.run(main())
        except BaseException as e:  # seen by the test
            self.error = e

    def stop(self) -> None:
        if self._running.wait(60):
            self._loop.call_soon_threadsafe(self._halt.set)

    def flying(self) -> dict[str, SimUav]:
        """Its UAVs while it flies (none once it has stopped)."""
        return dict(self.fleet.uavs) if self.is_alive() else {}
