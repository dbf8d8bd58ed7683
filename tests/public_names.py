"""Lock a module's public names, so that a test of them can fail for more than a typo."""

from __future__ import annotations

import inspect
from types import ModuleType


def assert_public_names(module: ModuleType, expected: set[str]) -> None:
    """Assert that ``module`` exposes exactly ``expected``, and means it.

    - ``__all__`` is exactly ``expected`` (a name added or dropped is a decision, made here);
    - ``from module import *`` binds exactly those names, each resolving to an object;
    - every public class and function of ``__all__`` has a docstring;
    - no public class or function defined in the module is left out of ``__all__``.
    """
    assert len(module.__all__) == len(set(module.__all__)), "a name is listed twice"
    assert set(module.__all__) == expected, (
        f"added: {sorted(set(module.__all__) - expected)}, "
        f"dropped: {sorted(expected - set(module.__all__))}"
    )
    star: dict[str, object] = {}
    exec(f"from {module.__name__} import *", star)
    star.pop("__builtins__", None)
    assert set(star) == expected
    undocumented = [
        name
        for name in expected
        if (inspect.isclass(star[name]) or inspect.isfunction(star[name]))
        and not (inspect.getdoc(star[name]) or "").strip()
    ]
    assert not undocumented, f"public names without a docstring: {undocumented}"
    escaped = [
        name
        for name, obj in vars(module).items()
        if not name.startswith("_")
        and (inspect.isclass(obj) or inspect.isfunction(obj))
        and getattr(obj, "__module__", None) == module.__name__
        and name not in expected
    ]
    assert not escaped, f"public but not in __all__ (prefix with _ or list them): {escaped}"
