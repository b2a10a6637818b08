"""Prometheus metrics: counters read from the pipeline at scrape time, latency histogram
observed per frame set. One registry per app (no global state)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Gauge,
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
        self.joint_angle = Gauge("armtrack_joint_angle_rad", "the arm's joint angle, newest fit (rad, or m for a "
                                 "prismatic joint)", ["joint"], registry=self.registry)
        self.joint_angle_std = Gauge("armtrack_joint_angle_std_rad", "standard deviation of that angle",
                                     ["joint"], registry=self.registry)
        self.arm_rms = Gauge("armtrack_arm_fit_rms_px", "RMS reprojection error of the newest arm fit, px",
                             registry=self.registry)

    def observe(self, fs, poses) -> None:
        if self._pipeline.stats.last_latency_s is not None:
            self.latency.observe(self._pipeline.stats.last_latency_s)
        arm = poses.arm
        if arm is not None:
            for j, v in arm.joint_angles_rad.items():
                self.joint_angle.labels(j).set(v)
                std = arm.joint_std_rad[j]
                self.joint_angle_std.labels(j).set(float("nan") if std is None else std)
            self.arm_rms.set(arm.rms_px)

    def render(self) -> tuple[bytes, str]:
        return generate_latest(self.registry), CONTENT_TYPE_LATEST
