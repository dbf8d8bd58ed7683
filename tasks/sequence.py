"""Users' own sequences: a declarative YAML file of steps with parameters, run as a task.

::

    name: inspect_and_return            # the task's name (POST /jobs {"task": ...})
    summary: Show the part, wait, go back.
    params:                             # each with a type, and a default or not (required)
      above: {type: target, default: above_part}
      part:  {type: target}
      dwell_s: {type: number, default: 0.5}
    steps:                              # the steps of POST /jobs {"steps": [...]}
      - {step: move, target: "${above}", duration_s: 2.0}
      - {step: move, target: "${part}", via: [{target: "${above}", share: 0.4}]}
      - {step: wait, seconds: "${dwell_s}"}
      - {step: release}
      - {step: teach, name: "seen_${part}"}

A value that is exactly ``"${name}"`` becomes the parameter's typed value; ``${name}``
inside a longer string is replaced by its text. Parameter types: ``target`` (a taught
target's name, checked at submission), ``number``, ``integer``, ``boolean``, ``string``,
``joints`` (6 numbers, deg) and ``affine`` (6 numbers per camera).

The file is validated when it is loaded: its keys, each parameter's default against its
type, every reference against the declared parameters, and every step (the discriminated
union of :mod:`cell.runtime.steps`, unknown keys refused), with each reference standing for
a value of its type. At submission the actual values are substituted and the steps checked
again, with their targets, before anything moves. An error names the file, the step (index
and kind) and the field in one sentence.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import pydantic
import yaml
from pydantic import BaseModel, ConfigDict, Field

from cell.core.errors import ConfigError
from cell.core.jsonable import jsonable
from cell.core.schema import key_part
from cell.runtime.coordinator import CellRuntime
from cell.runtime.steps import (
    TARGET_NAME,
    Step,
    StepInterpreter,
    check_ready,
    parse_step,
)
from tasks.registry import TASKS, ProgressFn, TaskParamsInvalid, TaskSpec

__all__ = [
    "ParamDecl",
    "SequenceFile",
    "SequenceResult",
    "catalogue",
    "load_sequence",
    "load_sequences",
    "resolve",
    "sequence_task",
    "shown_steps",
]

ParamType = Literal["target", "number", "integer", "boolean", "string", "joints", "affine"]

_REF = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")
_WHOLE = re.compile(r"^\$\{([A-Za-z_][A-Za-z0-9_]*)\}$")

_Finite = Annotated[float, Field(allow_inf_nan=False)]
_TYPES: dict[str, Any] = {
    "target": Annotated[str, Field(pattern=TARGET_NAME)],
    "number": _Finite,
    "integer": int,
    "boolean": bool,
    "string": Annotated[str, Field(max_length=256)],
    "joints": Annotated[list[_Finite], Field(min_length=6, max_length=6)],
    "affine": Annotated[list[_Finite], Field(min_length=6, max_length=96)],
}
# What a reference stands for while the file is checked without values: a value of its
# type that every step field of that type accepts.
_PROBES: dict[str, Any] = {
    "target": "probe",
    "number": 0.5,
    "integer": 1,
    "boolean": True,
    "string": "probe",
    "joints": [0.0] * 6,
    "affine": [0.0] * 6,
}


class ParamDecl(BaseModel):
    """One declared parameter: its type, its default (none: required), one line about it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    type: ParamType
    default: Any = None
    description: str = ""


class SequenceFile(BaseModel):
    """A sequence file's top level; ``steps`` are checked one by one (:func:`resolve`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(pattern=r"^[A-Za-z][A-Za-z0-9_]{0,63}$")
    summary: str = Field("", max_length=200)
    params: dict[str, ParamDecl] = Field(default_factory=dict)
    steps: list[dict[str, Any]] = Field(min_length=1, max_length=64)


class SequenceResult(BaseModel):
    """Each step's result, in order (as ``{"steps": [...]}`` jobs report them)."""

    steps: list[dict[str, Any]]


def _params_model(seq: SequenceFile) -> type[BaseModel]:
    fields: dict[str, Any] = {}
    for name, decl in seq.params.items():
        tp = _TYPES[decl.type]
        desc = decl.description or f"a {decl.type}"
        if decl.default is None:
            fields[name] = (tp, Field(description=desc))
        else:
            fields[name] = (tp, Field(decl.default, description=desc))
    model: type[BaseModel] = pydantic.create_model(
        f"{seq.name}_params",
        __config__=ConfigDict(extra="forbid", strict=True),
        **fields,
    )
    return model


def _substitute(value: Any, values: Mapping[str, Any], where: Callable[[str], str]) -> Any:
    """``value`` with every ``${name}`` replaced from ``values``; raises ValueError naming
    the unknown parameter."""
    if isinstance(value, str):
        whole = _WHOLE.match(value)
        if whole is not None:
            return values[_known(whole.group(1), values, where)]
        return _REF.sub(lambda m: str(values[_known(m.group(1), values, where)]), value)
    if isinstance(value, list):
        return [_substitute(v, values, where) for v in value]
    if isinstance(value, dict):
        return {k: _substitute(v, values, where) for k, v in value.items()}
    return value


def _known(name: str, values: Mapping[str, Any], where: Callable[[str], str]) -> str:
    if name not in values:
        declared = ", ".join(sorted(values)) or "none"
        raise ValueError(
            where(f"refers to ${{{name}}}, which is no declared parameter (declared: {declared})")
        )
    return name


def resolve(seq: SequenceFile, values: Mapping[str, Any]) -> list[Step]:
    """The typed steps of ``seq`` with ``values`` substituted for its parameters.

    Raises:
        ConfigError: naming the step (1-based index and kind) and the field.
    """
    out: list[Step] = []
    for i, raw in enumerate(seq.steps, start=1):
        kind = raw.get("step")

        def where(msg: str, i: int = i, kind: Any = kind) -> str:
            return f"step {i} ({kind}): {msg}"

        try:
            data = _substitute(raw, values, where)
        except ValueError as exc:
            raise ConfigError(str(exc), step=i, kind=kind) from None
        out.append(parse_step(data, i))
    return out


def load_sequence(path: str | Path) -> tuple[SequenceFile, list[Step]]:
    """Read and check the sequence file ``path``; returns it and its steps with the
    defaults substituted (a parameter without one stands as a value of its type).

    Raises:
        ConfigError: naming the file, and the step and field or the key.
    """
    p = Path(path)
    try:
        raw = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"sequence {p}: cannot read it ({exc.strerror})", path=str(p)) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"sequence {p}: not UTF-8 text (byte {exc.start} cannot be read)", path=str(p)
        ) from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"sequence {p}: not valid YAML{_yaml_where(exc)}", path=str(p)) from None
    try:
        seq = SequenceFile.model_validate(raw)
    except pydantic.ValidationError as exc:
        err = exc.errors()[0]
        key = ".".join(key_part(x) for x in err["loc"]) or "(the file)"
        raise ConfigError(f"sequence {p}: {key}: {err['msg']}", path=str(p), key=key) from None
    _check_defaults(seq, p)
    probes = {
        n: d.default if d.default is not None else _PROBES[d.type] for n, d in seq.params.items()
    }
    try:
        steps = resolve(seq, probes)
    except ConfigError as exc:
        raise ConfigError(f"sequence {p}: {exc.message}", path=str(p), **exc.details) from None
    return seq, steps


def _yaml_where(exc: yaml.YAMLError) -> str:
    """Where and why the YAML parser stopped, in one line (its own message spans three)."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or getattr(exc, "context", None)
    at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    why = f": {' '.join(str(problem).split())}" if problem else ""
    return at + why


def shown_steps(seq: SequenceFile, steps: Sequence[Step]) -> list[dict[str, Any]]:
    """The steps of :func:`load_sequence` for an operator to read: every default filled
    in, a reference to a parameter without a default left as ``${name}``."""
    values: dict[str, Any] = {
        n: d.default if d.default is not None else f"${{{n}}}" for n, d in seq.params.items()
    }
    out = []
    for raw, st in zip(seq.steps, steps, strict=True):
        shown = _substitute(raw, values, str)
        typed = st.model_dump(mode="json", exclude_none=True)
        out.append({k: shown[k] if "${" in str(shown.get(k)) else v for k, v in typed.items()})
    return out


def _check_defaults(seq: SequenceFile, path: Path) -> None:
    for name, decl in seq.params.items():
        if decl.default is None:
            continue
        try:
            pydantic.TypeAdapter(_TYPES[decl.type]).validate_python(decl.default, strict=True)
        except pydantic.ValidationError as exc:
            raise ConfigError(
                f"sequence {path}: params.{name}.default: {exc.errors()[0]['msg']} "
                f"(the parameter is a {decl.type})",
                path=str(path),
                key=f"params.{name}.default",
            ) from None


def sequence_task(seq: SequenceFile, source: str) -> TaskSpec:
    """The sequence as a task: its parameters' model, a check at submission (the steps with
    the given values, their targets, the calibration) and a run on the step interpreter."""
    params = _params_model(seq)

    def steps_for(values: BaseModel) -> list[Step]:
        try:
            return resolve(seq, values.model_dump())
        except ConfigError as exc:
            raise TaskParamsInvalid(
                f"task {seq.name!r}: {exc.message}", task=seq.name, **exc.details
            ) from None

    def check(runtime: CellRuntime, values: BaseModel) -> None:
        steps = steps_for(values)
        check_ready(
            steps,
            known=lambda name: runtime.store.get_target(name) is not None,
            calibrated=runtime.store.active_calibration() is not None,
        )

    async def run(runtime: CellRuntime, values: BaseModel, progress: ProgressFn) -> BaseModel:
        steps = steps_for(values)

        def on_step(i: int, of: int, kind: str) -> None:
            progress(kind, index=i, of=of)

        done = await StepInterpreter(runtime, on_step).run(steps)
        return SequenceResult(steps=[jsonable(r) for r in done.steps])

    return TaskSpec(
        name=seq.name,
        summary=seq.summary or f"the user's sequence in {source}",
        params=params,
        run=run,
        check=check,
        source=source,
    )


def load_sequences(
    dirs: Sequence[str | Path], builtin: Mapping[str, TaskSpec]
) -> dict[str, TaskSpec]:
    """Every sequence file (``*.yaml``, ``*.yml``) in ``dirs``, as tasks by name.

    Raises:
        ConfigError: a missing folder, a file that does not check, or a name taken by a
            built-in task or another file.
    """
    found: dict[str, TaskSpec] = {}
    for d in dirs:
        folder = Path(d)
        if not folder.is_dir():
            raise ConfigError(f"tasks.dirs: {folder} is no folder", key="tasks.dirs")
        files = sorted([*folder.glob("*.yaml"), *folder.glob("*.yml")])
        for path in files:
            seq, _ = load_sequence(path)
            other = builtin.get(seq.name) or found.get(seq.name)
            if other is not None:
                raise ConfigError(
                    f"sequence {path}: the name {seq.name!r} is taken by "
                    f"{'a built-in task' if seq.name in builtin else other.source}",
                    path=str(path),
                    key="name",
                )
            found[seq.name] = sequence_task(seq, str(path))
    return found


def catalogue(dirs: Sequence[str | Path] = ()) -> dict[str, TaskSpec]:
    """The tasks a cell runs: the built-in ones and the users' sequences in ``dirs``
    (``tasks.dirs`` of the config), by name.

    Raises:
        ConfigError: as :func:`load_sequences`.
    """
    return {**TASKS, **load_sequences(dirs, TASKS)}
