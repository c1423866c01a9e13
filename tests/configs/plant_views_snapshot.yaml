# A small snapshot station for the one-plant-per-capture tests: the registration test station's
# geometry (tripod 750 mm away, 40 deg pitch, half the RGB-D pixels) and a plant of three large,
# spread leaves, so that every view's segmentation separates them.
station_id: plant-views-test
devices:
  rotation: {kind: sim, axis_position_mm: [0.0, 0.0, 0.0], max_speed_deg_s: 60.0}
  snapshot_camera:
    kind: sim
    intrinsics: {width: 204, height: 108, fx: 290.0, fy: 290.0, cx: 102.9, cy: 53.2}
    bands: {start_nm: 650.0, stop_nm: 950.0, count: 25}
    integration_ms: 25.0
    bit_depth: 10
    pose: {position_mm: [55.0, -750.0, 780.0], rotation_deg: [-130.0, 0.8, -1.5]}
  depth:
    kind: sim_rgbd
    intrinsics: {width: 640, height: 360, hfov_deg: 90.0, vfov_deg: 59.0}
    pose: {position_mm: [0.0, -750.0, 780.0], rotation_deg: [-130.0, 0.0, 0.0]}
    min_range_mm: 250.0
    max_range_mm: 3000.0
    noise_mm_at_700: 1.0
  lights:
    - {kind: sim, name: halogen, position_mm: [350.0, -550.0, 700.0], power_w: 60.0, warmup_s: 5.0}
capture: {family: snapshot, views: 3, depth_frames: 1}
simulation:
  ideal: true
  scene: plant
  seed: 5
  plant: {leaves: 3, height_mm: 200.0, leaf_length_mm: [130.0, 150.0], leaf_width_mm: [60.0, 70.0], inclination_deg: [10.0, 30.0], pot_diameter_mm: 120.0}
processing:
  stages: [registration, multiview, traits]
