"""SIGINT/SIGTERM as a request for a controlled stop, for the runtime and the emulator process."""

from __future__ import annotations

import signal
import threading
from typing import Callable


def install_stop_signals(request_stop: Callable[[str], None]) -> Callable[[], None]:
    """Route SIGINT and SIGTERM to request_stop(signal name); returns a function that restores
    the previous handlers. Outside the main thread (where Python cannot set handlers) a no-op."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.getsignal(sig)
        signal.signal(sig, lambda signum, frame: request_stop(signal.Signals(signum).name))

    def restore() -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    return restore
