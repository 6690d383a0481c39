"""Persistent identities of candidate regions across frames (paper Alg. 1, region association).

``find_candidates`` labels the connected regions of one frame 1..n. Here each
frame's regions are matched to the previous frame's by the number of grid
cells they share, compared on the world grid: the rolling window may have
shifted by whole cells between the two frames (``BeliefGrid.follow``), so the
previous frame's id image is first moved into the current window.

Matching is greedy on the overlap, largest first (ties: the older id, then
the smaller label), one to one:

- a region matched to a previous one keeps its id (it may have grown or shrunk);
- **split**: a region that overlaps previous ones but whose largest parent was
  taken by a larger piece gets a new id, logged with the id it split from;
- **merge**: a previous region that overlaps a current one but lost the match
  to a larger partner ends, logged as absorbed into that partner's id;
- a region with no overlap is **born** with a new id; a previous region with
  no overlap left (out of sight of the safe mask, or out of the window) **ends**.

An id is never reused. A region that disappears for one frame and comes back
is a new region. The state (the previous id image, its window origin and the
next free id) is search-phase state held by ``SitePipeline`` beside the belief
grid.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import numpy as np

from evland3d.mapping.belief_grid import shifted
from evland3d.types import Candidate

log = logging.getLogger(__name__)


@dataclass
class RegionEvents:
    """What happened to the region identities at one frame (ids are persistent ids)."""

    born: list[int] = field(default_factory=list)
    ended: list[int] = field(default_factory=list)
    #: (new id, the id it split from)
    splits: list[tuple[int, int]] = field(default_factory=list)
    #: (surviving id, the ids it absorbed)
    merges: list[tuple[int, list[int]]] = field(default_factory=list)

    def to_json(self) -> dict:
        return {
            "born": list(self.born),
            "ended": list(self.ended),
            "splits": [{"region_id": a, "from": b} for a, b in self.splits],
            "merges": [{"region_id": a, "absorbed": list(b)} for a, b in self.merges],
        }


class RegionIdentities:
    """Association state: the previous frame's regions as an id image on the grid."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Forget every region (the next frame's regions are all born)."""
        self._prev_ids: np.ndarray | None = None  # (ny, nx) int32 persistent ids, 0 = none
        self._prev_origin_xy: np.ndarray | None = None
        self._next_id = 1

    def associate(
        self, cands: list[Candidate], labels: np.ndarray, origin_xy: np.ndarray, resolution_m: float
    ) -> tuple[list[Candidate], np.ndarray, RegionEvents]:
        """Give this frame's regions their persistent ids.

        ``cands`` carry the frame's labels as ``region_id``; ``labels`` is the
        (ny, nx) int32 label image (0 = none) of the grid window whose cell (0, 0)
        has its lower-left corner at ``origin_xy`` (world, metres). Returns the
        candidates with persistent ids, the label image relabelled with them (so
        ``labels == c.region_id`` still selects a region's cells) and the events.
        """
        origin_xy = np.asarray(origin_xy, float)
        n_labels = int(labels.max()) if labels.size else 0
        prev = self._prev_in_window(origin_xy, resolution_m, labels.shape)
        events = RegionEvents()
        new_of = np.zeros(n_labels + 1, np.int32)  # frame label -> persistent id
        overlaps: dict[int, list[tuple[int, int]]] = {}  # label -> [(prev id, cells)]
        absorbed_by: dict[int, list[int]] = {}
        matched_prev: set[int] = set()
        # every previous region, also one the window shift has just pushed out
        prev_ids_seen = (
            np.unique(self._prev_ids[self._prev_ids > 0]) if self._prev_ids is not None else np.zeros(0, np.int32)
        )
        if prev is not None and n_labels:
            both = (labels > 0) & (prev > 0)
            pairs, counts = (
                np.unique(np.stack((labels[both], prev[both]), axis=1), axis=0, return_counts=True)
                if both.any()
                else (np.zeros((0, 2), np.int64), np.zeros(0, np.int64))
            )
            order = np.lexsort((pairs[:, 0], pairs[:, 1], -counts))
            for k in order:
                lab, pid, n = int(pairs[k, 0]), int(pairs[k, 1]), int(counts[k])
                overlaps.setdefault(lab, []).append((pid, n))
                if new_of[lab] == 0 and pid not in matched_prev:
                    new_of[lab] = pid
                    matched_prev.add(pid)
            for k in order:  # previous regions that lost their match to a larger partner
                lab, pid = int(pairs[k, 0]), int(pairs[k, 1])
                if pid not in matched_prev:
                    absorbed_by.setdefault(pid, [])
                    if new_of[lab] != 0 and int(new_of[lab]) not in absorbed_by[pid]:
                        absorbed_by[pid].append(int(new_of[lab]))
        for lab in range(1, n_labels + 1):
            if new_of[lab] != 0:
                continue
            new_of[lab] = self._next_id
            self._next_id += 1
            if lab in overlaps:  # overlaps[lab] is ordered largest overlap first
                events.splits.append((int(new_of[lab]), overlaps[lab][0][0]))
            else:
                events.born.append(int(new_of[lab]))
        merges: dict[int, list[int]] = {}
        for pid, into in absorbed_by.items():
            # every region it overlaps was matched first (greedy), so ``into`` is not empty; the
            # partner with the largest overlap (the first) is the one it merged into
            merges.setdefault(into[0], []).append(pid)
        events.merges = sorted((k, sorted(v)) for k, v in merges.items())
        events.ended += [int(p) for p in prev_ids_seen if int(p) not in matched_prev and int(p) not in absorbed_by]
        events.ended.sort()
        for a, b in events.splits:
            log.debug("region %d split from region %d", a, b)
        for into_id, absorbed in events.merges:
            log.debug("region(s) %s merged into region %d", absorbed, into_id)

        ids = new_of[labels]
        self._prev_ids, self._prev_origin_xy = ids, origin_xy.copy()
        out = [dataclasses.replace(c, region_id=int(new_of[c.region_id])) for c in cands]
        return out, ids, events

    def _prev_in_window(self, origin_xy: np.ndarray, resolution_m: float, shape: tuple[int, int]) -> np.ndarray | None:
        """The previous frame's id image moved into the current window (cells that left: 0)."""
        if self._prev_ids is None:
            return None
        if self._prev_ids.shape != tuple(shape):
            return None
        dx, dy = np.round((origin_xy - self._prev_origin_xy) / resolution_m).astype(int)
        if dx == 0 and dy == 0:
            return self._prev_ids
        return shifted(self._prev_ids, int(dy), int(dx), 0)
