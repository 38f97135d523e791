# The smallest pick and place: two insulation boards to fixed targets (the hard-kill test walks every transition).
name: two_boards
cell: ../../recipes/cells/sim_abb_irb4600.yaml
materials:
  insulation: {size: [600, 400, 50], tolerance: 10}
calibration: {every: task}
tasks:
  - kind: pick_place
    materials: [insulation]
    tool: panel_gripper
    zone: insulation_stock
    targets:
      - [705, 0, 0, 0, 0, 0]
      - [1315, 0, 0, 0, 0, 0]
