# A small wall with no bed joints: the second course's brick bridges the head joint of the first course and
# lies flat on both bricks. Every placement within tolerance: the run ends Done.
name: wall_stacked
cell: ../../recipes/cells/sim_abb_irb4600.yaml
materials:
  brick: {size: [215, 102.5, 65], tolerance: 8}
calibration: {every: task}
tasks:
  - kind: pick_place
    name: wall
    materials: [brick]
    tool: cladding_tool
    zone: cladding
    targets:
      - [800, 0, 0, 0, 0, 0]
      - [1025, 0, 0, 0, 0, 0]
      - [912.5, 0, 65, 0, 0, 0]
