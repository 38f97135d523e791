# A cell that does every kind of task (simulated): it places base plates with a vacuum gripper, prints on
# them with a filament extruder and scans tapes with an AFP head's laser profiler, changing tools between
# tasks. One eye-in-hand D435 (1280 x 720, colour and depth) serves them all: depth to find and measure the
# plates, colour to map the print. The print bed is the top face of the base plate placed on the assembly
# table: its pose is the plate's corner, 20 mm in from the plate's edges, at the assembly table's height
# plus the plate's thickness (0 + 20 mm).
# Poses are [x, y, z, roll, pitch, yaw] in mm and degrees in the robot base frame (fixed-axis XYZ).
name: sim_mixed_cell
robot: {url: sim, reach_mm: 2550}   # an ABB IRB 4600-40/2.55; a real cell: {url: "abb://HOST:5000", ...}
tools:
  - name: plate_gripper           # four cups for 400 x 300 mm base plates
    kind: vacuum
    tcp: [0, 0, 200, 0, 0, 0]     # T_flange_tcp: the cup plane 200 mm out from the flange
    vacuum_output: 1
    vacuum_input: 1
    cups_mm: [[-140, -100], [140, -100], [-140, 100], [140, 100]]
    safe_vacuum: hold
    rack_pose: [-150, -900, 500, 180, 0, 0]
  - name: extruder                # the nozzle tip 180 mm out from the flange
    kind: extruder
    tcp: [0, 0, 180, 0, 0, 0]
    rack_pose: [-150, 0, 500, 180, 0, 0]
  - name: afp_head                # the compaction roller 250 mm out, the laser profiler behind it
    kind: sensor
    tcp: [0, 0, 250, 0, 0, 0]
    rack_pose: [-150, 900, 500, 180, 0, 0]
camera:
  kind: sim                       # a real cell: realsense
  tool: extruder                  # on the flange beside the nozzle (as the print cell's): 187 mm above its tip
  T_tcp_cam: [-43, -72, -187, 0, 0, 0]
  width: 1280                     # the D435 colour camera (and depth aligned to it) at 1280 x 720
  height: 720
profiler:
  kind: sim
  tool: afp_head
  T_tcp_sensor: [-80, 0, -65, 0, 0, -90]  # 80 mm behind the roller, 65 mm above it, the line across the tape
  rate_hz: 100
  points: 1280
  line_mm: 40
  pose_rate_hz: 50
chessboard: {pattern: [9, 6], square_mm: 25, pose: [-20, -60, 4, 0, 0, 0]}
pickup_zones:
  - name: plate_stock             # a stack of base plates
    area: [350, 650, 1050, 1250]
    z: 0
    overview: [[700, 950, 800, 180, 0, 0], [720, 930, 900, 180, 0, 0]]   # camera poses, 800 and 900 mm up
assembly: {area: [400, -450, 1300, 450], z: 0}
bed:
  pose: [620, -230, 20, 0, 0, 0]  # on the base plate placed at [800, -100, 0]: its corner, 20 mm in, on its top
  size: [360, 260]
extruder: {kind: sim}             # a real board: {kind: marlin, port: /dev/ttyACM0}
poses:
  home: [800, 0, 700, 180, 0, 0]           # TCP, tool pointing down
  calibration: [80, 2.5, 424, 180, 0, 0]   # camera 420 mm above the chessboard's centre
workspace: {min: [-400, -1500, 0], max: [2000, 1500, 1400]}
speeds: {travel_mm_s: 400, approach_mm_s: 30, max_mm_s: 500}
calibration_max_rms_mm: 1.0
