"""Tunable limits of the execution phase: :class:`SupervisorLimits` and :class:`TrackerParams`.

These dataclasses are the one definition of their defaults. A config section
with the same field names (e.g. ``cfg.supervisor``, ``cfg.tracker``) turns
into them with ``from_config``; ``problems()`` lists the values out of range
(for the config's range check, naming the field). Light on purpose (no
OpenCV): the config module may import it.
"""

from __future__ import annotations

from dataclasses import dataclass

from evland3d.param_checks import fields_from, positive, raise_problems

#: failsafe delays of the supervisor: above these a typo (1e6 s) would switch the failsafe off
FAILSAFE_MAX_S = {"lost_hold_s": 5.0, "lost_abort_s": 60.0, "stale_frame_s": 5.0, "mode_switch_s": 30.0}


@dataclass
class SupervisorLimits:
    """Limits of :class:`evland3d.execution.supervisor.LandingSupervisor` (seconds, metres).

    lost_hold_s:     track lost this long: hold and re-acquire from the belief grid.
    lost_abort_s:    track lost this long: abort (release the site, climb, search again).
    stale_frame_s:   newest depth frame older than this: hold.
    release_belief:  committed site's footprint belief (probability, 0-1) below this
                     during ALIGN / DESCEND / HOLD: abort.
    land_handover_m: below this height above the site, hand over to LAND.
    abort_climb_m:   climb this much (at the IBVS v_z_max) on abort before searching again.
    mode_switch_s:   a requested GUIDED may take this long to be reported before the
                     supervisor treats the autopilot as out of GUIDED.
    """

    lost_hold_s: float = 0.3
    lost_abort_s: float = 3.0
    stale_frame_s: float = 0.5
    release_belief: float = 0.5
    land_handover_m: float = 0.6
    abort_climb_m: float = 1.0
    mode_switch_s: float = 2.0

    def __post_init__(self):
        raise_problems(self)

    @classmethod
    def from_config(cls, section) -> SupervisorLimits:
        """Limits from a config section (object or mapping) with these field names; missing ones default."""
        return cls(**fields_from(cls, section))

    def problems(self) -> list[tuple[str, str]]:
        """``[(field, what is wrong), ...]``; empty when every value is in range."""
        found = positive(
            self, ("lost_hold_s", "lost_abort_s", "stale_frame_s", "land_handover_m", "abort_climb_m", "mode_switch_s")
        )
        if not 0.0 <= self.release_belief <= 1.0:
            found.append(("release_belief", "must be in [0, 1]"))
        found += [
            (name, f"must be <= {most:g} s (a failsafe delay: longer leaves the vehicle without a hold)")
            for name, most in FAILSAFE_MAX_S.items()
            if getattr(self, name) > most
        ]
        if not found and self.lost_abort_s < self.lost_hold_s:
            found.append(("lost_abort_s", "must be >= lost_hold_s"))
        return found


@dataclass
class TrackerParams:
    """Tuning of :class:`RegionTracker` (pixels of the tracked image unless named otherwise).

    max_features:      features kept at most (the KLT cost grows with it).
    grid_cells:        (rows, cols) of the detection grid over the region's bounding box.
    min_features:      fewer tracked features than this = lost.
    lock_min_features: features wanted at lock; fewer triggers the low-texture path.
    min_spread:        fraction of the grid cells that overlap the region which must
                       hold a feature for the lock to count as spread over the region.
    redetect_fraction: re-detect when the tracked count falls below this fraction
                       of the count at lock (and always below 2 * min_features).
    redetect_interval: frames between re-detection attempts (each costs a detection),
                       except below 2 * min_features, where every frame tries; a
                       re-detection that falls short lowers the FAST threshold a step.
    fast_thresholds:   FAST thresholds tried in turn (intensity levels of 0-255).
    grow_fractions:    mask dilations tried in turn after the lowest threshold,
                       as fractions of the region's equivalent radius sqrt(area / pi).
    min_distance_px:   minimum spacing of detected features.
    orb_levels, orb_scale: ORB pyramid.
    orb_edge_px:       ORB border/patch size.
    orb_nfeatures:     keypoints ORB keeps (best Harris score) before grid bucketing.
    detect_max_px:     a region wider or taller than this is detected on an image reduced
                       by an integer factor to at most this size (bounded cost; corners at
                       the region's scale).
    inset_px:          features are detected at least this far inside the region mask
                       (not on its edge, which is often an obstacle's edge).
    klt_win_px, klt_levels: Lucas-Kanade window side and pyramid levels.
    klt_margin_px:     the flow is computed on the points' bounding box grown by this
                       (crops the pyramid; must exceed the largest frame-to-frame motion).
    fb_max_px:         forward-backward error above which a track is dropped.
    ransac_px:         homography inlier threshold; also how far outside the carried
                       outline a feature may be before it is dropped.
    homography_min_spread: the frame-to-frame motion is a homography (the region is
                       planar) when the tracked points' minor-axis standard deviation is
                       at least this fraction of the image diagonal; otherwise (few
                       points, a sliver at the image edge) a similarity (rotation,
                       scale, translation: cv2.estimateAffinePartial2D), which
                       extrapolates to the region centre more stably.
    """

    max_features: int = 80
    grid_cells: tuple[int, int] = (4, 4)
    min_features: int = 6
    lock_min_features: int = 20
    min_spread: float = 0.5
    redetect_fraction: float = 0.6
    redetect_interval: int = 3
    fast_thresholds: tuple[int, ...] = (12, 6, 3)
    grow_fractions: tuple[float, ...] = (0.25, 0.5, 1.0)
    min_distance_px: float = 5.0
    orb_levels: int = 3
    orb_scale: float = 1.2
    orb_edge_px: int = 15
    detect_max_px: int = 320
    orb_nfeatures: int = 300
    inset_px: int = 2
    klt_win_px: int = 15
    klt_levels: int = 3
    klt_margin_px: int = 64
    fb_max_px: float = 1.0
    ransac_px: float = 2.0
    homography_min_spread: float = 0.03

    def __post_init__(self):
        raise_problems(self)

    @classmethod
    def from_config(cls, section) -> TrackerParams:
        """Parameters from a config section (object or mapping) with these field names; missing ones default."""
        return cls(**fields_from(cls, section))

    def problems(self) -> list[tuple[str, str]]:
        """``[(field, what is wrong), ...]``; empty when every value is in range."""
        found = []
        if self.min_features < 1 or self.lock_min_features < self.min_features:
            found.append(("lock_min_features", "need 1 <= min_features <= lock_min_features"))
        if self.max_features < self.lock_min_features:
            found.append(("max_features", "need max_features >= lock_min_features"))
        if not self.fast_thresholds or min(self.fast_thresholds) < 1:
            found.append(("fast_thresholds", "must be a non-empty list of values >= 1"))
        return found
