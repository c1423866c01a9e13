# The pushbroom station of 000_... (Purdue Via-Spec II) with a second, side-view head, simulated.
# Station frame: mm, X across the scan line, Y along the stage travel, Z up (docs/conventions.md).
# For sim devices, poses and optics are the simulation's ground truth; processing never reads
# them (it uses the calibration file, made by `plantfuse calibrate gauge`).
station_id: pushbroom-two-heads-sim-01

devices:
  stage:
    kind: sim                 # speaks Zaber ASCII over a pseudo-terminal to the real driver
    travel_mm: [0.0, 300.0]
    max_speed_mm_s: 50.0
    accel_mm_s2: 200.0
  # two heads (000_..., section 3.4: a top-view and a side-view hyperspectral camera, each with its
  # depth sensor), sharing the stage and the lamps; the first head is the primary one
  heads:
    - name: top
      line_camera:
        kind: sim
        pixels: 782
        bands: {start_nm: 400.0, stop_nm: 1000.0, count: 582}
        frame_rate_hz: 60.0
        integration_ms: 12.0
        bit_depth: 12
        pose: {position_mm: [153.0, -6.06, 755.0], rotation_deg: [179.6, 0.35, -0.5]}
        optics: {focal_length_px: 2710.0, principal_point_px: 388.4}
      depth:
        kind: sim_tof
        intrinsics: {width: 512, height: 424, fx: 365.2, fy: 365.0, cx: 257.1, cy: 209.6}
        pose: {position_mm: [43.0, -41.0, 673.0], rotation_deg: [181.2, -0.8, 0.6]}
        noise_mm_at_700: 1.5
    - name: side
      # east of the plant, looking at it 45 deg from the vertical (a rotation about the travel
      # axis Y keeps its scan line across the travel); its axis meets the plant's middle
      # (x 153 mm) 30 mm above the platform, ~760 mm away
      line_camera:
        kind: sim
        pixels: 782
        bands: {start_nm: 400.0, stop_nm: 1000.0, count: 582}
        frame_rate_hz: 60.0
        integration_ms: 12.0
        bit_depth: 12
        pose: {position_mm: [693.0, -6.0, 570.0], rotation_deg: [180.0, 45.0, 0.0]}
        optics: {focal_length_px: 2710.0, principal_point_px: 391.0}
      depth:
        kind: sim_tof
        intrinsics: {width: 512, height: 424, fx: 365.2, fy: 365.0, cx: 257.1, cy: 209.6}
        pose: {position_mm: [630.0, -45.0, 520.0], rotation_deg: [180.0, 45.0, 0.0]}
        noise_mm_at_700: 1.5
  lights:
    - {kind: sim, name: halogen_west, position_mm: [-60.0, -6.0, 520.0], power_w: 50.0, warmup_s: 5.0, flicker_hz: 100.0}
    - {kind: sim, name: halogen_east, position_mm: [366.0, -6.0, 520.0], power_w: 50.0, warmup_s: 5.0, flicker_hz: 100.0}

capture:
  family: pushbroom
  scan_start_mm: 20.32        # 0.8 in (Table 1)
  scan_end_mm: 233.68         # 9.2 in
  scan_speed_mm_s: 14.04      # 0.55 in/s: 0.234 mm per line at 60 Hz
  depth_frames: 20

simulation:
  scene: plant
  seed: 7
  plant: {leaves: 3, height_mm: 120.0}
  # the spectrograph's and depth sensor's imperfections are on by their defaults; the lamps' and the
  # stage's are stated here (their defaults are 0, so the focused test stations keep their budgets)
  imperfections:
    lamps: {warmup_fraction: 0.25, warmup_tau_s: 0.4, drift_fraction: 0.02, drift_tau_s: 150.0,
            flicker_depth: 0.03, mains_hz: 50.0, ageing_per_100h: 0.005}
    stage: {backlash_mm: 0.03, encoder_mm: 0.005}

processing:
  # model after traits: the plant model meshes the primary head and what the other heads added
  stages: [preview, fusion, correction, traits, model]
  calibration: ../calibrations/pushbroom-two-heads-sim-01.json

storage:
  output_dir: ../captures
  min_free_mb: 1024
