"""The simulator's modules: imports that run one way, and a driver that uses the public API.

Read from the source with :mod:`ast`, lazy imports inside functions included, so a
circle hidden in a function body (the old ``driver.py`` <-> ``cell.py``) fails here.
"""

from __future__ import annotations

import ast
from pathlib import Path

SIM = Path(__file__).resolve().parents[2] / "drivers" / "sim"
MODULES = {path.stem for path in SIM.glob("*.py")} - {"__init__"}


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _sim_imports(path: Path) -> set[str]:
    """The drivers.sim modules ``path`` imports at run time (not under TYPE_CHECKING)."""
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.ImportFrom) and node.module is not None:
            if node.module == "drivers.sim":
                # ``from drivers.sim import model`` imports the submodule; any other name
                # comes from the package, which imports everything
                for alias in node.names:
                    found.add(alias.name if alias.name in MODULES else "__init__")
            elif node.module.startswith("drivers.sim."):
                found.add(node.module.split(".")[2])
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("drivers.sim."):
                    found.add(alias.name.split(".")[2])
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text(encoding="utf-8")))
    return found


def test_the_simulator_modules_import_each_other_without_a_circle() -> None:
    graph = {name: _sim_imports(SIM / f"{name}.py") for name in MODULES}
    assert "cell" not in graph, "drivers/sim/cell.py is now drivers/sim/world.py"
    for name, deps in graph.items():
        assert "__init__" not in deps, f"{name} imports the drivers.sim package"
    done: set[str] = set()

    def walk(name: str, path: list[str]) -> None:
        if name in path:
            raise AssertionError("import circle: " + " -> ".join([*path, name]))
        if name in done:
            return
        for dep in sorted(graph.get(name, set())):
            walk(dep, [*path, name])
        done.add(name)

    for name in sorted(graph):
        walk(name, [])
    # the constants both sides need live below them
    assert graph["timing"] == set()
    assert "timing" in graph["driver"] and "timing" in graph["world"]


def test_the_drivers_use_only_the_worlds_public_interface() -> None:
    tree = ast.parse((SIM / "driver.py").read_text(encoding="utf-8"))
    private = []
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Attribute) and node.attr.startswith("_")):
            continue
        owner = node.value
        # ``self._cell._x`` or ``cell._x``: a private member of the world
        if (isinstance(owner, ast.Attribute) and owner.attr == "_cell") or (
            isinstance(owner, ast.Name) and owner.id == "cell"
        ):
            private.append(f"line {node.lineno}: .{node.attr}")
    assert not private, private
