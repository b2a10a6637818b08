"""Stopping a long-running command cleanly on Ctrl-C or SIGTERM."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


@contextlib.contextmanager
def stop_on_signals(signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)) -> Iterator[threading.Event]:
    """An Event that SIGINT / SIGTERM set while the block runs (the main loop waits on it
    and then stops what it started); the previous handlers are back afterwards. Outside the
    main thread, where Python cannot take signals, nothing sets it."""
    done = threading.Event()
    old = {}
    if threading.current_thread() is threading.main_thread():
        for sig in signals:
            old[sig] = signal.signal(sig, lambda signum, frame: done.set())
    try:
        yield done
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
