# A small simulated snapshot station for the correction tests: few pixels, 5 bands, 10 rig positions.
station_id: correction-test-snap
devices:
  rotation: {kind: sim, axis_position_mm: [0.0, 0.0, 0.0], max_speed_deg_s: 360.0, accel_deg_s2: 3600.0}
  snapshot_camera:
    kind: sim
    intrinsics: {width: 204, height: 108, fx: 290.0, fy: 290.0, cx: 102.1, cy: 53.4}
    bands: {start_nm: 650.0, stop_nm: 950.0, count: 5}
    integration_ms: 25.0
    bit_depth: 10
    pose: {position_mm: [55.0, -750.0, 640.0], rotation_deg: [-130.0, 0.8, -1.5]}
  depth:
    kind: sim_rgbd
    intrinsics: {width: 480, height: 270, hfov_deg: 90.0, vfov_deg: 59.0}
    pose: {position_mm: [0.0, -750.0, 640.0], rotation_deg: [-130.0, 0.0, 0.0]}
    min_range_mm: 250.0
    max_range_mm: 3000.0
    noise_mm_at_700: 0.3
    dropout_fraction: 0.0
  lights:
    - {kind: sim, name: halogen, position_mm: [350.0, -550.0, 700.0], power_w: 60.0, warmup_s: 1.0}
capture: {family: snapshot, views: 3, depth_frames: 1}
simulation:
  # a focused test station: the nominal station exactly, no mounting errors or sensor imperfections
  # (its correction accuracy budget was set on it; it maps depth to snapshot through the surveyed
  # geometry, and with issue 15's default mounting errors the budget does not hold)
  ideal: true
  scene: plant
  seed: 3
  plant: {leaves: 3, height_mm: 220.0, leaf_length_mm: [150.0, 170.0], leaf_width_mm: [80.0, 95.0], inclination_deg: [15.0, 30.0], pot_diameter_mm: 120.0}
  reference_rig_positions: 10
processing:
  stages: [correction, multiview]
  calibration: ../../calibrations-test/correction-test-snap.json
