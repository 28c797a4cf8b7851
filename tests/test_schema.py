"""flightsw.schema: the one validator of the four user files (issue 13)."""
from __future__ import annotations

import math
import pickle
from dataclasses import dataclass, field

import pytest

from flightsw import schema
from flightsw.adapters.config import ConfigError
from flightsw.ouq.problems import ProblemError
from flightsw.schema import Schema, SchemaError
from flightsw.vehicle import VehicleError
from sim_hil.scenario import ScenarioError


@dataclass(frozen=True)
class Leg:
    t_s: float
    speed_m_s: float | None = field(default=None, metadata={"check": schema.in_range(0.0)})


@dataclass(frozen=True)
class Plan:
    name: str
    mode: str = field(default="a", metadata={"check": schema.one_of("a", "b")})
    gain: float = 1.0
    until_s: float = field(default=math.inf, metadata={"check": schema.OWN_NUMBERS})
    legs: tuple[Leg, ...] = ()
    weights: dict[str, float] = field(default_factory=dict)


SCHEMA = Schema(checks={Plan: {"gain": schema.in_range(0.0, 10.0, lo_open=True)}},
                invariants={Leg: (lambda leg: [("t_s", "must follow speed")] if leg.t_s < 0 else [],)},
                numbers=schema.finite(1e6))


def test_every_problem_at_once_with_key_paths():
    doc = {"mode": "c", "gain": 0.0, "legs": [{"t_s": 1.0}, {"speed_m_s": -1.0}, {"t_s": "x"}, {"t_s": -1.0}],
           "weights": {"w": 1e9}, "colour": 1}
    with pytest.raises(SchemaError) as ei:
        SCHEMA.build(Plan, doc, "plan")
    assert ei.value.problems == [
        ("plan.colour", "unknown key (known: name, mode, gain, until_s, legs, weights)"),
        ("plan.name", "missing required key"),
        ("plan.mode", "must be one of a, b, got 'c'"),
        ("plan.gain", "must be in (0, 10], got 0.0"),
        ("plan.legs[1].t_s", "missing required key"),
        ("plan.legs[1].speed_m_s", "must be >= 0, got -1.0"),
        ("plan.legs[2].t_s", "expected a number, got 'x'"),
        ("plan.legs[3].t_s", "must follow speed"),
        ("plan.weights.w", "must be finite with magnitude at most 1e+06, got 1000000000.0"),
    ]
    assert str(ei.value).splitlines()[0] == "plan.colour: unknown key (known: name, mode, gain, until_s, legs, weights)"


def test_coercion_and_the_number_policy():
    p = SCHEMA.build(Plan, {"name": "n", "gain": 2, "legs": [{"t_s": 3}], "until_s": math.inf})
    assert p == Plan("n", gain=2.0, legs=(Leg(3.0),)) and isinstance(p.gain, float) and p.until_s == math.inf
    for bad in (math.nan, True, 10**400):
        with pytest.raises(SchemaError, match="plan.gain"):
            SCHEMA.build(Plan, {"name": "n", "gain": bad}, "plan")


def test_error_constructors_and_formats():
    e = SchemaError("a.b[0]: must be > 0")            # one message, as code raises them
    assert e.problems == [("a.b[0]", "must be > 0")] and e.key == "a.b[0]" and str(e) == "a.b[0]: must be > 0"
    assert SchemaError("a sentence without a key").problems == [("", "a sentence without a key")]
    assert str(SchemaError("x", "bad")) == "x: bad"
    both = ConfigError.combine([ConfigError("x", "bad"), ConfigError("y", "worse")])
    assert isinstance(both, ConfigError) and str(both) == "x: bad\ny: worse"
    src = both.with_source("f.toml")
    assert str(src) == "f.toml: x: bad\nf.toml: y: worse" and src.problems == both.problems
    back = pickle.loads(pickle.dumps(src))
    assert type(back) is ConfigError and str(back) == str(src)
    for cls in (ConfigError, VehicleError, ProblemError, ScenarioError):
        assert issubclass(cls, SchemaError) and issubclass(cls, ValueError)


def test_one_of_does_not_take_a_bool_for_a_number():
    assert schema.one_of(-1, 0, 1)(True) is not None and schema.one_of(-1, 0, 1)(1) is None
