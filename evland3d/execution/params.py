"""Tunable limits of the execution phase: :class:`SupervisorLimits` and :class:`TrackerParams`.

These dataclasses are the one definition of their defaults. A config section
with the same field names (e.g. ``cfg.supervisor``, ``cfg.tracker``) turns
into them with ``from_config``; ``problems()`` lists the values out of range
(for the config's range check, naming the field). Light on purpose (no
OpenCV): the config module may import it.
"""

from __future__ import annotations

from dataclasses import dataclass

from evland3d.param_checks import each_in_range, fields_from, in_range, positive, raise_problems

#: failsafe delays of the supervisor: above these a typo (1e6 s) would switch the failsafe off
FAILSAFE_MAX_S = {"lost_hold_s": 5.0, "lost_abort_s": 60.0, "stale_frame_s": 5.0, "mode_switch_s": 30.0}

#: the abort climb: enough to clear what moved onto the site and see the area afresh; more climbs out of the
#: depth camera's working range (a D435 ranges the ground to ~10 m): 1e5 m climbed until the ground was lost
MAX_ABORT_CLIMB_M = 5.0
ABORT_CLIMB_WHY = "enough to clear what moved in; higher, the depth camera loses the ground and the search with it"
#: the handover to LAND: LAND descends without the companion's lateral correction, and the alignment
#: tolerance (image error 0.05, ~3 deg) leaves up to 5 % of the height as lateral error: 7.5 cm at 1.5 m
MAX_LAND_HANDOVER_M = 1.5
LAND_HANDOVER_WHY = (
    "LAND finishes without the companion's lateral correction: at the 0.05 alignment tolerance 1.5 m leaves "
    "7.5 cm of error; higher hands a site over barely aligned"
)

#: the tracker's ranges (TrackerParams.problems); each reason is part of the error a value outside gets
MAX_FEATURES = 10_000
MAX_GRID_CELLS = 32
MAX_FAST_THRESHOLD = 100
MAX_GROW_FRACTION = 2.0
MAX_ORB_NFEATURES = 100_000
#: the smallest ORB pyramid level is at least 1/this of the detection image (orb_scale ** (orb_levels - 1))
MAX_ORB_REDUCTION = 16.0
MIN_FEATURES_WHY = "a similarity needs 2 tracked points and RANSAC a third to refuse an outlier"
LOCK_WHY = "at least min_features"
FAST_WHY = (
    "FAST intensity differences of 8-bit pixels (OpenCV's default 20; above 100 only extreme contrast is a corner, "
    "at 255 none); tried in turn, so each lower than the last"
)
GROW_WHY = (
    "fractions of the region's equivalent radius, tried in turn, each larger; beyond 2 radii the features "
    "are mostly not on the site"
)
ORB_LEVELS_WHY = "OpenCV's ORB needs at least 1 pyramid level"
ORB_SCALE_WHY = "OpenCV's ORB needs a pyramid scale > 1 (a float32); 2 is the classical octave pyramid"
ORB_DEPTH_WHY = (
    "and orb_scale give a smallest pyramid level of 1/{:g} of the detection image: at most 1/16 "
    "(orb_scale ** (orb_levels - 1) <= 16), or a small region's level has no pixel (an OpenCV error)"
)
ORB_EDGE_WHY = "ORB's border and patch size: OpenCV needs >= 2"
DETECT_MAX_WHY = "the detection image's size: below 64 px ORB's border leaves no corners"
ORB_NFEATURES_WHY = "keypoints ORB keeps before the grid picks max_features ({}): fewer leave the grid nothing to pick"
KLT_WIN_WHY = "the Lucas-Kanade window side: OpenCV needs > 2; its cost grows with the area"
KLT_LEVELS_WHY = "0-based Lucas-Kanade pyramid levels (OpenCV needs >= 0); 8 halvings leave a 3 px image"
KLT_MARGIN_WHY = "the flow's crop around the points must hold the Lucas-Kanade window (klt_win_px)"
FB_WHY = (
    "the forward-backward error a track may have: the flow converges to 0.03 px, so below 0.1 px good tracks "
    "are dropped; beyond 10 px a track that slid passes"
)
RANSAC_WHY = "an inlier distance in the image: below 0.1 px no real feature is an inlier"
SPREAD_WHY = "a fraction of the image diagonal: points in the image spread at most half of it"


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
        found = positive(self, ("lost_hold_s", "lost_abort_s", "stale_frame_s", "mode_switch_s"))
        # a belief of 0 is never fallen below: the site is never released, the vehicle lands on what moved in
        found += in_range(self, "release_belief", 0, 1, "a probability; 0 never releases the site", "", True, True)
        found += in_range(self, "abort_climb_m", 0, MAX_ABORT_CLIMB_M, ABORT_CLIMB_WHY, " m", low_open=True)
        found += in_range(self, "land_handover_m", 0, MAX_LAND_HANDOVER_M, LAND_HANDOVER_WHY, " m", low_open=True)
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
        """``[(field, what is wrong), ...]``; empty when every value is in range.

        Each range is what OpenCV accepts (``cv2.ORB_create``, ``cv2.calcOpticalFlowPyrLK``: a value outside
        is a traceback at the first lock) narrowed to what means something for a site in a depth camera's
        image; configs/default.yaml lists them.
        """
        found = in_range(self, "min_features", 3, MAX_FEATURES, MIN_FEATURES_WHY)
        found += in_range(self, "lock_min_features", self.min_features, MAX_FEATURES, LOCK_WHY)
        found += in_range(
            self,
            "max_features",
            self.lock_min_features,
            MAX_FEATURES,
            "at least lock_min_features; the KLT's cost grows",
        )
        found += each_in_range(
            self, "grid_cells", 1, MAX_GRID_CELLS, "rows and columns of the detection grid; 0 divides by zero"
        )
        if not found and self.grid_cells[0] * self.grid_cells[1] > self.max_features:
            found.append(
                ("grid_cells", f"has more cells than max_features ({self.max_features}): they cannot all hold one")
            )
        found += in_range(self, "min_spread", 0, 1, "a fraction of the grid's cells")
        found += in_range(self, "redetect_fraction", 0, 1, "a fraction of the features at lock")
        found += in_range(self, "redetect_interval", 1, 1000, "frames between re-detections; 1 = every frame")
        found += each_in_range(
            self, "fast_thresholds", 1, MAX_FAST_THRESHOLD, FAST_WHY, order="decreasing", min_items=1
        )
        found += each_in_range(
            self, "grow_fractions", 0, MAX_GROW_FRACTION, GROW_WHY, low_open=True, order="increasing"
        )
        found += in_range(self, "min_distance_px", 0, 64, "spacing of detected features", " px")
        found += in_range(self, "orb_levels", 1, 16, ORB_LEVELS_WHY)
        found += in_range(self, "orb_scale", 1.01, 2, ORB_SCALE_WHY)
        if not found and self.orb_scale ** (self.orb_levels - 1) > MAX_ORB_REDUCTION:
            found.append(("orb_levels", ORB_DEPTH_WHY.format(self.orb_scale ** (self.orb_levels - 1))))
        found += in_range(self, "orb_edge_px", 2, 64, ORB_EDGE_WHY, " px")
        found += in_range(self, "detect_max_px", 64, 4096, DETECT_MAX_WHY, " px")
        found += in_range(
            self, "orb_nfeatures", self.max_features, MAX_ORB_NFEATURES, ORB_NFEATURES_WHY.format(self.max_features)
        )
        found += in_range(self, "inset_px", 0, 32, "a distance inside the region's edge", " px")
        found += in_range(self, "klt_win_px", 3, 63, KLT_WIN_WHY, " px")
        found += in_range(self, "klt_levels", 0, 8, KLT_LEVELS_WHY)
        found += in_range(self, "klt_margin_px", max(3, self.klt_win_px), 4096, KLT_MARGIN_WHY, " px")
        found += in_range(self, "fb_max_px", 0.1, 10, FB_WHY, " px")
        found += in_range(self, "ransac_px", 0.1, 20, RANSAC_WHY, " px")
        found += in_range(self, "homography_min_spread", 0, 0.5, SPREAD_WHY)
        return found
