"""A camera worker in a process of its own: the source and the detector run in a spawned
child (the same CameraWorker loop as the thread version), which sends each frame's
detections, and its status, to this process over a pipe.

Why processes: the AprilTag C code releases the interpreter lock, but the Python around it
(ROI crops, building detections, the background searches) does not, and with fusion and
the server in the same interpreter on a 2-core machine that sharing showed in the latency
tail. A child also contains a crash in a native library: a camera process that dies is
restarted with back-off while the other cameras keep measuring, and its state says so.

The source object is pickled to the child before it is opened, so it must hold no open
device (OpenCVLiveSource, FileLiveSource and SimLiveSource with FramesFile frames qualify).
"""

from __future__ import annotations

import gc
import logging
import os
import pickle
import signal
import threading
import time

from tracker.detect.settings import DetectorSettings
from tracker.live.handoff import DropOldestQueue, PipeWriter
from tracker.live.worker import MP_CONTEXT, CameraFrame, CameraStatus, CameraWorker, LiveSource, make_live_detector

log = logging.getLogger("armtrack.camera_process")

_COUNTERS = ("frames", "detections", "failures")  # cumulative across restarts of the child


# ---------------------------------------------------------------------------- in the child
class _PipeOut:
    """The child's end: CameraWorker.out and on_status, sending to the parent. When the
    parent has gone, the worker is stopped (nothing to measure for)."""

    def __init__(self, conn):
        self.conn = conn
        self.worker: CameraWorker | None = None

    def _send(self, msg) -> None:
        try:
            self.conn.send(msg)
        except (BrokenPipeError, EOFError, OSError):
            if self.worker is not None:
                self.worker.stop()

    def put(self, frame: CameraFrame) -> None:
        self._send(("frame", frame, self.worker.status))

    def status(self, st: CameraStatus) -> None:
        self._send(("status", None, st))


def _watch_parent(stop_flag, parent_pid: int, worker: CameraWorker) -> None:
    """Stop when told to, or when the parent is gone (killed without telling us). The flag
    is polled: a multiprocessing.Event's set() hangs for ever if a waiter was killed."""
    while not stop_flag.value and os.getppid() == parent_pid:
        time.sleep(0.1)
    worker.stop()
    time.sleep(3.0)  # a source blocked in read() for longer than this is not waited for
    os._exit(0)


def _read_hints(conn, worker: CameraWorker) -> None:
    """The parent's cross-camera hints (pickled dicts, tracker/live/hints.py) -> the detector."""
    try:
        while True:
            worker.hint(pickle.loads(conn.recv_bytes()))
    except (EOFError, OSError):
        pass


def camera_process_main(source: LiveSource, settings: DetectorSettings, wanted: set[int], phase: int,
                        expected_size: tuple[int, int] | None, keep_images: bool, backoff_s: tuple[float, float],
                        conn, stop_flag, parent_pid: int, hints_conn=None, nice: int = 0) -> None:
    """The child process: run one CameraWorker until stopped, `nice` steps below the parent's
    scheduling priority."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group; the parent stops us
    if nice > 0:
        os.nice(nice)
    out = _PipeOut(conn)
    worker = CameraWorker(source, make_live_detector(settings, wanted, phase), out, expected_size, keep_images,
                          backoff_s, on_status=out.status)
    out.worker = worker
    gc.collect()
    gc.freeze()  # the imported modules live as long as we do: keep full collections short (see LivePipeline.start)
    threading.Thread(target=_watch_parent, args=(stop_flag, parent_pid, worker), daemon=True).start()
    if hints_conn is not None:
        threading.Thread(target=_read_hints, args=(hints_conn, worker), daemon=True, name="hints").start()
    worker.run()
    conn.close()


# ---------------------------------------------------------------------------- in the parent
class CameraProcess:
    """The parent's side of one camera process: starts it, turns its messages into
    CameraFrames on `out` and its status into `status`, and restarts it with exponential
    back-off (0.2 s doubling to 5 s) when it dies. Same interface as CameraWorker.

    nice: how many steps below this process's priority the child runs. Every frame set
    passes through this (tracking) process one after another, while the cameras' frames are
    detected side by side: when the cameras of a trigger all want the CPU at once, the frame
    set they make should not wait behind them. But other programs on the machine then win
    over the cameras too (3:1 at nice 5): under two busy loops a niced camera fell behind
    and lost frames (tests/test_robustness.py's replay); hence 0 by default."""

    def __init__(self, source: LiveSource, settings: DetectorSettings, wanted: set[int], phase: int,
                 out: DropOldestQueue, expected_size: tuple[int, int] | None = None, keep_images: bool = False,
                 backoff_s: tuple[float, float] = (0.2, 5.0), nice: int = 0):
        self.source = source
        self.nice = nice
        self.name = source.name
        self._args = (settings, set(wanted), phase, expected_size, keep_images, backoff_s)
        self.out = out
        self.status = CameraStatus(source.name)
        self.restarts = 0
        self.proc = None
        self._backoff = backoff_s
        self._base = dict.fromkeys(_COUNTERS, 0)
        self._stop_evt = threading.Event()
        self._child_stop = MP_CONTEXT.RawValue("b", 0)
        self._hints: PipeWriter | None = None  # to the running child's hint reader
        self._thread = threading.Thread(target=self._supervise, name=f"camera-{source.name}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def hint(self, tags: dict) -> None:
        """Where the other cameras put tags this one lost: to the child's detector (dropped,
        never waited for, when the child does not read)."""
        w = self._hints
        if w is not None:
            w.send(pickle.dumps(tags))

    def stop(self) -> None:
        self._stop_evt.set()
        self._child_stop.value = 1

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)
        p = self.proc
        if p is not None and p.is_alive():
            p.terminate()
            p.join(1.0)
            if p.is_alive():
                p.kill()
                p.join(1.0)

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def _apply(self, st: CameraStatus) -> None:
        """Take the child's status; counters add to those of the child's predecessors."""
        for k, v in st.__dict__.items():
            setattr(self.status, k, v + self._base[k] if k in _COUNTERS else v)

    def _receive(self, conn) -> bool:
        """Read the child's messages until it closes the pipe; True if a frame came."""
        got_frame = False
        while True:
            try:
                kind, frame, st = conn.recv()
            except (EOFError, OSError):
                return got_frame
            except Exception:  # noqa: BLE001 - a message that does not unpickle: report, keep reading
                log.exception("camera %s: unreadable message from the camera process", self.name)
                continue
            self._apply(st)
            if kind == "frame":
                got_frame = True
                self.out.put(frame)

    def _supervise(self) -> None:
        delay = self._backoff[0]
        while not self._stop_evt.is_set():
            recv_conn, send_conn = MP_CONTEXT.Pipe(duplex=False)
            hints_r, hints_w = MP_CONTEXT.Pipe(duplex=False)
            proc = MP_CONTEXT.Process(target=camera_process_main, name=f"armtrack-camera-{self.name}", daemon=True,
                                      args=(self.source, *self._args, send_conn, self._child_stop, os.getpid(),
                                            hints_r, self.nice))
            try:
                proc.start()
            except (TypeError, AttributeError, pickle.PicklingError) as exc:
                # the source cannot be sent to a process: no retry will change that
                self.status.state = "failed"
                self.status.last_error = (f"its source cannot be sent to a camera process ({exc}); "
                                          "use live.camera_workers: thread")
                log.error("camera %s: %s", self.name, self.status.last_error)
                recv_conn.close()
                send_conn.close()
                hints_r.close()
                hints_w.close()
                return
            except Exception as exc:  # noqa: BLE001 - cannot start a process now (resources): retry
                got_frame, why = False, f"camera process could not start ({type(exc).__name__}: {exc})"
                hints_r.close()
                hints_w.close()
            else:
                self.proc = proc
                send_conn.close()
                hints_r.close()
                self._hints = writer = PipeWriter(hints_w, capacity_bytes=1 << 14)
                got_frame = self._receive(recv_conn)
                self._hints = None
                writer.close()
                proc.join(2.0)
                if proc.is_alive():  # closed its pipe but did not exit
                    proc.kill()
                    proc.join(1.0)
                why = f"camera process exited with code {proc.exitcode}"
            recv_conn.close()
            if self._stop_evt.is_set():
                break
            # the process is gone though nobody stopped it: a crash, a kill, out of memory
            self._base = {k: getattr(self.status, k) for k in _COUNTERS}
            st = self.status
            st.failures += 1
            self._base["failures"] = st.failures
            st.state = "retrying"
            st.last_error = why
            self.restarts += 1
            if got_frame:
                delay = self._backoff[0]
            log.warning("camera %s: %s; restarting in %.1f s", self.name, why, delay)
            self._stop_evt.wait(delay)
            delay = min(delay * 2, self._backoff[1])
        self.status.state = "stopped"
