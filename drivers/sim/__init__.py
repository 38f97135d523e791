"""The simulated drivers, one module a device: each satisfies its protocol of :mod:`drivers.protocols` over the
simulated world (:mod:`drivers.world`), as a real driver does over its device."""
