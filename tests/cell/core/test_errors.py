"""The one error tree: every servo fault is a MoveFault with its stable API code."""

from __future__ import annotations

import inspect

import pytest

import cell.core.errors as errors
from api.errors import ERROR_CODES, status_for
from cell.core.errors import (
    CellError,
    Diverged,
    MarkerNotVisible,
    MoveFault,
    MoveTimeout,
    Overrun,
    StaleMeasurement,
)


@pytest.mark.parametrize(
    ("cls", "code"),
    [
        (MoveFault, "FAULT"),
        (StaleMeasurement, "MARKER_NOT_VISIBLE"),
        (Diverged, "DIVERGED"),
        (Overrun, "OVERRUN"),
        (MoveTimeout, "MOVE_TIMEOUT"),
    ],
)
def test_each_servo_fault_has_its_stable_code_and_status(cls: type[CellError], code: str) -> None:
    err = cls("the robot is holding", residual_px=0.1)
    assert isinstance(err, MoveFault) and isinstance(err, CellError)
    assert err.code == code
    assert err.details == {"residual_px": 0.1}
    # a state of the cell, never of the request: 409, from the table (not its fallback)
    assert code in ERROR_CODES
    assert status_for(code) == 409


def test_a_stale_measurement_is_also_a_lost_marker() -> None:
    assert issubclass(StaleMeasurement, MarkerNotVisible)
    with pytest.raises(MarkerNotVisible):
        raise StaleMeasurement("the marker is lost in camera(s) right", cameras=["right"])


def test_the_tree_in_the_docstring_names_every_error() -> None:
    doc = errors.__doc__ or ""
    names = [
        name
        for name, cls in inspect.getmembers(errors, inspect.isclass)
        if issubclass(cls, CellError) and cls.__module__ == errors.__name__
    ]
    assert {"MoveFault", "Diverged", "Overrun", "MoveTimeout", "StaleMeasurement"} <= set(names)
    for name in names:
        if name != "CellError":
            assert name in doc, f"{name} is missing from the tree in cell.core.errors"
