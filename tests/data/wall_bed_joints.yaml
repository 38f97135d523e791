# A wall planned with 10 mm bed joints the cell does not lay (mortar is someone else's): the first course on
# the table, the second planned 10 mm above it. The sim fills no joint, so the second course comes to rest on
# the first, 10 mm below its plan, and Inspect stops the run naming its first brick.
name: wall_bed_joints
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
    bed_joint_mm: 10
    targets:                      # bottom-face centres; head joints 10 mm
      - [800, 0, 0, 0, 0, 0]      # course 1
      - [1025, 0, 0, 0, 0, 0]
      - [912.5, 0, 75, 0, 0, 0]   # course 2: 65 mm brick + 10 mm bed joint up, over the head joint
