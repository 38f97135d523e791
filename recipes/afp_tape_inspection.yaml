# Scan placed 1" prepreg courses with the laser line profiler and measure them in 2 s windows (the online
# NDE of automated fibre placement paper): width (the mean distance between paired edge points, along the
# surface), thickness (the course above the surface under it), lateral position against the planned
# course, edge curvature, the gaps or overlaps to the courses laid before it, and gaps, buckles and
# course gaps and overlaps past their limits where they are. In the dry run each course is laid just
# before it is scanned: course_1 0.3 mm off the plan with waving edges, a gap, an in-plane buckle and an
# out-of-plane buckle; course_2 beside it, overlapping it by 0.3 mm but where it bulges away (a gap of
# about 0.9 mm, past the 0.76 mm limit); course_3 a second ply over both at 90 degrees. The summary scores
# what was found.
name: afp_tape_inspection
cell: cells/sim_afp_cell.yaml
calibration: {every: never}             # the profiler scans; the camera is not used
tasks:
  - kind: inspect
    inspect: tape
    name: course_1
    tool: afp_head
    path: [[300, 0, 0], [900, 0, 0]]    # the planned tape centreline, base frame, mm
    standoff_mm: 80                     # the sensor 80 mm above the tape: the roller 15 mm clear of it
    speed_mm_s: 50                      # 100 profiles a second: a profile every 0.5 mm
    window_s: 2.0
    width_mm: 25.4
    thickness_mm: 0.18
    width_tolerance_mm: 0.5
    max_curvature_per_mm: 0.002
    buckle_mm: 0.05
    max_gap_mm: 0.76                    # a gap to a neighbouring course past this is a course_gap
    max_overlap_mm: 0.0                 # any overlap with one is a course_overlap
    sim:
      offset_mm: 0.3
      waviness_mm: 0.05
      waviness_wavelength_mm: 80
      defects:
        - {kind: gap, at_mm: 140, length_mm: 8}
        - {kind: in_plane_buckle, at_mm: 300, length_mm: 30, size_mm: 0.5}
        - {kind: out_of_plane_buckle, at_mm: 460, length_mm: 10, size_mm: 0.3}
  - kind: inspect
    inspect: tape
    name: course_2                      # the next course of the ply, to the left of course_1
    tool: afp_head
    path: [[300, 25.4, 0], [900, 25.4, 0]]
    standoff_mm: 80
    speed_mm_s: 50
    width_mm: 25.4
    thickness_mm: 0.18
    max_gap_mm: 0.76
    max_overlap_mm: 0.0
    sim:
      offset_mm: 0.0                    # 0.3 mm over course_1 (laid 0.3 mm left of its plan) ...
      defects:
        - {kind: in_plane_buckle, at_mm: 400, length_mm: 60, size_mm: 1.2}  # ... but 0.9 mm clear of it here
  - kind: inspect
    inspect: tape
    name: course_3                      # a second ply at 90 degrees, over both courses of the first
    tool: afp_head
    path: [[600, -60, 0], [600, 90, 0]]
    standoff_mm: 80
    speed_mm_s: 50
    width_mm: 25.4
    thickness_mm: 0.18
