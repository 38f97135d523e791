"""The simulated world: what the simulated drivers act on and observe, and the truth a dry run is scored by.

A scene of boxes, a chessboard, tools (:mod:`~drivers.world.world`, :mod:`~drivers.world.scene`, the
random pickup layouts of :mod:`~drivers.world.layout`), rendered like a D435 (:mod:`~drivers.world.render`),
with textiles (:mod:`~drivers.world.textile`), a print bed (:mod:`~drivers.world.bed`), tapes
(:mod:`~drivers.world.tape`) and injected faults (:mod:`~drivers.world.faults`); built from a recipe
(:mod:`~drivers.world.build`) and scored against (:mod:`~drivers.world.truth`). It never imports the states
or the simulated drivers.
"""
