"""The cell's state machine, as data: the states and every allowed transition in one table.

::

    idle ──calibrate──▶ calibrating ──done──▶ idle
    idle ──move───────▶ moving      ──done──▶ idle
    idle ──run_task───▶ running_task──done──▶ idle
    idle ──jog────────▶ jogging     ──done──▶ idle
    any  ──halt───────▶ halted      ──reset─▶ idle
    any  ──fault──────▶ fault       ──reset─▶ idle
    any  ──link_lost──▶ link_lost   ──reset─▶ idle   (once the driver has reconnected)

The runtime (one scheduler) applies events; this module only says what is allowed and
records each transition with its reason.
"""

from __future__ import annotations

import enum
import time
from collections.abc import Callable
from dataclasses import dataclass


class State(enum.StrEnum):
    """Where the cell stands."""

    IDLE = "idle"
    CALIBRATING = "calibrating"
    MOVING = "moving"
    RUNNING_TASK = "running_task"
    JOGGING = "jogging"
    HALTED = "halted"
    FAULT = "fault"
    LINK_LOST = "link_lost"


class Event(enum.StrEnum):
    """What can happen to the cell."""

    CALIBRATE = "calibrate"
    MOVE = "move"
    RUN_TASK = "run_task"
    JOG = "jog"
    DONE = "done"
    HALT = "halt"
    FAULT = "fault"
    LINK_LOST = "link_lost"
    RESET = "reset"


_BUSY = (State.CALIBRATING, State.MOVING, State.RUNNING_TASK, State.JOGGING)
_ANY = tuple(State)

# (event, from-states, to-state). The one place the transitions are listed.
TRANSITIONS: tuple[tuple[Event, tuple[State, ...], State], ...] = (
    (Event.CALIBRATE, (State.IDLE,), State.CALIBRATING),
    (Event.MOVE, (State.IDLE,), State.MOVING),
    (Event.RUN_TASK, (State.IDLE,), State.RUNNING_TASK),
    (Event.JOG, (State.IDLE,), State.JOGGING),
    # A task runs moves and calibrations inside itself: it stays running_task.
    (Event.MOVE, (State.RUNNING_TASK,), State.RUNNING_TASK),
    (Event.CALIBRATE, (State.RUNNING_TASK,), State.RUNNING_TASK),
    (Event.DONE, _BUSY, State.IDLE),
    (Event.HALT, _ANY, State.HALTED),
    (Event.FAULT, tuple(s for s in _ANY if s not in (State.HALTED, State.LINK_LOST)), State.FAULT),
    # The robot's link dropped (a network driver): nothing moves until it is back and the
    # operator resets. A halt still latches over it; a later fault does not hide it.
    (Event.LINK_LOST, tuple(s for s in _ANY if s is not State.HALTED), State.LINK_LOST),
    (Event.RESET, (State.HALTED, State.FAULT, State.LINK_LOST, State.IDLE), State.IDLE),
)

_TABLE: dict[tuple[Event, State], State] = {
    (ev, src): dst for ev, srcs, dst in TRANSITIONS for src in srcs
}


class TransitionError(RuntimeError):
    """An event that the current state does not allow."""

    def __init__(self, state: State, event: Event) -> None:
        super().__init__(f"cannot {event.value} while the cell is {state.value}")
        self.state = state
        self.event = event


@dataclass(frozen=True)
class Transition:
    """One recorded state change."""

    source: State
    target: State
    event: Event
    reason: str
    t: float


class StateMachine:
    """Holds the current state and applies events through ``TRANSITIONS``."""

    def __init__(self, on_transition: Callable[[Transition], None] | None = None) -> None:
        self.state = State.IDLE
        self.history: list[Transition] = []
        self._on_transition = on_transition

    def allowed(self, event: Event) -> bool:
        """Whether ``event`` is allowed now."""
        return (event, self.state) in _TABLE

    def apply(self, event: Event, reason: str) -> Transition:
        """Apply ``event``; raises ``TransitionError`` when the state does not allow it."""
        target = _TABLE.get((event, self.state))
        if target is None:
            raise TransitionError(self.state, event)
        tr = Transition(self.state, target, event, reason, time.time())
        self.state = target
        self.history.append(tr)
        del self.history[:-200]
        if self._on_transition is not None:
            self._on_transition(tr)
        return tr
