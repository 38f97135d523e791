# The material dictionary of the spandrel panel: every material by its absolute size.
# size: [length, width, thickness] in mm; tolerance: how far a measured length or width may be off, mm.
materials:
  cladding_long: {size: [300, 100, 20], tolerance: 8}
  cladding_short: {size: [200, 100, 20], tolerance: 8}
