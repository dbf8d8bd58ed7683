"""The state machine table."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.core.states import (
    BUSY_STATES,
    STATE_CODES,
    TRANSITIONS,
    Event,
    State,
    StateMachine,
    TransitionError,
    controller_event,
    health_ready,
    ready_for_job,
    state_from_code,
)
from cell.core.types import ControllerFault, ControllerStatus


def test_normal_cycle_and_history() -> None:
    seen = []
    sm = StateMachine(on_transition=seen.append)
    sm.apply(Event.CALIBRATE, "operator asked")
    assert sm.state is State.CALIBRATING
    sm.apply(Event.DONE, "calibrated")
    sm.apply(Event.MOVE, "move to a")
    sm.apply(Event.DONE, "arrived")
    assert sm.state is State.IDLE
    assert [t.reason for t in seen] == ["operator asked", "calibrated", "move to a", "arrived"]


def test_busy_refuses_second_motion() -> None:
    sm = StateMachine()
    sm.apply(Event.MOVE, "a")
    assert not sm.allowed(Event.CALIBRATE)
    with pytest.raises(TransitionError, match="cannot calibrate while the cell is moving"):
        sm.apply(Event.CALIBRATE, "b")


def test_halt_latches_until_reset() -> None:
    sm = StateMachine()
    sm.apply(Event.MOVE, "a")
    sm.apply(Event.HALT, "stop pressed")
    assert sm.state is State.HALTED
    for ev in (Event.MOVE, Event.CALIBRATE, Event.DONE, Event.FAULT):
        assert not sm.allowed(ev)
    sm.apply(Event.RESET, "operator reset")
    assert sm.state is State.IDLE


def test_every_state_but_the_controllers_stops_can_halt_and_every_fault_can_reset() -> None:
    for state in State:
        halts = any(ev is Event.HALT and state in srcs for ev, srcs, _ in TRANSITIONS)
        # an e-stop or drives off dominate a halt: the controller has already stopped
        assert halts is (state not in (State.ESTOP, State.MOTORS_OFF))
    sm = StateMachine()
    sm.apply(Event.FAULT, "camera lost")
    sm.apply(Event.RESET, "ok")
    assert sm.state is State.IDLE


def test_a_lost_link_holds_until_reset_and_a_fault_does_not_hide_it() -> None:
    sm = StateMachine()
    sm.apply(Event.MOVE, "a")
    sm.apply(Event.LINK_LOST, "motion socket closed")
    assert sm.state is State.LINK_LOST
    for ev in (Event.MOVE, Event.CALIBRATE, Event.JOG, Event.RUN_TASK, Event.FAULT):
        assert not sm.allowed(ev)
    sm.apply(Event.HALT, "stop pressed")  # a halt still latches over it
    sm.apply(Event.RESET, "reconnected")
    assert sm.state is State.IDLE
    sm.apply(Event.LINK_LOST, "state stream silent")
    sm.apply(Event.RESET, "reconnected")
    assert sm.state is State.IDLE


# --- the states of the safety issue ---------------------------------------------------------

#: The PLC numbers, pinned: a change here is a change of the PLC interface.
PINNED_CODES = {
    "idle": 1,
    "calibrating": 2,
    "moving": 3,
    "jogging": 4,
    "running_task": 5,
    "teaching": 6,
    "gripping": 7,
    "halted": 10,
    "fault": 11,
    "link_lost": 12,
    "estop": 13,
    "motors_off": 14,
    "recovery_needed": 15,
}


def test_plc_numbers_are_pinned_unique_and_round_trip() -> None:
    assert {s.value: c for s, c in STATE_CODES.items()} == PINNED_CODES
    assert set(STATE_CODES) == set(State)
    assert len(set(STATE_CODES.values())) == len(STATE_CODES)
    assert 0 not in STATE_CODES.values()  # 0 is "no state" for a PLC
    for state in State:
        assert state.code == PINNED_CODES[state.value]
        assert state_from_code(state.code) is state
    with pytest.raises(ValueError, match="no cell state has the number 0"):
        state_from_code(0)


def test_teach_and_grip_are_states_of_their_own_and_keep_a_task_running() -> None:
    for start, state in ((Event.TEACH, State.TEACHING), (Event.GRIP, State.GRIPPING)):
        sm = StateMachine()
        sm.apply(start, "operator")
        assert sm.state is state
        for ev in (Event.JOG, Event.MOVE, Event.CALIBRATE, Event.TEACH, Event.GRIP):
            assert not sm.allowed(ev), (state, ev)  # no motion beside motion
        sm.apply(Event.DONE, "done")
        assert sm.state is State.IDLE
    sm = StateMachine()
    sm.apply(Event.RUN_TASK, "job")
    for ev in (Event.TEACH, Event.GRIP, Event.MOVE, Event.CALIBRATE):
        sm.apply(ev, "inside the task")
        assert sm.state is State.RUNNING_TASK
    assert not sm.allowed(Event.JOG)


def test_estop_dominates_motors_off_and_is_left_by_reset_only() -> None:
    sm = StateMachine()
    sm.apply(Event.MOVE, "a")
    sm.apply(Event.MOTORS_OFF, "drives off")
    assert sm.state is State.MOTORS_OFF
    sm.apply(Event.ESTOP, "e-stop pressed")
    assert sm.state is State.ESTOP
    for ev in Event:
        if ev is not Event.RESET and ev is not Event.RECOVERY_NEEDED:
            assert not sm.allowed(ev), ev
    with pytest.raises(TransitionError, match="cannot motors_off while the cell is estop"):
        sm.apply(Event.MOTORS_OFF, "drives off")
    sm.apply(Event.RESET, "released and reset")
    assert sm.state is State.IDLE


def test_a_part_recovery_survives_an_estop_and_is_cleared_only_by_recover() -> None:
    sm = StateMachine()
    sm.apply(Event.RUN_TASK, "job")
    sm.apply(Event.RECOVERY_NEEDED, "halted while holding")
    assert sm.state is State.RECOVERY_NEEDED
    assert not sm.allowed(Event.RESET)
    sm.apply(Event.JOG, "operator jogs the part out")
    assert sm.state is State.RECOVERY_NEEDED
    assert not sm.allowed(Event.DONE)  # the jog's end leaves the recovery in place
    sm.apply(Event.ESTOP, "e-stop")
    sm.apply(Event.RESET, "released")
    assert sm.state is State.RECOVERY_NEEDED  # not idle: the part is still to be dealt with
    sm.apply(Event.RECOVER, "part put down")
    assert sm.state is State.IDLE and not sm.recovery_pending
    # a recovery owed while e-stopped is latched, the state stays
    sm.apply(Event.ESTOP, "e-stop")
    sm.apply(Event.RECOVERY_NEEDED, "restart found an interrupted job")
    assert sm.state is State.ESTOP
    sm.apply(Event.RESET, "released")
    assert sm.state is State.RECOVERY_NEEDED
    assert StateMachine(initial=State.RECOVERY_NEEDED).recovery_pending


def test_readiness() -> None:
    assert [s for s in State if ready_for_job(s)] == [State.IDLE]
    ready = {s for s in State if health_ready(s)}
    assert ready == {State.IDLE, *BUSY_STATES}
    for s in (State.HALTED, State.FAULT, State.LINK_LOST, State.ESTOP, State.MOTORS_OFF):
        assert not health_ready(s)
    assert not health_ready(State.RECOVERY_NEEDED)


def test_controller_event_maps_the_controllers_state() -> None:
    assert controller_event(ControllerStatus()) is None  # unknown: no guess
    nominal = ControllerStatus(e_stopped=False, motors_on=True, manual=True, in_error=True)
    assert controller_event(nominal) is None  # manual and errors are no states
    assert controller_event(ControllerStatus(motors_on=False)) is Event.MOTORS_OFF
    both = ControllerStatus(e_stopped=True, motors_on=False, motion_possible=False)
    assert controller_event(both) is Event.ESTOP
    assert both.faults == (
        ControllerFault.ESTOP,
        ControllerFault.MOTORS_OFF,
        ControllerFault.MOTION_IMPOSSIBLE,
    )
    assert ControllerStatus().faults == ()


@settings(max_examples=300, deadline=None)
@given(st.lists(st.sampled_from(list(Event)), max_size=60))
def test_any_event_sequence_stays_in_the_table(events: list[Event]) -> None:
    """Whatever happens: a defined state, refusals raise and change nothing, estop is left
    only by reset, and a pending recovery is cleared only by recover."""
    sm = StateMachine()
    for ev in events:
        before, pending = sm.state, sm.recovery_pending
        if not sm.allowed(ev):
            with pytest.raises(TransitionError):
                sm.apply(ev, "refused")
            assert (sm.state, sm.recovery_pending) == (before, pending)
            continue
        tr = sm.apply(ev, "x")
        assert sm.state in State and tr.source is before and tr.target is sm.state
        if before is State.ESTOP and sm.state is not State.ESTOP:
            assert ev is Event.RESET
        if pending and not sm.recovery_pending:
            assert ev is Event.RECOVER
        if sm.state is State.IDLE:
            assert not sm.recovery_pending
        if ev is Event.ESTOP:
            assert sm.state is State.ESTOP


def test_the_api_names_every_state() -> None:
    from typing import get_args

    from api.schemas import CellStateName

    assert set(get_args(CellStateName)) == {s.value for s in State}


def test_every_state_is_reachable_and_none_is_a_dead_end() -> None:
    """From idle the table reaches every state, and from every state some events lead
    back to idle: no state the cell could be left in forever."""
    edges: dict[State, set[State]] = {s: set() for s in State}
    for _ev, srcs, dst in TRANSITIONS:
        for src in srcs:
            edges[src].add(dst)
    seen, todo = {State.IDLE}, [State.IDLE]
    while todo:
        for nxt in edges[todo.pop()] - seen:
            seen.add(nxt)
            todo.append(nxt)
    assert seen == set(State)
    for start in State:
        seen, todo = {start}, [start]
        while todo:
            for nxt in edges[todo.pop()] - seen:
                seen.add(nxt)
                todo.append(nxt)
        assert State.IDLE in seen, start
