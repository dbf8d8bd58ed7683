"""Validated settings: the base of every config model, and pydantic errors as ``ConfigError``.

Pure: pydantic only. The config file (:mod:`cell.config`), each driver's own config model
(``drivers/<kind>/config.py``) and the controller's settings (:mod:`cell.core.control`)
share these, so that every problem reads the same way, key first:
``cameras[1].fov_deg: Input should be less than or equal to 120``.
"""

from __future__ import annotations

import re
from types import UnionType
from typing import Annotated, Any, Final, Literal, Union, get_args, get_origin

from pydantic import BaseModel, ConfigDict, ValidationError

from cell.core.errors import ConfigError

__all__ = ["Section", "config_error", "error_key", "unique_names"]


class Section(BaseModel):
    """A config section: unknown keys are refused with their name; values are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True)


def unique_names(names: list[str], what: str) -> None:
    """Raise ``ValueError`` (for a pydantic validator) naming every repeated name."""
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise ValueError(f"{what} names must be unique; repeated: {', '.join(sorted(dup))}")


def _flatten(annotation: Any) -> list[Any]:
    """The alternatives of an annotation: ``Annotated``, ``Optional`` and unions expanded,
    ``list[...]`` kept whole."""
    origin = get_origin(annotation)
    if origin is Annotated:
        return _flatten(get_args(annotation)[0])
    if origin in (Union, UnionType):
        return [x for a in get_args(annotation) if a is not type(None) for x in _flatten(a)]
    return [annotation]


def _is_model(x: Any) -> bool:
    return isinstance(x, type) and issubclass(x, BaseModel)


def _is_tag(model: type[BaseModel], value: str) -> bool:
    """Whether ``value`` is one of the literal values of a field of ``model``: the tag
    pydantic writes into the error location of a discriminated union."""
    for field in model.model_fields.values():
        for alt in _flatten(field.annotation):
            if get_origin(alt) is Literal and value in get_args(alt):
                return True
    return False


def key_part(part: int | str) -> str:
    """One part of an error's key as a message shows it: a name that is not plain printable
    text (a YAML key of newlines, say) as its Python repr, so the message stays one line."""
    text = str(part)
    return text if text and text.isprintable() and text.strip() == text else repr(text)


def _walk(loc: tuple[int | str, ...], root: type[BaseModel]) -> tuple[str, Any]:
    """The dotted key of ``loc`` without union tags, and the annotation its last part has."""
    key = ""
    current: Any = root
    for part in loc:
        alts = _flatten(current) if current is not None else []
        if isinstance(part, int):
            key += f"[{part}]"
            lists = [a for a in alts if get_origin(a) is list]
            current = get_args(lists[0])[0] if lists else None
            continue
        models = [a for a in alts if _is_model(a)]
        holder = next((m for m in models if part in m.model_fields), None)
        if holder is not None:
            key += ("." if key else "") + part
            current = holder.model_fields[part].annotation
            continue
        tagged = next((m for m in models if _is_tag(m, part)), None)
        if tagged is not None and len(models) > 1:
            current = tagged  # a union tag: not part of the key the operator wrote
            continue
        key += ("." if key else "") + key_part(part)
        current = None
    return key, current


def error_key(loc: tuple[int | str, ...], root: type[BaseModel] = BaseModel) -> str:
    """The key an operator wrote for a pydantic error location (``cameras[1].fov_deg``)."""
    return _walk(loc, root)[0]


def _holder(loc: tuple[int | str, ...], root: type[BaseModel]) -> type[BaseModel] | None:
    """The model that holds the last key of ``loc``, if the path leads to one."""
    _, current = _walk(loc[:-1], root)
    models = [a for a in _flatten(current) if _is_model(a)] if current is not None else []
    return models[0] if len(models) == 1 else None


_KEYED: Final = re.compile(r"^([A-Za-z_][\w.\[\]]*): (.*)$", re.DOTALL)


def config_error(
    exc: ValidationError,
    root: type[BaseModel] = BaseModel,
    prefix: str = "",
    where: str = "",
    rename: dict[str, str] | None = None,
) -> ConfigError:
    """A ``ConfigError`` for a pydantic ``ValidationError``: the first problem, key first.

    Args:
        exc: what pydantic raised.
        root: the model that was validated (lets unknown keys list the known ones).
        prefix: prepended to every key (``"scene."``, say, when embedded).
        where: the file or source, prepended to the message (``"cell.yaml: "``).
        rename: key prefixes to rewrite, e.g. ``{"world.": ""}`` when the file used the
            top-level ``objects:`` that the model keeps under ``world``.
    """
    problems = []
    for err in exc.errors():
        loc = tuple(err["loc"])
        key = prefix + error_key(loc, root)
        if err["type"] in ("union_tag_invalid", "union_tag_not_found"):
            # a discriminated union's tag (kind, driver, source) is missing or unknown
            ctx = err.get("ctx", {})
            tag = str(ctx.get("discriminator", "")).strip("'\"")
            key = f"{key}.{tag}" if key else tag
            expected = str(ctx.get("expected_tags", "")).replace("'", "")
            reason = (
                f"unknown {tag} {ctx['tag']!r}; use one of {expected}"
                if err["type"] == "union_tag_invalid"
                else "missing"
            )
        elif err["type"] == "extra_forbidden":
            holder = _holder(loc, root)
            known = f"; known keys: {', '.join(holder.model_fields)}" if holder else ""
            reason = f"unknown key{known}"
        else:
            reason = str(err["msg"]).removeprefix("Value error, ")
            # a cross-field check names its own key at the start of its message
            inner = _KEYED.match(reason)
            if inner:
                key = f"{key}.{inner[1]}" if key else prefix + inner[1]
                reason = inner[2]
        for old, new in (rename or {}).items():
            if key.startswith(old):
                key = new + key.removeprefix(old)
        problems.append((key, reason))
    key, reason = problems[0]
    head = f"{key}: {reason}" if key else reason
    more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
    return ConfigError(
        f"{where}{head}{more}",
        key=key,
        reason=reason,
        problems=[{"key": k, "reason": r} for k, r in problems],
    )
