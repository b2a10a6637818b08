"""Prometheus metrics: counters read from the service's status at scrape time, latency
histogram observed per frame set. One registry per app (no global state)."""

from __future__ import annotations

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Gauge,
    Histogram,
    generate_latest,
)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

from tracker.io.poses import PosesFrame
from tracker.live.status import TrackingService


class _StatusCollector:
    def __init__(self, service: TrackingService):
        self.service = service

    def collect(self):
        s = self.service.status()
        sets = CounterMetricFamily("armtrack_frame_sets", "frame sets fused")
        sets.add_metric([], s.frame_sets)
        yield sets
        dropped = CounterMetricFamily("armtrack_dropped_frames", "camera frames dropped (loop behind or late)")
        dropped.add_metric([], s.dropped_frames)
        yield dropped
        frames = CounterMetricFamily("armtrack_camera_frames", "frames delivered per camera", labels=["camera"])
        dets = CounterMetricFamily("armtrack_camera_detections", "tag detections per camera", labels=["camera"])
        fails = CounterMetricFamily("armtrack_camera_failures", "camera failures per camera", labels=["camera"])
        up = GaugeMetricFamily("armtrack_camera_up", "1 when the camera is delivering frames", labels=["camera"])
        for st in s.cameras:
            frames.add_metric([st.name], st.frames)
            dets.add_metric([st.name], st.detections)
            fails.add_metric([st.name], st.failures)
            up.add_metric([st.name], 1.0 if st.state == "running" else 0.0)
        yield from (frames, dets, fails, up)


class Metrics:
    def __init__(self, service: TrackingService):
        self.registry = CollectorRegistry()
        self.registry.register(_StatusCollector(service))
        self.latency = Histogram("armtrack_latency_seconds", "capture -> fused latency of a frame set, seconds",
                                 buckets=(0.005, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1, 0.2, 0.5, 1.0),
                                 registry=self.registry)
        self.joint_angle = Gauge("armtrack_joint_angle_rad", "the arm's joint angle, newest fit (rad, or m for a "
                                 "prismatic joint)", ["joint"], registry=self.registry)
        self.joint_angle_std = Gauge("armtrack_joint_angle_std_rad", "standard deviation of that angle",
                                     ["joint"], registry=self.registry)
        # only with an arm: an unlabelled gauge is exported from the start, and 0.0 read as a perfect fit
        self.arm_rms = None
        if service.scene.arm is not None:
            self.arm_rms = Gauge("armtrack_arm_fit_rms_px", "RMS reprojection error of the newest arm fit, px (NaN "
                                 "before the first fit)", registry=self.registry)
            self.arm_rms.set(float("nan"))

    def observe(self, poses: PosesFrame, latency_s: float | None) -> None:
        if latency_s is not None:
            self.latency.observe(latency_s)
        arm = poses.arm
        if arm is not None:
            for j, v in arm.joint_angles_rad.items():
                self.joint_angle.labels(j).set(v)
                std = arm.joint_std_rad[j]
                self.joint_angle_std.labels(j).set(float("nan") if std is None else std)
            if self.arm_rms is not None:
                self.arm_rms.set(arm.rms_px)

    def render(self) -> tuple[bytes, str]:
        return generate_latest(self.registry), CONTENT_TYPE_LATEST
