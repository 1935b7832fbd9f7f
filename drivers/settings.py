"""The base of every backend's configuration model (pydantic, no vendor library).

Each backend's model sits beside the backend, in a module that imports nothing but pydantic,
so that composing the daemon's configuration never loads a vendor library: a backend is
imported only when a configuration names it (:mod:`drivers.registry`).
"""

from __future__ import annotations

import types
import typing
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, model_validator


def _numeric(annotation: Any) -> bool:
    """A number (int or float), an optional one, or a list of them."""
    if annotation in (int, float):
        return True
    args = typing.get_args(annotation)
    origin = typing.get_origin(annotation)
    if origin is Annotated:
        return _numeric(args[0])
    if origin in (list, tuple):
        return bool(args) and all(_numeric(a) or a is Ellipsis for a in args)
    if origin in (typing.Union, types.UnionType):
        return any(_numeric(a) for a in args) and not any(a is bool for a in args)
    return False


def reject_bool_numbers(model_cls: type[BaseModel], data: Any) -> Any:
    """A model's before-validator: a boolean is never a number (pydantic's lax mode takes
    ``level = true`` as 1.0, which for a drive level is full power). Names every such key."""
    if not isinstance(data, dict):
        return data
    bad = []
    for name, field in model_cls.model_fields.items():
        key = field.alias or name
        if key not in data:
            continue
        value = data[key]
        items = value if isinstance(value, (list, tuple)) else [value]
        if any(isinstance(v, bool) for v in items) and _numeric(field.annotation):
            bad.append(f"{key} = {value!r}")
    if bad:
        raise ValueError(f"a boolean is not a number: {', '.join(bad)}")
    return data


class Model(BaseModel):
    """Base of all configuration models: frozen, strict about unknown keys, no boolean numbers."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=False)

    @model_validator(mode="before")
    @classmethod
    def _no_bool_numbers(cls, data: Any) -> Any:
        return reject_bool_numbers(cls, data)
