"""Hand-offs between the tracking loop and its consumers that never make the loop wait:
a one-slot latest-wins value, a bounded drop-oldest queue (threads), and a pipe writer
that drops a message rather than block when the reading process falls behind (processes).
"""

from __future__ import annotations

import fcntl
import queue
import struct
import termios
import threading


class LatestValue:
    """A one-slot, latest-wins hand-off between threads: put never blocks, get returns the
    newest value put since the last get (or waits for one)."""

    def __init__(self):
        self._cond = threading.Condition()
        self._value = None
        self._version = 0

    def put(self, value) -> None:
        with self._cond:
            self._value = value
            self._version += 1
            self._cond.notify_all()

    def get(self, after_version: int = 0, timeout: float | None = None):
        """(value, version) of the newest value with version > after_version, or (None, v)."""
        with self._cond:
            self._cond.wait_for(lambda: self._version > after_version, timeout)
            return self._value, self._version


class DropOldestQueue:
    """Bounded queue whose put never blocks: when full, the oldest item is dropped."""

    def __init__(self, maxsize: int):
        self._q: queue.Queue = queue.Queue(maxsize)
        self.dropped = 0

    def put(self, item) -> None:
        while True:
            try:
                self._q.put_nowait(item)
                return
            except queue.Full:
                try:
                    self._q.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    pass

    def get(self, timeout: float):
        return self._q.get(timeout=timeout)



F_SETPIPE_SZ = 1031  # Linux fcntl: set a pipe's capacity


class PipeWriter:
    """Messages (bytes) to another process down a one-way multiprocessing pipe, never
    blocking: a message that would not fit in the pipe's free space (the reader has fallen
    behind by a quarter of the buffer, 256 KiB where the system allows a 1 MiB pipe) is
    dropped and counted. Thread-safe (several threads may send on one writer)."""

    def __init__(self, conn, capacity_bytes: int = 1 << 20):
        self.conn = conn
        self._fd = conn.fileno()
        try:
            self.capacity = fcntl.fcntl(self._fd, F_SETPIPE_SZ, capacity_bytes)
        except OSError:  # above /proc/sys/fs/pipe-max-size: keep the default
            self.capacity = 65536
        self._lock = threading.Lock()
        self.sent = 0
        self.dropped = 0
        self.closed = False

    def _unread(self) -> int:
        buf = fcntl.ioctl(self._fd, termios.FIONREAD, b"\0\0\0\0")
        return struct.unpack("i", buf)[0]

    def send(self, message: bytes) -> bool:
        """True when sent; False when dropped (reader behind) or the reader has gone."""
        with self._lock:
            if self.closed:
                return False
            try:
                # A pipe holds `capacity` bytes only when its pages are full; writes that do
                # not fill a page waste the rest of it (down to half a page used), and a full
                # set of pages blocks the writer whatever the byte count: allow a quarter
                # (a frame set is 1-4 KB: ~100 of them queued before one is dropped).
                if self._unread() + len(message) + 4 > self.capacity // 4:
                    self.dropped += 1
                    return False
                self.conn.send_bytes(message)
            except (BrokenPipeError, OSError):
                self.closed = True
                return False
        self.sent += 1
        return True

    def close(self) -> None:
        with self._lock:  # not while a send is under way (the fd number could be reused)
            self.closed = True
            try:
                self.conn.close()
            except OSError:
                pass
