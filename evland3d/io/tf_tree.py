"""The ``/tf`` and ``/tf_static`` transform tree of a bag of standard messages."""

from __future__ import annotations

import logging

import numpy as np

from evland3d.io.ros_messages import TF, stamp_seconds, transform_matrix
from evland3d.io.rosbag import RosBag

log = logging.getLogger(__name__)


class TfTree:
    """The ``/tf`` and ``/tf_static`` transforms of a bag.

    Every edge is ``parent -> child`` with T_parent_child (4, 4) (maps child
    coordinates to parent coordinates). Static edges are constant; dynamic
    ones are looked up at the nearest stamp within ``window_s``.
    """

    def __init__(self, bag: RosBag, clock: str) -> None:
        self.static: dict[str, tuple[str, np.ndarray]] = {}
        dynamic: dict[str, tuple[str, list[float], list[np.ndarray]]] = {}
        bad = 0
        for topic, is_static in (("/tf_static", True), ("/tf", False)):
            if bag.topics.get(topic) != TF:
                continue
            entries, msgs = bag.messages(topic)
            for entry, msg in zip(entries, msgs):
                for ts in msg.transforms:
                    try:
                        parent, child = str(ts.header.frame_id).lstrip("/"), str(ts.child_frame_id).lstrip("/")
                        T = transform_matrix(ts.transform)
                    except (AttributeError, ValueError):
                        bad += 1
                        continue
                    if is_static:
                        self.static[child] = (parent, T)
                    else:
                        t = stamp_seconds(ts.header.stamp) if clock == "header" else entry.time_ns / 1e9
                        d = dynamic.setdefault(child, (parent, [], []))
                        d[1].append(t)
                        d[2].append(T)
        if bad:
            log.warning("%s: %d tf transforms unreadable, skipped", bag.path, bad)
        self.dynamic: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}
        for child, (parent, ts, Ts) in dynamic.items():
            order = np.argsort(ts, kind="stable")
            self.dynamic[child] = (parent, np.asarray(ts)[order], np.asarray(Ts)[order])

    def parent(self, frame: str) -> str | None:
        if frame in self.dynamic:
            return self.dynamic[frame][0]
        if frame in self.static:
            return self.static[frame][0]
        return None

    def chain(self, frame: str) -> list[str]:
        """[frame, its parent, ..., root]."""
        out = [frame]
        while (p := self.parent(out[-1])) is not None and p not in out:
            out.append(p)
        return out

    def moving(self, frames: list[str]) -> bool:
        return any(f in self.dynamic for f in frames[:-1])

    def lookup(self, target: str, source: str, t: float, window_s: float) -> np.ndarray | None:
        """T_target_source at time t (source coordinates -> target coordinates), None if
        the tree does not link them or a moving link has no transform within window_s."""
        up = self.chain(source)
        if target not in up:
            down = self.chain(target)
            common = next((f for f in up if f in down), None)
            if common is None:
                return None
            a = self._to_ancestor(source, common, t, window_s)
            b = self._to_ancestor(target, common, t, window_s)
            return None if a is None or b is None else np.linalg.inv(b) @ a
        return self._to_ancestor(source, target, t, window_s)

    def _to_ancestor(self, frame: str, ancestor: str, t: float, window_s: float) -> np.ndarray | None:
        T = np.eye(4)
        while frame != ancestor:
            if frame in self.dynamic:
                parent, ts, Ts = self.dynamic[frame]
                i = int(np.searchsorted(ts, t))
                best = min((j for j in (i - 1, i) if 0 <= j < len(ts)), key=lambda j: abs(ts[j] - t), default=None)
                if best is None or abs(ts[best] - t) > window_s:
                    return None
                edge = Ts[best]
            else:
                parent, edge = self.static[frame]
            T = edge @ T
            frame = parent
        return T
