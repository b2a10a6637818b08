"""The offset of a camera host's clock to the fusion node's, NTP-style.

The fusion node sends a query at t0 (its clock), the host answers with its clock t1, the
answer arrives at t2. If the two legs take equally long, offset = t1 - (t0 + t2) / 2 (host
minus fusion); whatever the legs, the true offset is within rtt / 2 of it. Of the round
trips in the window (the last `window` samples) the one with the smallest round trip is
kept (min-RTT filter: queueing only ever adds delay, so the fastest exchange is the least
asymmetric), and its rtt / 2 is the reported bound. A capture time t on the host's clock
is t - offset on the fusion node's.
"""

from __future__ import annotations

import struct
from collections import deque
from dataclasses import dataclass

HOST_CLOCK = struct.Struct("<d")  # the clock query's answer: the host's capture clock now, float64 seconds


@dataclass(frozen=True)
class ClockSample:
    sent_s: float  # t0, fusion clock
    host_s: float  # t1, host clock
    received_s: float  # t2, fusion clock

    @property
    def rtt_s(self) -> float:
        return self.received_s - self.sent_s

    @property
    def offset_s(self) -> float:
        return self.host_s - 0.5 * (self.sent_s + self.received_s)


@dataclass(frozen=True)
class ClockEstimate:
    offset_s: float  # host clock minus fusion clock
    uncertainty_s: float  # the true offset is within this of offset_s (half the kept round trip)
    rtt_s: float
    samples: int


def best_estimate(samples: list[ClockSample]) -> ClockEstimate | None:
    """The min-RTT sample's offset, and half its round trip as the bound; None without samples."""
    good = [s for s in samples if s.rtt_s >= 0]
    if not good:
        return None
    s = min(good, key=lambda x: x.rtt_s)
    return ClockEstimate(s.offset_s, 0.5 * s.rtt_s, s.rtt_s, len(good))


class ClockFilter:
    """Continuous estimate over a sliding window of round trips (drift is followed as old
    samples leave the window)."""

    def __init__(self, window: int = 20):
        self.samples: deque[ClockSample] = deque(maxlen=window)
        self.estimate: ClockEstimate | None = None

    def add(self, sample: ClockSample) -> ClockEstimate | None:
        self.samples.append(sample)
        self.estimate = best_estimate(list(self.samples))
        return self.estimate
