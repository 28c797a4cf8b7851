"""One validator for the project's user files: a TOML table -> a frozen dataclass, every problem at once.

The four loaders (service config, vehicle, OUQ problem, scenario) describe their files as frozen
dataclasses (the file's shape) and hand them to :meth:`Schema.build`, which

* coerces each value to the field's annotation (``float``, ``int``, ``bool``, ``str``, ``X | None``,
  ``tuple[...]``, ``Mapping[str, X]``, nested dataclasses, arrays of tables),
* refuses an unknown key, naming it and the known ones,
* reports a missing required key (a field without a default),
* runs the per-field checks declared with the field (``field(metadata={"check": ...})``) or in the
  schema's per-class table (for classes the loader does not own), and a policy for every number
  (e.g. finite, ``|x| <= 1e6``),
* runs the per-class invariants (cross-field rules) on each object that was built,
* and maps a class' own ``__post_init__`` error to the key it names,

collecting every problem of the file before raising ONE :class:`SchemaError` whose ``problems`` is
the list of ``(key path, problem)`` and whose message is one ``key.path: problem`` line each.

A check is ``check(value) -> None | str | Iterable[(subkey, problem)]``: ``None`` when the value is
fine, a string (the problem at the field's key) or pairs naming a part of the value (``"x"`` ->
``field.x``, ``"[2]"`` -> ``field[2]``, ``""`` -> the field).  An invariant takes the built object
and returns such pairs relative to the object's key.  The core stays pure: no I/O here.

Why not pydantic or msgspec: neither is installed, either would be a new compiled dependency for
four small files, and both report in their own formats and type names; the project's callers and
operators read ``key.path: problem`` lines, which this module (about 300 lines) gives directly.
"""
from __future__ import annotations

import collections.abc
import dataclasses
import functools
import math
import re
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping, Sequence

Problem = tuple[str, str]
Check = Callable[[Any], Any]
Invariant = Callable[[Any], Iterable[Problem]]

_BAD = object()  # a value that could not be coerced (its problem is recorded)


class SchemaError(ValueError):
    """One or more values of a user file are wrong; each line of the message is ``key.path: problem``.

    ``problems`` is the list of ``(key, problem)`` (``key`` "" for a problem of the whole file);
    ``key`` is the first one's; ``source`` (the file, when known) prefixes every line.
    ``SchemaError("key.path: problem")`` (one message) and ``SchemaError(key, problem)`` both work.
    """

    def __init__(self, key: str = "", problem: str | None = None, *,
                 problems: Iterable[Problem] | None = None, source: str = ""):
        if problems is not None:
            self.problems: list[Problem] = [(str(k), str(p)) for k, p in problems]
        elif problem is None:
            self.problems = [_split(str(key))]
        else:
            self.problems = [(str(key), str(problem))]
        if not self.problems:
            self.problems = [("", "invalid")]
        self.source = source
        self.key = self.problems[0][0]
        super().__init__("\n".join(self.lines()))

    def lines(self) -> list[str]:
        """One ``[source: ]key: problem`` line per problem."""
        pre = f"{self.source}: " if self.source else ""
        return [f"{pre}{k}: {p}" if k else f"{pre}{p}" for k, p in self.problems]

    @classmethod
    def combine(cls, errors: Iterable[SchemaError], *, source: str = "") -> SchemaError:
        """One error (of this class) holding every problem of ``errors``, in order."""
        return cls(problems=[p for e in errors for p in e.problems], source=source)

    def with_source(self, source: str) -> SchemaError:
        """The same problems, every line prefixed with ``source`` (the file)."""
        return type(self)(problems=self.problems, source=source)

    def __reduce__(self):  # picklable across processes (dask, multiprocessing)
        return _rebuild, (type(self), self.problems, self.source)


def _rebuild(cls: type, problems: list[Problem], source: str) -> SchemaError:
    return cls(problems=problems, source=source)


def _split(message: str) -> Problem:
    """``"a.b[0]: problem"`` -> ``("a.b[0]", "problem")``; a sentence without a key path -> ``("", it)``."""
    m = re.match(r"([A-Za-z0-9_.\[\]\-]+): (.*)\Z", message, re.S)
    return (m.group(1), m.group(2)) if m else ("", message)


def join(key: str, sub: str) -> str:
    """``key`` + a sub-key: ``join("a", "b") == "a.b"``, ``join("a", "[0]") == "a[0]"``."""
    if not sub:
        return key
    if not key or sub.startswith("["):
        return f"{key}{sub}"
    return f"{key}.{sub}"


def show(v: Any) -> str:
    """repr of a value, shortened (an integer of 400 digits stays one readable line)."""
    r = repr(v)
    return r if len(r) <= 40 else f"{r[:20]}...{r[-8:]} ({len(r)} characters)"


# ---------------------------------------------------------------------------
# checks (each returns None when the value is fine)


def finite(max_magnitude: float = math.inf) -> Check:
    """A finite number with ``|x| <= max_magnitude``."""
    def check(v: Any) -> str | None:
        try:
            ok = math.isfinite(v) and abs(v) <= max_magnitude
        except OverflowError:
            ok = False
        if ok:
            return None
        if max_magnitude == math.inf:
            return f"must be finite, got {show(v)}"
        return f"must be finite with magnitude at most {max_magnitude:g}, got {show(v)}"
    return check


def in_range(lo: float = -math.inf, hi: float = math.inf, *, lo_open: bool = False,
             hi_open: bool = False, note: str = "") -> Check:
    """A number in [lo, hi] (``lo_open`` / ``hi_open``: that end excluded); an infinite end is no limit."""
    def check(v: Any) -> str | None:
        below = v <= lo if lo_open else v < lo
        above = v >= hi if hi_open else v > hi
        if not (below or above or math.isnan(v)):
            return None
        if lo == -math.inf:
            return f"must be {'<' if hi_open else '<='} {hi:g}{note}, got {show(v)}"
        if hi == math.inf:
            return f"must be {'>' if lo_open else '>='} {lo:g}{note}, got {show(v)}"
        return f"must be in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}{note}, got {show(v)}"
    return check


def one_of(*choices: Any) -> Check:
    """One of ``choices``."""
    def check(v: Any) -> str | None:
        if v in choices and not (isinstance(v, bool) and not any(c is v for c in choices)):
            return None
        return f"must be one of {', '.join(map(str, choices))}, got {show(v)}"
    return check


def each(*checks: Check) -> Check:
    """Every element of an array (problems named ``[i]``) or every value of a table (named by key)."""
    def check(v: Any) -> list[Problem]:
        items = v.items() if isinstance(v, Mapping) else ((f"[{i}]", x) for i, x in enumerate(v))
        out: list[Problem] = []
        for k, x in items:
            out.extend(_run(checks, x, str(k)))
        return out
    return check


def keys_in(known: Sequence[str], what: str = "key") -> Check:
    """Every key of a table is one of ``known``."""
    def check(v: Mapping[str, Any]) -> list[Problem]:
        return [(str(k), f"unknown {what} (known: {', '.join(known)})") for k in v if k not in known]
    return check


def non_decreasing(index: int | None = None) -> Check:
    """Array elements (their ``[index]`` when given) that never decrease."""
    def check(v: Sequence[Any]) -> str | None:
        xs = [x[index] if index is not None else x for x in v]
        return "times must not decrease" if any(b < a for a, b in zip(xs, xs[1:])) else None
    return check


def ordered_pair(v: Sequence[float]) -> str | None:
    """A [lower, upper] pair with lower <= upper."""
    return "lower bound above upper bound" if v[0] > v[1] else None


def non_empty(v: Any) -> str | None:
    return "must not be empty" if len(v) == 0 else None


def _run(checks: Iterable[Check], value: Any, key: str) -> list[Problem]:
    """Problems of ``value`` (at ``key``) by ``checks``, stopping at the first check that fails."""
    for c in checks:
        got = c(value)
        if got is None:
            continue
        if isinstance(got, str):
            return [(key, got)]
        got = [(join(key, k), p) for k, p in got]
        if got:
            return got
    return []


# ---------------------------------------------------------------------------
# the schema


#: In a field's checks: the schema's number policy does not apply to this field (e.g. ``inf`` allowed).
OWN_NUMBERS: Check = lambda v: None  # noqa: E731


def _field_checks(f: dataclasses.Field) -> tuple[Check, ...]:
    c = f.metadata.get("check", ())
    return tuple(c) if isinstance(c, (tuple, list)) else (c,)


@dataclass(frozen=True)
class Schema:
    """How one kind of file is checked.

    checks: per-class table ``{cls: {field: check or (checks...)}}`` (besides the fields' own
        ``metadata["check"]``), run in order on the coerced value, stopping at the first problem.
    invariants: ``{cls: (invariant, ...)}`` run on every object of ``cls`` that was built.
    numbers: run on every number (each element of arrays too) before the field's checks.
    defaults: ``{cls: {field: value}}`` for a key missing from the file (where the file's default is
        not the dataclass' default, e.g. a vehicle without ``[pv]``).
    error: the error class raised (a :class:`SchemaError`).
    """

    checks: Mapping[type, Mapping[str, Check | Sequence[Check]]] = field(default_factory=dict)
    invariants: Mapping[type, Sequence[Invariant]] = field(default_factory=dict)
    numbers: Check | None = None
    defaults: Mapping[type, Mapping[str, Any]] = field(default_factory=dict)
    error: type[SchemaError] = SchemaError

    def build(self, cls: type, table: Any, key: str = "", *, source: str = "") -> Any:
        """``cls`` from ``table``; raises :attr:`error` listing every problem."""
        problems: list[Problem] = []
        out = self.collect(cls, table, key, problems)
        if problems:
            raise self.error(problems=problems, source=source)
        return out

    def coerce(self, value: Any, tp: Any, key: str = "", *, source: str = "") -> Any:
        """``value`` as annotation ``tp``; raises :attr:`error` listing every problem."""
        problems: list[Problem] = []
        out = self._coerce(value, tp, key, problems, ())
        if problems:
            raise self.error(problems=problems, source=source)
        return out

    def collect(self, cls: type, table: Any, key: str, problems: list[Problem]) -> Any:
        """``cls`` from ``table``, its problems appended to ``problems`` (then the result is None)."""
        out = self._coerce(table, cls, key, problems, ())
        return None if out is _BAD else out

    # -- coercion by annotation

    def _coerce(self, value: Any, tp: Any, key: str, problems: list[Problem], checks: tuple) -> Any:
        n = len(problems)
        out = self._convert(value, tp, key, problems, checks)
        if len(problems) > n:
            return _BAD
        return out

    def _number(self, v: Any, key: str, problems: list[Problem], checks: tuple) -> Any:
        if self.numbers is not None and OWN_NUMBERS not in checks:
            found = _run((self.numbers,), v, key)
            if found:
                problems.extend(found)
                return _BAD
        return v

    def _convert(self, value: Any, tp: Any, key: str, problems: list[Problem], checks: tuple) -> Any:
        def bad(why: str) -> Any:
            problems.append((key, why))
            return _BAD

        origin = typing.get_origin(tp)
        if tp is Any:
            return value
        if origin in (typing.Union, types.UnionType):
            args = [a for a in typing.get_args(tp) if a is not type(None)]
            if value is None and len(args) < len(typing.get_args(tp)):
                return None
            for a in args:
                trial: list[Problem] = []
                out = self._coerce(value, a, key, trial, checks)
                if not trial:
                    return out
                if len(args) == 1:
                    problems.extend(trial)
                    return _BAD
            return bad(f"expected {_describe(tp)}, got {show(value)}")
        if tp is bool:
            return value if isinstance(value, bool) else bad(f"expected true or false, got {show(value)}")
        if tp is int:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                return bad(f"expected an integer, got {show(value)}")
            if isinstance(value, float) and not value.is_integer():
                return bad(f"expected an integer, got {show(value)}")
            return self._number(int(value), key, problems, checks)
        if tp is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                return bad(f"expected a number, got {show(value)}")
            if isinstance(value, float) and math.isnan(value):
                return bad("NaN is not allowed")
            if self._number(value, key, problems, checks) is _BAD:
                return _BAD
            try:
                return float(value)
            except OverflowError:
                return bad(f"{show(value)} is out of range")
        if tp is str:
            return value if isinstance(value, str) else bad(f"expected a string, got {show(value)}")
        if origin in (tuple, list) or tp in (tuple, list):
            if not isinstance(value, (list, tuple)):
                return bad(f"expected an array, got {show(value)}")
            args = typing.get_args(tp)
            if origin is tuple and args and args[-1] is not Ellipsis:
                if len(args) != len(value):
                    return bad(f"expected {len(args)} values, got {len(value)}")
                items = [self._coerce(v, a, f"{key}[{i}]", problems, checks)
                         for i, (v, a) in enumerate(zip(value, args))]
            else:
                a = args[0] if args else Any
                items = [self._coerce(v, a, f"{key}[{i}]", problems, checks) for i, v in enumerate(value)]
            if any(x is _BAD for x in items):
                return _BAD
            return tuple(items) if origin is tuple or tp is tuple else items
        if origin in (dict, collections.abc.Mapping) or tp in (dict, Mapping, collections.abc.Mapping):
            if not isinstance(value, Mapping):
                return bad(f"expected a table, got {show(value)}")
            args = typing.get_args(tp)
            vt = args[1] if len(args) == 2 else Any
            out = {k: self._coerce(v, vt, join(key, str(k) or '""'), problems, checks) for k, v in value.items()}
            return _BAD if any(x is _BAD for x in out.values()) else out
        if dataclasses.is_dataclass(tp):
            if isinstance(value, tp):
                return value
            if not isinstance(value, Mapping):
                return bad(f"expected a table, got {show(value)}")
            return self._dataclass(tp, value, key, problems)
        if isinstance(tp, type) and issubclass(tp, (int, float, str)):  # enums etc.
            try:
                return tp(value)
            except (TypeError, ValueError) as exc:
                return bad(str(exc))
        return value

    def _dataclass(self, cls: type, table: Mapping[str, Any], key: str, problems: list[Problem]) -> Any:
        hints = _hints(cls)
        flds = [f for f in dataclasses.fields(cls) if f.init]
        names = [f.name for f in flds]
        table_checks = self.checks.get(cls, {})
        defaults = self.defaults.get(cls, {})
        n = len(problems)
        kwargs: dict[str, Any] = {}
        for k in table:
            if k not in names:
                problems.append((join(key, str(k) or '""'), f"unknown key (known: {', '.join(names)})"))
        for f in flds:
            fkey = join(key, f.name)
            if f.name not in table:
                if f.name in defaults:
                    kwargs[f.name] = defaults[f.name]
                elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                    problems.append((fkey, "missing required key"))
                continue
            own = table_checks.get(f.name, ())
            checks = _field_checks(f) + (tuple(own) if isinstance(own, (tuple, list)) else (own,))
            v = self._coerce(table[f.name], hints.get(f.name, Any), fkey, problems, checks)
            if v is _BAD:
                continue
            found = [] if v is None else _run([c for c in checks if c is not OWN_NUMBERS], v, fkey)
            if found:
                problems.extend(found)
                continue
            kwargs[f.name] = v
        if len(problems) > n:
            return _BAD
        obj = self._construct(cls, kwargs, key, names, problems)
        if obj is _BAD:
            return _BAD
        for inv in self.invariants.get(cls, ()):
            problems.extend((join(key, k), p) for k, p in inv(obj))
        return _BAD if len(problems) > n else obj

    def _construct(self, cls: type, kwargs: Mapping[str, Any], key: str, names: list[str],
                   problems: list[Problem]) -> Any:
        """``cls(**kwargs)``; the class' own check failing is mapped to the key it names.

        A class' own checks stop at the first problem: then each key is tried alone on the
        defaults, to report every key that is wrong by itself (then the whole error if none is).
        """
        whole = self._try(cls, kwargs, key, names)
        if not isinstance(whole, list):
            return whole
        alone: list[Problem] = []
        if len(kwargs) >= 2:
            required = {f.name for f in dataclasses.fields(cls) if f.init and f.default is dataclasses.MISSING
                        and f.default_factory is dataclasses.MISSING}
            base = {k: v for k, v in kwargs.items() if k in required}
            for k, v in kwargs.items():
                got = self._try(cls, {**base, k: v}, key, names)
                if isinstance(got, list):
                    alone.extend(p for p in got if p not in alone)
        if not alone:
            problems.extend(whole)
        else:
            problems.extend(alone)
            problems.extend(p for p in whole if p[0] not in {a[0] for a in alone})
        return _BAD

    def _try(self, cls: type, kwargs: Mapping[str, Any], key: str, names: list[str]) -> Any:
        """``cls(**kwargs)``, or its problems: this schema's own error keeps its keys (they are the
        file's); any other error's message is put at the field it names (else at ``key``)."""
        try:
            return cls(**kwargs)
        except self.error as exc:
            return list(exc.problems)
        except (TypeError, ValueError, OverflowError) as exc:
            msg = str(exc)
            if key and (msg.startswith(f"{key}.") or msg.startswith(f"{key}:")):
                k, p = _split(msg)
                if k:
                    return [(k, p)]
            bad = _field_named(msg, names, cls)
            return [(join(key, bad) if bad else key, msg)]


@functools.lru_cache(maxsize=None)
def _hints(cls: type) -> dict[str, Any]:
    """A dataclass' resolved annotations (resolved once per class)."""
    return typing.get_type_hints(cls)


def _field_named(msg: str, names: list[str], cls: type) -> str | None:
    """The field a dataclass' error message is about: ``Class.field`` first, else a whole-word field name."""
    m = re.search(rf"\b{re.escape(cls.__name__)}\.(\w+)", msg)
    if m and m.group(1) in names:
        return m.group(1)
    return next((n for n in sorted(names, key=len, reverse=True) if re.search(rf"\b{re.escape(n)}\b", msg)), None)


def _describe(tp: Any) -> str:
    """A type annotation in the file's words."""
    words = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    return " or ".join(words.get(a, getattr(a, "__name__", str(a))) for a in args) or str(tp)
