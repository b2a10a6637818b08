"""The uvicorn server both ways of serving run (server/run.py in this process,
server/process.py in a process of its own)."""

from __future__ import annotations

import contextlib
import signal
import threading

import uvicorn


class Server(uvicorn.Server):
    """uvicorn re-raises SIGINT/SIGTERM after its shutdown, so the process would end by
    the signal; we want the sinks closed and exit code 0: our handlers ask it to exit."""

    @contextlib.contextmanager
    def capture_signals(self):
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

        def stop(signum, frame):
            self.should_exit = True

        for s in old:
            signal.signal(s, stop)
        try:
            yield
        finally:
            for s, h in old.items():
                signal.signal(s, h)
