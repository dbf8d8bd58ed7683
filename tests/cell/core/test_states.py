"""The state machine table."""

from __future__ import annotations

import pytest

from cell.core.states import TRANSITIONS, Event, State, StateMachine, TransitionError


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


def test_every_state_can_halt_and_every_fault_can_reset() -> None:
    for state in State:
        assert any(ev is Event.HALT and state in srcs for ev, srcs, _ in TRANSITIONS)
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
