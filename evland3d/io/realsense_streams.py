"""What the librealsense sensor callbacks hand to the live reader's consumer, and the
association of colour images and accel samples to a depth frame (all under one lock)."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from evland3d.io.common import COLOR_MAX_DT_S, IMU_WINDOW_S

log = logging.getLogger(__name__)

COLOR_WAIT_S = 0.1
"""Live: how long a depth frame waits for a colour image later than itself (then the nearest is known)."""

ACCEL_MAX_AGE_S = 0.5
"""Without a sample in that window, the latest earlier one if at most this old, else none (stale)."""

ACCEL_WAIT_S = 0.05
"""Live: how long a depth frame waits for an accel sample at or after its time."""

SYNC_WAIT_PLAYBACK_S = 1.0
"""Playback: the same waits (colour, accel). Colour and accel come from other sensor threads than
depth; waiting makes the association the same on every run. Cut short at the end of the bag and
when the read-ahead is full and the other streams have settled."""

SETTLE_S = 0.05
"""Playback with a full read-ahead: no colour/accel frame for this long means none is on its way."""

STARTUP_TIMEOUT_S = 5.0
"""The first frame after starting the sensors may take this long (at least ``timeout_s``)."""

LIVE_QUEUE_FRAMES = 4
"""Live: depth frames waiting for the consumer; when full the oldest is dropped (and counted)."""

PLAYBACK_QUEUE_FRAMES = 8
"""Playback: depth frames read ahead; when full, playback waits (non-real-time: nothing is dropped)."""


def rgb_of(image: np.ndarray, fmt: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a colour image in librealsense format ``fmt`` (rgb8, bgr8, rgba8, bgra8)."""
    if fmt == "rgb8":
        return image
    if fmt == "bgr8":
        return np.ascontiguousarray(image[..., ::-1])
    if fmt == "rgba8":
        return np.ascontiguousarray(image[..., :3])
    return np.ascontiguousarray(image[..., 2::-1])  # bgra8


@dataclass
class DepthEntry:
    """A depth frame waiting for the consumer."""

    frame: object  # rs.frame, kept (not yet filtered)
    t_s: float  # frame timestamp, seconds
    domain: object  # rs.timestamp_domain
    host_time_s: float | None = None  # time.monotonic() when it reached the host (live only)


@dataclass
class StreamBuffer:
    """What the sensor callbacks hand to the consumer (guarded by ``cond``)."""

    live: bool
    cond: threading.Condition = field(default_factory=threading.Condition)
    depth: deque = field(default_factory=deque)
    colors: deque = field(default_factory=lambda: deque(maxlen=16))  # (t_s, domain, (H, W, C) uint8 copy, fmt)
    accel: deque = field(default_factory=lambda: deque(maxlen=2048))  # (t_s, domain, (3,) array), ~8 s at 250 Hz
    dropped: int = 0
    arrivals: int = 0  # colour and accel frames received (progress of the other sensors)
    playing_seen: bool = False
    ended: bool = False
    closing: bool = False
    callback_error: str | None = None
    warned_color_clock: bool = False
    warned_accel_clock: bool = False

    def wait_until(self, ready, timeout_s: float) -> None:
        """Wait (holding ``cond``) until ``ready()`` or nothing more can come soon.

        Gives up at the end of a bag, on close, after ``timeout_s``, or when the
        playback read-ahead is full (playback then waits for the consumer) and
        no colour or accel frame arrived for ``SETTLE_S`` (the other sensors'
        threads may still be delivering what was read before).
        """
        deadline = time.monotonic() + timeout_s
        while not ready():
            if self.ended or self.closing:
                return
            left = deadline - time.monotonic()
            if left <= 0:
                return
            if not self.live and len(self.depth) >= PLAYBACK_QUEUE_FRAMES:
                seen = self.arrivals
                self.cond.wait(min(left, SETTLE_S))
                if self.arrivals == seen and not ready():
                    return
                continue
            self.cond.wait(left)

    def color_for(self, t_s: float, domain, path: str) -> np.ndarray | None:
        """(H, W, 3) uint8 RGB nearest to ``t_s`` within COLOR_MAX_DT_S, else None.

        Waits (``COLOR_WAIT_S`` live, ``SYNC_WAIT_PLAYBACK_S`` playback) until a
        colour image later than ``t_s`` has arrived, so that the nearest one is
        known; colour and depth come from different sensor threads.
        """
        with self.cond:
            if self.colors and all(dom != domain for _, dom, _, _ in self.colors):
                # colour on another clock than depth: times cannot be compared; take the newest
                if not self.warned_color_clock:
                    log.warning(
                        "%s: colour and depth timestamps are on different clocks; attaching the newest colour image",
                        path,
                    )
                    self.warned_color_clock = True
                _, _, image, fmt = self.colors[-1]
                return rgb_of(image, fmt)
            self.wait_until(
                lambda: bool(self.colors) and self.colors[-1][1] == domain and self.colors[-1][0] >= t_s,
                COLOR_WAIT_S if self.live else SYNC_WAIT_PLAYBACK_S,
            )
            near = [
                (abs(tc - t_s), image, fmt)
                for tc, dom, image, fmt in self.colors
                if dom == domain and abs(tc - t_s) <= COLOR_MAX_DT_S
            ]
        if not near:
            return None
        _, image, fmt = min(near, key=lambda x: x[0])
        return rgb_of(image, fmt)

    def accel_for(self, t_s: float, domain, R_depth_accel: np.ndarray, path: str) -> np.ndarray | None:
        """(3,) m/s^2, depth camera frame: mean of the accel samples in [t_s - IMU_WINDOW_S, t_s],
        rotated by ``R_depth_accel`` (3, 3; accel axes -> depth camera axes).

        Without a sample in the window: the latest earlier one if at most
        ``ACCEL_MAX_AGE_S`` old, else the first later one within
        ``IMU_WINDOW_S``, else None. Waits for a sample at or after ``t_s``
        (``ACCEL_WAIT_S`` live, ``SYNC_WAIT_PLAYBACK_S`` playback).
        """
        with self.cond:
            if self.accel and all(dom != domain for _, dom, _ in self.accel):
                if not self.warned_accel_clock:
                    log.warning(
                        "%s: accel and depth timestamps are on different clocks; using the latest accel sample",
                        path,
                    )
                    self.warned_accel_clock = True
                return R_depth_accel @ self.accel[-1][2]
            self.wait_until(
                lambda: bool(self.accel) and self.accel[-1][1] == domain and self.accel[-1][0] >= t_s,
                ACCEL_WAIT_S if self.live else SYNC_WAIT_PLAYBACK_S,
            )
            samples = [(ta, a) for ta, dom, a in self.accel if dom == domain]
        window = [a for ta, a in samples if t_s - IMU_WINDOW_S <= ta <= t_s]
        if window:
            return R_depth_accel @ np.mean(window, axis=0)
        before = [(ta, a) for ta, a in samples if ta < t_s - IMU_WINDOW_S and t_s - ta <= ACCEL_MAX_AGE_S]
        if before:
            return R_depth_accel @ before[-1][1]
        after = [(ta, a) for ta, a in samples if t_s < ta <= t_s + IMU_WINDOW_S]
        if after:
            return R_depth_accel @ after[0][1]
        return None
