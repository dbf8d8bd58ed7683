"""The wheel, installed without the dev extras, runs every console command (defect #11.11).

``pip install .`` (the Dockerfile's install) must give a working ``cell``: everything a
command imports is a runtime dependency. The test builds the wheel from a copy of the
sources, installs it into an empty venv (no pip, no site-packages of this one), and gives
that venv exactly the distributions the wheel's ``Requires-Dist`` names, transitively,
without extras: each one's files (its RECORD) are linked from this environment, where the
pinned versions are installed already. So it runs offline and in seconds, and a module
that a command imports but the wheel does not declare is missing there, as it would be in
the image. ``--system-site-packages`` would hide exactly that, so it is not used.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cell", "drivers", "api", "tasks", "tools")
# pip, offline, the project alone (its dependencies are linked in below)
_PIP = (sys.executable, "-m", "pip", "--quiet", "--no-input")
_OFFLINE = ("--no-deps", "--no-index")


def _build_wheel(tmp: Path) -> Path:
    """Build the project's wheel from a copy of its sources (the tree stays clean)."""
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    dist = tmp / "dist"
    subprocess.run(
        [*_PIP, "wheel", *_OFFLINE, "--no-build-isolation", "-w", str(dist), str(src)],
        check=True,
        timeout=180,
    )
    (wheel,) = dist.glob("cell_controller-*.whl")
    return wheel


def _requirements(wheel: Path) -> list[Requirement]:
    """The wheel's own ``Requires-Dist`` (what ``pip install`` would install)."""
    with zipfile.ZipFile(wheel) as zf:
        name = next(n for n in zf.namelist() if n.endswith(".dist-info/METADATA"))
        meta = zf.read(name).decode("utf-8")
    return [
        Requirement(line.split(":", 1)[1].strip())
        for line in meta.splitlines()
        if line.startswith("Requires-Dist:")
    ]


def _closure(reqs: list[Requirement]) -> dict[str, metadata.Distribution]:
    """Every distribution the requirements need, transitively, without any extra."""
    found: dict[str, metadata.Distribution] = {}
    todo = [r for r in reqs if r.marker is None or r.marker.evaluate({"extra": ""})]
    while todo:
        req = todo.pop()
        key = canonicalize_name(req.name)
        if key in found:
            continue
        dist = metadata.distribution(req.name)  # missing here: the pins are broken
        found[key] = dist
        for line in dist.requires or []:
            sub = Requirement(line)
            if sub.marker is None or sub.marker.evaluate({"extra": ""}):
                todo.append(sub)
    return found


def _link(dist: metadata.Distribution, site: Path) -> None:
    """Make ``dist`` importable in ``site`` by linking each file of its RECORD."""
    base = Path(str(dist.locate_file("")))
    files = dist.files
    assert files is not None, f"{dist.metadata['Name']} has no RECORD"
    for f in files:
        rel = Path(str(f))
        if rel.parts[0] == ".." or "__pycache__" in rel.parts:
            continue  # console scripts outside site-packages; byte code is rebuilt
        target = site / rel
        if target.exists():
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        target.symlink_to(base / rel)


_IMPORT_ALL = """
import importlib, pkgutil, sys
import cell, drivers, api, tasks, tools
names = []
for pkg in (cell, drivers, api, tasks, tools):
    names.append(pkg.__name__)
    names += [m.name for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + ".")]
for name in names:
    importlib.import_module(name)
assert all(not m.startswith("tests") for m in sys.modules)
print(len(names), cell.__file__)
"""


def test_the_wheel_without_dev_extras_runs_every_command(tmp_path: Path) -> None:
    wheel = _build_wheel(tmp_path)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run(
        [*_PIP, "--python", str(python), "install", *_OFFLINE, str(wheel)],
        check=True,
        timeout=120,
    )
    (site,) = (venv / "lib").glob("python3.*/site-packages")
    deps = _closure(_requirements(wheel))
    assert {"httpx", "pydantic-settings", "pybullet"} <= set(deps)
    assert not {"pytest", "hypothesis", "mypy"} & set(deps)  # dev extras stay out
    for dist in deps.values():
        _link(dist, site)

    # -I and a neutral cwd: only the venv's site-packages, never this source tree
    env = {"PATH": f"{venv / 'bin'}:{os.environ.get('PATH', '')}", "HOME": str(tmp_path)}

    def run(*cmd: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env, check=False
        )

    cell = str(venv / "bin" / "cell")
    out = run(cell, "--help")
    assert out.returncode == 0, out.stderr
    for command in ("demo", "serve", "config", "calibrate", "bench", "sim"):
        assert command in out.stdout
    out = run(str(python), "-I", "-c", _IMPORT_ALL)
    assert out.returncode == 0, out.stderr
    count, where = out.stdout.split()[-2:]
    assert int(count) > 40 and Path(where).is_relative_to(site)
    # a command that reads a config through pydantic-settings, from the installed wheel
    out = run(cell, "config", "check", "--format", "json")
    assert out.returncode == 0, out.stderr
    assert '"driver": "sim"' in out.stdout
