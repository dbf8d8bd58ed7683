"""The base of the vision settings: one validated pydantic model per setting.

:class:`~cell.vision.marker.TrackerConfig`, :class:`~cell.vision.filter.FilterConfig` and
:class:`~cell.vision.dice.DiceConfig` are frozen pydantic models: their bounds are declared
on the fields, unknown keys are refused, and a value out of range raises
:class:`~cell.core.errors.ConfigError` naming the config key (``tracker.marker.order_gap``),
whether the model is built in code or read as a section of the cell's config file.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar, Self

from pydantic import (
    BaseModel,
    ConfigDict,
    ModelWrapValidatorHandler,
    ValidationError,
    model_validator,
)

from cell.core.errors import ConfigError

__all__ = ["Settings"]


class Settings(BaseModel):
    """Frozen settings whose validation errors are :class:`ConfigError` with the key named.

    Subclasses set ``section``, the dotted config key they are read from.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    section: ClassVar[str] = ""

    @model_validator(mode="wrap")
    @classmethod
    def _as_config_error(cls, data: Any, handler: ModelWrapValidatorHandler[Self]) -> Self:
        try:
            return handler(data)
        except ValidationError as exc:
            raise _config_error(cls, exc) from None

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> Self:
        """Build from a plain mapping (a YAML section); unknown keys raise ConfigError."""
        return cls.model_validate(dict(data))


def _config_error(cls: type[Settings], exc: ValidationError) -> ConfigError:
    """The first problem of ``exc`` as one sentence naming its key, all of them in details."""
    problems = []
    for err in exc.errors():
        key = ".".join([cls.section, *(str(p) for p in err["loc"])]).strip(".")
        if err["type"] == "extra_forbidden":
            known = ", ".join(sorted(cls.model_fields))
            reason = f"unknown setting; known: {known}"
        else:
            msg = str(err["msg"]).removeprefix("Value error, ")
            reason = f"{msg} (got {err.get('input')!r})"
        problems.append({"key": key, "reason": reason})
    first = problems[0]
    return ConfigError(f"{first['key']}: {first['reason']}", key=first["key"], problems=problems)
