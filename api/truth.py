"""The simulator's truth as it stood at each job event: the per-move truth of the demos.

A tool that reads ``GET /sim/truth`` when it hears of a job's next step reads the world
some milliseconds to seconds later than the step's end (the event's trip, the request's),
while the arm already makes the next move. :class:`TruthLog` instead snapshots the truth
inside the event bus's publish (:meth:`~cell.runtime.events.EventBus.tap`), in the same
instant the job publishes its progress: a ``job`` event announcing step n is taken when
step n − 1 has ended, and the job's last event when its last step has. ``GET /sim/truth?
event=ID`` answers with that snapshot.

The truth stays outside the controller: the API layer holds the log, fed by the truth
provider of whoever built the simulated world; the runtime only publishes its events.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from typing import Any

from cell.core.jsonable import jsonable
from cell.runtime.events import CellEvent

#: Snapshots kept (one per ``job`` event): a tower job publishes a few dozen.
KEEP = 500


class TruthLog:
    """Truth snapshots by event id, taken as each ``job`` event is published.

    Args:
        truth: the simulated world's truth (plain data: metres, radians).
        keep: how many of the newest snapshots are kept.
    """

    def __init__(self, truth: Callable[[], Any], keep: int = KEEP) -> None:
        self._truth = truth
        self._snaps: collections.OrderedDict[int, dict[str, Any]] = collections.OrderedDict()
        self._keep = keep

    def on_event(self, ev: CellEvent) -> None:
        """The bus's tap: snapshot the truth for every ``job`` event."""
        if ev.type != "job":
            return
        self._snaps[ev.id] = jsonable(self._truth())
        while len(self._snaps) > self._keep:
            self._snaps.popitem(last=False)

    def at(self, event_id: int) -> dict[str, Any] | None:
        """The truth as it stood when event ``event_id`` was published, if kept."""
        snap = self._snaps.get(event_id)
        return None if snap is None else dict(snap)

    def oldest(self) -> int | None:
        """The id of the oldest event still kept, if any."""
        return next(iter(self._snaps), None)
