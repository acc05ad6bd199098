"""Data files into frozen dataclasses: one way to read them, one rule for what is wrong, one message.

Every file that configures a node -- the controller calibration and its estimator table, the plant
configuration, the vehicle parameters, the hardware ratings -- is read with :func:`load_toml` and
:func:`from_table` (rows of a table, which are not dataclass fields, with :func:`check`). A field
declares its bound beside it, as dataclass metadata::

    @dataclass(frozen=True)
    class LimitsCal:
        torque_peak_nm: float = field(metadata=number(0.0, lambda v: motor().peak_torque_nm, lo_open=True,
                                                      why="the motor's peak torque, dbc/hardware.toml"))

and anything wrong raises :class:`ConfigError` (a ValueError) naming the file, the key, the value
and the bound, always in this form::

    .../calibration.toml: limits.torque_peak_nm = 3000.0: must be a finite number in (0, 1500] (the motor's
    peak torque, dbc/hardware.toml)

A bound may be a number or a callable of the values read so far (fields are read in declaration
order), which is how one field is bounded by another or by the hardware. Cross-field checks that are
not a bound raise the same error through :func:`fail`. Each node subclasses ConfigError (e.g.
``CalibrationError``) so a caller can tell whose file it was.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "MISSING",
    "Check",
    "check",
    "ConfigError",
    "choice",
    "fail",
    "from_table",
    "integer",
    "load_toml",
    "number",
    "recheck",
    "text",
    "vector",
]


class _Missing:
    def __repr__(self) -> str:
        return "<missing>"


#: The value of a key that is not in the file.
MISSING: Any = _Missing()

Bound = float | int | Callable[[Mapping[str, Any]], float] | None


class ConfigError(ValueError):
    """A value in a data file is missing, of the wrong type or outside its bound.

    ``key`` is ``section.name`` (``.parameter`` is the same), ``value`` what the file held
    (:data:`MISSING` if nothing), ``bound`` what it must be, ``file`` where it came from (None when
    the values did not come from a file). With ``key=None`` the file as a whole is at fault.
    """

    def __init__(self, key: str | None, value: Any, bound: str, file: str | Path | None = None) -> None:
        self.key = key
        self.parameter = key
        self.value = value
        self.bound = bound
        self.file = None if file is None else str(file)
        super().__init__(self._text())

    def _text(self) -> str:
        where = f"{self.file}: " if self.file else ""
        if self.key is None:
            return f"{where}{self.bound}"
        if self.value is MISSING:
            return f"{where}{self.key} is missing (must be {self.bound})"
        return f"{where}{self.key} = {self.value!r}: must be {self.bound}"


def fail(error: type[ConfigError], key: str | None, value: Any, bound: str, file: str | Path | None = None) -> None:
    """Raise ``error(key, value, bound, file)`` (for checks that are not a field's own bound)."""
    raise error(key, value, bound, file)


def load_toml(path: str | Path, error: type[ConfigError] = ConfigError, hint: str = "") -> dict:
    """The parsed TOML file; ``error`` (file-level) when it is missing, a directory or not TOML."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise error(None, None, f"file not found{hint}", path) from None
    except IsADirectoryError:
        raise error(None, None, "is a directory, expected a TOML file", path) from None
    except UnicodeDecodeError:
        raise error(None, None, "not a TOML file (not UTF-8 text)", path) from None
    except tomllib.TOMLDecodeError as exc:
        raise error(None, None, f"not valid TOML ({exc})", path) from None


def _resolve(bound: Bound, values: Mapping[str, Any]) -> float | None:
    return bound(values) if callable(bound) else bound


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


@dataclass(frozen=True)
class Check:
    """How one field is read: its kind and bound (build with :func:`number`, :func:`integer` ...)."""

    kind: str
    lo: Bound = None
    hi: Bound = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[str, ...] = ()
    min_len: int = 1
    increasing: bool = False
    why: str = ""

    def bound_text(self, values: Mapping[str, Any]) -> str:
        lo, hi = _resolve(self.lo, values), _resolve(self.hi, values)
        why = f" ({self.why})" if self.why else ""
        if self.kind == "choice":
            return f"one of {', '.join(self.choices)}{why}"
        if self.kind == "text":
            return f"a non-empty string{why}"
        what = "an integer" if self.kind == "integer" else "a finite number"
        if self.kind == "vector":
            what = f"a list of >= {self.min_len} finite numbers" + (", strictly increasing" if self.increasing else "")
        def fmt(x: float) -> str:  # an integer bound in full (2**32 - 1, not 4.29497e+09)
            return str(x) if self.kind == "integer" and isinstance(x, int) else f"{x:g}"

        if lo is not None and hi is not None:
            rng = f"in {'(' if self.lo_open else '['}{fmt(lo)}, {fmt(hi)}{')' if self.hi_open else ']'}"
        elif lo is not None:
            rng = f"{'>' if self.lo_open else '>='} {fmt(lo)}"
        elif hi is not None:
            rng = f"{'<' if self.hi_open else '<='} {fmt(hi)}"
        else:
            return what + why
        if self.kind == "vector":
            return f"{what}, each {rng}{why}"
        return f"{what} {rng}{why}"

    def _in_range(self, v: float, values: Mapping[str, Any]) -> bool:
        lo, hi = _resolve(self.lo, values), _resolve(self.hi, values)
        if lo is not None and not (v > lo if self.lo_open else v >= lo):
            return False
        return hi is None or (v < hi if self.hi_open else v <= hi)

    def apply(self, key: str, value: Any, values: Mapping[str, Any], error: type[ConfigError],
              file: str | Path | None) -> Any:
        """The checked value (floats as float, lists as tuples), or ``error`` naming key and bound."""

        def bad(k: str = key, v: Any = value) -> None:
            raise error(k, v, self.bound_text(values), file)

        if self.kind == "choice":
            if value not in self.choices:
                bad()
            return value
        if self.kind == "text":
            if not isinstance(value, str) or not value:
                bad()
            return value
        if self.kind == "integer":
            if isinstance(value, bool) or not isinstance(value, int) or not self._in_range(value, values):
                bad()
            return value
        if self.kind == "number":
            if not _is_number(value) or not math.isfinite(value) or not self._in_range(value, values):
                bad()
            return float(value)
        # vector
        if not isinstance(value, (list, tuple)) or len(value) < self.min_len:
            bad()
        out = []
        for i, x in enumerate(value):
            if not _is_number(x) or not math.isfinite(x) or not self._in_range(x, values):
                bad(f"{key}[{i}]", x)
            if self.increasing and out and not x > out[-1]:
                raise error(f"{key}[{i}]", x, f"strictly increasing (> {out[-1]:g})", file)
            out.append(float(x))
        return tuple(out)


def number(lo: Bound = None, hi: Bound = None, *, lo_open: bool = False, hi_open: bool = False,
           why: str = "") -> dict:
    """Field metadata: a finite number within the bound."""
    return {"check": Check("number", lo, hi, lo_open, hi_open, why=why)}


def integer(lo: Bound = None, hi: Bound = None, *, why: str = "") -> dict:
    """Field metadata: an integer (not a bool, not 2.0) within [lo, hi]."""
    return {"check": Check("integer", lo, hi, why=why)}


def choice(choices: tuple[str, ...], *, why: str = "") -> dict:
    """Field metadata: one of the given strings."""
    return {"check": Check("choice", choices=tuple(choices), why=why)}


def vector(min_len: int = 1, *, increasing: bool = False, lo: Bound = None, hi: Bound = None, why: str = "") -> dict:
    """Field metadata: a list of at least ``min_len`` finite numbers (a tuple once read)."""
    return {"check": Check("vector", lo, hi, min_len=min_len, increasing=increasing, why=why)}


def text(*, why: str = "") -> dict:
    """Field metadata: a non-empty string."""
    return {"check": Check("text", why=why)}


def check(meta: Mapping[str, Any], key: str, value: Any, *, error: type[ConfigError] = ConfigError,
          file: str | Path | None = None, values: Mapping[str, Any] | None = None) -> Any:
    """Check one value that is not a dataclass field (e.g. a row of a table) by ``number()`` etc. metadata."""
    return meta["check"].apply(key, value, values or {}, error, file)


def _checked_fields(cls: type) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if "check" in f.metadata]


def from_table(cls: type, table: Any, *, section: str, file: str | Path | None = None,
               error: type[ConfigError] = ConfigError, extra_ok: bool = False) -> Any:
    """An instance of dataclass ``cls`` from one TOML table ``[section]``.

    In field order: a key not among the checked fields is an error (unless ``extra_ok``), a missing
    key takes the field's default or is an error (several missing: one error naming them all), every value is checked by its field's
    :class:`Check`. Fields without a check are not read from the file (their default applies).
    """
    if not isinstance(table, Mapping):
        raise error(f"[{section}]", MISSING if table is None else table, "a table of the file", file)
    checked = _checked_fields(cls)
    known = [f.name for f in checked]
    if not extra_ok:
        for key in table:
            if key not in known:
                raise error(f"{section}.{key}", table[key], f"a known key of [{section}] ({', '.join(known)})", file)
    required = [f.name for f in checked if f.name not in table and f.default is dataclasses.MISSING
                and f.default_factory is dataclasses.MISSING]
    if len(required) > 1:  # all at once: a file of the wrong kind, or an old one, is told in one go
        raise error(None, MISSING, f"missing keys {', '.join(required)} (in [{section}])", file)
    values: dict[str, Any] = {}
    for f in checked:
        chk: Check = f.metadata["check"]
        key = f"{section}.{f.name}"
        if f.name in table:
            raw = table[f.name]
        elif f.default is not dataclasses.MISSING:
            raw = f.default
        elif f.default_factory is not dataclasses.MISSING:
            raw = f.default_factory()
        else:
            raise error(key, MISSING, chk.bound_text(values), file)
        # a field whose default is None is optional: None (absent from the file) means "derive it"
        values[f.name] = None if raw is None and f.default is None else chk.apply(key, raw, values, error, file)
    return cls(**values)


def recheck(obj: Any, *, section: str, file: str | Path | None = None,
            error: type[ConfigError] = ConfigError) -> None:
    """Check the fields of an existing instance (e.g. after ``dataclasses.replace`` with overrides)."""
    values: dict[str, Any] = {}
    for f in _checked_fields(type(obj)):
        v = getattr(obj, f.name)
        values[f.name] = None if v is None and f.default is None else \
            f.metadata["check"].apply(f"{section}.{f.name}", v, values, error, file)
