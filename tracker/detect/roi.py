"""Region-of-interest tag tracking for live rates.

A full-frame AprilTag search of a 1280x720 image costs ~35 ms at quad_decimate=2 (140 ms at
full resolution) at the library's thresholds on this class of machine; six cameras at 60
frame sets/s leave ~5 ms per image on two cores. Once the joint tags have been found, the
next frame is searched only in boxes around their last corners (at full resolution, so
corner accuracy is the same); a full-frame search runs when a wanted tag was lost (with a
back-off per tag, see _retry_due) and, optionally, every ``full_interval_s`` while all are
tracked (off by default: with every wanted tag tracked a search finds nothing new, and its
bursts showed in the live latency tail).

Both kinds of search skip the pixels whose neighbourhood is too flat to hold a tag's edge
(AprilTag's min_white_black_diff): crops at half the tag's own measured contrast, full-frame
searches at 15 grey levels (DetectorSettings). The same tags and corners as the library's
threshold (tests/test_roi.py), at 2.5x less cost per crop (1.6x less detection per frame on
the six-camera rig) and 12-16x less per full search (benchmarks/results.md roi_detect); in
poor light the sensor noise spreads as much as the thresholds and little is skipped.
"""

from __future__ import annotations

import os
import threading
import time

import cv2
import numpy as np

from tracker.datatypes import TagDetection
from tracker.detect.detector import LIBRARY_MIN_WHITE_BLACK_DIFF, TagDetector
from tracker.detect.research import Researcher, TagDiagnostic, diagnose, tag_size_px
from tracker.detect.settings import DetectorSettings

TRACK_MAX_AGE = 3  # frames a lost tag's predicted position is searched again (its own track)
DIAG_EVERY = 30  # frames between the diagnostics of tags that are found (cheap, but not on every frame)
LOW_CONTRAST_FRAMES = 30  # a tag its crop's raised threshold missed: frames its crops keep the library's


def _area(b) -> int:
    return (b[2] - b[0]) * (b[3] - b[1])


def _boxes(dets: list[TagDetection], shape: tuple[int, int], grow: float,
           min_pad_px: int) -> list[tuple[tuple[int, int, int, int], list[int]]]:
    """Expanded (x0, y0, x1, y1) boxes around the detections, clipped to the image, each with
    the tag ids it was made for; two boxes are merged into their bounding box only where that
    reads no more pixels than the two (they mostly overlap): the detector's cost grows with
    the pixels it reads, and the bounding box of neighbouring joint tags is mostly arm.
    Measured on the simulated arm (all cameras, five interleaved repeats): 3 tags 2.04 ->
    1.63 ms, 6 tags 5.37 -> 2.92 ms per frame against merging any boxes that touch, the same
    tags found; merging nothing is no faster. A tag found in two boxes is one detection
    (RoiDetector._best)."""
    h, w = shape
    boxes = []
    for d in dets:
        lo = d.corners_px.min(axis=0)
        hi = d.corners_px.max(axis=0)
        pad = np.maximum((hi - lo) * grow, min_pad_px)
        boxes.append(([int(max(lo[0] - pad[0], 0)), int(max(lo[1] - pad[1], 0)),
                       int(min(hi[0] + pad[0] + 1, w)), int(min(hi[1] + pad[1] + 1, h))], [d.tag_id]))
    merged = True
    while merged and len(boxes) > 1:
        merged = False
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                (a, ids_a), (b, ids_b) = boxes[i], boxes[j]
                u = [min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])]
                if _area(u) <= _area(a) + _area(b):
                    boxes[i] = (u, ids_a + ids_b)
                    del boxes[j]
                    merged = True
                    break
            if merged:
                break
    return [(tuple(b), ids) for b, ids in boxes]


def _contrast_threshold(fraction: float, contrast_dn: float) -> int:
    """AprilTag's min_white_black_diff at `fraction` of a tag's contrast (grey levels),
    never under the library's own."""
    return max(int(fraction * contrast_dn), LIBRARY_MIN_WHITE_BLACK_DIFF)


def _lower_priority(niceness: int = 10) -> None:
    """Run this (background search) thread at a lower scheduling priority than its process,
    so that on a small machine its bursts do not delay the frames in flight (Linux threads have their own
    nice value; elsewhere this does nothing)."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(os.getpriority(os.PRIO_PROCESS, tid) + niceness, 19))
    except (AttributeError, OSError):
        pass


class RoiDetector:
    """Detects the wanted tags, searching near their last positions when it can.

    Full-frame searches run at quad_decimate 1 every ``retry_interval_s`` while a wanted tag
    is missing, and (if ``full_interval_s`` is set) at the configured quad_decimate every
    ``full_interval_s`` while every wanted tag is tracked (at 2 a small or oblique tag can be missed in the decimated image, though it
    is found at full resolution: measured on the simulator, 6 vs 60 of 60 frames for one
    camera). With ``discover_async`` (live) they run in a low-priority background thread on a
    recent frame and seed the next frame's boxes, so a search never delays a frame set; the
    only synchronous one is when nothing is tracked. Without it (offline) they run on the
    frame itself, so nothing a full search would find is lost.
    """

    def __init__(self, settings: DetectorSettings, wanted: set[int], full_interval_s: float | None = None,
                 retry_interval_s: float = 1.0, grow: float = 0.6, min_pad_px: int = 16, phase: int = 0,
                 discover_async: bool = True, retry_max_s: float = 4.0):
        self.full = TagDetector(settings)
        self.fine = TagDetector(settings.model_copy(update={"quad_decimate": 1.0})) if settings.quad_decimate > 1 else self.full
        self.crop = TagDetector(settings.model_copy(update={"quad_decimate": 1.0}))
        for searcher in {id(self.full): self.full, id(self.fine): self.fine}.values():
            searcher.set_min_white_black_diff(settings.search_min_white_black_dn)
        self.wanted = set(wanted)
        self.full_interval_s = full_interval_s
        self.retry_interval_s = retry_interval_s
        # a tag that stays out of view is searched for less and less often (x2 per search, up
        # to retry_max_s): a full-resolution search costs ~120 ms at the library's threshold
        # (~8 ms at search_min_white_black_dn on a flat background), and a camera that can
        # never see one joint's tag would otherwise pay it every second
        self.retry_max_s = max(retry_max_s, retry_interval_s)
        self._losses: dict[int, list[float]] = {}  # missing tag id -> [next search due (s), interval (s)]
        self._tracked_since: dict[int, float] = {}  # wanted tag id -> when it was last found again
        self.grow = grow
        self.min_pad_px = min_pad_px
        self.discover_async = discover_async
        self._prev: dict[int, TagDetection] = {}
        self._found: dict[int, TagDetection] = {}
        self._hints: dict[int, TagDetection] = {}  # where the other cameras put a tag this one lost (hint)
        self.hinted_finds = 0  # tags found again in a hinted box
        self._full_lock = threading.Lock()  # the full-frame detectors: background search or cold start
        self._found_lock = threading.Lock()  # only the hand-over of what a background search found
        self._busy = threading.Event()
        # spread the cameras' background searches over the interval
        self._last_full = time.monotonic() - (full_interval_s or 0.0) * (1 - 0.01 * (phase % 10))
        self.full_searches = 0
        self._closed = False
        # the second look for wanted tags lost where their track predicts them (research.py)
        self.researcher = Researcher(settings) if settings.research else None
        self._track: dict[int, tuple[TagDetection, np.ndarray, int]] = {}  # id -> (last, px/frame, frames lost)
        self.diagnostics: dict[int, TagDiagnostic] = {}
        self._frames = 0
        self.crop_contrast_fraction = settings.crop_contrast_fraction
        self._low_contrast_until: dict[int, int] = {}  # tag id -> frame its crops may raise the threshold again
        self.crop_threshold_retries = 0  # crops searched again at the library's threshold

    def close(self) -> None:
        self._closed = True
        with self._full_lock:
            self.full.close()
            self.fine.close()
        self.crop.close()
        if self.researcher is not None:
            self.researcher.close()

    def search_near(self, image: np.ndarray, tag_id: int, center_px: np.ndarray, size_px: float, camera: str = "",
                    frame: int = 0) -> TagDetection | None:
        """The second look for one wanted tag near center_px (distorted px; e.g. where the
        other cameras put it); a tag found is tracked from then on."""
        if self.researcher is None:
            return None
        d = self.researcher.search(image, tag_id, np.asarray(center_px, dtype=np.float64), size_px, camera, frame)
        if d is not None:
            self._prev[tag_id] = d
            self._track[tag_id] = (d, np.zeros(2), 0)
        return d

    def status(self) -> dict:
        """Counters and per-tag diagnostics, for the camera's status."""
        out = {"tags": {str(t): dg.as_dict() for t, dg in sorted(self.diagnostics.items())},
               "hinted_finds": self.hinted_finds, "crop_threshold_retries": self.crop_threshold_retries,
               "full_searches": self.full_searches}
        if self.researcher is not None:
            out.update(self.researcher.counters())
        return out

    def _second_look(self, image: np.ndarray, camera: str, frame: int) -> None:
        """Wanted tags tracked until lately but not found now: searched for again where their
        track predicts them; then the tracks and diagnostics are brought up to date."""
        grey: list[np.ndarray] = []  # converted from colour only if a diagnosis needs it

        def gray() -> np.ndarray:
            if not grey:
                grey.append(image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
            return grey[0]

        for tid, (last, vel, age) in list(self._track.items()):
            if tid in self._prev:
                continue
            pred = last.center_px + vel * (age + 1)
            size = tag_size_px(last.corners_px)
            d = None
            if self.researcher is not None and age < TRACK_MAX_AGE:
                d = self.researcher.search(image, tid, pred, size, camera, frame,
                                           max_offset_px=0.5 * size + 6.0 + float(np.linalg.norm(vel)),
                                           min_white_black_dn=self._research_threshold(tid))
            if d is not None:
                self._prev[tid] = d
            else:
                self.diagnostics[tid] = diagnose(gray(), tid, pred, size, float("nan"), False)
        # found tags: one diagnosed per frame at most (each about every DIAG_EVERY frames), so
        # that the ~0.1 ms it costs never lands on one frame for all tags
        due = None
        for tid, d in self._prev.items():
            old = self._track.get(tid)
            vel = (d.center_px - old[0].center_px) / (old[2] + 1) if old is not None else np.zeros(2)
            self._track[tid] = (d, vel, 0)
            if due is None and (tid not in self.diagnostics or not self.diagnostics[tid].found
                                or (self._frames + tid) % DIAG_EVERY == 0):
                due = tid
        if due is not None:
            d = self._prev[due]
            self.diagnostics[due] = diagnose(gray(), due, d.center_px, tag_size_px(d.corners_px), d.decision_margin, True)
        for tid in [t for t in self._track if t not in self._prev]:
            last, vel, age = self._track[tid]
            if age + 1 > TRACK_MAX_AGE:
                del self._track[tid]
            else:
                self._track[tid] = (last, vel, age + 1)

    def _full_search(self, image: np.ndarray, camera: str, frame: int, fine: bool = False) -> list[TagDetection]:
        with self._full_lock:
            if self._closed:
                return []
            dets = (self.fine if fine else self.full).detect(image, camera, frame)
        self.full_searches += 1
        return dets

    def _discover_in_background(self, image: np.ndarray, camera: str, frame: int, fine: bool) -> None:
        _lower_priority()
        self._discover(image, camera, frame, fine)

    def _discover(self, image: np.ndarray, camera: str, frame: int, fine: bool) -> None:
        try:
            found = {d.tag_id: d for d in self._full_search(image, camera, frame, fine) if d.tag_id in self.wanted}
            with self._found_lock:
                self._found = found
        finally:
            self._busy.clear()

    def hint(self, tags: dict[int, tuple[np.ndarray, float]]) -> None:
        """Where the other cameras put wanted tags that this camera does not track: tag id ->
        (centre (2,) distorted px, edge px). The next frame also searches a box around each
        (at crop cost, ~0.5 ms), so a tag that comes back into view (an occluder gone) is
        found at once instead of at the next full search (up to retry_max_s later). Safe to
        call from another thread."""
        boxes = {}
        for tid, (uv, size_px) in tags.items():
            if tid not in self.wanted:
                continue
            half = 0.5 * float(size_px) * 1.4  # the box of a tag at any rotation
            c = np.asarray(uv, dtype=np.float64)
            boxes[tid] = TagDetection("", -1, tid, c + half * np.array([[-1, 1], [1, 1], [1, -1], [-1, -1]]), c)
        with self._found_lock:
            self._hints.update(boxes)

    def detect(self, image: np.ndarray, camera: str = "", frame: int = 0) -> list[TagDetection]:
        now = time.monotonic()
        with self._found_lock:  # never held across a detection: a frame never waits for a search
            found, self._found = self._found, {}
            hinted, self._hints = self._hints, {}
        seeds = {**found, **self._prev}  # tracked positions win over older discoveries
        hinted = {t: d for t, d in hinted.items() if t not in seeds}
        if seeds and hinted:
            seeds.update(hinted)
        if not seeds:
            self._last_full = now
            dets = self._full_search(image, camera, frame)
            if self._retry_due(self.wanted - {d.tag_id for d in dets}, now):
                dets = self._full_search(image, camera, frame, fine=True)
            self._prev = self._best(dets)
            self._frames += 1
            self._second_look(image, camera, frame)
            return dets
        dets = []
        for (x0, y0, x1, y1), ids in _boxes(list(seeds.values()), image.shape[:2], self.grow, self.min_pad_px):
            off = np.array([x0, y0], dtype=np.float64)
            for d in self._detect_crop(np.ascontiguousarray(image[y0:y1, x0:x1]), ids, camera, frame):
                dets.append(TagDetection(camera, frame, d.tag_id, d.corners_px + off, d.center_px + off,
                                         d.decision_margin, d.hamming))
        self._prev = self._best(dets)
        self.hinted_finds += len(hinted.keys() & self._prev.keys())
        self._frames += 1
        self._second_look(image, camera, frame)
        missing = self.wanted - set(self._prev)
        if missing:
            due = not self._busy.is_set() and self._retry_due(missing, now)
        else:
            self._note_losses(missing, now)
            due = self.full_interval_s is not None and now - self._last_full >= self.full_interval_s
        if due and not self._busy.is_set():
            self._last_full = now
            self._busy.set()
            if self.discover_async:
                threading.Thread(target=self._discover_in_background, args=(image, camera, frame, bool(missing)), daemon=True,
                                 name=f"discover-{camera}").start()
            else:
                self._discover(image, camera, frame, bool(missing))
                with self._found_lock:
                    found, self._found = self._found, {}
                # offline: what the search found in this very frame is this frame's result
                self._prev = {**found, **self._prev}
        return list(self._prev.values())

    def _crop_threshold(self, ids: list[int]) -> int:
        """min_white_black_diff for a crop made for these tags: crop_contrast_fraction of the
        lowest contrast among them (their diagnostics, refreshed every DIAG_EVERY frames), or
        the library's when one has no recent contrast or was missed at a raised threshold."""
        if self.crop_contrast_fraction <= 0:
            return LIBRARY_MIN_WHITE_BLACK_DIFF
        lowest = np.inf
        for t in ids:
            dg = self.diagnostics.get(t)
            if dg is None or not dg.found or self._low_contrast_until.get(t, -1) > self._frames:
                return LIBRARY_MIN_WHITE_BLACK_DIFF
            lowest = min(lowest, dg.contrast_dn)
        return _contrast_threshold(self.crop_contrast_fraction, lowest)

    def _research_threshold(self, tag_id: int) -> int:
        """min_white_black_diff for the second look at a lost tag: half the crops' fraction
        of its last measured contrast (a tag lost to shadow or blur has less than it had):
        the same tags recovered as at the library's value in poor light, 25% light and at
        3 m, at ~1.4x less cost per search (~6 ms when nothing is found)."""
        dg = self.diagnostics.get(tag_id)
        if self.crop_contrast_fraction <= 0 or dg is None or not np.isfinite(dg.contrast_dn):
            return LIBRARY_MIN_WHITE_BLACK_DIFF
        return _contrast_threshold(0.5 * self.crop_contrast_fraction, dg.contrast_dn)

    def _detect_crop(self, crop: np.ndarray, ids: list[int], camera: str, frame: int) -> list[TagDetection]:
        """The crop's tags (crop pixels). At a raised threshold first (2.5x cheaper); if a tag
        the crop was made for is not found so, the crop again at the library's threshold, so
        that nothing the library would find is lost to the speed-up; a tag found only then
        (it went into shadow since its contrast was measured) keeps the library's threshold
        for LOW_CONTRAST_FRAMES."""
        threshold = self._crop_threshold(ids)
        missed: set[int] = set()
        if threshold > LIBRARY_MIN_WHITE_BLACK_DIFF and self.crop.set_min_white_black_diff(threshold):
            out = self.crop.detect(crop, camera, frame)
            missed = set(ids) - {d.tag_id for d in out}
            if not missed:
                return out
            self.crop_threshold_retries += 1
        self.crop.set_min_white_black_diff(LIBRARY_MIN_WHITE_BLACK_DIFF)
        out = self.crop.detect(crop, camera, frame)
        for d in out:  # missed only because of the raised threshold (not gone, not blurred away)
            if d.tag_id in missed:
                self._low_contrast_until[d.tag_id] = self._frames + LOW_CONTRAST_FRAMES
        return out

    def _note_losses(self, missing: set[int], now: float) -> None:
        """Keep each wanted tag's search back-off: a tag lost gets one (due at once), which it
        keeps until it has been tracked again for retry_max_s, so that a tag that flickers in
        and out of view (grazing, at the image edge) is not searched for every time it goes."""
        for t in self.wanted:
            if t in missing:
                self._tracked_since.pop(t, None)
                self._losses.setdefault(t, [now, self.retry_interval_s])
            else:
                since = self._tracked_since.setdefault(t, now)
                if t in self._losses and now - since >= self.retry_max_s:
                    del self._losses[t]

    def _retry_due(self, missing: set[int], now: float) -> bool:
        """Is a full-resolution search for the missing tags due (and then counted as made)?
        Each missing tag is due at once when lost, then retry_interval_s later, the interval
        doubling with each search up to retry_max_s."""
        self._note_losses(missing, now)
        if not missing or all(self._losses[t][0] > now for t in missing):
            return False
        for t in missing:
            loss = self._losses[t]
            if loss[0] <= now:  # (a tag not yet due keeps its own schedule)
                loss[0] = now + loss[1]
                loss[1] = min(2 * loss[1], self.retry_max_s)
        return True

    def _best(self, dets: list[TagDetection]) -> dict[int, TagDetection]:
        best: dict[int, TagDetection] = {}
        for d in dets:
            if d.tag_id in self.wanted and (d.tag_id not in best or d.decision_margin > best[d.tag_id].decision_margin):
                best[d.tag_id] = d
        return best
