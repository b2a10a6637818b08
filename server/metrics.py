"""Prometheus metrics: counters read from the pipeline at scrape time, latency histogram
observed per frame set. One registry per app (no global state)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Histogram,
    generate_latest,
)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

if TYPE_CHECKING:  # a LivePipeline, or server/process.py's RemotePipeline
    from tracker.live.pipeline import LivePipeline


class _PipelineCollector:
    def __init__(self, pipeline: LivePipeline):
        self.p = pipeline

    def collect(self):
        p = self.p
        sets = CounterMetricFamily("armtrack_frame_sets", "frame sets fused")
        sets.add_metric([], p.stats.frame_sets)
        yield sets
        dropped = CounterMetricFamily("armtrack_dropped_frames", "camera frames dropped (loop behind or late)")
        dropped.add_metric([], p.dropped_frames)
        yield dropped
        frames = CounterMetricFamily("armtrack_camera_frames", "frames delivered per camera", labels=["camera"])
        dets = CounterMetricFamily("armtrack_camera_detections", "tag detections per camera", labels=["camera"])
        fails = CounterMetricFamily("armtrack_camera_failures", "camera failures per camera", labels=["camera"])
        up = GaugeMetricFamily("armtrack_camera_up", "1 when the camera is delivering frames", labels=["camera"])
        for name, st in p.camera_status().items():
            frames.add_metric([name], st.frames)
            dets.add_metric([name], st.detections)
            fails.add_metric([name], st.failures)
            up.add_metric([name], 1.0 if st.state == "running" else 0.0)
        yield from (frames, dets, fails, up)


class Metrics:
    def __init__(self, pipeline: LivePipeline):
        self.registry = CollectorRegistry()
        self.registry.register(_PipelineCollector(pipeline))
        self.latency = Histogram("armtrack_latency_seconds", "capture -> fused latency of a frame set, seconds",
                                 buckets=(0.005, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1, 0.2, 0.5, 1.0),
                                 registry=self.registry)
        self._pipeline = pipeline

    def observe(self, fs, poses) -> None:
        if self._pipeline.stats.last_latency_s is not None:
            self.latency.observe(self._pipeline.stats.last_latency_s)

    def render(self) -> tuple[bytes, str]:
        return generate_latest(self.registry), CONTENT_TYPE_LATEST
