"""The seam between tracking and serving (tracker/live/status.py): a running pipeline's
ServiceStatus and frame sets reach the process server's RemoteService through a real pipe
unchanged, and the status goes stale (not running) when the updates stop."""

from live_helpers import LIVE_SIM, sim_pipeline, wait_until

from server.process import RemoteService, poses_message, status_message
from tracker.live.handoff import PipeWriter
from tracker.live.status import ServiceStatus
from tracker.live.worker import MP_CONTEXT


def test_status_and_poses_cross_the_pipe_unchanged(live_sim_frames):
    pipeline, _, _ = sim_pipeline(LIVE_SIM, live_sim_frames)
    data_r, data_w = MP_CONTEXT.Pipe(duplex=False)
    writer = PipeWriter(data_w)
    remote = RemoteService(pipeline.scene, pipeline.rig, data_r, stale_after_s=1.0)
    received = []
    remote.add_pose_sink(lambda p, latency_s: received.append((p, latency_s)))
    sent = []

    def forward(p, latency_s):
        sent.append((p, latency_s))
        writer.send(poses_message(p, latency_s))

    pipeline.add_pose_sink(forward)
    assert remote.status() == ServiceStatus() and not remote.status().running  # nothing told yet
    remote.start()
    pipeline.start()
    try:
        wait_until(lambda: pipeline.status().frame_sets >= 5 and pipeline.status().cameras, 60)
        s = pipeline.status()
        assert s.running and len(s.cameras) == len(LIVE_SIM.cameras) and s.latency_ms
        writer.send(status_message(s))
        wait_until(lambda: remote.status().frame_sets == s.frame_sets, 10)
        assert remote.status() == s  # every field, the cameras' statuses and dicts included
    finally:
        pipeline.stop()
    wait_until(lambda: len(received) == len(sent), 10)
    assert [(p.model_dump(), t) for p, t in received] == [(p.model_dump(), t) for p, t in sent]
    assert all(t is not None and t > 0 for _, t in received)
    wait_until(lambda: not remote.status().running, 10)  # no update for stale_after_s: down
    assert remote.status().frame_sets == s.frame_sets  # the newest status it was told, otherwise
    writer.close()
    wait_until(lambda: not remote.connected, 10)
