"""The import graph runs one way: core <- vision <- runtime <- {tasks, api} <- tools.

Every ``import`` in the project's packages, lazy ones inside functions included, is read
with :mod:`ast` and checked against the layer rules below. Drivers see only the core's
types and errors; nothing imports ``tools``; the core and vision do no I/O.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cell", "drivers", "api", "tasks", "tools")

# Which project modules each layer may import (prefix match on dotted names; a ``*``
# stands for any one name).
ALLOWED: dict[str, tuple[str, ...]] = {
    "cell": (),
    "cell.core": ("cell.core",),
    "cell.vision": ("cell.core", "cell.vision"),
    # The config validates each driver's own keys with that driver's config model, which
    # is plain pydantic: drivers.<kind>.config imports neither pybullet nor a socket.
    # (Importing drivers.sim.config runs drivers/sim/__init__.py, which loads pybullet
    # only on first use of SimCell; tests/cell/test_config.py checks that.)
    # drivers.abb holds two drivers, so the EGM backend's model is drivers.abb.egm_config.
    "cell.config": (
        "cell.core",
        "cell.vision",
        "cell.config",
        "drivers.*.config",
        "drivers.abb.egm_config",
    ),
    "cell.runtime": ("cell", "drivers.base", "drivers.*.config", "drivers.abb.egm_config"),
    "cell.runtime.build": ("cell", "drivers"),
    "drivers": ("cell.core", "drivers"),
    # The ABB driver sees the core, the driver interface and itself; and the arm's
    # parameter table (drivers.sim.model, pure numpy, no pybullet), which gives the
    # controller's default joint limits and the emulator's joint speed limits.
    "drivers.abb": ("cell.core", "drivers.base", "drivers.abb", "drivers.sim.model"),
    "tasks": ("cell", "drivers.base", "tasks"),
    "api": ("cell", "tasks", "api"),
    "tools": PACKAGES,
}

# Modules the pure layers must never import: I/O, concurrency and the web framework.
IMPURE = (
    "asyncio",
    "threading",
    "socket",
    "sqlite3",
    "fastapi",
    "uvicorn",
    "pybullet",
    "multiprocessing",
    "subprocess",
    "rerun",
    "httpx",
)


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, module: str) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found: list[tuple[int, str]] = []
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base[: len(base) - node.level + (1 if is_pkg else 0)]
                name = ".".join([*base, node.module] if node.module else base)
            else:
                name = node.module or ""
            found.append((node.lineno, name))
            # ``from cell.core import lie`` imports cell.core.lie
            found.extend((node.lineno, f"{name}.{a.name}") for a in node.names)
    return found


def _layer(module: str) -> str:
    best = ""
    for layer in ALLOWED:
        if (module == layer or module.startswith(layer + ".")) and len(layer) > len(best):
            best = layer
    return best


def _sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def _allows(allowed: str, name: str) -> bool:
    """Whether ``name`` is ``allowed`` or inside it; ``*`` in ``allowed`` is any one name."""
    want, parts = allowed.split("."), name.split(".")
    return len(parts) >= len(want) and all(w in ("*", p) for w, p in zip(want, parts, strict=False))


def _is_project(name: str) -> bool:
    return name.split(".")[0] in PACKAGES


def _exists(name: str) -> bool:
    path = ROOT.joinpath(*name.split("."))
    return path.with_suffix(".py").exists() or (path / "__init__.py").exists()


@pytest.mark.parametrize("path", _sources(), ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_follow_the_layers(path: Path) -> None:
    module = _module_name(path)
    layer = _layer(module)
    assert layer, f"{module} belongs to no layer; add it to ALLOWED"
    allowed = ALLOWED[layer]
    bad = []
    for line, name in _imports(path, module):
        if not _is_project(name) or not _exists(name):
            continue  # third-party, or ``from pkg import name`` naming a class
        if not any(_allows(a, name) for a in allowed):
            bad.append(f"line {line}: {name}")
    assert not bad, f"{module} ({layer}) imports outside its layer: {bad}"


@pytest.mark.parametrize(
    "path",
    [p for p in _sources() if _layer(_module_name(p)) in ("cell.core", "cell.vision")],
    ids=lambda p: str(p.relative_to(ROOT)),
)
def test_pure_layers_do_no_io(path: Path) -> None:
    module = _module_name(path)
    bad = [
        f"line {line}: {name}"
        for line, name in _imports(path, module)
        if name.split(".")[0] in IMPURE
    ]
    assert not bad, f"{module} is pure maths or image processing but imports {bad}"


def test_the_rule_catches_a_violation(tmp_path: Path) -> None:
    """The checker itself: an upward import from the core is found."""
    src = tmp_path / "x.py"
    src.write_text("import asyncio\nfrom cell.runtime import coordinator\n", encoding="utf-8")
    names = [n for _, n in _imports(src, "cell.core.x")]
    assert "cell.runtime.coordinator" in names
    assert "asyncio" in names
    assert _layer("cell.core.x") == "cell.core"
    assert not any(_allows(a, "cell.runtime.coordinator") for a in ALLOWED["cell.core"])
    # a wildcard stands for one name, and a driver's config module is not its driver
    assert _allows("drivers.*.config", "drivers.sim.config")
    assert not _allows("drivers.*.config", "drivers.sim.world")
    assert not _allows("drivers.*.config", "drivers.sim")
    assert not any(_allows(a, "drivers.sim") for a in ALLOWED["cell.config"])


def test_only_the_ground_truth_and_the_tools_reach_the_operators_stand_in() -> None:
    """``grasp_joints_deg`` (drivers.sim.standin) is for demos and checks: the controller,
    the tasks and the API never compute it; the API only passes the truth on."""
    users = {
        _module_name(path)
        for path in _sources()
        for _, name in _imports(path, _module_name(path))
        if _allows("drivers.sim.standin", name)
    }
    assert users == {"drivers.sim.truth"} | {u for u in users if u.startswith("tools")}
