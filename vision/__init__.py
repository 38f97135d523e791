"""Pure computation on numpy arrays: poses, frames, the camera model, calibration and detection.

Nothing in this package talks to a device or reads the clock; every function takes arrays (and,
for the few file helpers, a path) and returns arrays or plain dataclasses. Units: millimetres and
radians inside functions, degrees only where a person reads the value.
"""
