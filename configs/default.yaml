rate_hz: 10.0
seed: 0
likelihood:
  w_f: 0.4
  w_s: 0.2
  w_o: 0.4
  flatness_scale_m: 0.02
  slope_scale_deg: 8.0
  obstacle_scale_m: 0.04
  sharpness: 4.0
  p_max: 0.8
  p_min: 0.02
belief:
  alpha: 0.95
  b0: 0.5
  tau: 0.75
  temporal: true
  min_frames: 3
feasibility:
  rho_min_m: 0.55
  enforce: true
ibvs:
  gain: 0.8
  v_xy_max_mps: 0.25  # (0, 1] m/s: faster, the tracked point slides off the site during the alignment
  v_z_max_mps: 0.3
execution:
  mode: ibvs
  autopilot: ardupilot
  telemetry_hz: 20.0  # [10, 400] Hz: ATTITUDE, LOCAL_POSITION_NED, DISTANCE_SENSOR asked for at this rate
supervisor:  # ranges: execution/params.py SupervisorLimits.problems and config.py
  lost_hold_s: 0.3  # (0, 5] s
  lost_abort_s: 3.0  # [lost_hold_s, 60] s
  stale_frame_s: 0.5  # (0, 5] s
  release_belief: 0.5  # [1 - belief.tau, belief.tau): lower keeps a site the evidence calls unsafe (0: never released)
  land_handover_m: 0.6  # [1.5 x cloud.min_range_m and sim.camera.min_range_m, 1.5] m: LAND does not correct laterally
  abort_climb_m: 1.0  # (0, 5] m, and sim.search.altitude_m + it <= sim.camera.max_range_m: the ground stays in view
  mode_switch_s: 2.0  # (0, 30] s
tracker:  # ranges: execution/params.py TrackerParams.problems (what OpenCV's ORB and LK accept, narrowed)
  max_features: 80  # [lock_min_features, 10000]
  grid_cells:  # rows, cols: each 1..32, rows * cols <= max_features
  - 4
  - 4
  min_features: 6  # [3, 10000]: a similarity needs 2 points, RANSAC a third
  lock_min_features: 20  # [min_features, 10000]
  min_spread: 0.5  # [0, 1], a fraction of the grid's cells
  redetect_fraction: 0.6  # [0, 1]
  redetect_interval: 3  # [1, 1000] frames
  fast_thresholds:  # 1..100 each (8-bit intensity differences), each lower than the one before
  - 12
  - 6
  - 3
  grow_fractions:  # (0, 2] each (of the region's equivalent radius), each larger; may be empty
  - 0.25
  - 0.5
  - 1.0
  min_distance_px: 5.0  # [0, 64]
  orb_levels: 3  # [1, 16], with orb_scale ** (orb_levels - 1) <= 16
  orb_scale: 1.2  # [1.01, 2]: OpenCV needs > 1, 2 is an octave pyramid
  orb_edge_px: 15  # [2, 64]: OpenCV's patch size needs >= 2
  detect_max_px: 320  # [64, 4096]
  orb_nfeatures: 300  # [max_features, 100000]
  inset_px: 2  # [0, 32]
  klt_win_px: 15  # [3, 63]: OpenCV's LK window needs > 2
  klt_levels: 3  # [0, 8], 0-based (0 = no pyramid)
  klt_margin_px: 64  # [klt_win_px, 4096]
  fb_max_px: 1.0  # [0.1, 10]
  ransac_px: 2.0  # [0.1, 20]
  homography_min_spread: 0.03  # [0, 0.5] of the image diagonal
grid:
  resolution_m: 0.1
  size_m: 20.0
  recenter_m: 2.0
cloud:
  pixel_stride: 1
  min_range_m: 0.2
  max_range_m: 10.0
cues:
  flatness_window_m: 0.5
  slope_window_m: 0.5
  obstacle_radius_m: 0.2
  min_points_per_cell: 3
gravity:
  voxel_m: 0.05
  ransac_distance_m: 0.03
  ransac_iterations: 200
  accel_min_mps2: 5.0
crosscheck:
  enable: true
  frames_kept: 5
  margin_m: 0.1
  cell_m: 0.04
  min_points_per_cell: 3
  min_coverage: 0.8
  ransac_distance_m: 0.02
  ransac_iterations: 200
  normal_radius_m: 0.1
  tilt_max_deg: 8.0
  inlier_ratio_min: 0.8
  rms_max_m: 0.012
  step_max_m: 0.05
  normal_spread_max_deg: 10.0
  veto_frames: 100
realsense:
  width: 848
  height: 480
  fps: 30
  decimation: 1
  spatial: true
  temporal: false
  hole_filling: false
  imu: true
  color: true
  timeout_s: 2.0
io:
  depth_topic: null
  info_topic: null
  imu_topic: null
  pose_topic: null
  max_pose_speed_mps: 20.0
  max_pose_rate_dps: 180.0
sim:  # ranges: config.py _check_simulator (physical ones)
  step_hz: 50.0  # (0, 10000] Hz, >= rate_hz when simulating (simulate, sitl, evaluate; process and the rest ignore it)
  duration_limit_s: 180.0  # (0, 86400] s
  intruder_after_commit_s: -1.0  # -1 = none, or [0, duration_limit_s] s
  intruder_size_m: 0.6  # (0, 10] m
  intruder_height_m: 0.5  # (0, 10] m
  camera:
    width: 848  # [1, 4096] px (geometry/camera.MAX_IMAGE_SIDE_PX); width x height at most 16.8 MP
    height: 480  # [1, 4096] px
    fx: 424.0  # >= 1 px; with fy, cx, cy a plausible camera (geometry/camera.intrinsics_problem)
    fy: 424.0
    cx: 424.0
    cy: 240.0
    range_sigma_per_m2: 0.0015  # [0, 0.02] 1/m: depth std = k z^2 (a D435 ~0.0015)
    dropout_prob: 0.01  # [0, 1]
    edge_dropout_prob: 0.3  # [0, 1]
    flying_pixel_prob: 0.3  # [0, 1]
    min_range_m: 0.2  # [0, 10] m
    max_range_m: 10.0  # (min_range_m, 1000] m
    attitude_jitter_deg: 0.3  # [0, 10] deg
    motion_blur: true
    exposure_s: 0.008  # at most one frame period (1 / rate_hz)
    renderer: raster  # raster | raycast
    color_every_frames: 1  # [1, 30]: a fresh colour image every N depth frames (RealSense 15 Hz beside 30 Hz: 2)
  vehicle:
    footprint_diameter_m: 0.95  # [0.1, 5] m
    velocity_time_constant_s: 0.4  # [0.01, 2] s
    accel_max_mps2: 2.5  # (0, 20] m/s^2
    tilt_max_deg: 25.0  # (0, 60) deg
    wind_mps: 0.0  # within +-30 m/s
    gust_mps: 0.0  # gust standard deviation, in [0, 30] m/s
  search:
    altitude_m: 4.0  # (sim.camera.min_range_m, sim.camera.max_range_m): the camera sees the ground
live:
  color_hz: 2.0
  depth_hz: 1.0
  cloud_hz: 1.0
  grid_hz: 1.0
  cues_hz: 0.2
  regions_hz: 5.0
  landing_hz: 5.0
  image_decimation: 2
  depth_decimation: 4
  jpeg_quality: 60
  cloud_max_points: 4000
  grid_decimation: 2
  queue_frames: 8
  backlog_messages: 256  # 1..1024 a viewer, and times the largest message (config.live_message_bytes) <= 256 MB
search:
  pattern: spiral
  speed_mps: 0.5
  spiral_step_m: 2.0
  time_limit_s: 90.0  # (0, 86400] s
  min_altitude_m: 3.0  # [0, 100] m: handed GUIDED lower, the spiral climbs straight up to it first
baselines:
  px4_description:
    cell_m: 0.25
    grid_size_m: 10.0
    alpha: 0.9
    n_points_min: 20
    std_dev_max_m: 0.1
    vote_share: 0.9
  px4_slp:
    n_points_threshold: 100.0
    std_dev_threshold_m: 0.2
    smoothing_size: 5
    mean_diff_thr_m: 0.1
    max_n_mean_diff_cells: 70
    min_n_land_cells: 70
    grid_size_m: 10.0
    cell_size_m: 0.25
    alpha: 0.9
    beta: 0.9
    can_land_thr: 0.4
    smoothing_land_cell: 6
    stride: 1
    loiter_grids: 21
  elevation_map:
    resolution_m: 0.1
    length_m: 10.0
    normal_factor_a: 0.0
    normal_factor_c: 0.0
    normal_factor_d: 0.0
    normal_factor_e: 0.0
    lateral_factor: 0.0
    min_variance_m2: 9.0e-06
    max_variance_m2: 0.0009
    mahalanobis_distance_threshold: 2.5
    multi_height_noise_m2: 9.0e-06
    estimation_radius_m: 0.1
    slope_critical_deg: 10.0
    step_critical_m: 0.05
    roughness_critical_m: 0.02
    weights:
    - 2.0
    - 2.0
    - 1.0
    footprint_offset_m: 0.15
