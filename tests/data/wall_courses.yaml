# A wall filled course upon course with 10 mm bed joints the cell does not lay: one row of two bricks a course,
# two courses. The sim fills no joint, so the second course comes to rest on the first, 10 mm below its plan,
# and Inspect stops the run naming the course.
name: wall_courses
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
    fill_rows:
      origin: [700, -51.25, 0, 0, 0, 0]   # the row's start corner on the table
      row_length_mm: 440                  # two bricks and a 10 mm head joint
      rows: 1
      courses: 2
      gap_mm: 10
      modules: [brick]
