# The pushbroom station of 000_... with its line camera on the real pylon SDK, through pylon's camera
# emulation (no camera needed): acquisition, timing and recording go through pypylon's node map,
# stream grabber and grab thread at the real line rate; the stage (Zaber ASCII over a pty), depth
# sensor and lamps are simulated. The emulated camera delivers its test pattern, not the plant, so
# the products are not a plant (the capture says so). Needs the extra: pip install '.[pylon]'.
# Station frame: mm, X across the scan line, Y along the stage travel, Z up (docs/conventions.md).
# For sim devices, poses and optics are the simulation's ground truth; processing never reads
# them (it uses the calibration file, made by `plantfuse calibrate gauge`).
station_id: pushbroom-emulated-01

devices:
  stage:
    kind: sim                 # speaks Zaber ASCII over a pseudo-terminal to the real driver
    travel_mm: [0.0, 300.0]
    max_speed_mm_s: 50.0
    accel_mm_s2: 200.0
  line_camera:
    kind: pylon               # pypylon; pylon's camera emulation (PYLON_CAMEMU) stands in for the camera
    emulation: true
    serial_number: "0815-0000"
    test_image: Testimage1
    pixel_format: Mono12
    # host-timed software triggers at frame_rate_hz, on an absolute schedule: the emulation's own
    # free-run timer drifts under host load (a real camera's does not); wire the stage's position
    # output to Line1 and say `trigger: line` on the real station (docs/hardware.md)
    trigger: software
    pixels: 782               # ROI width: spatial pixels
    bands: {start_nm: 400.0, stop_nm: 1000.0, count: 582}   # ROI height: bands
    frame_rate_hz: 60.0
    # the emulation integrates no light, and after a trigger it is busy for the exposure plus ~4 ms
    # (p95 ~9 ms on the loaded 2-core build machine): with the paper's 12 ms it misses triggers at
    # 60 Hz, with 4 ms it keeps up
    integration_ms: 4.0
    bit_depth: 12
    pose: {position_mm: [153.0, -6.06, 755.0], rotation_deg: [179.6, 0.35, -0.5]}
    optics: {focal_length_px: 2710.0, principal_point_px: 388.4}
  depth:
    kind: sim_tof             # Kinect V2-like: 512 x 424, 70.6 x 60 deg, 0.5-4.5 m
    intrinsics: {width: 512, height: 424, fx: 365.2, fy: 365.0, cx: 257.1, cy: 209.6}
    # depth-sensor centre as in the paper (Eq. 6: [43, -41, 673] mm)
    pose: {position_mm: [43.0, -41.0, 673.0], rotation_deg: [181.2, -0.8, 0.6]}
    noise_mm_at_700: 1.5
  lights:
    - {kind: sim, name: halogen_west, position_mm: [-60.0, -6.0, 520.0], power_w: 50.0, warmup_s: 5.0}
    - {kind: sim, name: halogen_east, position_mm: [366.0, -6.0, 520.0], power_w: 50.0, warmup_s: 5.0}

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

processing:
  # the preview only: fusion needs a gauge calibration of this station, which a test pattern cannot
  # give (plantfuse calibrate gauge needs the camera to see the gauge)
  stages: [preview]

storage:
  output_dir: ../captures
  min_free_mb: 1024
