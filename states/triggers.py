"""The machine's triggers: what a routine reports it has done, and the two the machine fires itself.

A routine returns the outcome of its work (``HOMED``, ``PLACED``...), never the state to go to: the table
in ``cell/machine.py`` routes each outcome by guards (:mod:`states.guards`). ``START`` and ``FAULT`` are
the machine's own; no routine returns them.
"""

from __future__ import annotations

from enum import Enum


class Trigger(str, Enum):
    """A trigger of the machine; its value names the event in the table, the run's log and the diagram."""

    START = "start"  # the machine: the run begins at Home
    HOMED = "homed"  # Home: at the home pose, a held part checked, the finished tasks passed over
    TOOL_CHANGED = "tool_changed"  # ChangeTool: the current task's tool is on the flange
    CALIBRATED = "calibrated"  # Calibrate: the camera mounting is measured
    CHOSEN = "chosen"  # Pick: a part is chosen from an overview
    GRIPPED = "gripped"  # Verify: the part is confirmed and picked
    VERIFY_FAILED = "verify_failed"  # Verify: the part is gone or has moved
    PLACED = "placed"  # Place: the part is on its target
    PRINTED = "printed"  # Print: the toolpath is printed
    NEXT = "next"  # Inspect: measured; on to the next part or task
    FAULT = "fault"  # the machine: an error, routed to Fault
