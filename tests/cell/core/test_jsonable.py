"""The one JSON conversion: dataclasses, numpy values, non-finite floats."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from cell.core.jsonable import jsonable


@dataclass(frozen=True)
class _Inner:
    a: np.ndarray
    b: float


@dataclass(frozen=True)
class _Outer:
    inner: _Inner
    items: list[_Inner]
    name: str | None


def test_dataclasses_and_numpy_become_plain_json() -> None:
    x = _Outer(_Inner(np.arange(3.0), np.float64(1.5)), [_Inner(np.eye(2), math.inf)], None)
    out = jsonable(x)
    assert out == {
        "inner": {"a": [0.0, 1.0, 2.0], "b": 1.5},
        "items": [{"a": [[1.0, 0.0], [0.0, 1.0]], "b": None}],
        "name": None,
    }
    assert json.loads(json.dumps(out, allow_nan=False)) == out


@given(
    st.recursive(
        st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
        lambda kids: (
            st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=4), kids, max_size=4)
        ),
        max_leaves=20,
    )
)
def test_any_nesting_is_strict_json(x: object) -> None:
    out = jsonable(x)
    text = json.dumps(out, allow_nan=False)  # raises on NaN or infinity
    assert json.loads(text) == out
