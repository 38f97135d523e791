"""The simulated cell: a small world (table, materials, chessboard) and a D435-like RGB-D renderer."""
