"""Inspect: one state for every inspection; it runs the one the current task calls for (:data:`INSPECTIONS`).

After a place, the part placed against the plan (:mod:`states.inspect_placement`); after a print, the
print (:mod:`states.inspect_print`); as a task of its own, a draped preform's fibre orientation
(:mod:`states.inspect_fibre`) or a placed tape's geometry (:mod:`states.inspect_tape`).
"""

from __future__ import annotations

from collections.abc import Callable

from states import inspect_fibre, inspect_placement, inspect_print, inspect_tape
from states.context import RunContext
from states.triggers import Trigger

#: The inspection that follows the work of a task that is not an inspection of its own, by task kind.
AFTER_TASK = {"pick_place": "placement", "print": "print"}

#: The routine of each kind of inspection.
INSPECTIONS: dict[str, Callable[[RunContext], Trigger]] = {
    "placement": inspect_placement.run,
    "print": inspect_print.run,
    "fibre": inspect_fibre.run,
    "tape": inspect_tape.run,
}


def inspection_kind(ctx: RunContext) -> str:
    """The kind of inspection the current task calls for: its own (``fibre``, ``tape``), or the one that
    follows its work (``AFTER_TASK``)."""
    task = ctx.task()
    assert task is not None
    return task.inspect if task.kind == "inspect" else AFTER_TASK[task.kind]


def run(ctx: RunContext) -> Trigger:
    """Inspect what the current task calls for, by the table of inspection kinds."""
    return INSPECTIONS[inspection_kind(ctx)](ctx)
