# The snapshot station of 001_... with its cameras on the real vendor SDKs, no hardware needed: the
# snapshot camera through pylon's camera emulation (pypylon), the RGB-D sensor through librealsense
# (pyrealsense2) with a software device that the simulator feeds; the holder (Zaber ASCII over a pty)
# and lamp are simulated. The pylon emulation shows its test pattern, not the plant, so the products
# are not of a plant (the capture says so). Needs the extras: pip install '.[pylon,realsense]'.
# Station frame: mm, origin on the holder's rotation axis at the pot rim plane, Z up.
# Cameras on a tripod ~750 mm from the plant, pitched down 40 deg (Fig. 1B).
station_id: snapshot-emulated-01

devices:
  rotation:
    kind: sim
    serial: true              # the real Zaber rotary driver, over a pty to a simulated controller
    axis_position_mm: [0.0, 0.0, 0.0]
    max_speed_deg_s: 60.0
  snapshot_camera:
    kind: pylon               # pypylon; pylon's camera emulation (PYLON_CAMEMU) stands in for the camera
    emulation: true
    serial_number: "0815-0001"
    test_image: Testimage1
    trigger: software
    pixel_format: Mono10
    bit_depth: 10
    mosaic: 5                 # 5x5 filter mosaic: 25 bands; the ROI is 5 x the cube
    # the emulated sensor is 1024 x 1040 at most: a 204 x 208 cube (a real MQ022 gives 409 x 216)
    intrinsics: {width: 204, height: 208, fx: 289.0, fy: 289.0, cx: 101.5, cy: 103.5}
    bands: {start_nm: 650.0, stop_nm: 950.0, count: 25}
    integration_ms: 25.0
    pose: {position_mm: [55.0, -750.0, 780.0], rotation_deg: [-130.0, 0.8, -1.5]}
  depth:
    kind: realsense           # librealsense with a software device fed from the simulated world
    software_device_from_sim: true
    # colour 640 x 360 and depth 424 x 240 (D400 modes) keep the simulator's rendering at 30 fps
    # affordable on a small machine; the SDK aligns depth to colour
    intrinsics: {width: 640, height: 360, hfov_deg: 69.0, vfov_deg: 42.0}
    depth_width: 424
    depth_height: 240
    frame_rate_hz: 30.0
    pose: {position_mm: [0.0, -750.0, 780.0], rotation_deg: [-130.0, 0.0, 0.0]}
    min_range_mm: 250.0
    max_range_mm: 3000.0
  lights:
    - {kind: sim, name: halogen, position_mm: [350.0, -550.0, 700.0], power_w: 60.0, warmup_s: 5.0}

capture:
  family: snapshot
  views: 15
  # RGB-D frames averaged per view: the correction's remaining error is leaf-normal noise at grazing
  # incidence (python -m benchmarks correction: 5 frames 88.0 %, 15: 90.0 %, 20: 90.6 % RMSE reduction)
  depth_frames: 20

simulation:
  scene: plant
  seed: 11
  plant: {leaves: 6, height_mm: 220.0, leaf_length_mm: [90.0, 130.0], leaf_width_mm: [45.0, 65.0], inclination_deg: [10.0, 45.0], pot_diameter_mm: 120.0}
  reference_rig_positions: 70

processing:
  # the preview only: registration and correction need the snapshot camera to see the plant
  stages: [preview]

storage:
  output_dir: ../captures
  min_free_mb: 512
