# A cell of three cameras (simulated): an eye-in-hand D435 on the flange that finds and measures the parts, a
# print camera beside the nozzle that maps the deposit, and a fixed camera over the fibre inspection station.
# Each task kind has its default camera (default_for); a task may name another (camera: NAME).
name: three_cameras_cell
robot: {url: sim, reach_mm: 2550}
tools:
  - name: plate_gripper
    kind: vacuum
    tcp: [0, 0, 200, 0, 0, 0]
    vacuum_output: 1
    vacuum_input: 1
    cups_mm: [[-140, -100], [140, -100], [-140, 100], [140, 100]]
    safe_vacuum: hold
    rack_pose: [-150, -900, 500, 180, 0, 0]
  - name: extruder
    kind: extruder
    tcp: [0, 0, 180, 0, 0, 0]
    rack_pose: [-150, 0, 500, 180, 0, 0]
  - name: probe                   # a tool for the inspection station: the fixed camera does the seeing
    kind: sensor
    tcp: [0, 0, 150, 0, 0, 0]
    rack_pose: [-150, 900, 500, 180, 0, 0]
cameras:
  - name: d435                    # on the flange, 60 mm beside the gripper's axis, 40 mm out from the flange
    kind: sim
    default_for: [pick_place]
    tool: plate_gripper
    T_tcp_cam: [0, -160, -160, 0, 0, 0]
  - name: print_cam               # on the flange beside the nozzle: 187 mm above its tip
    kind: sim
    default_for: [print]
    tool: extruder
    T_tcp_cam: [-43, -72, -187, 0, 0, 0]
    width: 1280
    height: 720
  - name: overhead                # stationary, 380 mm above the inspection station, looking down
    kind: sim
    default_for: [inspect]
    mounting: fixed
    T_base_cam: [1150, 300, 425, 180, 0, 0]
    width: 1280
    height: 720
    fx_px: 909
chessboard: {pattern: [9, 6], square_mm: 25, pose: [-20, -60, 4, 0, 0, 0]}
pickup_zones:
  - name: plate_stock
    area: [350, 650, 1050, 1250]
    z: 0
    overview: [[700, 950, 800, 180, 0, 0], [720, 930, 900, 180, 0, 0]]
assembly: {area: [400, -450, 1300, 450], z: 0}
bed:
  pose: [620, -230, 20, 0, 0, 0]  # on the base plate placed at [800, -100, 0]
  size: [360, 260]
extruder: {kind: sim}
poses:
  home: [800, 0, 700, 180, 0, 0]
  calibration: [80, 2.5, 424, 180, 0, 0]
workspace: {min: [-400, -1500, 0], max: [2000, 1500, 1400]}
speeds: {travel_mm_s: 400, approach_mm_s: 30, max_mm_s: 500}
calibration_max_rms_mm: 1.0
