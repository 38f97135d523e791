# A brick bedded on a mortar joint on one side and directly on a taller block on the other: the second
# course's brick is planned 10 mm above the first course's brick (bed_joint_mm) and on the block's top. The
# sim lays no mortar, so there is a gap under one half of it: it rests on the block's edge, its centre over
# the gap, and tips into it until it meets the brick below. Inspect stops the run on its tilt.
name: wall_uneven_joint
cell: ../../recipes/cells/sim_abb_irb4600.yaml
materials:
  brick: {size: [215, 102.5, 65], tolerance: 8}
  block: {size: [240, 102.5, 75], tolerance: 8}
calibration: {every: once}
tasks:
  - kind: pick_place
    name: first course
    materials: [brick]
    tool: cladding_tool
    zone: cladding
    targets:
      - [800, 0, 0, 0, 0, 0]
  - kind: pick_place
    name: pier
    materials: [block]
    tool: cladding_tool
    zone: cladding
    targets:
      - [1037.5, 0, 0, 0, 0, 0]   # a 10 mm head joint after the brick
  - kind: pick_place
    name: second course
    materials: [brick]
    tool: cladding_tool
    zone: cladding
    bed_joint_mm: 10
    targets:
      - [912.5, 0, 75, 0, 0, 0]   # on the block's top, and a bed joint above the brick
