# Tiles too close for the camera to separate: two rows of four with 3 mm joints at fixed targets, then a row
# filled with the tiles butted (no joint at all). Inspect must measure each or flag it, never skip one.
name: wall_tight_joints
cell: ../../recipes/cells/sim_abb_irb4600.yaml
materials:
  tile: {size: [200, 100, 20], tolerance: 8}
calibration: {every: once}
tasks:
  - kind: pick_place
    name: tight joints
    materials: [tile]
    tool: cladding_tool
    zone: cladding
    targets:                      # 203 mm apart along x, 103 mm across: 3 mm joints
      - [700, -200, 0, 0, 0, 0]
      - [903, -200, 0, 0, 0, 0]
      - [1106, -200, 0, 0, 0, 0]
      - [1309, -200, 0, 0, 0, 0]
      - [700, -97, 0, 0, 0, 0]
      - [903, -97, 0, 0, 0, 0]
      - [1106, -97, 0, 0, 0, 0]
      - [1309, -97, 0, 0, 0, 0]
  - kind: pick_place
    name: butted row
    materials: [tile]
    tool: cladding_tool
    zone: cladding
    fill_rows: {origin: [600, 150, 0, 0, 0, 0], row_length_mm: 800, rows: 1, gap_mm: 0, modules: [tile]}
