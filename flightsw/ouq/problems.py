"""OUQ problem definition (Section V, Eq. 21-23): independent bounded inputs, constants, a response.

An :class:`OUQProblem` says: the inputs ``X_j`` are independent, ``X_j`` lies in
``[lower, upper]`` and optionally ``E[X_j] = m_j`` (or ``<=``, ``>=``); the
response ``P_non(X, constants)`` fails when it exceeds ``threshold``.  The
bounds ``U = sup mu[P_non > threshold]`` and ``L = inf mu[...]`` over all such
product measures are computed in :mod:`flightsw.ouq.bounds`.

Problems come from the Python API or from a TOML / JSON file::

    response = "steady_flight"
    threshold = 1.0
    [constants]
    v_m_s = 5.0
    ...
    [inputs.eta]
    bounds = [0.05, 0.15]
    mean = 0.10            # or mean_max = ... (E <= m), mean_min = ... (E >= m)

Optional top-level keys: ``name``, ``description``, ``epsilon`` (admissible
failure probability of Eq. 21), ``monotone`` (table argument -> +1/-1/0 for a
user response) and an ``[inverse]`` table (``variable``, ``direction`` =
"max"|"min", ``bracket`` = [lo, hi], ``tol``) for the certified-speed
question.  ``response`` names a response of the shipped library
(:data:`flightsw.ouq.responses.RESPONSES`) or one registered by an installed
package under the entry-point group ``flightsw.ouq_responses`` (a
:class:`Response` or a callable taking keyword arrays); a file can never make
the program import an arbitrary module or call an arbitrary function.  Every
number is finite with magnitude at most :data:`MAX_MAGNITUDE`, at least one
input is uncertain, and a response's own limits (e.g. the trajectory's number
of steps) are checked before solving.  A file is checked by :mod:`flightsw.schema`:
one :class:`ProblemError` lists every problem, each with its key.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from flightsw.ouq.responses import RESPONSES, Response, response_from_callable
from flightsw import schema
from flightsw.records import finite_number
from flightsw.schema import SchemaError

RELATIONS = ("==", "<=", ">=")
#: Largest magnitude of any number in a problem (SI units: 1e12 W is far above any vehicle).
MAX_MAGNITUDE = 1e12
#: Entry-point group under which installed packages register extra responses by name.
ENTRY_POINT_GROUP = "flightsw.ouq_responses"


def _finite(v: Any) -> bool:
    """A finite real number of magnitude at most MAX_MAGNITUDE (not a bool)."""
    return finite_number(v, MAX_MAGNITUDE)


class ProblemError(SchemaError):
    """A problem definition is malformed; one ``key.path: problem`` line per problem."""


@dataclass(frozen=True)
class Input:
    """One uncertain input X_j in [lower, upper] with an optional mean constraint.

    relation "==" means E[X_j] = mean, "<=" means E[X_j] <= mean, ">=" E[X_j] >= mean.
    ``mean=None``: no moment constraint (the reduction theorem then allows one Dirac mass).
    Units are those of the response argument of the same name.
    """

    name: str
    lower: float
    upper: float
    mean: float | None = None
    relation: str = "=="

    def __post_init__(self) -> None:
        found = _input_problems(self.lower, self.upper, self.mean, self.relation)
        if found:
            raise ProblemError(problems=[(schema.join(f"inputs.{self.name}", k), p) for k, p in found])

    @property
    def n_constraints(self) -> int:
        """Number of generalized-moment constraints on mu_j (the reduction theorem allows n+1 Diracs)."""
        return 0 if self.mean is None else 1

    @property
    def width(self) -> float:
        return self.upper - self.lower


def _input_problems(lower: float, upper: float, mean: float | None, relation: str) -> list[tuple[str, str]]:
    """Problems of one input's bounds and mean, keyed relative to ``inputs.NAME``."""
    out: list[tuple[str, str]] = []
    for v in (lower, upper):
        if not _finite(v):
            out.append(("bounds", f"expected finite numbers (|x| <= {MAX_MAGNITUDE:g}), got {v!r}"))
    if out:
        return out[:1]
    if lower > upper:
        out.append(("bounds", f"lower {lower!r} is above upper {upper!r}"))
    if relation not in RELATIONS:
        out.append(("relation", f"must be one of {RELATIONS}, got {relation!r}"))
    if mean is not None:
        m = mean
        if not _finite(m):
            out.append(("mean", f"expected a finite number, got {m!r}"))
        elif relation == "==" and not (lower <= m <= upper):
            out.append(("mean", f"{m!r} is outside bounds [{lower!r}, {upper!r}]"))
        elif relation == "<=" and m < lower:
            out.append(("mean_max", f"{m!r} is below the lower bound {lower!r} (infeasible)"))
        elif relation == ">=" and m > upper:
            out.append(("mean_min", f"{m!r} is above the upper bound {upper!r} (infeasible)"))
    return out


@dataclass(frozen=True)
class InverseSpec:
    """The inverse question: extremal ``variable`` (a constant, or an input's mean) with U <= epsilon.

    direction "max": largest value (speed, acceleration); "min": smallest (efficiency).
    """

    variable: str = "v_m_s"
    direction: str = "max"
    bracket: tuple[float, float] = (0.0, 30.0)
    tol: float = 1e-3


@dataclass(frozen=True)
class OUQProblem:
    """inputs (independent), constants, response, failure threshold (Eq. 21: P[P_non > threshold])."""

    inputs: tuple[Input, ...]
    response: Response
    constants: Mapping[str, float] = field(default_factory=dict)
    threshold: float = 1.0
    epsilon: float = 0.0
    name: str = ""
    description: str = ""
    inverse: InverseSpec | None = None
    monotone_override: Mapping[str, int] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "inputs", tuple(self.inputs))
        object.__setattr__(self, "constants", dict(self.constants))
        found = self.problems()
        if found:
            raise ProblemError(problems=found)

    def problems(self) -> list[tuple[str, str]]:
        """Every inconsistency of the problem as a whole, ``(key, problem)``; [] when it is sound."""
        out: list[tuple[str, str]] = []
        names = [i.name for i in self.inputs]
        if not names:
            out.append(("inputs", "at least one uncertain input is needed (none given)"))
        for dup in sorted({n for n in names if names.count(n) > 1}):
            out.append((f"inputs.{dup}", "defined twice"))
        for k, v in self.constants.items():
            if not _finite(v):
                out.append((f"constants.{k}", f"expected a finite number (|x| <= {MAX_MAGNITUDE:g}), got {v!r}"))
            elif k in names:
                out.append((f"constants.{k}", "also defined as an input"))
        if not _finite(self.threshold):
            out.append(("threshold", f"expected a finite number, got {self.threshold!r}"))
        if not (_finite(self.epsilon) and 0.0 <= self.epsilon <= 1.0):
            out.append(("epsilon", f"must be in [0, 1], got {self.epsilon!r}"))
        args = self.response.arguments
        given = set(names) | set(self.constants)
        if args is not None:
            for k in sorted(given - set(args)):
                where = "inputs" if k in names else "constants"
                out.append((f"{where}.{k}", f"not an argument of response {self.response.name!r} "
                                            f"(arguments: {', '.join(args)})"))
            for a in args:
                if a not in given and a not in self.response.defaults:
                    out.append((f"constants.{a}", f"missing (response {self.response.name!r} "
                                                  "needs it as a constant or an input)"))
        check = getattr(self.response, "check", None)
        if check is not None and not out:
            for arg, why in check({**dict(self.response.defaults), **self.constants}, tuple(names)):
                out.append((f"{'inputs' if arg in names else 'constants'}.{arg}", why))
        inv = self.inverse
        if inv is not None:
            if inv.direction not in ("max", "min"):
                out.append(("inverse.direction", f"must be 'max' or 'min', got {inv.direction!r}"))
            if inv.variable not in given:
                out.append(("inverse.variable", f"{inv.variable!r} is neither a constant nor an input"))
            lo, hi = inv.bracket
            if not (_finite(lo) and _finite(hi) and lo < hi):
                out.append(("inverse.bracket", f"need finite lo < hi, got {inv.bracket!r}"))
            if not (_finite(inv.tol) and inv.tol > 0):
                out.append(("inverse.tol", f"must be a finite number > 0, got {inv.tol!r}"))
        return out

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(i.name for i in self.inputs)

    def input(self, name: str) -> Input:
        for i in self.inputs:
            if i.name == name:
                return i
        raise KeyError(name)

    def monotone_signs(self) -> dict[str, int]:
        """Sign of dP_non/dX_j over the box for each input (+1, -1, or 0 = unknown / not monotone)."""
        ranges: dict[str, tuple[float, float]] = {k: (float(v), float(v)) for k, v in self.constants.items()}
        for i in self.inputs:
            ranges[i.name] = (i.lower, i.upper)
        signs = dict(self.response.monotone_signs(ranges))
        if self.monotone_override:
            signs.update({k: int(v) for k, v in self.monotone_override.items()})
        return {i.name: int(signs.get(i.name, 0)) for i in self.inputs}

    def with_constant(self, name: str, value: float) -> "OUQProblem":
        import dataclasses
        c = dict(self.constants)
        c[name] = float(value)
        return dataclasses.replace(self, constants=c)

    def with_input(self, inp: Input) -> "OUQProblem":
        import dataclasses
        return dataclasses.replace(self, inputs=tuple(inp if i.name == inp.name else i for i in self.inputs))

    def evaluate(self, **values: Any):
        """P_non at the given input values (constants filled in); arrays broadcast."""
        kw = dict(self.constants)
        kw.update(values)
        return self.response(kw)


# --- files ------------------------------------------------------------------

def registered_responses() -> dict[str, Any]:
    """Entry points of the group ``flightsw.ouq_responses`` by name (installed packages' responses)."""
    from importlib.metadata import entry_points
    try:
        return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}
    except Exception:  # noqa: BLE001 - a broken distribution's metadata: no registered responses
        return {}


def _resolve_response(spec: Any, key: str = "response") -> Response:
    """The library's response ``spec`` or a registered entry point's: never an arbitrary import."""
    if not isinstance(spec, str) or not spec:
        raise ProblemError(f"{key}: expected a response name, got {spec!r}")
    if spec in RESPONSES:
        return RESPONSES[spec]
    registered = registered_responses()
    ep = registered.get(spec)
    if ep is None:
        extra = f"; registered: {', '.join(sorted(registered))}" if registered else ""
        raise ProblemError(f"{key}: unknown response {spec!r} (library: {', '.join(sorted(RESPONSES))}{extra}; "
                           f"a package can register more under the entry-point group {ENTRY_POINT_GROUP!r}; "
                           "a problem file cannot name a module or function)")
    try:
        func: Callable[..., Any] = ep.load()
    except Exception as exc:  # noqa: BLE001 - the registering package is broken: say so, do not crash
        raise ProblemError(f"{key}: registered response {spec!r} ({ep.value}) cannot be loaded: "
                           f"{type(exc).__name__}: {exc}") from None
    if isinstance(func, Response):
        return func
    if not callable(func):
        raise ProblemError(f"{key}: registered response {spec!r} ({ep.value}) is not callable")
    return response_from_callable(func, name=spec)


def _response_problem(spec: str) -> str | None:
    try:
        _resolve_response(spec)
    except ProblemError as exc:
        return exc.problems[0][1]
    return None


def _input_file_problems(f: "_InputFile") -> list[tuple[str, str]]:
    given = [k for k in ("mean", "mean_max", "mean_min") if getattr(f, k) is not None]
    if len(given) > 1:
        return [(given[1], "give only one of mean, mean_max, mean_min")]
    rel = {"mean": "==", "mean_max": "<=", "mean_min": ">="}[given[0]] if given else "=="
    return _input_problems(f.bounds[0], f.bounds[1], getattr(f, given[0]) if given else None, rel)


@dataclass(frozen=True)
class _InputFile:
    """One ``[inputs.NAME]`` table of a problem file."""

    bounds: tuple[float, float]
    mean: float | None = None          # E[X] = mean
    mean_max: float | None = None      # E[X] <= mean_max
    mean_min: float | None = None      # E[X] >= mean_min

    def to_input(self, name: str) -> Input:
        for key, rel in (("mean", "=="), ("mean_max", "<="), ("mean_min", ">=")):
            if getattr(self, key) is not None:
                return Input(name, self.bounds[0], self.bounds[1], getattr(self, key), rel)
        return Input(name, self.bounds[0], self.bounds[1])


@dataclass(frozen=True)
class _ProblemFile:
    """The shape of a problem file (see the module doc)."""

    response: str = field(metadata={"check": (schema.non_empty, _response_problem)})
    threshold: float = 1.0
    epsilon: float = field(default=0.0, metadata={"check": schema.in_range(0.0, 1.0)})
    constants: Mapping[str, float] = field(default_factory=dict)
    inputs: Mapping[str, _InputFile] = field(default_factory=dict)
    name: str = ""
    description: str = ""
    inverse: InverseSpec | None = None
    monotone: Mapping[str, int] | None = field(default=None, metadata={"check": schema.each(schema.one_of(-1, 0, 1))})


#: The problem file's schema: every number finite with |x| <= MAX_MAGNITUDE, every problem at once.
SCHEMA = schema.Schema(
    checks={InverseSpec: {"direction": schema.one_of("max", "min"), "tol": schema.in_range(0.0, lo_open=True)}},
    invariants={_InputFile: (_input_file_problems,), InverseSpec: (
        lambda inv: [("bracket", f"need lo < hi, got {list(inv.bracket)!r}")] if inv.bracket[0] >= inv.bracket[1]
        else [],)},
    numbers=schema.finite(MAX_MAGNITUDE),
    error=ProblemError,
)


def problem_from_dict(data: Mapping[str, Any], *, source: str = "<dict>") -> OUQProblem:
    """Build and validate an :class:`OUQProblem` from a parsed TOML / JSON mapping; every problem at once."""
    if not isinstance(data, Mapping):
        raise ProblemError("(top level)", f"expected a table, got {type(data).__name__}", source=source)
    f = SCHEMA.build(_ProblemFile, data, source=source)
    inverse = f.inverse if f.inverse is not None else InverseSpec() if "v_m_s" in f.constants else None
    try:
        return OUQProblem(inputs=tuple(spec.to_input(str(n)) for n, spec in f.inputs.items()),
                          response=_resolve_response(f.response), constants=dict(f.constants),
                          threshold=f.threshold, epsilon=f.epsilon, name=f.name, description=f.description,
                          inverse=inverse, monotone_override=dict(f.monotone) if f.monotone else None)
    except ProblemError as exc:
        raise exc.with_source(source) from None


def load_problem(path: str | Path) -> OUQProblem:
    """Load a problem from a ``.toml`` or ``.json`` file (errors name the file and the key)."""
    from flightsw.userfiles import UserFileError, load_document  # the file side; the rest stays pure
    p = Path(path)
    if not p.exists():
        raise ProblemError("no such problem file", source=str(p))
    try:
        data = load_document(p)
    except UserFileError as exc:
        raise ProblemError(str(exc), source=str(p)) from None
    return problem_from_dict(data, source=str(p))
