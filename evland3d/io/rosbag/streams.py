"""Topics' time lines (header stamps or bag time) and matching one stream to another on a shared clock."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from evland3d.io.rosbag.bag import BagEntry

log = logging.getLogger(__name__)

SAME_CLOCK_TOLERANCE_S = 1.0
"""Two streams' header stamps are taken to be on one clock when their offsets to
bag time agree within this (latency differences are milliseconds; different
clocks differ by seconds to years)."""


@dataclass
class StreamTimes:
    """The time line of one topic's messages.

    bag_time_s: (N,) float64, bag (record) time of each message, seconds.
    stamp_s:    (N,) float64, header stamps, seconds; NaN where unreadable or 0.
    times_s:    (N,) float64, the stream's time line: the stamps where valid,
                else bag time shifted by the stream's median stamp-bag offset.
    clock:      "header" when times_s are header stamps, else "bag".
    """

    bag_time_s: np.ndarray
    stamp_s: np.ndarray = field(default=None)
    times_s: np.ndarray = field(init=False)
    clock: str = field(init=False, default="bag")
    offset_s: float = field(init=False, default=0.0)  # median(stamp - bag time)

    def __post_init__(self) -> None:
        self.bag_time_s = np.asarray(self.bag_time_s, dtype=np.float64)
        stamps = np.full(len(self.bag_time_s), np.nan) if self.stamp_s is None else self.stamp_s
        self.set_stamps(np.asarray(stamps, dtype=np.float64))

    @classmethod
    def of(cls, entries: list[BagEntry], stamp_s: np.ndarray | None = None) -> StreamTimes:
        return cls(np.array([e.time_ns for e in entries], dtype=np.int64) / 1e9, stamp_s)

    def set_stamps(self, stamp_s: np.ndarray) -> None:
        stamp_s = np.where(stamp_s > 0, stamp_s, np.nan)
        self.stamp_s = stamp_s
        valid = np.isfinite(stamp_s)
        if not valid.any():
            self.clock, self.offset_s, self.times_s = "bag", 0.0, self.bag_time_s.copy()
            return
        self.clock = "header"
        self.offset_s = float(np.median(stamp_s[valid] - self.bag_time_s[valid]))
        self.times_s = np.where(valid, stamp_s, self.bag_time_s + self.offset_s)


@dataclass
class Sync:
    """Another stream put on the reference (depth) stream's clock.

    ref_t:  (N,) float64 s, time of each reference (depth) message.
    t:      (M,) float64 s, times of the other stream's messages, ascending.
    order:  (M,) int, index into the other stream's messages of each ``t``.
    clock:  "header" or "bag", the clock both are on.
    """

    ref_t: np.ndarray
    t: np.ndarray
    order: np.ndarray
    clock: str

    def window(self, index: int, half_width_s: float) -> np.ndarray:
        """Indices (into the other stream) of its messages within +-half_width_s of reference message ``index``."""
        t = self.ref_t[index]
        lo = np.searchsorted(self.t, t - half_width_s, side="left")
        hi = np.searchsorted(self.t, t + half_width_s, side="right")
        return self.order[lo:hi]

    def nearest(self, index: int, max_dt_s: float) -> int | None:
        """Index (into the other stream) of its message nearest to reference message ``index``, within max_dt_s."""
        if len(self.t) == 0:
            return None
        t = self.ref_t[index]
        i = int(np.searchsorted(self.t, t))
        best = None
        for j in (i - 1, i):
            if 0 <= j < len(self.t) and abs(self.t[j] - t) <= max_dt_s:
                if best is None or abs(self.t[j] - t) < abs(self.t[best] - t):
                    best = j
        return None if best is None else int(self.order[best])


def associate(ref: StreamTimes, other: StreamTimes, what: str = "", path: str = "") -> Sync:
    """Put ``other`` on a clock shared with ``ref``: header stamps when both have them
    and they are on one clock (offsets to bag time within ``SAME_CLOCK_TOLERANCE_S``),
    else bag time."""
    same_clock = (
        ref.clock == "header"
        and other.clock == "header"
        and abs(ref.offset_s - other.offset_s) <= SAME_CLOCK_TOLERANCE_S
    )
    ref_t, other_t = (ref.times_s, other.times_s) if same_clock else (ref.bag_time_s, other.bag_time_s)
    if not same_clock:
        log.info("%s: matching %s to depth on bag time", path, what or "a stream")
    order = np.argsort(other_t, kind="stable")
    return Sync(ref_t=ref_t, t=other_t[order], order=order, clock="header" if same_clock else "bag")
