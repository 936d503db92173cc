"""Any config dataclass to and from a JSON-ready dict (tuples as lists, nested configs as
dicts); `from_dict` rebuilds through the constructors, so every check runs on what it reads."""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

_C = TypeVar("_C")


def to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-ready dict of a (nested) config dataclass."""
    out = {}
    for f in dataclasses.fields(cfg):
        out[f.name] = _encode(getattr(cfg, f.name))
    return out


def _encode(v):
    if dataclasses.is_dataclass(v):
        return to_dict(v)
    if isinstance(v, tuple):
        return [_encode(x) for x in v]
    return v


def from_dict(cls: type[_C], data: Mapping[str, Any]) -> _C:
    """Builds config `cls` from a dict made by `to_dict`; unknown keys raise ValueError."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{cls.__name__}: expected a JSON object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    data = _drop_removed(cls, data)
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown field(s) {sorted(unknown)}; "
                         f"valid fields are {sorted(names)}")
    kwargs = {k: _decode(hints[k], v) for k, v in data.items()}
    return cls(**kwargs)


# Fields that older config files hold and that no longer exist, with the one value that means
# what the code does now (any other value is refused, so no run changes meaning silently).
_REMOVED = {("ModelConfig", "hard_gate"): (False, "pass hard_gate=True to contactjax.rollout or "
                                                  "set EvalConfig.hard_gate")}


def _drop_removed(cls: type, data: Mapping[str, Any]) -> Mapping[str, Any]:
    out = dict(data)
    for (owner, name), (same, instead) in _REMOVED.items():
        if owner == cls.__name__ and name in out:
            if out.pop(name) != same:
                raise ValueError(f"{owner}.{name}={data[name]!r} is no longer a field; {instead}")
    return out


def _decode(tp, v):
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, v)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_decode(args[0], x) for x in v)
        return tuple(_decode(a, x) for a, x in zip(args, v, strict=False)) if isinstance(
            v, list) else v
    if origin in (typing.Union, types.UnionType):
        for a in typing.get_args(tp):
            if a is type(None) and v is None:
                return None
        return v
    if tp is float and isinstance(v, int) and not isinstance(v, bool):
        return float(v)
    return v
