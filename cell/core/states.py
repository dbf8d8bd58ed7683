"""The cell's state machine, as data: the states and every allowed transition in one table.

::

    idle ──calibrate──▶ calibrating ──done──▶ idle
    idle ──move───────▶ moving      ──done──▶ idle
    idle ──run_task───▶ running_task──done──▶ idle   (move, calibrate, teach, grip inside it
                                                      keep running_task)
    idle ──jog────────▶ jogging     ──done──▶ idle
    idle ──teach──────▶ teaching    ──done──▶ idle
    idle ──grip───────▶ gripping    ──done──▶ idle
    any  ──halt───────▶ halted      ──reset─▶ idle
    any  ──fault──────▶ fault       ──reset─▶ idle
    any  ──link_lost──▶ link_lost   ──reset─▶ idle   (once the driver has reconnected)
    any  ──motors_off─▶ motors_off  ──reset─▶ idle   (once the controller's drives are on)
    any  ──estop──────▶ estop       ──reset─▶ idle   (once the controller's e-stop is released)
    any  ──recovery_needed─▶ recovery_needed ──recover─▶ idle   (jog allowed inside it)

Precedence, strongest first: ``estop`` > ``motors_off`` > ``halted`` > ``link_lost`` >
``fault``. A weaker event in a stronger state is refused (``allowed`` is False) and the
state stays: an e-stopped controller has its drives off too, so ``motors_off`` while
``estop`` is no news; a halt, a fault or a link loss while the controller is e-stopped or
its motors are off would hide the state that reset must check. ``estop`` is left only by
``reset``, and the runtime applies that reset only once the controller reports the e-stop
released (``motors_off``: the drives on; ``link_lost``: the link up).

Part recovery is the one thing the machine remembers across states: ``recovery_needed``
(a job was interrupted, or the cell halted while holding a part) latches
``recovery_pending``, which only ``recover`` clears. In a state that dominates it (estop,
motors_off, halted, link_lost, fault) the event leaves the state as it is and sets the
latch; while the latch is set, ``reset`` leads to ``recovery_needed`` instead of ``idle``.
So an e-stop during a part recovery can never reset the cell into ``idle``.

Manual mode (the pendant's key switch) is a flag of the controller, not a state: see
:class:`cell.core.types.ControllerStatus` and :func:`controller_event`.

Each state has a number for PLCs (``State.code``, :data:`STATE_CODES`). The numbers are
part of the interface: once given, a number never changes and is never reused. 0 is no
state (a register a PLC reads before the cell publishes one).

======================  ====
state                   code
======================  ====
``idle``                1
``calibrating``         2
``moving``              3
``jogging``             4
``running_task``        5
``teaching``            6
``gripping``            7
``halted``              10
``fault``               11
``link_lost``           12
``estop``               13
``motors_off``          14
``recovery_needed``     15
======================  ====

DESIGN.md calls a job's state ``running``; here its value stays ``running_task``, the name
the API, the store and clients already use.

The runtime (one scheduler) applies events; this module only says what is allowed and
records each transition with its reason.
"""

from __future__ import annotations

import enum
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Final

from cell.core.types import ControllerStatus


class State(enum.StrEnum):
    """Where the cell stands."""

    IDLE = "idle"
    CALIBRATING = "calibrating"
    MOVING = "moving"
    RUNNING_TASK = "running_task"
    JOGGING = "jogging"
    TEACHING = "teaching"
    GRIPPING = "gripping"
    HALTED = "halted"
    FAULT = "fault"
    LINK_LOST = "link_lost"
    ESTOP = "estop"
    MOTORS_OFF = "motors_off"
    RECOVERY_NEEDED = "recovery_needed"

    @property
    def code(self) -> int:
        """The state's stable number for PLCs (see the module's table)."""
        return STATE_CODES[self]


#: The PLC numbers. Append only: a given number never changes and is never reused.
STATE_CODES: Final[Mapping[State, int]] = MappingProxyType(
    {
        State.IDLE: 1,
        State.CALIBRATING: 2,
        State.MOVING: 3,
        State.JOGGING: 4,
        State.RUNNING_TASK: 5,
        State.TEACHING: 6,
        State.GRIPPING: 7,
        State.HALTED: 10,
        State.FAULT: 11,
        State.LINK_LOST: 12,
        State.ESTOP: 13,
        State.MOTORS_OFF: 14,
        State.RECOVERY_NEEDED: 15,
    }
)


def state_from_code(code: int) -> State:
    """The state whose PLC number is ``code``; raises ``ValueError`` for any other."""
    for state, c in STATE_CODES.items():
        if c == code:
            return state
    raise ValueError(f"no cell state has the number {code}")


class Event(enum.StrEnum):
    """What can happen to the cell."""

    CALIBRATE = "calibrate"
    MOVE = "move"
    RUN_TASK = "run_task"
    JOG = "jog"
    TEACH = "teach"
    GRIP = "grip"
    DONE = "done"
    HALT = "halt"
    FAULT = "fault"
    LINK_LOST = "link_lost"
    ESTOP = "estop"
    MOTORS_OFF = "motors_off"
    RECOVERY_NEEDED = "recovery_needed"
    RECOVER = "recover"
    RESET = "reset"


#: States of normal work: each holds the motion lock for one piece of work.
BUSY_STATES: Final = (
    State.CALIBRATING,
    State.MOVING,
    State.RUNNING_TASK,
    State.JOGGING,
    State.TEACHING,
    State.GRIPPING,
)
#: States the cell leaves only on an operator's reset (or recover), strongest first.
STOPPED_STATES: Final = (
    State.ESTOP,
    State.MOTORS_OFF,
    State.HALTED,
    State.LINK_LOST,
    State.FAULT,
    State.RECOVERY_NEEDED,
)
_ANY = tuple(State)


def _but(*states: State) -> tuple[State, ...]:
    return tuple(s for s in _ANY if s not in states)


# (event, from-states, to-state). The one place the transitions are listed.
TRANSITIONS: tuple[tuple[Event, tuple[State, ...], State], ...] = (
    (Event.CALIBRATE, (State.IDLE,), State.CALIBRATING),
    (Event.MOVE, (State.IDLE,), State.MOVING),
    (Event.RUN_TASK, (State.IDLE,), State.RUNNING_TASK),
    (Event.JOG, (State.IDLE,), State.JOGGING),
    (Event.TEACH, (State.IDLE,), State.TEACHING),
    (Event.GRIP, (State.IDLE,), State.GRIPPING),
    # A task runs moves, calibrations, teaching and grips inside itself: it stays running_task.
    (Event.MOVE, (State.RUNNING_TASK,), State.RUNNING_TASK),
    (Event.CALIBRATE, (State.RUNNING_TASK,), State.RUNNING_TASK),
    (Event.TEACH, (State.RUNNING_TASK,), State.RUNNING_TASK),
    (Event.GRIP, (State.RUNNING_TASK,), State.RUNNING_TASK),
    # Part recovery: the operator jogs (at reduced speed) without leaving recovery_needed.
    (Event.JOG, (State.RECOVERY_NEEDED,), State.RECOVERY_NEEDED),
    (Event.DONE, BUSY_STATES, State.IDLE),
    (Event.HALT, _but(State.ESTOP, State.MOTORS_OFF), State.HALTED),
    (Event.FAULT, _but(State.HALTED, State.LINK_LOST, State.ESTOP, State.MOTORS_OFF), State.FAULT),
    # The robot's link dropped (a network driver): nothing moves until it is back and the
    # operator resets. A halt still latches over it; a later fault does not hide it.
    (Event.LINK_LOST, _but(State.HALTED, State.ESTOP, State.MOTORS_OFF), State.LINK_LOST),
    # The controller's own stops: they dominate everything the cell decides.
    (Event.ESTOP, _but(State.ESTOP), State.ESTOP),
    (Event.MOTORS_OFF, _but(State.ESTOP, State.MOTORS_OFF), State.MOTORS_OFF),
    (Event.RECOVERY_NEEDED, (State.IDLE, *BUSY_STATES), State.RECOVERY_NEEDED),
    # In a dominating state the need is latched (StateMachine.recovery_pending) and the
    # state stays; reset then leads to recovery_needed.
    *((Event.RECOVERY_NEEDED, (s,), s) for s in STOPPED_STATES),
    (Event.RECOVER, (State.RECOVERY_NEEDED,), State.IDLE),
    (
        Event.RESET,
        (State.HALTED, State.FAULT, State.LINK_LOST, State.ESTOP, State.MOTORS_OFF, State.IDLE),
        State.IDLE,
    ),
)

_TABLE: dict[tuple[Event, State], State] = {
    (ev, src): dst for ev, srcs, dst in TRANSITIONS for src in srcs
}
assert len(_TABLE) == sum(len(srcs) for _, srcs, _ in TRANSITIONS), "a transition is listed twice"


def ready_for_job(state: State) -> bool:
    """Whether the cell may start a new job in ``state``: only ``idle``."""
    return state is State.IDLE


def health_ready(state: State) -> bool:
    """Whether ``/health`` reports ready in ``state``: ``idle`` and the states of normal
    work; every state that needs an operator (halted, fault, link_lost, estop,
    motors_off, recovery_needed) is not ready."""
    return state is State.IDLE or state in BUSY_STATES


def controller_event(status: ControllerStatus) -> Event | None:
    """The event the controller's own state calls for: ``ESTOP`` while it reports an
    emergency stop, else ``MOTORS_OFF`` while its drives are off, else None.

    Unknown flags (None) call for nothing: a driver that cannot tell never stops the cell
    on a guess (its link supervision does). Manual mode and a controller error are not
    states: the runtime reads ``status.manual`` and ``status.in_error`` itself.
    """
    if status.e_stopped:
        return Event.ESTOP
    if status.motors_on is False:
        return Event.MOTORS_OFF
    return None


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
    """Holds the current state and applies events through ``TRANSITIONS``.

    Attributes:
        state: the current state.
        recovery_pending: a part recovery is owed (set by ``RECOVERY_NEEDED``, cleared by
            ``RECOVER`` only); while set, ``RESET`` leads to ``recovery_needed``.
        history: the last 200 transitions, oldest first.
    """

    def __init__(
        self,
        on_transition: Callable[[Transition], None] | None = None,
        initial: State = State.IDLE,
    ) -> None:
        self.state = initial
        self.recovery_pending = initial is State.RECOVERY_NEEDED
        self.history: list[Transition] = []
        self._on_transition = on_transition

    def allowed(self, event: Event) -> bool:
        """Whether ``event`` is allowed now."""
        return (event, self.state) in _TABLE

    def target(self, event: Event) -> State | None:
        """The state ``event`` would lead to now, or None when it is not allowed."""
        dst = _TABLE.get((event, self.state))
        if dst is State.IDLE and event is Event.RESET and self.recovery_pending:
            return State.RECOVERY_NEEDED
        return dst

    def apply(self, event: Event, reason: str) -> Transition:
        """Apply ``event``; raises ``TransitionError`` when the state does not allow it."""
        target = self.target(event)
        if target is None:
            raise TransitionError(self.state, event)
        if event is Event.RECOVERY_NEEDED:
            self.recovery_pending = True
        elif event is Event.RECOVER:
            self.recovery_pending = False
        tr = Transition(self.state, target, event, reason, time.time())
        self.state = target
        self.history.append(tr)
        del self.history[:-200]
        if self._on_transition is not None:
            self._on_transition(tr)
        return tr
