# The printing cell (UR10, simulated): a filament extruder on the flange with an eye-in-hand colour
# camera beside the nozzle (as in the paper: 648 x 488 pixels seeing 138 x 104 mm with the nozzle on
# the bed, about [-43, -72] mm beside the TCP and 187 mm above it), a blue print bed and a chessboard.
# Poses are [x, y, z, roll, pitch, yaw] in mm and degrees in the robot base frame (fixed-axis XYZ).
name: sim_ur10_print
robot: {url: sim, reach_mm: 1300}   # a real cell: {url: "ur://192.168.1.10", ...}; or --robot URL
tools:
  - name: extruder
    kind: extruder
    tcp: [0, 0, 180, 0, 0, 0]     # T_flange_tcp: the nozzle tip 180 mm out from the flange
camera:
  kind: sim
  tool: extruder
  T_tcp_cam: [-43, -72, -187, 0, 0, 0]   # beside the nozzle, 187 mm back from its tip, looking along it
  width: 648
  height: 488
  fx_px: 878                             # 138 mm across at 187 mm
chessboard: {pattern: [9, 6], square_mm: 10, pose: [150, -350, 1, 0, 0, 0]}
bed:
  pose: [400, -150, 0, 0, 0, 0]          # the bed frame: its corner, x-y on the surface
  size: [400, 300]
extruder: {kind: sim}                    # a real board: {kind: marlin, port: /dev/ttyACM0}
poses:
  home: [600, 0, 300, 180, 0, 0]
  calibration: [190, -325, 188, 180, 0, 0]   # camera 187 mm above the chessboard's centre
workspace: {min: [0, -700, -2], max: [1100, 700, 900]}
speeds: {travel_mm_s: 200, approach_mm_s: 30, max_mm_s: 250}
calibration_max_rms_mm: 1.0
