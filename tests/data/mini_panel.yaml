# A small panel for fast end-to-end tests: two insulation boards, then one row of cladding.
name: mini_panel
cell: ../../recipes/cells/sim_abb_irb4600.yaml
materials:
  insulation: {size: [600, 400, 50], tolerance: 10}
  cladding_long: {size: [300, 100, 20], tolerance: 8}
  cladding_short: {size: [200, 100, 20], tolerance: 8}
calibration: {every: task}
tasks:
  - kind: pick_place
    materials: [insulation]
    tool: panel_gripper
    zone: insulation_stock
    targets:
      - [705, 0, 0, 0, 0, 0]
      - [1315, 0, 0, 0, 0, 0]
  - kind: pick_place
    materials: [cladding_long, cladding_short]
    tool: cladding_tool
    zone: cladding
    fill_rows:
      origin: [450, -50, 50, 0, 0, 0]
      row_length_mm: 720
      rows: 1
      gap_mm: 5.25
      modules: [cladding_long, cladding_short]
