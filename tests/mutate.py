"""Hypothesis strategies for bad input: a valid document with a few of its values, keys or
items swapped for others, so that the fuzz reaches deep into a loader's checks rather than
stopping at the first missing key."""

from __future__ import annotations

from typing import Any

from hypothesis import strategies as st

# Values of every YAML kind, the awkward ones included: NaN, infinities, huge integers,
# empty and odd strings, nested lists and maps.
scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.sampled_from(["", "sim", "abb", "0", "-1", "1e9", "nan", "~", "${x}", "../x"]),
)
values = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=6),
        st.dictionaries(st.text(max_size=8), inner, max_size=4),
    ),
    max_leaves=12,
)


def _paths(doc: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _paths(v, (*prefix, i))
    return out


def _apply(doc: Any, path: tuple[Any, ...], op: str, new: Any, key: Any) -> Any:
    if not path:
        if op == "add" and isinstance(doc, dict):
            return {**doc, key: new}
        if op == "add" and isinstance(doc, list):
            return [*doc, new]
        return new
    head, *rest = path
    if isinstance(doc, dict):
        out = dict(doc)
        if op == "drop" and not rest:
            out.pop(head, None)
        else:
            out[head] = _apply(doc[head], tuple(rest), op, new, key)
        return out
    out_list = list(doc)
    if op == "drop" and not rest:
        del out_list[head]
    else:
        out_list[head] = _apply(doc[head], tuple(rest), op, new, key)
    return out_list


@st.composite
def mutated(draw: st.DrawFn, doc: Any, max_changes: int = 3) -> Any:
    """``doc`` with 1 to ``max_changes`` changes: a value replaced, a key or item dropped,
    or one added (a known key with a wrong value as often as an unknown key)."""
    n = draw(st.integers(1, max_changes))
    for _ in range(n):
        path = draw(st.sampled_from(_paths(doc)))
        op = draw(st.sampled_from(["replace", "replace", "drop", "add"]))
        if op == "drop" and not path:
            op = "replace"
        key = draw(st.one_of(st.text(max_size=8), st.sampled_from(sorted(_keys(doc)) or ["x"])))
        doc = _apply(doc, path, op, draw(values), key)
    return doc


def _keys(doc: Any) -> set[str]:
    out: set[str] = set()
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.add(str(k))
            out |= _keys(v)
    elif isinstance(doc, list):
        for v in doc:
            out |= _keys(v)
    return out
