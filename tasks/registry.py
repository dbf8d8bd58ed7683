"""The task registry: named jobs with typed parameters, run inside the runtime.

A task is a :class:`TaskSpec`: a name, one sentence for ``GET /tasks``, a pydantic model
of its parameters (``extra="forbid"``; its JSON schema is what ``GET /tasks`` shows), the
coroutine that runs it on a :class:`~cell.runtime.coordinator.CellRuntime`, and an optional
submission-time check (an unknown target, no calibration) that raises a ``CellError``
before anything moves.

The built-in tasks live in :mod:`tasks.library`, one module each with a ``SPEC``;
:data:`TASKS` holds them. Users' own sequences (:mod:`tasks.sequence`) become TaskSpecs
too; :func:`start_task` runs any spec as a job (event ``RUN_TASK``), its progress
``{"step": <name>, **details}``, each progress call a ``job`` event.

Errors::

    CellError
     ├── TaskUnknown       TASK_UNKNOWN      no task of that name
     └── TaskParamsInvalid VALIDATION_ERROR  a parameter is missing, unknown or of the wrong
                                             type; the message names it
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Awaitable, Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import pydantic

from cell.core.errors import CellError, TaskUnknown
from cell.runtime.coordinator import CellRuntime
from cell.runtime.store import JobRecord

__all__ = [
    "TASKS",
    "ProgressFn",
    "TaskParamsInvalid",
    "TaskSpec",
    "library_tasks",
    "lookup",
    "parse_params",
    "start_task",
]

ProgressFn = Callable[..., None]
"""``progress(step: str, **details)``: names the step a task works on now (JSON details)."""


class TaskParamsInvalid(CellError):
    """A task's parameters do not fit its schema; the message names the parameter."""

    code = "VALIDATION_ERROR"


@dataclass(frozen=True)
class TaskSpec:
    """A named task.

    Attributes:
        name: the name jobs give (``POST /jobs {"task": name}``), e.g. ``"dice_tower"``.
        summary: one sentence for ``GET /tasks``.
        params: the parameters' model (``extra="forbid"``).
        run: ``run(runtime, params, progress)``, the job's body; returns the result model,
            stored as JSON.
        check: ``check(runtime, params)`` at submission, before any motion; raises a
            ``CellError`` (``TargetUnknown``, ``NotCalibrated``, ...). Not a
            ``ConfigError``: the API reports that as the server's misconfiguration.
        source: ``"builtin"`` (tasks/library), or the path of a user's sequence file.
    """

    name: str
    summary: str
    params: type[pydantic.BaseModel]
    run: Callable[[CellRuntime, Any, ProgressFn], Awaitable[pydantic.BaseModel]]
    check: Callable[[CellRuntime, Any], None] | None = None
    source: str = "builtin"

    def schema(self) -> dict[str, Any]:
        """The parameters' JSON schema."""
        return self.params.model_json_schema()


def library_tasks(package: str = "tasks.library") -> dict[str, TaskSpec]:
    """Every ``SPEC`` of the modules in ``package``, by name.

    Raises:
        CellError: a module's ``SPEC`` is no TaskSpec, or two modules share a name.
    """
    pkg = importlib.import_module(package)
    found: dict[str, TaskSpec] = {}
    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{package}.{info.name}")
        spec = getattr(module, "SPEC", None)
        if spec is None:
            continue  # a helper module of the library
        if not isinstance(spec, TaskSpec):
            raise CellError(f"{module.__name__}.SPEC is a {type(spec).__name__}, not a TaskSpec")
        if spec.name in found:
            raise CellError(f"two built-in tasks are named {spec.name!r}")
        found[spec.name] = spec
    return found


TASKS: dict[str, TaskSpec] = library_tasks()
"""The built-in tasks of :mod:`tasks.library`, by name."""


def lookup(name: str, tasks: Mapping[str, TaskSpec] | None = None) -> TaskSpec:
    """The task ``name`` of ``tasks`` (the built-in ones by default).

    Raises:
        TaskUnknown: naming the known tasks.
    """
    known = TASKS if tasks is None else tasks
    spec = known.get(name)
    if spec is None:
        names = ", ".join(sorted(known)) or "none"
        raise TaskUnknown(
            f"there is no task named {name!r}; known tasks: {names}",
            task=name,
            known=sorted(known),
        )
    return spec


def _where(loc: Iterable[int | str]) -> str:
    return ".".join(str(p) for p in loc)


def parse_params(spec: TaskSpec, params: Mapping[str, Any] | None) -> pydantic.BaseModel:
    """``params`` validated against the task's model.

    Raises:
        TaskParamsInvalid: naming the task and the first bad parameter, with every problem
            in ``details.problems``.
    """
    try:
        return spec.params.model_validate(dict(params or {}))
    except pydantic.ValidationError as exc:
        problems = [
            {"param": _where(e["loc"]), "reason": e["msg"], "type": e["type"]} for e in exc.errors()
        ]
        first = problems[0]
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise TaskParamsInvalid(
            f"task {spec.name!r}: parameter {first['param'] or '(params)'!r}: "
            f"{first['reason']}{more}",
            task=spec.name,
            param=first["param"],
            problems=problems,
        ) from None


def start_task(
    runtime: CellRuntime,
    name: str,
    params: Mapping[str, Any] | None = None,
    tasks: Mapping[str, TaskSpec] | None = None,
) -> JobRecord:
    """Validate and check the task now, then run it as a job; returns the job.

    Raises (before any motion): ``TaskUnknown``, ``TaskParamsInvalid``, whatever the
    spec's ``check`` raises, and ``Busy``/``Halted`` from the runtime.
    """
    spec = lookup(name, tasks)
    model = parse_params(spec, params)
    if spec.check is not None:
        spec.check(runtime, model)
    request = {"task": spec.name, "params": model.model_dump(mode="json")}

    async def body(progress: ProgressFn) -> pydantic.BaseModel:
        return await spec.run(runtime, model, progress)

    return runtime.start_task(spec.name, request, body)
