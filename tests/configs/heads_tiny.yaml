# A tiny two-head pushbroom station (top + side, 45 deg): 48 px x 6 bands, a 10 mm scan, coarse
# depth, so one simulated capture of both heads takes seconds.
station_id: heads-tiny
devices:
  stage: {kind: sim, serial: false, travel_mm: [0.0, 300.0], max_speed_mm_s: 50.0, accel_mm_s2: 400.0}
  heads:
    - name: top
      line_camera:
        kind: sim
        pixels: 48
        bands: {start_nm: 550.0, stop_nm: 800.0, count: 6}
        frame_rate_hz: 60.0
        integration_ms: 12.0
        pose: {position_mm: [153.0, -6.06, 755.0], rotation_deg: [179.6, 0.35, -0.5]}
        optics: {focal_length_px: 166.5, principal_point_px: 23.8}
      depth:
        kind: sim_tof
        intrinsics: {width: 64, height: 53, fx: 45.6, fy: 45.6, cx: 32.0, cy: 26.2}
        pose: {position_mm: [43.0, -41.0, 673.0], rotation_deg: [181.2, -0.8, 0.6]}
    - name: side
      line_camera:
        kind: sim
        pixels: 48
        bands: {start_nm: 550.0, stop_nm: 800.0, count: 6}
        frame_rate_hz: 60.0
        integration_ms: 12.0
        pose: {position_mm: [693.0, -6.0, 570.0], rotation_deg: [180.0, 45.0, 0.0]}
        optics: {focal_length_px: 166.5, principal_point_px: 24.0}
      depth:
        kind: sim_tof
        intrinsics: {width: 64, height: 53, fx: 45.6, fy: 45.6, cx: 32.0, cy: 26.2}
        pose: {position_mm: [630.0, -45.0, 520.0], rotation_deg: [180.0, 45.0, 0.0]}
  lights:
    - {kind: sim, name: lamp, position_mm: [153.0, -6.0, 520.0], power_w: 50.0, warmup_s: 0.5}
capture: {family: pushbroom, scan_start_mm: 110.0, scan_end_mm: 120.0, scan_speed_mm_s: 14.04, depth_frames: 2}
simulation: {scene: plant, seed: 3}
processing: {stages: [preview]}
storage: {min_free_mb: 1}
