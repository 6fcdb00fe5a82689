"""What every long-running client command does with SIGINT and SIGTERM: ask itself to stop."""

from __future__ import annotations

import asyncio
import contextlib
import signal
import threading
from collections.abc import Callable, Iterator


@contextlib.contextmanager
def stop_on_signals(stop: Callable[[], None]) -> Iterator[None]:
    """Within the block, SIGINT and SIGTERM call ``stop`` (in the running event loop), when this
    runs in the main thread: only it may take signals (a command run from a test's thread lets
    its caller stop it)."""
    loop = asyncio.get_running_loop()
    signals = (signal.SIGINT, signal.SIGTERM) if threading.current_thread() is threading.main_thread() else ()
    for sig in signals:
        loop.add_signal_handler(sig, stop)
    try:
        yield
    finally:
        for sig in signals:
            with contextlib.suppress(Exception):  # (the loop may be closing)
                loop.remove_signal_handler(sig)
