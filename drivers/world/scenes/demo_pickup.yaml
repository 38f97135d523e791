# A pickup table seen by the demo: cladding modules of two sizes, one stacked on another, a part
# clipped by the edge of the view and the calibration chessboard. Box poses are the centre of the
# bottom face: [x, y, z, roll, pitch, yaw] in mm and degrees, in the robot base frame.
table: {z: 0, color: [92, 94, 100]}
materials:
  cladding_long: {size: [300, 100, 20], tolerance: 8}
  cladding_short: {size: [200, 100, 20], tolerance: 8}
boxes:
  - {material: cladding_long, pose: [-330, 120, 0, 0, 0, 12]}
  - {material: cladding_long, pose: [40, 160, 0, 0, 0, -35]}
  - {material: cladding_short, pose: [330, 150, 0, 0, 0, 80]}
  - {material: cladding_short, pose: [-120, -170, 0, 0, 0, 3]}
  - {material: cladding_long, pose: [240, -140, 0, 0, 0, 25]}
  - {material: cladding_short, pose: [250, -150, 20, 0, 0, 31]}     # stacked on the one before
  - {material: cladding_long, pose: [-700, -120, 0, 0, 0, 0]}       # half outside the view
chessboard: {pattern: [9, 6], square_mm: 25, thickness_mm: 4, pose: [-520, -330, 4, 0, 0, 0]}   # printed face 4 mm up
