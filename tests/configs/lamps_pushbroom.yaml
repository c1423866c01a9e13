# A small pushbroom station for the lamp calibration test (calibrate lamps): the geometry of
# configs/pushbroom.sim.yaml with a 300-px line camera (focal length scaled), 4 bands, a 1 mm scan
# step and 3 depth frames, so each lamp's hemisphere scan takes seconds; the sim's realistic
# mounting errors and imperfections are on (the default), with the shipped config's lamp drift.
station_id: lamps-pushbroom
devices:
  stage: {kind: sim, serial: false, travel_mm: [0.0, 300.0], max_speed_mm_s: 50.0, accel_mm_s2: 200.0}
  line_camera:
    kind: sim
    pixels: 300
    bands: {start_nm: 500.0, stop_nm: 800.0, count: 4}
    frame_rate_hz: 40.0
    integration_ms: 12.0
    bit_depth: 12
    pose: {position_mm: [153.0, -6.06, 755.0], rotation_deg: [179.6, 0.35, -0.5]}
    optics: {focal_length_px: 1040.0, principal_point_px: 151.3}
  depth:
    kind: sim_tof
    intrinsics: {width: 512, height: 424, fx: 365.2, fy: 365.0, cx: 257.1, cy: 209.6}
    pose: {position_mm: [43.0, -41.0, 673.0], rotation_deg: [181.2, -0.8, 0.6]}
    noise_mm_at_700: 1.5
  lights:
    - {kind: sim, name: halogen_west, position_mm: [-60.0, -6.0, 520.0], power_w: 50.0, warmup_s: 1.0, flicker_hz: 100.0}
    - {kind: sim, name: halogen_east, position_mm: [366.0, -6.0, 520.0], power_w: 50.0, warmup_s: 1.0, flicker_hz: 100.0}
capture: {family: pushbroom, scan_start_mm: 20.32, scan_end_mm: 233.68, scan_speed_mm_s: 40.0, depth_frames: 3}
simulation:
  scene: hemispheres
  seed: 7
  plant: {leaves: 3, height_mm: 120.0}
  imperfections:
    lamps: {warmup_fraction: 0.25, warmup_tau_s: 0.4, drift_fraction: 0.02, drift_tau_s: 150.0,
            flicker_depth: 0.03, mains_hz: 50.0, ageing_per_100h: 0.005}
    stage: {backlash_mm: 0.03, encoder_mm: 0.005}
processing:
  stages: [fusion]
  calibration: null
storage:
  output_dir: /tmp/lamps-pushbroom-captures
  min_free_mb: 64
