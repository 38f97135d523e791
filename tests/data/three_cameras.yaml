# Every task on its own camera (three_cameras_cell.yaml): a base plate found and placed with the D435, a mesh
# printed on it and mapped by the print camera, a preform inspected by the fixed camera; the plate is then
# looked at once more by the D435 from a task that names it.
name: three_cameras
cell: three_cameras_cell.yaml
materials:
  base_plate: {size: [400, 300, 20], tolerance: 8}
calibration: {every: once}
tasks:
  - kind: pick_place
    name: base plate
    materials: [base_plate]
    tool: plate_gripper
    zone: plate_stock
    targets:
      - [800, -100, 0, 0, 0, 0]
  - kind: print
    name: mesh
    tool: extruder
    toolpath:
      polylines:
        - [[110, 100, 0.9], [250, 100, 0.9], [250, 125, 0.9], [110, 125, 0.9]]
        - [[150, 85, 0.9], [150, 140, 0.9], [210, 140, 0.9], [210, 85, 0.9]]
    bead_width_mm: 2.5
    speed_mm_s: 20
    nozzle_temperature_c: 210
    flow: 0.935
    move_mm: 10
    map: {cell_mm: 0.4617, survey: true}
  - kind: inspect
    inspect: fibre
    name: preform
    tool: probe
    space: {min: [1060, 220, 5], max: [1240, 380, 90]}
    textile: {weave: plain, yarns_per_cm: 3}
    sim:
      shape: flat
      pose: [1150, 300, 40, 15, 0, 0]
      size_mm: [200, 160]
      angle_deg: 30
      shear_deg: 0
