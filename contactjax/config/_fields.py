"""A config field's valid values, declared once in its metadata, and the one function that
checks them.

    lr: float = real(1e-3, gt=0.0, le=10.0)
    steps: int = integer(2000, ge=1, le=1 << 30)
    method: Literal["dopri5", "bosh3", "rk4"] = choice("dopri5")  # the options: the Literal

Every config's `__post_init__` calls `check_fields(self)`, which checks the declared fields in
their order and raises `ValueError` naming the class, the field, the value and what would be
valid. A bound may be a function of the config (`gt=lambda c: c.znear`); it sees the fields
declared before it already checked. A rule that no single field can state stays as explicit
code after the call, raising through `fail`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import typing
from collections.abc import Callable
from typing import Any

Bound = float | Callable[[Any], float]


def fail(owner: str, name: str, value: Any, valid: str) -> typing.NoReturn:
    """Raises the one ValueError of a bad config field."""
    raise ValueError(f"{owner}.{name}={value!r} is invalid; expected {valid}")


@dataclasses.dataclass(frozen=True)
class Check:
    """What one field accepts (one of the kinds below; its bounds as the constructor gave them)."""

    kind: str  # "real", "int", "choice", "flag", "pair", "vector", "instance", "sizes"
    lo: Bound = -math.inf
    hi: Bound = math.inf
    lo_open: bool = False
    hi_open: bool = False
    options: tuple | None = None  # choice: None takes the field's Literal
    n: int = 0  # vector: its length
    cls: type | None = None  # instance: its class
    optional: bool = False  # None is accepted too

    def bounds(self, cfg: Any) -> tuple[float, float]:
        """(lo, hi) for this config (a bound may be a function of the config)."""
        return (self.lo(cfg) if callable(self.lo) else self.lo,
                self.hi(cfg) if callable(self.hi) else self.hi)


def _field(default: Any, check: Check) -> Any:
    return dataclasses.field(default=default, metadata={"check": check})


def _bounds(ge, gt, le, lt) -> dict[str, Any]:
    if (ge is not None and gt is not None) or (le is not None and lt is not None):
        raise TypeError("give at most one lower (ge, gt) and one upper (le, lt) bound")
    return {"lo": -math.inf if ge is None and gt is None else gt if gt is not None else ge,
            "lo_open": gt is not None,
            "hi": math.inf if le is None and lt is None else lt if lt is not None else le,
            "hi_open": lt is not None}


def real(default: Any, *, ge: Bound | None = None, gt: Bound | None = None,
         le: Bound | None = None, lt: Bound | None = None) -> Any:
    """A finite number (int or float, not bool) in the interval; a tuple: each of its numbers."""
    return _field(default, Check("real", **_bounds(ge, gt, le, lt)))


def integer(default: Any, *, ge: Bound = -math.inf, le: Bound = math.inf) -> Any:
    """An int (not bool) in [ge, le]."""
    return _field(default, Check("int", lo=ge, hi=le))


def choice(default: Any, options: tuple | None = None, *, optional: bool = False) -> Any:
    """One of `options` (None: the values of the field's Literal annotation)."""
    return _field(default, Check("choice", options=options, optional=optional))


def flag(default: bool) -> Any:
    """True or False."""
    return _field(default, Check("flag"))


def pair(default: Any, *, ge: Bound | None = None, gt: Bound | None = None,
         le: Bound | None = None, optional: bool = False) -> Any:
    """A (low, high) tuple with low <= high, both in the interval."""
    return _field(default, Check("pair", optional=optional, **_bounds(ge, gt, le, None)))


def vector(default: Any, n: int, *, ge: Bound | None = None, le: Bound | None = None) -> Any:
    """A tuple of n finite numbers, each in [ge, le]."""
    return _field(default, Check("vector", n=n, **_bounds(ge, None, le, None)))


def instance(default: Any, cls: type, *, optional: bool = False) -> Any:
    """An instance of `cls` (a nested config)."""
    return _field(default, Check("instance", cls=cls, optional=optional))


def sizes(default: tuple[int, ...]) -> Any:
    """A non-empty tuple of positive ints (channel counts)."""
    return _field(default, Check("sizes"))


def check_fields(cfg: Any) -> None:
    """Checks every field of dataclass `cfg` that declares a Check, in declaration order.

    Raises:
      ValueError: the first bad field: "Owner.name=value is invalid; expected ...".
    """
    owner = type(cfg).__name__
    for f in dataclasses.fields(cfg):
        check = f.metadata.get("check")
        if check is not None:
            _check(cfg, owner, f.name, getattr(cfg, f.name), check)


def _check(cfg: Any, o: str, name: str, value: Any, c: Check) -> None:
    if c.optional and value is None:
        return
    if c.kind == "real":
        _check_range(o, name, value, *c.bounds(cfg), lo_open=c.lo_open, hi_open=c.hi_open)
    elif c.kind == "int":
        lo, hi = c.bounds(cfg)
        if not isinstance(value, int) or isinstance(value, bool):
            fail(o, name, value, f"an integer in [{lo}, {hi}]")
        _check_range(o, name, value, lo, hi)
    elif c.kind == "choice":
        options = c.options if c.options is not None else _literal(type(cfg), name)
        if value not in options:
            fail(o, name, value, f"one of {sorted(options)}")
    elif c.kind == "flag":
        if not isinstance(value, bool):
            fail(o, name, value, "True or False")
    elif c.kind == "pair":
        if not (isinstance(value, tuple) and len(value) == 2):
            fail(o, name, value, "a (low, high) pair")
        _check_range(o, name, value, *c.bounds(cfg), lo_open=c.lo_open)
        if value[0] > value[1]:
            fail(o, name, value, "low <= high")
    elif c.kind == "vector":
        if not (isinstance(value, tuple) and len(value) == c.n):
            fail(o, name, value, f"a tuple of {c.n} numbers")
        _check_range(o, name, value, *c.bounds(cfg))
    elif c.kind == "instance":
        if not isinstance(value, c.cls):
            an = "an" if c.cls.__name__[0] in "AEIOU" else "a"
            fail(o, name, value, f"{an} {c.cls.__name__}{' or None' if c.optional else ''}")
    elif c.kind == "sizes":
        if not (isinstance(value, tuple) and value
                and all(isinstance(v, int) and v > 0 for v in value)):
            fail(o, name, value, "a non-empty tuple of positive ints")
    else:
        raise TypeError(f"{o}.{name}: unknown check kind {c.kind!r}")


def _check_range(owner: str, name: str, value: Any, lo: float = -math.inf, hi: float = math.inf,
                *, lo_open: bool = False, hi_open: bool = False) -> None:
    """Checks lo <= value <= hi (strict where open); value may be a number or a sequence."""
    values = value if isinstance(value, tuple | list) else (value,)
    for v in values:
        if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
            fail(owner, name, value, f"a finite number in {_interval(lo, hi, lo_open, hi_open)}")
        below = v <= lo if lo_open else v < lo
        above = v >= hi if hi_open else v > hi
        if below or above:
            fail(owner, name, value, f"a value in {_interval(lo, hi, lo_open, hi_open)}")


def _interval(lo: float, hi: float, lo_open: bool = False, hi_open: bool = False) -> str:
    """The interval as text: [lo, hi], with ( or ) on an open side."""
    return f"{'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"


@functools.cache
def _literal(cls: type, name: str) -> tuple:
    hint = typing.get_type_hints(cls)[name]
    if typing.get_origin(hint) is not typing.Literal:
        raise TypeError(f"{cls.__name__}.{name}: choice() without options needs a Literal type")
    return typing.get_args(hint)
