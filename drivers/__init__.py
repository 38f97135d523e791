"""Everything that talks to a device, one module per device family behind a small protocol.

``drivers.sim`` holds the simulated cell: the same protocols, backed by a small world.
"""
