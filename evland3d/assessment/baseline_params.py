"""Parameters of the peer baselines: the config sections ``baselines.px4_description``, ``baselines.px4_slp``
and ``baselines.elevation_map``.

These dataclasses are the one definition of the baselines' own defaults (where each value comes from:
the docstrings of :mod:`evland3d.assessment.baselines`, :mod:`evland3d.assessment.px4_slp` and
:mod:`evland3d.assessment.elevation_map`). What a baseline shares with the run is not here: the point
cloud (``cloud.pixel_stride``, ``cloud.min_range_m``, ``cloud.max_range_m``), the vehicle's footprint
(``feasibility.rho_min_m`` for the description rule, ``sim.vehicle.footprint_diameter_m`` / 2 for the
elevation map) and the depth noise (``sim.camera.range_sigma_per_m2``, the elevation map's
``normal_factor_b``); each baseline's ``from_config`` takes them from the config. ``problems()`` lists
the values out of range (for the config's range check, naming the field). Light on purpose (no
numpy): the config module imports it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from evland3d.param_checks import in_unit, non_negative, positive, raise_problems

#: most cells per side of a baseline's grid (the main grid's limit)
MAX_CELLS_PER_SIDE = 4000


def _grid_problems(cell_name: str, cell_m: float, size_name: str, size_m: float) -> list[tuple[str, str]]:
    """A square grid of ``size_m`` with cells of ``cell_m``: cells in (0, 5] m, 10 to 4000 cells per side."""
    if not (math.isfinite(cell_m) and 0 < cell_m <= 5.0):
        return [(cell_name, "must be in (0, 5] m")]
    if not (math.isfinite(size_m) and 10 * cell_m <= size_m <= MAX_CELLS_PER_SIDE * cell_m):
        return [(size_name, f"must be 10 to {MAX_CELLS_PER_SIDE} cells ({cell_name}) per side")]
    return []


@dataclass
class Px4DescriptionParams:
    """``baselines.px4_description``: the PX4 landing rule written from its description (method
    ``px4_rule_description``, :mod:`evland3d.assessment.baselines`).

    cell_m:       side of a grid cell (m).
    grid_size_m:  side of the vehicle-centred square grid (m).
    alpha:        weight of the history in the moving average of each cell's count, mean and variance (0-1).
    n_points_min: a cell is land only with at least this many (smoothed) points.
    std_dev_max_m: a cell is land only when its smoothed height standard deviation is at most this (m).
    vote_share:   a cell is landable when at least this share (0-1] of the cells within the
                  footprint disk (``feasibility.rho_min_m``) around it are land.
    """

    cell_m: float = 0.25
    grid_size_m: float = 10.0
    alpha: float = 0.9
    n_points_min: int = 20
    std_dev_max_m: float = 0.10
    vote_share: float = 0.9

    def __post_init__(self):
        raise_problems(self)

    def problems(self) -> list[tuple[str, str]]:
        """``[(field, what is wrong), ...]``; empty when every value is in range."""
        found = _grid_problems("cell_m", self.cell_m, "grid_size_m", self.grid_size_m)
        found += in_unit(self, ("alpha",))
        found += non_negative(self, ("n_points_min",))
        found += positive(self, ("std_dev_max_m",))
        found += in_unit(self, ("vote_share",), low_open=True)
        return found


@dataclass
class Px4SlpParams:
    """``baselines.px4_slp``: the port of PX4-Avoidance's safe_landing_planner (method ``px4_slp``,
    :mod:`evland3d.assessment.px4_slp`); published defaults.

    From ``safe_landing_planner_node.cfg``:

    n_points_threshold:    a cell is land only with at least this many points in the frame.
    std_dev_threshold_m:   ... and a smoothed height standard deviation of at most this (m).
    smoothing_size:        half side s of the (2s+1)^2 neighbourhood window in cells (0 = no neighbourhood test).
    mean_diff_thr_m:       a neighbour whose mean height differs from the cell's by more than this (m) counts
                           as different.
    max_n_mean_diff_cells: a cell stays land with at most this many different neighbours.
    min_n_land_cells:      ... and more than this many land neighbours.
    grid_size_m:           side of the vehicle-centred square grid (m).
    cell_size_m:           side of a grid cell (m).
    alpha:                 weight of the previous grid in the mean and variance (0-1).

    From ``waypoint_generator_node.cfg`` / ``waypoint_generator.hpp``:

    beta:                  weight of the history in the per-cell land hysteresis (0-1).
    can_land_thr:          hysteresis above this is can-land (0-1).
    smoothing_land_cell:   radius r of the circular landing patch in cells (mask radius r + 0.5 cells).
    stride:                step in cells between the patch centres tried outward from the vehicle.
    loiter_grids:          grids accumulated before the first decision (``runLoiter``: abs(seq - start) <= 20).
    """

    n_points_threshold: float = 100.0
    std_dev_threshold_m: float = 0.2
    smoothing_size: int = 5
    mean_diff_thr_m: float = 0.1
    max_n_mean_diff_cells: int = 70
    min_n_land_cells: int = 70
    grid_size_m: float = 10.0
    cell_size_m: float = 0.25
    alpha: float = 0.9
    beta: float = 0.9
    can_land_thr: float = 0.4
    smoothing_land_cell: int = 6
    stride: int = 1
    loiter_grids: int = 21

    def __post_init__(self):
        raise_problems(self)

    def problems(self) -> list[tuple[str, str]]:
        """``[(field, what is wrong), ...]``; empty when every value is in range."""
        found = _grid_problems("cell_size_m", self.cell_size_m, "grid_size_m", self.grid_size_m)
        n_cells = math.ceil(self.grid_size_m / self.cell_size_m - 1e-9) if not found else 0
        found += non_negative(self, ("n_points_threshold", "max_n_mean_diff_cells", "min_n_land_cells"))
        found += positive(self, ("std_dev_threshold_m", "mean_diff_thr_m"))
        found += in_unit(self, ("alpha", "beta"))
        found += in_unit(self, ("can_land_thr",), high_open=True)
        for name in ("smoothing_size", "smoothing_land_cell"):
            if not 0 <= getattr(self, name) <= max((n_cells - 1) // 2, 0):
                found.append((name, "must be >= 0 and fit its window (2 r + 1 cells) in the grid"))
        if self.stride < 1:
            found.append(("stride", "must be >= 1"))
        if not 1 <= self.loiter_grids <= 10_000:
            found.append(("loiter_grids", "must be in [1, 10000]"))
        return found


@dataclass
class ElevationMapParams:
    """``baselines.elevation_map``: the elevation map with a traversability filter chain and a footprint check
    (method ``elevmap``, :mod:`evland3d.assessment.elevation_map`).

    resolution_m:     side of a map cell (m).
    length_m:         side of the robot-centric square map (m).
    normal_factor_a, normal_factor_c, normal_factor_d, normal_factor_e: the structured-light sensor model's
                      depth std a + b (Z - c)^2 + d Z^e (m; b is ``sim.camera.range_sigma_per_m2``).
    lateral_factor:   lateral std = lateral_factor * Z.
    min_variance_m2:  cell variances are raised to at least this (m^2; ``clean()``).
    max_variance_m2:  cells with a variance above this are cleared (m^2).
    mahalanobis_distance_threshold: a point within this many standard deviations of the cell's height
                      is fused (Kalman update); farther, the cell's variance grows by multi_height_noise_m2.
    multi_height_noise_m2: that growth (m^2).
    estimation_radius_m: neighbourhood radius of the normal, step and roughness filters (m).
    slope_critical_deg, step_critical_m, roughness_critical_m: each filter's critical value (deg, m, m):
                      a cell at or above it fails, below it scores 1 - value / critical.
    weights:          (slope, step, roughness) weights of the traversability mean.
    footprint_offset_m: the footprint disk is the vehicle radius plus this (m; checkCircularFootprintPath).
    """

    resolution_m: float = 0.1
    length_m: float = 10.0
    normal_factor_a: float = 0.0
    normal_factor_c: float = 0.0
    normal_factor_d: float = 0.0
    normal_factor_e: float = 0.0
    lateral_factor: float = 0.0
    min_variance_m2: float = 0.003**2
    max_variance_m2: float = 0.03**2
    mahalanobis_distance_threshold: float = 2.5
    multi_height_noise_m2: float = 0.003**2
    estimation_radius_m: float = 0.1
    slope_critical_deg: float = 10.0
    step_critical_m: float = 0.05
    roughness_critical_m: float = 0.02
    weights: tuple[float, float, float] = (2.0, 2.0, 1.0)
    footprint_offset_m: float = 0.15

    def __post_init__(self):
        raise_problems(self)

    def problems(self) -> list[tuple[str, str]]:
        """``[(field, what is wrong), ...]``; empty when every value is in range."""
        grid = _grid_problems("resolution_m", self.resolution_m, "length_m", self.length_m)
        found = grid + non_negative(
            self,
            ("normal_factor_a", "normal_factor_d", "lateral_factor", "multi_height_noise_m2", "footprint_offset_m"),
        )
        found += positive(
            self, ("min_variance_m2", "mahalanobis_distance_threshold", "step_critical_m", "roughness_critical_m")
        )
        if not self.max_variance_m2 > self.min_variance_m2:
            found.append(("max_variance_m2", "must be > min_variance_m2"))
        if not grid and not self.resolution_m <= self.estimation_radius_m <= self.length_m / 4:
            found.append(("estimation_radius_m", "must be in [resolution_m, length_m / 4]"))
        if not 0 < self.slope_critical_deg < 90:
            found.append(("slope_critical_deg", "must be in (0, 90)"))
        if len(self.weights) != 3 or min(self.weights) < 0 or sum(self.weights) <= 0:
            found.append(("weights", "must be 3 values >= 0, not all 0"))
        return found
