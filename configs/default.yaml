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
  v_xy_max_mps: 0.25
  v_z_max_mps: 0.3
execution:
  mode: ibvs
grid:
  resolution_m: 0.1
  size_m: 20.0
  recenter_m: 2.0
cloud:
  pixel_stride: 2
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
sim:
  step_hz: 50.0
  duration_limit_s: 180.0
  intruder_after_commit_s: -1.0
  intruder_size_m: 0.6
  intruder_height_m: 0.5
  camera:
    width: 848
    height: 480
    fx: 424.0
    fy: 424.0
    cx: 424.0
    cy: 240.0
    range_sigma_per_m2: 0.0015
    dropout_prob: 0.01
    edge_dropout_prob: 0.3
    flying_pixel_prob: 0.3
    min_range_m: 0.2
    max_range_m: 10.0
    attitude_jitter_deg: 0.3
    motion_blur: true
    exposure_s: 0.008
  vehicle:
    footprint_diameter_m: 0.95
    velocity_time_constant_s: 0.4
    accel_max_mps2: 2.5
    tilt_max_deg: 25.0
    wind_mps: 0.0
    gust_mps: 0.0
  search:
    altitude_m: 4.0           # the simulated flight starts this high (the search flies at its start altitude)
# who flies the search: spiral = the companion, in GUIDED (also in simulate); hover = the pilot or mission
search:
  pattern: spiral
  speed_mps: 0.5
  spiral_step_m: 2.0
  time_limit_s: 90.0
