"""The hand-offs out of the tracking loop never make it wait: a real pipe whose reader has
stopped reading, and a server process that dies."""

import threading

import httpx
from live_helpers import LIVE_SIM, free_port, sim_pipeline, wait_until

from tracker.io.config import ServerConfig
from tracker.live.handoff import PipeWriter
from tracker.live.worker import MP_CONTEXT


def test_pipe_writer_drops_instead_of_blocking_and_keeps_messages_whole():
    r, w = MP_CONTEXT.Pipe(duplex=False)
    writer = PipeWriter(w)
    msg = lambda k: k.to_bytes(4, "little") + bytes(10_000)  # noqa: E731
    done = threading.Event()
    results = []

    def flood():  # nobody reads: a blocking write would hang this thread
        results.extend(writer.send(msg(k)) for k in range(1000))
        done.set()

    threading.Thread(target=flood, daemon=True).start()
    assert done.wait(30), "PipeWriter.send blocked on a full pipe"
    assert writer.dropped > 0 and writer.sent == sum(results) and writer.sent + writer.dropped == 1000
    assert writer.sent * 10_004 <= writer.capacity // 4  # what was accepted fits in the pipe's buffer
    got = []
    while r.poll(0.5):
        got.append(r.recv_bytes())
    assert [int.from_bytes(m[:4], "little") for m in got] == [k for k, ok in enumerate(results) if ok]
    assert all(len(m) == 10_004 for m in got)  # whole messages, never a torn one
    r.close()
    assert writer.send(msg(0)) is False and writer.closed  # the reader has gone: no exception, no retry
    writer.close()


def test_tracking_goes_on_when_the_server_process_dies(live_sim_frames):
    from server.process import ServerProcess

    pipeline, world, _ = sim_pipeline(LIVE_SIM, live_sim_frames, fps=30.0)
    srv = ServerProcess(ServerConfig(port=free_port()), pipeline)
    srv.start()
    pipeline.start()
    try:
        wait_until(lambda: httpx.get(f"http://127.0.0.1:{srv.port}/v1/stats", timeout=1).json()["frame_sets"] > 10, 60)
        srv.proc.kill()
        srv.proc.join(10)
        n = pipeline.stats.frame_sets
        wait_until(lambda: pipeline.stats.frame_sets > n + 30, 30)  # still tracking, one second later and on
        wait_until(lambda: srv.writer.closed, 10)  # the hand-off noticed, and stopped trying
        assert pipeline.running
    finally:
        srv.stop()
        pipeline.stop()
