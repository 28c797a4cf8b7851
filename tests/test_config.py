"""Config: defaults, validation naming the bad key, generic dataclass building."""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass

import pytest

from flightsw.adapters.config import (Bound, ConfigError, build_params, default_text, load_settings,
                                      settings_from_mapping)


def test_default_file_parses_and_validates():
    tomllib.loads(default_text())
    s = load_settings(check_core=False)
    assert s.connection.url.startswith("udpin://")
    assert s.service.mode == "monitor"
    assert "MPC_XY_VEL_MAX" in s.bounds and "WPNAV_SPEED" in s.bounds


def test_user_file_overrides_only_given_keys(tmp_path):
    p = tmp_path / "f.toml"
    p.write_text('[service]\nmode = "active"\n[bounds.MPC_XY_VEL_MAX]\nmax = 9.0\n')
    s = load_settings(p, check_core=False)
    assert s.service.mode == "active"
    assert s.service.restore_on_exit is True           # default kept
    assert s.bounds["MPC_XY_VEL_MAX"].max == 9.0
    assert s.bounds["MPC_XY_VEL_MAX"].min == 1.0       # merged with the default entry
    assert s.source == str(p)


@pytest.mark.parametrize("doc, key", [
    ({"service": {"mode": "agressive"}}, "service.mode"),
    ({"service": {"moed": "active"}}, "service.moed"),
    ({"connection": {"url": "http://x"}}, "connection.url"),
    ({"connection": {"telemetry_rate_hz": "fast"}}, "connection.telemetry_rate_hz"),
    ({"connection": {"max_concurrent_calls": 2.5}}, "connection.max_concurrent_calls"),
    ({"connection": {"executor_workers": 2}}, "connection.executor_workers"),
    ({"connection": {"pv_current_sign": 0.5}}, "connection.pv_current_sign"),
    ({"can": {"channel": "carrier-pigeon:1"}}, "can.channel"),
    ({"journal": {"synchronous": "OFF"}}, "journal.synchronous"),
    ({"bounds": {"MPC_XY_P": {"min": 2.0, "max": 1.0}}}, "bounds.MPC_XY_P"),
    ({"bounds": {"MPC_XY_P": {"min": 0.1, "max": 1.0, "max_stp": 1}}}, "bounds.MPC_XY_P.max_stp"),
    ({"bounds": {"NEW_PARAM": {"max": 1.0}}}, "bounds.NEW_PARAM.min"),
    ({"bounds": {"MPC_XY_VEL_MAXX": {"min": 1.0, "max": 9.0}}}, "bounds.MPC_XY_VEL_MAXX"),  # in neither table
    ({"bogus": {}}, "bogus"),
    ({"service": {"restore_on_exit": "yes"}}, "service.restore_on_exit"),
])
def test_errors_name_the_key(doc, key):
    with pytest.raises(ConfigError) as ei:
        settings_from_mapping(doc, check_core=False)
    assert ei.value.key == key, str(ei.value)
    assert str(ei.value).startswith(key + ":")


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_settings(tmp_path / "nope.toml")
    p = tmp_path / "bad.toml"
    p.write_text("[service\nmode=1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_settings(p)


@dataclass(frozen=True)
class Inner:
    a: float = 1.0


@dataclass(frozen=True)
class Demo:
    gain: float = 1.0
    count: int = 3
    name: str = "x"
    flag: bool = False
    limits: tuple[float, float] = (0.0, 1.0)
    opt: float | None = None
    inner: Inner = Inner()

    def __post_init__(self):
        if self.gain < 0:
            raise ValueError("gain must be >= 0")


def test_build_params_generic():
    d = build_params(Demo, {"gain": 2, "count": 5, "limits": [0.5, 2], "opt": 3, "inner": {"a": 4}}, "policy")
    assert d == Demo(gain=2.0, count=5, limits=(0.5, 2.0), opt=3.0, inner=Inner(4.0))
    assert isinstance(d.gain, float) and isinstance(d.limits, tuple)
    for table, key in [({"gian": 1}, "policy.gian"), ({"count": 1.5}, "policy.count"),
                       ({"limits": [1]}, "policy.limits"), ({"flag": 1}, "policy.flag"),
                       ({"inner": {"b": 1}}, "policy.inner.b"), ({"gain": -1.0}, "policy.gain"),
                       ({"name": 3}, "policy.name")]:
        with pytest.raises(ConfigError) as ei:
            build_params(Demo, table, "policy")
        assert ei.value.key == key, (table, str(ei.value))


def test_bound_clamp():
    # a config bound goes through the core's write plan (the policy's and the writer's)
    from flightsw.control.write_plan import limits_of, plan_value
    b = limits_of(Bound(min=1.0, max=12.0, max_step=2.0, max_frac=0.5))
    assert plan_value(b, 0.0) == 1.0
    assert plan_value(b, 20.0) == 12.0
    assert plan_value(b, 3.0, present=10.0) == 8.0                  # step limit
    assert plan_value(b, 2.0, present=10.0, original=10.0) == 8.0
    assert plan_value(b, 4.5, present=5.5, original=10.0) == 5.0    # 50 % of the original
    assert b.contains(1.0) and not b.contains(12.5)
    assert math.isinf(Bound(0, 1).max_step)


def test_core_params_when_available():
    """The real core classes, once they exist, build from the [estimator]/[monitor]/[policy] tables."""
    from flightsw.adapters.config import param_class
    s = load_settings(check_core=True)  # empty tables -> the core's defaults
    for sec in ("estimator", "monitor", "policy"):
        cls = param_class(sec)
        if cls is None:
            continue
        from flightsw.adapters.config import core_params
        assert isinstance(core_params(s, sec), cls)
        with pytest.raises(ConfigError) as ei:
            core_params(s.with_overrides(**{sec: {"no_such_field_xyz": 1}}), sec)
        assert ei.value.key == f"{sec}.no_such_field_xyz"


def test_deploy_example_config_is_valid():
    from pathlib import Path
    p = Path(__file__).resolve().parents[1] / "deploy" / "flightsw-companion.toml"
    s = load_settings(p)
    assert s.connection.url.startswith("serial:///dev/")
    assert s.can.channel == "socketcan:can0"
    assert s.bounds["MPC_XY_VEL_MAX"].max == 8.0


def test_one_file_lists_every_problem_with_its_key_path(tmp_path):
    """Three errors in three tables and an unknown key: one ConfigError lists all four (issue 13)."""
    p = tmp_path / "three.toml"
    p.write_text('[connection]\ntelemetry_rate_hz = "fast"\ncolour = 3\n[service]\nmode = "wild"\n'
                 '[journal]\nflush_interval_s = -1.0\n')
    with pytest.raises(ConfigError) as ei:
        load_settings(p, check_core=False)
    keys = [k for k, _ in ei.value.problems]
    assert sorted(keys) == ["connection.colour", "connection.telemetry_rate_hz", "journal.flush_interval_s",
                            "service.mode"], str(ei.value)
    lines = str(ei.value).splitlines()
    assert len(lines) == 4 and all(any(ln.startswith(k + ": ") for ln in lines) for k in keys), lines
    assert "connection.colour: unknown key (known: url, autopilot, system_wait_s," in str(ei.value)
