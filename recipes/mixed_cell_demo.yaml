# Every kind of task in one cell (cells/sim_mixed_cell.yaml): place a base plate on the assembly table, print
# a small mesh on it (two lines crossing four times), inspect the print, then scan a tape laid beside the plate
# with the laser profiler. The plate's top face is the print bed (the profile's bed: pose and size).
name: mixed_cell_demo
cell: cells/sim_mixed_cell.yaml
materials:
  base_plate: {size: [400, 300, 20], tolerance: 8}
calibration: {every: once}              # the camera sits on the flange: one calibration serves every tool
tasks:
  - kind: pick_place
    name: base plate
    materials: [base_plate]
    tool: plate_gripper
    zone: plate_stock
    targets:
      - [800, -100, 0, 0, 0, 0]          # bottom-face centre: the plate covers x 600..1000, y -250..50
  - kind: print
    name: mesh
    tool: extruder
    toolpath:
      polylines:                         # bed frame, mm: a serpentine and a crossing one
        - [[110, 100, 0.9], [250, 100, 0.9], [250, 125, 0.9], [110, 125, 0.9]]
        - [[150, 85, 0.9], [150, 140, 0.9], [210, 140, 0.9], [210, 85, 0.9]]
    bead_width_mm: 2.5
    speed_mm_s: 20
    nozzle_temperature_c: 210
    flow: 0.935                          # mm of 1.75 mm filament per mm of path: 2.5 mm x 0.9 mm bead
    move_mm: 10
    press_depth_mm: 0.4
    map: {cell_mm: 0.4617, survey: true}
    misalignment: {action: abort, max_offset_mm: 1.5, max_rotation_deg: 1.0}
  - kind: inspect
    inspect: tape
    name: tape course
    tool: afp_head
    path: [[650, 250, 0], [1000, 250, 0]]   # on the assembly table beside the plate, base frame, mm
    standoff_mm: 80
    speed_mm_s: 50
    window_s: 2.0
    width_mm: 25.4
    thickness_mm: 0.18
    width_tolerance_mm: 0.5
    sim:
      offset_mm: 0.3
      waviness_mm: 0.05
      waviness_wavelength_mm: 80
      defects:
        - {kind: gap, at_mm: 150, length_mm: 8}
