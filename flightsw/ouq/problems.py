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
of steps) are checked before solving.  Every error names the offending key.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from flightsw.ouq.responses import RESPONSES, Response, response_from_callable
from flightsw.records import finite_number

RELATIONS = ("==", "<=", ">=")
#: Largest magnitude of any number in a problem (SI units: 1e12 W is far above any vehicle).
MAX_MAGNITUDE = 1e12
#: Entry-point group under which installed packages register extra responses by name.
ENTRY_POINT_GROUP = "flightsw.ouq_responses"


def _finite(v: Any) -> bool:
    """A finite real number of magnitude at most MAX_MAGNITUDE (not a bool)."""
    return finite_number(v, MAX_MAGNITUDE)


class ProblemError(ValueError):
    """A problem definition is malformed; the message starts with the offending key."""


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
        key = f"inputs.{self.name}"
        for label, v in (("bounds", self.lower), ("bounds", self.upper)):
            if not _finite(v):
                raise ProblemError(f"{key}.{label}: expected finite numbers (|x| <= {MAX_MAGNITUDE:g}), got {v!r}")
        if self.lower > self.upper:
            raise ProblemError(f"{key}.bounds: lower {self.lower!r} is above upper {self.upper!r}")
        if self.relation not in RELATIONS:
            raise ProblemError(f"{key}.relation: must be one of {RELATIONS}, got {self.relation!r}")
        if self.mean is not None:
            m = self.mean
            if not _finite(m):
                raise ProblemError(f"{key}.mean: expected a finite number, got {m!r}")
            if self.relation == "==" and not (self.lower <= m <= self.upper):
                raise ProblemError(f"{key}.mean: {m!r} is outside bounds [{self.lower!r}, {self.upper!r}]")
            if self.relation == "<=" and m < self.lower:
                raise ProblemError(f"{key}.mean_max: {m!r} is below the lower bound {self.lower!r} (infeasible)")
            if self.relation == ">=" and m > self.upper:
                raise ProblemError(f"{key}.mean_min: {m!r} is above the upper bound {self.upper!r} (infeasible)")

    @property
    def n_constraints(self) -> int:
        """Number of generalized-moment constraints on mu_j (the reduction theorem allows n+1 Diracs)."""
        return 0 if self.mean is None else 1

    @property
    def width(self) -> float:
        return self.upper - self.lower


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
        names = [i.name for i in self.inputs]
        if not names:
            raise ProblemError("inputs: at least one uncertain input is needed (none given)")
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})[0]
            raise ProblemError(f"inputs.{dup}: defined twice")
        for k, v in self.constants.items():
            if not _finite(v):
                raise ProblemError(f"constants.{k}: expected a finite number (|x| <= {MAX_MAGNITUDE:g}), got {v!r}")
            if k in names:
                raise ProblemError(f"constants.{k}: also defined as an input")
        if not _finite(self.threshold):
            raise ProblemError(f"threshold: expected a finite number, got {self.threshold!r}")
        if not (_finite(self.epsilon) and 0.0 <= self.epsilon <= 1.0):
            raise ProblemError(f"epsilon: must be in [0, 1], got {self.epsilon!r}")
        args = self.response.arguments
        if args is not None:
            given = set(names) | set(self.constants)
            for k in sorted(given - set(args)):
                where = "inputs" if k in names else "constants"
                raise ProblemError(f"{where}.{k}: not an argument of response {self.response.name!r} "
                                   f"(arguments: {', '.join(args)})")
            missing = [a for a in args if a not in given and a not in self.response.defaults]
            if missing:
                raise ProblemError(f"constants.{missing[0]}: missing (response {self.response.name!r} "
                                   f"needs it as a constant or an input)")
        check = getattr(self.response, "check", None)
        if check is not None:
            for arg, why in check({**dict(self.response.defaults), **self.constants}, tuple(names)):
                raise ProblemError(f"{'inputs' if arg in names else 'constants'}.{arg}: {why}")
        if self.inverse is not None:
            if self.inverse.direction not in ("max", "min"):
                raise ProblemError(f"inverse.direction: must be 'max' or 'min', got {self.inverse.direction!r}")
            if self.inverse.variable not in set(names) | set(self.constants):
                raise ProblemError(f"inverse.variable: {self.inverse.variable!r} is neither a constant nor an input")
            lo, hi = self.inverse.bracket
            if not (_finite(lo) and _finite(hi) and lo < hi):
                raise ProblemError(f"inverse.bracket: need finite lo < hi, got {self.inverse.bracket!r}")
            if not (_finite(self.inverse.tol) and self.inverse.tol > 0):
                raise ProblemError(f"inverse.tol: must be a finite number > 0, got {self.inverse.tol!r}")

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

_TOP_KEYS = {"response", "threshold", "constants", "inputs", "epsilon", "name", "description",
             "inverse", "monotone"}
_INPUT_KEYS = {"bounds", "mean", "mean_max", "mean_min"}
_INVERSE_KEYS = {"variable", "direction", "bracket", "tol"}


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ProblemError(f"{key}: expected a number, got {value!r}")
    if not _finite(value):
        raise ProblemError(f"{key}: must be finite with magnitude at most {MAX_MAGNITUDE:g}, got {value!r}")
    return float(value)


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


def problem_from_dict(data: Mapping[str, Any], *, source: str = "<dict>") -> OUQProblem:
    """Build and validate an :class:`OUQProblem` from a parsed TOML / JSON mapping."""
    try:
        return _problem_from_dict(data)
    except ProblemError as exc:
        raise ProblemError(f"{source}: {exc}") from None


def _problem_from_dict(data: Mapping[str, Any]) -> OUQProblem:
    if not isinstance(data, Mapping):
        raise ProblemError(f"(top level): expected a table, got {type(data).__name__}")
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ProblemError(f"{sorted(unknown)[0]}: unknown key (known: {', '.join(sorted(_TOP_KEYS))})")
    if "response" not in data:
        raise ProblemError("response: missing required key")
    response = _resolve_response(data["response"])
    threshold = _number(data.get("threshold", 1.0), "threshold")
    epsilon = _number(data.get("epsilon", 0.0), "epsilon")
    consts_raw = data.get("constants", {})
    if not isinstance(consts_raw, Mapping):
        raise ProblemError("constants: expected a table")
    constants = {str(k): _number(v, f"constants.{k}") for k, v in consts_raw.items()}
    inputs_raw = data.get("inputs", {})
    if not isinstance(inputs_raw, Mapping):
        raise ProblemError("inputs: expected a table of tables")
    inputs: list[Input] = []
    for name, spec in inputs_raw.items():
        key = f"inputs.{name}"
        if not isinstance(spec, Mapping):
            raise ProblemError(f"{key}: expected a table with 'bounds' (and 'mean', 'mean_max' or 'mean_min')")
        bad = set(spec) - _INPUT_KEYS
        if bad:
            raise ProblemError(f"{key}.{sorted(bad)[0]}: unknown key (known: {', '.join(sorted(_INPUT_KEYS))})")
        if "bounds" not in spec:
            raise ProblemError(f"{key}.bounds: missing required key")
        b = spec["bounds"]
        if not isinstance(b, (list, tuple)) or len(b) != 2:
            raise ProblemError(f"{key}.bounds: expected [lower, upper], got {b!r}")
        lo, hi = _number(b[0], f"{key}.bounds"), _number(b[1], f"{key}.bounds")
        given = [k for k in ("mean", "mean_max", "mean_min") if k in spec]
        if len(given) > 1:
            raise ProblemError(f"{key}.{given[1]}: give only one of mean, mean_max, mean_min")
        mean, rel = None, "=="
        if given:
            mean = _number(spec[given[0]], f"{key}.{given[0]}")
            rel = {"mean": "==", "mean_max": "<=", "mean_min": ">="}[given[0]]
        inputs.append(Input(str(name), lo, hi, mean, rel))
    inverse = None
    if "inverse" in data:
        inv = data["inverse"]
        if not isinstance(inv, Mapping):
            raise ProblemError("inverse: expected a table")
        bad = set(inv) - _INVERSE_KEYS
        if bad:
            raise ProblemError(f"inverse.{sorted(bad)[0]}: unknown key (known: {', '.join(sorted(_INVERSE_KEYS))})")
        br = inv.get("bracket", [0.0, 30.0])
        if not isinstance(br, (list, tuple)) or len(br) != 2:
            raise ProblemError(f"inverse.bracket: expected [lo, hi], got {br!r}")
        inverse = InverseSpec(
            variable=str(inv.get("variable", "v_m_s")),
            direction=str(inv.get("direction", "max")),
            bracket=(_number(br[0], "inverse.bracket"), _number(br[1], "inverse.bracket")),
            tol=_number(inv.get("tol", 1e-3), "inverse.tol"),
        )
    elif "v_m_s" in constants:
        inverse = InverseSpec()
    mono = data.get("monotone")
    if mono is not None:
        if not isinstance(mono, Mapping):
            raise ProblemError("monotone: expected a table argument -> +1 / -1 / 0")
        for k, v in mono.items():
            if v not in (-1, 0, 1) or isinstance(v, bool):
                raise ProblemError(f"monotone.{k}: expected +1, -1 or 0, got {v!r}")
    name = data.get("name", "")
    desc = data.get("description", "")
    for k, v in (("name", name), ("description", desc)):
        if not isinstance(v, str):
            raise ProblemError(f"{k}: expected a string, got {v!r}")
    return OUQProblem(inputs=tuple(inputs), response=response, constants=constants, threshold=threshold,
                      epsilon=epsilon, name=name, description=desc, inverse=inverse,
                      monotone_override=dict(mono) if mono else None)


def load_problem(path: str | Path) -> OUQProblem:
    """Load a problem from a ``.toml`` or ``.json`` file (errors name the file and the key)."""
    from flightsw.userfiles import UserFileError, load_document  # the file side; the rest stays pure
    p = Path(path)
    if not p.exists():
        raise ProblemError(f"{p}: no such problem file")
    try:
        data = load_document(p)
    except UserFileError as exc:
        raise ProblemError(f"{p}: {exc}") from None
    return problem_from_dict(data, source=str(p))
