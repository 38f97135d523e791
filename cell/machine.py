"""The state machine (``transitions``): one table of states, transitions and their guards; routines on entry.

Each state's routine is ``states.<module>.run(ctx) -> Trigger``: it does the state's work and returns its
outcome (Home returns ``HOMED``), and the table routes it: of the transitions with that trigger from that
state, in the table's order, the first whose guards (:mod:`states.guards`) hold is taken. Entering a state
runs its routine and fires the trigger it returns; triggers are queued, so the machine walks a whole recipe
without recursion, and the guards are evaluated when the trigger fires, on the run as the routine left it.

The table is checked when the machine is built (:func:`check_table`). Any exception — in a routine or a
guard, a routine returning what its state cannot fire, an invalid trigger (``MachineError``) — is routed by
``on_exception`` to ``Fault``; so is a trigger none of whose transitions' guards hold (the machine stops
short, and ``run`` sees it). Fault is final: nothing is fired after it. Every transition is written to the
run's event log by ``before_state_change``, a callback on the machine, not code in each state.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

from transitions import EventData, Machine

from states import calibrate, change_tool, fault, home, inspect_, pick, place, print_, verify
from states.context import RunContext
from states.guards import (
    calibration_due,
    part_held,
    task_is_inspection,
    task_is_pick_and_place,
    task_is_print,
    tasks_left,
    tool_change_needed,
)
from states.triggers import Trigger
from vision.errors import CellError

Guard = Callable[[RunContext], bool]
Routine = Callable[[RunContext], Trigger | str]

STATES = ["Home", "ChangeTool", "Calibrate", "Pick", "Verify", "Place", "Print", "Inspect", "Fault", "Done"]
#: States nothing leaves: the run ends there (Fault's routine, ``states.fault.run``, is given the reason).
FINAL_STATES = ("Done", "Fault")
#: The triggers the machine fires itself; a routine never returns one.
MACHINE_TRIGGERS = (Trigger.START, Trigger.FAULT)
#: The states that do work; any of them can fault.
WORKING_STATES = [s for s in STATES if s not in FINAL_STATES]


class Route(NamedTuple):
    """A transition: ``trigger`` from ``source`` (a state, or a list of them) to ``dest``, taken when every
    guard of ``conditions`` holds and none of ``unless`` does."""

    trigger: Trigger
    source: str | Sequence[str]
    dest: str
    conditions: Sequence[Guard] = ()
    unless: Sequence[Guard] = ()

    @property
    def sources(self) -> tuple[str, ...]:
        return (self.source,) if isinstance(self.source, str) else tuple(self.source)

    def label(self) -> str:
        """The arrow's text: the trigger and its guards (``homed [calibration due]``)."""
        guards = [_guard_label(g) for g in self.conditions] + [f"not {_guard_label(g)}" for g in self.unless]
        return f"{self.trigger.value} [{', '.join(guards)}]" if guards else self.trigger.value


#: The whole wiring of the cell. Transitions with the same trigger and source are tried in this order.
TRANSITIONS: list[Route] = [
    Route(Trigger.START, "Home", "Home"),
    Route(Trigger.HOMED, "Home", "Place", [part_held]),
    Route(Trigger.HOMED, "Home", "Done", unless=[tasks_left]),
    Route(Trigger.HOMED, "Home", "ChangeTool", [tool_change_needed]),
    Route(Trigger.HOMED, "Home", "Calibrate", [calibration_due]),
    Route(Trigger.HOMED, "Home", "Print", [task_is_print]),
    Route(Trigger.HOMED, "Home", "Inspect", [task_is_inspection]),
    Route(Trigger.HOMED, "Home", "Pick", [task_is_pick_and_place]),
    Route(Trigger.TOOL_CHANGED, "ChangeTool", "Calibrate", [calibration_due]),
    Route(Trigger.TOOL_CHANGED, "ChangeTool", "Print", [task_is_print]),
    Route(Trigger.TOOL_CHANGED, "ChangeTool", "Inspect", [task_is_inspection]),
    Route(Trigger.TOOL_CHANGED, "ChangeTool", "Pick", [task_is_pick_and_place]),
    Route(Trigger.CALIBRATED, "Calibrate", "Print", [task_is_print]),
    Route(Trigger.CALIBRATED, "Calibrate", "Inspect", [task_is_inspection]),
    Route(Trigger.CALIBRATED, "Calibrate", "Pick", [task_is_pick_and_place]),
    Route(Trigger.CHOSEN, "Pick", "Verify"),
    Route(Trigger.GRIPPED, "Verify", "Place"),
    Route(Trigger.VERIFY_FAILED, "Verify", "Pick"),
    Route(Trigger.PLACED, "Place", "Inspect"),
    Route(Trigger.PRINTED, "Print", "Inspect"),
    Route(Trigger.NEXT, "Inspect", "Home"),
    Route(Trigger.FAULT, WORKING_STATES, "Fault"),
]

ROUTINES: dict[str, Routine] = {
    "Home": home.run,
    "ChangeTool": change_tool.run,
    "Calibrate": calibrate.run,
    "Pick": pick.run,
    "Verify": verify.run,
    "Place": place.run,
    "Print": print_.run,
    "Inspect": inspect_.run,
}


class TableError(ValueError):
    """The machine's table is wired wrong; the message names every fault found."""


class RoutingError(CellError):
    """A routine returned what its state cannot fire, or no transition of the trigger fired has its guards
    holding: the run goes to Fault."""


def check_table(transitions: Sequence[Route], routines: Mapping[str, Routine]) -> None:
    """Refuse a table that cannot work: a trigger that is not a :class:`Trigger`, a Trigger in no transition,
    a transition from or to no state or out of a final one, a guard that is not a function, a state with no
    routine, no way in or no way to Fault, a routine for no state or for a final one."""
    problems = []
    for r in transitions:
        where = f"{getattr(r.trigger, 'value', r.trigger)!r} from {', '.join(r.sources)} to {r.dest}"
        if not isinstance(r.trigger, Trigger):
            problems.append(f"the trigger of {where} is not a Trigger")
        problems += [f"{where}: {s!r} is not in STATES" for s in (*r.sources, r.dest) if s not in STATES]
        problems += [f"{where}: {s} is final, nothing leaves it" for s in r.sources if s in FINAL_STATES]
        guards = (*r.conditions, *r.unless)
        problems += [f"{where}: the guard {g!r} is not a function" for g in guards if not callable(g)]
    used = {r.trigger for r in transitions}
    problems += [f"Trigger.{t.name} is in no transition" for t in Trigger if t not in used]
    for name, routine in routines.items():
        if name not in STATES:
            problems.append(f"the routine {_routine_name(routine)} is for {name!r}, which is not in STATES")
        elif name in FINAL_STATES:
            problems.append(f"{name} is final: it has no routine in the table")
    reached = {r.dest for r in transitions}
    faulting = {s for r in transitions if r.trigger == Trigger.FAULT for s in r.sources}
    for state in STATES:
        if state not in reached:
            problems.append(f"no transition goes to {state}")
        if state not in FINAL_STATES:
            if state not in routines:
                problems.append(f"{state} has no routine")
            if state not in faulting:
                problems.append(f"{state} has no transition to Fault")
    if problems:
        raise TableError("the machine's table is wrong: " + "; ".join(problems))


class CellMachine:
    """The model the ``transitions`` machine drives; ``run()`` walks from Home to Done or Fault.

    ``transitions`` and ``routines`` are the table's (checked here, :func:`check_table`)."""

    def __init__(
        self,
        ctx: RunContext,
        on_transition: Callable[[dict], None] | None = None,
        *,
        transitions: Sequence[Route] = TRANSITIONS,
        routines: Mapping[str, Routine] = ROUTINES,
    ) -> None:
        check_table(transitions, routines)
        self.ctx = ctx
        self.on_transition = on_transition
        self.fault_reason: str | None = None
        self.routes = list(transitions)
        self.fired: tuple[str, Trigger] | None = None  # the state whose routine returned last, and what
        self.machine = Machine(
            model=self,
            states=STATES,
            transitions=[self._transition(r) for r in self.routes],
            initial="Home",
            auto_transitions=False,
            queued=True,
            send_event=True,
            on_exception="_on_exception",
            before_state_change="_log_transition",
        )
        for name, routine in routines.items():
            self.machine.get_state(name).add_callback("enter", self._runner(name, routine))
        self.machine.get_state("Fault").add_callback("enter", self._enter_fault)

    def _transition(self, route: Route) -> dict:
        def on_ctx(guard: Guard) -> Callable[[EventData], bool]:
            return lambda event: guard(self.ctx)

        return {
            "trigger": route.trigger.value,
            "source": list(route.sources),
            "dest": route.dest,
            "conditions": [on_ctx(g) for g in route.conditions],
            "unless": [on_ctx(g) for g in route.unless],
        }

    def _runner(self, state: str, routine: Routine) -> Callable[[EventData], None]:
        # what the routine may return: the triggers out of its state, but the machine's own
        fired = [r.trigger for r in self.routes if state in r.sources and r.trigger not in MACHINE_TRIGGERS]
        outcomes = list(dict.fromkeys(fired))

        def enter(event: EventData) -> None:
            returned = routine(self.ctx)
            trigger = _as_trigger(returned)
            if trigger not in outcomes:
                shown = repr(returned.value) if isinstance(returned, Trigger) else repr(returned)
                raise RoutingError(
                    f"{_routine_name(routine)} returned {shown}, not a trigger {state} can fire "
                    f"(it can return {', '.join(repr(t.value) for t in outcomes)})"
                )
            self.fired = (state, trigger)
            self.trigger(trigger.value)

        return enter

    def _enter_fault(self, event: EventData) -> None:
        fault.run(self.ctx, self.fault_reason or "fault")

    def _fault(self, err: BaseException) -> None:
        self.ctx.error = err
        self.fault_reason = f"{type(err).__name__}: {err}".replace("\n", "; ")
        if self.state not in FINAL_STATES:  # type: ignore[attr-defined]
            self.trigger(Trigger.FAULT.value)

    def _on_exception(self, event: EventData) -> None:
        self._fault(event.error)

    def _log_transition(self, event: EventData) -> None:
        if self.on_transition is not None:
            self.on_transition(
                {"trigger": event.event.name, "source": event.transition.source, "state": event.transition.dest}
            )

    def run(self) -> str:
        """Walk the recipe; returns the final state ("Done" or "Fault")."""
        self.trigger(Trigger.START.value)
        if self.state not in FINAL_STATES:  # type: ignore[attr-defined]
            self._fault(self._unrouted())
        return self.state  # type: ignore[attr-defined]

    def _unrouted(self) -> RoutingError:
        """Why the machine stopped short: the trigger fired last found no transition whose guards hold."""
        assert self.fired is not None
        state, trigger = self.fired
        tried = "; ".join(
            f"to {r.dest}: {r.label()}" for r in self.routes if r.trigger == trigger and state in r.sources
        )
        return RoutingError(f"{trigger.value!r} from {state}: the guards of none of its transitions hold ({tried})")


def _as_trigger(value: object) -> Trigger | None:
    """``value`` as a Trigger: a member, or the plain string value of one; else None."""
    if not isinstance(value, str):
        return None
    try:
        return Trigger(value)
    except ValueError:
        return None


def _guard_label(guard: Guard) -> str:
    return getattr(guard, "__name__", repr(guard)).replace("_", " ")


def _routine_name(routine: Routine) -> str:
    return f"{getattr(routine, '__module__', '?')}.{getattr(routine, '__qualname__', repr(routine))}"


def mermaid() -> str:
    """The state diagram as Mermaid text (for the README): every arrow with its trigger and guards."""
    lines = ["stateDiagram-v2", "    [*] --> Home"]
    for route in TRANSITIONS:
        if route.trigger == Trigger.START:
            continue
        lines += [f"    {s} --> {route.dest}: {route.label()}" for s in route.sources]
    lines += ["    Done --> [*]", "    Fault --> [*]: resume from checkpoint"]
    return "\n".join(lines)
