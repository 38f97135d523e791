# A unitized spandrel panel (Tish, King, Cote): insulation boards, then cement backer boards at fixed
# targets with the panel gripper; then cladding modules of 300 x 100 and 200 x 100 mm filled in rows
# with a 5.25 mm mortar gap with the two-cup tool. At least 32 parts, whatever the vision picks.
name: spandrel_panel
cell: cells/sim_abb_irb4600.yaml
materials:
  insulation: {size: [600, 400, 50], tolerance: 10}
  cement_board: {size: [600, 400, 12], tolerance: 10}
  cladding_long: {size: [300, 100, 20], tolerance: 8}
  cladding_short: {size: [200, 100, 20], tolerance: 8}
calibration: {every: task}        # the paper calibrates before every pick (its robot rode a track): every: pick
tasks:
  - kind: pick_place
    name: insulation
    materials: [insulation]
    tool: panel_gripper
    zone: insulation_stock
    targets:                      # bottom-face centres, x along the board's length
      - [705, -205, 0, 0, 0, 0]
      - [1315, -205, 0, 0, 0, 0]
      - [705, 205, 0, 0, 0, 0]
      - [1315, 205, 0, 0, 0, 0]
  - kind: pick_place
    name: cement boards
    materials: [cement_board]
    tool: panel_gripper
    zone: cement_stock
    targets:
      - [705, -205, 50, 0, 0, 0]
      - [1315, -205, 50, 0, 0, 0]
      - [705, 205, 50, 0, 0, 0]
      - [1315, 205, 50, 0, 0, 0]
  - kind: pick_place
    name: cladding
    materials: [cladding_long, cladding_short]
    tool: cladding_tool
    zone: cladding
    fill_rows:
      origin: [450, -313, 62, 0, 0, 0]   # first row's start corner on the cement boards (50 + 12 mm up)
      row_length_mm: 1120
      rows: 6
      gap_mm: 5.25
      modules: [cladding_long, cladding_short]
