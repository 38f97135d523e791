"""The machine's table, its check at build, its diagram, its routing and its error paths."""

import json

import pytest
from helpers import events, sim_cell

from cell.machine import (
    ROUTINES,
    STATES,
    TRANSITIONS,
    CellMachine,
    Route,
    TableError,
    check_table,
    mermaid,
)
from states import home
from states.context import CameraCalibration
from states.guards import calibration_due, task_is_pick_and_place
from states.triggers import Trigger


def test_every_state_is_reachable_and_drawn_with_its_guards():
    dests = {r.dest for r in TRANSITIONS}
    assert set(STATES) == dests
    text = mermaid()
    for r in TRANSITIONS:
        if r.trigger != Trigger.START:
            for s in r.sources:
                assert f"{s} --> {r.dest}: {r.label()}" in text
    assert "    Home --> Calibrate: homed [calibration due]\n" in text
    assert "    Home --> Done: homed [not tasks left]\n" in text
    assert "    Pick --> Verify: chosen\n" in text


def test_the_table_is_checked_when_the_machine_is_built(tmp_path):
    check_table(TRANSITIONS, ROUTINES)  # the cell's own table is sound
    ctx, _world, _store = sim_cell(tmp_path)
    text_trigger = [Route("homed", "Home", "Done") if r.dest == "Done" else r for r in TRANSITIONS]
    with pytest.raises(TableError, match="the trigger of 'homed' from Home to Done is not a Trigger"):
        CellMachine(ctx, transitions=text_trigger)
    no_print = [r for r in TRANSITIONS if r.trigger != Trigger.PRINTED]
    with pytest.raises(TableError, match=r"Trigger\.PRINTED is in no transition"):
        CellMachine(ctx, transitions=no_print)
    with pytest.raises(TableError, match="Verify has no routine"):
        CellMachine(ctx, routines={k: v for k, v in ROUTINES.items() if k != "Verify"})
    with pytest.raises(TableError, match=r"the routine states\.home\.run is for 'Polish', which is not in STATES"):
        CellMachine(ctx, routines={**ROUTINES, "Polish": home.run})
    with pytest.raises(TableError, match="Done is final: it has no routine"):
        CellMachine(ctx, routines={**ROUTINES, "Done": home.run})
    to_nowhere = [*TRANSITIONS, Route(Trigger.PLACED, "Place", "Polish")]
    with pytest.raises(TableError, match="'placed' from Place to Polish: 'Polish' is not in STATES"):
        CellMachine(ctx, transitions=to_nowhere)
    out_of_done = [*TRANSITIONS, Route(Trigger.NEXT, "Done", "Home")]
    with pytest.raises(TableError, match="Done is final, nothing leaves it"):
        CellMachine(ctx, transitions=out_of_done)
    bad_guard = [*TRANSITIONS, Route(Trigger.PLACED, "Place", "Home", ["calibration_due"])]
    with pytest.raises(TableError, match="the guard 'calibration_due' is not a function"):
        CellMachine(ctx, transitions=bad_guard)
    # every fault found is named at once
    with pytest.raises(TableError, match=r"Trigger\.PRINTED is in no transition; .*Verify has no routine"):
        CellMachine(ctx, transitions=no_print, routines={k: v for k, v in ROUTINES.items() if k != "Verify"})


@pytest.mark.slow
def test_a_run_is_routed_by_the_guards(tmp_path):
    ctx, _world, store = sim_cell(tmp_path, faults=["robot_disconnect@30"])
    assert CellMachine(ctx, store.transition).run() == "Fault"
    walk = [(e["source"], e["trigger"], e["dest"]) for e in events(store) if e["event"] == "transition"]
    first_part = [
        ("Home", "start", "Home"),
        ("Home", "homed", "Calibrate"),  # never calibrated
        ("Calibrate", "calibrated", "Pick"),
        ("Pick", "chosen", "Verify"),
        ("Verify", "gripped", "Place"),
        ("Place", "placed", "Inspect"),
        ("Inspect", "next", "Home"),
        ("Home", "homed", "Pick"),  # calibrated for this task already
    ]
    assert walk[: len(first_part)] == first_part
    assert walk[-1][1:] == ("fault", "Fault")


def test_a_routine_returning_what_its_state_cannot_fire_ends_in_fault_naming_it(tmp_path):
    def stay(ctx):
        return "stay"

    ctx, _world, store = sim_cell(tmp_path)
    m = CellMachine(ctx, store.transition, routines={**ROUTINES, "Home": stay})
    assert m.run() == "Fault"
    (reason,) = ctx.progress.faults
    assert reason.startswith("RoutingError: ") and reason.endswith(
        "<locals>.stay returned 'stay', not a trigger Home can fire (it can return 'homed')"
    )
    assert ctx.robot.stopped
    # Fault is final: nothing is fired after it
    assert [e["dest"] for e in events(store) if e["event"] == "transition"] == ["Home", "Fault"]

    def place_at_home(ctx):
        return Trigger.PLACED  # a trigger, but not one out of Home

    ctx2, _world2, _store2 = sim_cell(tmp_path / "b")
    assert CellMachine(ctx2, routines={**ROUTINES, "Home": place_at_home}).run() == "Fault"
    assert "returned 'placed', not a trigger Home can fire (it can return 'homed')" in ctx2.progress.faults[0]


def test_a_routine_may_return_the_plain_value_of_a_trigger(tmp_path):
    def home_in_text(ctx):
        return home.run(ctx).value

    ctx, _world, store = sim_cell(tmp_path, faults=["robot_disconnect@2"])  # the second motion: Calibrate's
    assert CellMachine(ctx, store.transition, routines={**ROUTINES, "Home": home_in_text}).run() == "Fault"
    walk = [(e["trigger"], e["dest"]) for e in events(store) if e["event"] == "transition"]
    assert walk == [("start", "Home"), ("homed", "Calibrate"), ("fault", "Fault")]
    assert "ConnectionLost" in ctx.progress.faults[0]


def test_a_trigger_none_of_whose_guards_hold_ends_in_fault(tmp_path):
    no_pick_from_home = [r for r in TRANSITIONS if not (r.source == "Home" and r.dest == "Pick")]
    ctx, world, store = sim_cell(tmp_path)
    # calibrated: the pick and place task goes to Pick, which is gone
    ctx.progress.calibrations["camera"] = CameraCalibration(world.T_flange_cam.tolist(), picks=0, task=0)
    assert not calibration_due(ctx) and task_is_pick_and_place(ctx)
    assert CellMachine(ctx, store.transition, transitions=no_pick_from_home).run() == "Fault"
    (reason,) = ctx.progress.faults
    assert reason.startswith("RoutingError: 'homed' from Home: the guards of none of its transitions hold (")
    assert "to Calibrate: homed [calibration due]" in reason
    assert [e["dest"] for e in events(store) if e["event"] == "transition"] == ["Home", "Fault"]


def test_an_invalid_trigger_ends_in_fault_with_motion_stopped(tmp_path):
    ctx, _world, store = sim_cell(tmp_path)
    m = CellMachine(ctx, store.transition)
    assert m.state == "Home"
    m.trigger(Trigger.PLACED.value)  # not a transition from Home
    assert m.state == "Fault"
    assert "MachineError" in ctx.progress.faults[0] and "placed" in ctx.progress.faults[0]
    assert ctx.robot.stopped
    (fault,) = [e for e in events(store) if e["event"] == "fault"]
    assert "motion stopped" in fault["safe"]


def test_an_exception_in_a_routine_goes_to_fault_and_is_logged(tmp_path):
    ctx, _world, store = sim_cell(tmp_path, faults=["robot_disconnect@1"])
    m = CellMachine(ctx, store.transition)
    assert m.run() == "Fault"
    assert ctx.progress.faults == ["ConnectionLost: sim-robot: connection to the robot dropped (motion 1)"]
    log = events(store)
    assert [e["dest"] for e in log if e["event"] == "transition"] == ["Home", "Fault"]
    assert all(json.dumps(e) for e in log)
