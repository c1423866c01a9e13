# A small two-head pushbroom station (top + side at 45 deg) imaging the gauge: 300 px x 8 bands
# per head, for the several-head calibration tests (seconds per head, not minutes).
station_id: heads-calibration-small
devices:
  stage:
    kind: sim
    travel_mm: [0.0, 300.0]
    max_speed_mm_s: 50.0
    accel_mm_s2: 200.0
  heads:
  - name: top
    line_camera:
      kind: sim
      pixels: 300
      bands: {start_nm: 400.0, stop_nm: 1000.0, count: 8}
      frame_rate_hz: 60.0
      integration_ms: 12.0
      bit_depth: 12
      pose:
        position_mm: [153.0, -6.06, 755.0]
        rotation_deg: [179.6, 0.35, -0.5]
      optics: {focal_length_px: 1040.0, principal_point_px: 151.3}
    depth:
      kind: sim_tof
      intrinsics: {width: 512, height: 424, fx: 365.2, fy: 365.0, cx: 257.1, cy: 209.6}
      pose:
        position_mm: [43.0, -41.0, 673.0]
        rotation_deg: [181.2, -0.8, 0.6]
      noise_mm_at_700: 1.5
  - name: side
    line_camera:
      kind: sim
      pixels: 300
      bands: {start_nm: 400.0, stop_nm: 1000.0, count: 8}
      frame_rate_hz: 60.0
      integration_ms: 12.0
      bit_depth: 12
      pose:
        position_mm: [693.0, -6.0, 570.0]
        rotation_deg: [180.0, 45.0, 0.0]
      optics: {focal_length_px: 1040.0, principal_point_px: 150.0}
    depth:
      kind: sim_tof
      intrinsics: {width: 512, height: 424, fx: 365.2, fy: 365.0, cx: 257.1, cy: 209.6}
      pose:
        position_mm: [630.0, -45.0, 520.0]
        rotation_deg: [180.0, 45.0, 0.0]
      noise_mm_at_700: 1.5
  lights:
  - kind: sim
    name: halogen_west
    position_mm: [-60.0, -6.0, 520.0]
    power_w: 50.0
    warmup_s: 5.0
  - kind: sim
    name: halogen_east
    position_mm: [366.0, -6.0, 520.0]
    power_w: 50.0
    warmup_s: 5.0
capture: {family: pushbroom, scan_start_mm: 20.32, scan_end_mm: 233.68, scan_speed_mm_s: 40.0,
  depth_frames: 20}
simulation:
  scene: gauge
  seed: 7
  plant: {leaves: 3, height_mm: 120.0}
processing:
  stages: [fusion, correction, traits]
  calibration: null
storage: {output_dir: /tmp/heads-calibration-small-captures, min_free_mb: 1024}
