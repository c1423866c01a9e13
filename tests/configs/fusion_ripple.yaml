# As fusion_small.yaml, but the stage speed ripples by +-30 % (2.5 s period) during the scan
# (devices.stage.speed_ripple): lines are not equally spaced, up to ~10 lines off a constant-speed model.
station_id: fusion-ripple
devices:
  stage: {kind: sim, serial: false, travel_mm: [0.0, 300.0], max_speed_mm_s: 50.0, accel_mm_s2: 200.0, speed_ripple: 0.3, speed_ripple_period_s: 2.5}
  line_camera:
    kind: sim
    pixels: 160
    bands: {start_nm: 450.0, stop_nm: 1000.0, count: 12}
    frame_rate_hz: 40.0
    integration_ms: 12.0
    pose: {position_mm: [153.0, -6.06, 755.0], rotation_deg: [179.6, 0.35, -0.5]}
    optics: {focal_length_px: 554.5, principal_point_px: 79.5}
  depth:
    kind: sim_tof
    intrinsics: {width: 384, height: 318, fx: 273.9, fy: 273.75, cx: 192.6, cy: 157.0}
    pose: {position_mm: [43.0, -41.0, 673.0], rotation_deg: [181.2, -0.8, 0.6]}
    noise_mm_at_700: 1.5
  lights:
    - {kind: sim, name: halogen_west, position_mm: [-60.0, -6.0, 520.0], power_w: 50.0, warmup_s: 1.0}
    - {kind: sim, name: halogen_east, position_mm: [366.0, -6.0, 520.0], power_w: 50.0, warmup_s: 1.0}
capture: {family: pushbroom, scan_start_mm: 20.32, scan_end_mm: 233.68, scan_speed_mm_s: 42.0, depth_frames: 20}
# a focused test station: the nominal station exactly, no mounting errors or sensor imperfections
# (fusion accuracy budgets were set on it; issue 15: with the default errors they do not hold)
simulation: {scene: plant, seed: 7, ideal: true, plant: {leaves: 3, height_mm: 120.0}}
