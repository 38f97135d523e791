# The cell of the spandrel panel (ABB IRB 4600, simulated): two vacuum tools, an eye-in-hand D435,
# a chessboard on the table, a pickup zone for boards, one for cladding, and the assembly table.
# Poses are [x, y, z, roll, pitch, yaw] in mm and degrees in the robot base frame (fixed-axis XYZ).
name: sim_abb_irb4600
robot: {url: sim, reach_mm: 2550}   # a real cell: {url: "abb://192.168.125.1:5000", ...}; or --robot URL
tools:
  - name: panel_gripper         # Schmalz area gripper for insulation and cement boards
    kind: vacuum
    tcp: [0, 0, 220, 0, 0, 0]   # T_flange_tcp: the cup plane 220 mm out from the flange
    vacuum_output: 1
    vacuum_input: 1
    cups_mm: [[-200, -120], [200, -120], [-200, 120], [200, 120], [0, 0]]
    safe_vacuum: hold
    rack_pose: [-150, -900, 400, 180, 0, 0]
  - name: cladding_tool         # two 40 mm cups with in-line venturi generators
    kind: vacuum
    tcp: [0, 0, 150, 0, 0, 0]
    vacuum_output: 2
    vacuum_input: 2
    cups_mm: [[-75, 0], [75, 0]]
    safe_vacuum: hold
    rack_pose: [-150, 900, 400, 180, 0, 0]
camera:
  kind: sim
  tool: cladding_tool
  T_tcp_cam: [0, 60, -120, 0, 0, 90]   # nominal: above the TCP, 60 mm to the side, turned 90 deg
chessboard: {pattern: [9, 6], square_mm: 25, pose: [-20, -60, 4, 0, 0, 0]}
pickup_zones:
  - name: insulation_stock      # a pallet of insulation boards
    area: [250, -1400, 950, -600]
    z: 0
    overview: [[600, -1000, 1000, 180, 0, 0], [620, -980, 1100, 180, 0, 0]]
  - name: cement_stock          # a pallet of cement backer boards
    area: [1050, -1400, 1750, -600]
    z: 0
    overview: [[1400, -1000, 1000, 180, 0, 0], [1380, -980, 1100, 180, 0, 0]]
  - name: cladding
    area: [300, 600, 1600, 1380]
    z: 0
    overview: [[950, 990, 1000, 180, 0, 0], [800, 990, 1050, 180, 0, 0]]
assembly: {area: [350, -450, 1700, 450], z: 0}
poses:
  home: [900, 0, 700, 180, 0, 0]           # TCP, tool pointing down
  calibration: [80, 2.5, 424, 180, 0, 0]   # camera 420 mm above the chessboard's centre
workspace: {min: [-400, -1500, 0], max: [2000, 1500, 1400]}
speeds: {travel_mm_s: 400, approach_mm_s: 30, max_mm_s: 500}
calibration_max_rms_mm: 1.0
