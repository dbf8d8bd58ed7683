"""The one conversion of the cell's values to plain JSON data.

Used wherever a value leaves the process: the store's job results, the API's bodies, the
event stream. Dataclasses become dicts of their fields, pydantic models their dumps, numpy
arrays and scalars become lists and numbers, NaN and infinities become null (JSON has
neither), and any other object becomes its text.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any


def jsonable(x: Any) -> Any:
    """``x`` as plain JSON data (dict, list, str, int, float, bool, None)."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if hasattr(x, "model_dump") and callable(x.model_dump) and not isinstance(x, type):
        return jsonable(x.model_dump())  # a pydantic model (a task's result)
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if hasattr(x, "tolist") and callable(x.tolist):  # numpy arrays and scalars
        return jsonable(x.tolist())
    if isinstance(x, bool) or x is None or isinstance(x, int | str):
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    return str(x)
