# The snapshot station of 001_... (Zhejiang University), simulated.
# Station frame: mm, origin on the holder's rotation axis at the pot rim plane, Z up.
# Cameras on a tripod ~750 mm from the plant, pitched down 40 deg (Fig. 1B).
station_id: snapshot-sim-01

devices:
  rotation:
    kind: sim
    serial: true              # the real Zaber rotary driver, over a pty to a simulated controller
    axis_position_mm: [0.0, 0.0, 0.0]
    max_speed_deg_s: 60.0
  snapshot_camera:
    kind: sim                 # XIMEA MQ022MG-CM-like: 5x5 mosaic, 25 bands 650-950 nm
    intrinsics: {width: 409, height: 216, fx: 580.0, fy: 580.0, cx: 206.3, cy: 106.9}
    bands: {start_nm: 650.0, stop_nm: 950.0, count: 25}
    integration_ms: 25.0
    bit_depth: 10
    # on the adapter beside the RGB-D sensor: 55 mm to the side, 1.5 deg yaw toward it
    pose: {position_mm: [55.0, -750.0, 780.0], rotation_deg: [-130.0, 0.8, -1.5]}
  depth:
    kind: sim_rgbd            # Azure Kinect DK-like: colour 1280 x 720 with registered depth
    intrinsics: {width: 1280, height: 720, hfov_deg: 90.0, vfov_deg: 59.0}
    pose: {position_mm: [0.0, -750.0, 780.0], rotation_deg: [-130.0, 0.0, 0.0]}
    min_range_mm: 250.0
    max_range_mm: 3000.0
    noise_mm_at_700: 1.0
  lights:
    - {kind: sim, name: halogen, position_mm: [350.0, -550.0, 700.0], power_w: 60.0, warmup_s: 5.0, flicker_hz: 100.0}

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
  imperfections:  # the lamp's and the snapshot camera's (defaults 0); the depth sensor's are on by their defaults
    lamps: {warmup_fraction: 0.25, warmup_tau_s: 0.4, drift_fraction: 0.02, drift_tau_s: 150.0,
            flicker_depth: 0.03, mains_hz: 50.0, ageing_per_100h: 0.005}
    # dark signal per pixel and band: offset non-uniformity, dark current warming with the sensor,
    # hot pixels (the capture's own dark frames remove it; a per-band dark level does not)
    snapshot_camera: {dsnu_dn: 2.0, dark_current_dn_per_ms: 0.1, warmup_k: 4.0, warmup_s: 1800.0,
                      hot_pixel_fraction: 2.0e-5}

processing:
  stages: [preview, registration, correction, multiview, traits, model]
  # the registration camera model (snapshot camera pose in the RGB-D frame), fitted from a 15-view
  # capture: plantfuse calibrate registration --config configs/snapshot.sim.yaml; captures of fewer
  # than 8 views use it, the others fit their own and report the drift from it. The surveyed
  # mounting of the cameras and lamp is calibrations/snapshot-sim-01.geometry.yaml
  calibration: ../calibrations/snapshot-sim-01.json

storage:
  output_dir: ../captures
  min_free_mb: 512
