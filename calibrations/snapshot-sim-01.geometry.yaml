# Station geometry (plantfuse_station/geometry.py): measured mounting of cameras and lamps in
# the station frame (mm, degrees) and the reference material's reflectance.
station_id: snapshot-sim-01
survey: {source: tape-measured nominal mounting (station file), position_error_mm: 5.0, rotation_error_deg: 1.0,
  lamp_position_error_mm: 10.0}
spectral_camera:
  pose:
    position_mm: [55.0, -750.0, 780.0]
    rotation_deg: [-130.0, 0.8, -1.5]
  intrinsics: {width: 409, height: 216, fx: 580.0, fy: 580.0, cx: 206.3, cy: 106.9}
depth_camera:
  pose:
    position_mm: [0.0, -750.0, 780.0]
    rotation_deg: [-130.0, 0.0, 0.0]
holder_axis:
  position_mm: [0.0, 0.0, 0.0]
  direction: [0.0, 0.0, 1.0]
lamps:
- name: halogen
  position_mm: [356.4587568792464, -553.3498869076714, 702.1425918610079]
  provenance:
    command: plantfuse calibrate lamps
    config_digest: sha256:b66c9e5b4e62466a3de947553adf483e45630c2e32e7d50c1e2e998509f2e453
    created_utc: '2026-12-22T08:21:14+00:00'
    software: 0.1.0
    source_capture: ''
    method: hemisphere images, lamp and snapshot pose fitted together (calibration.lamp_pose)
    fit:
      moved_mm: 7.58
      depth_frame_mm: [356.46, -66.76, 200.69]
      pixels: 42263
      rms_relative: 0.006
      camera_shift_mm: 0.41
      camera_turn_deg: 0.007
      rig_positions: [3, 24, 45, 66]
      depth_frames: 5
      position_sigma_depth_frame_mm: [0.094, 0.051, 0.169]
reference_material:
  name: sintered PTFE
  spectrum:
  - [400.0, 0.95]
  - [410.0, 0.95235]
  - [420.0, 0.95442]
  - [430.0, 0.95625]
  - [440.0, 0.95787]
  - [450.0, 0.95929]
  - [460.0, 0.96055]
  - [470.0, 0.96166]
  - [480.0, 0.96264]
  - [490.0, 0.96351]
  - [500.0, 0.96427]
  - [510.0, 0.96494]
  - [520.0, 0.96554]
  - [530.0, 0.96606]
  - [540.0, 0.96652]
  - [550.0, 0.96693]
  - [560.0, 0.96729]
  - [570.0, 0.96761]
  - [580.0, 0.96789]
  - [590.0, 0.96814]
  - [600.0, 0.96836]
  - [610.0, 0.96855]
  - [620.0, 0.96872]
  - [630.0, 0.96887]
  - [640.0, 0.969]
  - [650.0, 0.96912]
  - [660.0, 0.96922]
  - [670.0, 0.96932]
  - [680.0, 0.9694]
  - [690.0, 0.96947]
  - [700.0, 0.96953]
  - [710.0, 0.96958]
  - [720.0, 0.96963]
  - [730.0, 0.96968]
  - [740.0, 0.96971]
  - [750.0, 0.96975]
  - [760.0, 0.96978]
  - [770.0, 0.9698]
  - [780.0, 0.96983]
  - [790.0, 0.96985]
  - [800.0, 0.96987]
  - [810.0, 0.96988]
  - [820.0, 0.9699]
  - [830.0, 0.96991]
  - [840.0, 0.96992]
  - [850.0, 0.96993]
  - [860.0, 0.96994]
  - [870.0, 0.96994]
  - [880.0, 0.96995]
  - [890.0, 0.96996]
  - [900.0, 0.96996]
  - [910.0, 0.96997]
  - [920.0, 0.96997]
  - [930.0, 0.96997]
  - [940.0, 0.96998]
  - [950.0, 0.96998]
  - [960.0, 0.96998]
  - [970.0, 0.96998]
  - [980.0, 0.96999]
  - [990.0, 0.96999]
  - [1000.0, 0.96999]
