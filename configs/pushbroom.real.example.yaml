# Example: the pushbroom station of 000_... on real hardware. Copy it, then set the port, the
# GenTL producer, serial numbers and the measured mounting poses of your station.
# Needs the extras: pip install 'plantfuse-station[genicam,kinect-v2]'
# Station frame: mm, X across the scan line, Y along the stage travel, Z up (docs/conventions.md).
# Poses and optics here are nominal mounting values; processing uses the calibration file
# made by `plantfuse calibrate gauge`.
station_id: pushbroom-lab-01

devices:
  stage:
    kind: zaber               # Zaber ASCII protocol (firmware 7) over USB-serial
    port: /dev/ttyUSB0        # a udev symlink such as /dev/serial/by-id/usb-Zaber_... is steadier
    baudrate: 115200
    device_address: 1
    axis: 1
    mm_per_microstep: 0.000047625   # from the stage's datasheet ("microstep size")
    travel_mm: [0.0, 300.0]         # must lie within the controller's limit.min/limit.max
    max_speed_mm_s: 25.0            # written to the controller (maxspeed) on connect
    accel_mm_s2: 100.0              # written to the controller (accel) on connect
    timeout_s: 2.0
  # a positioner that brings the station to each plant (e.g. a long-travel Zaber axis carrying it
  # over a bench), with named positions that schedules and `plantfuse capture --position` use:
  # positioner:
  #   kind: zaber
  #   port: /dev/ttyUSB1
  #   mm_per_microstep: 0.000124023
  #   travel_mm: [0.0, 1500.0]
  #   max_speed_mm_s: 100.0
  #   accel_mm_s2: 200.0
  # positions: {bench-A-1: 150.0, bench-A-2: 650.0, bench-A-3: 1150.0}
  line_camera:
    kind: genicam
    cti_file: /opt/genicam/producers/GenTLProducer.cti   # your camera vendor's GenTL producer
    serial_number: null       # null: the only camera the producer finds
    pixels: 782
    bands: {start_nm: 400.0, stop_nm: 1000.0, count: 582}
    frame_rate_hz: 60.0
    integration_ms: 12.0
    bit_depth: 12
    pose: {position_mm: [153.0, -6.06, 755.0], rotation_deg: [180.0, 0.0, 0.0]}
    optics: {focal_length_px: 2710.0, principal_point_px: 390.5}
    # the camera's dark level (DN, lens capped): each capture checks the lamps really are dark first
    # (a welded relay contact reads back "off"; docs/hardware.md, "Lamps"). Measure it, then uncomment:
    # dark_level_dn: 64.0
    # A Basler camera on pylon instead (pip install '.[pylon]'): kind: pylon, serial_number: "...",
    # pixel_format: Mono12, trigger: line (the stage's position output on Line1), no cti_file.
  depth:
    kind: kinect_v2           # intrinsics are replaced by the sensor's factory values on connect
    serial_number: null
    intrinsics: {width: 512, height: 424, fx: 365.0, fy: 365.0, cx: 255.5, cy: 211.5}
    pose: {position_mm: [43.0, -41.0, 673.0], rotation_deg: [180.0, 0.0, 0.0]}
    min_range_mm: 500.0
    max_range_mm: 4500.0
  lights:
    # one DCTTECH USB relay board (16c0:05df), two channels; its 5-character serial tells it
    # apart from other boards (read it with the board's own tool, or leave null with one board)
    - {kind: usb_relay, name: halogen_west, channel: 1, serial: null, position_mm: [-60.0, -6.0, 520.0],
       power_w: 50.0, warmup_s: 5.0}
    - {kind: usb_relay, name: halogen_east, channel: 2, serial: null, position_mm: [366.0, -6.0, 520.0],
       power_w: 50.0, warmup_s: 5.0}

capture:
  family: pushbroom
  scan_start_mm: 20.32        # 0.8 in (Table 1)
  scan_end_mm: 233.68         # 9.2 in
  scan_speed_mm_s: 14.04      # 0.234 mm per line at 60 Hz
  depth_frames: 20
  position_poll_hz: 20.0

processing:
  stages: [fusion, correction, traits, model]
  calibration: ../calibrations/pushbroom-lab-01.json

storage:
  output_dir: /data/plantfuse/captures
  min_free_mb: 20480
