"""Hostile inputs (issue 16): every file or value a user gives ends in a clear error, never a traceback or a hang.

Three layers:

* limits: the values issue 16 found accepted (``monitor.epsilon = 5``, ``verify_rel_tol = 1e9``,
  ``heartbeat_timeout_s = inf``, bounds of +-1e308, ``executor_workers = 99999999999999999``,
  reversed ranges) are refused by the config, by the core's own parameter classes, by vehicle and
  scenario files, all problems of a file at once, each naming its dotted key;
* fuzzers (Hypothesis, derandomized by tests/conftest.py): random and mutated config documents,
  OUQ problem documents and raw bytes give a valid object or the loader's own error naming a key,
  never another exception, each example within a time limit;
* the CLI in a subprocess, as an operator runs it: non-zero exit, a one-line ``error`` and no
  "Traceback" for bad config, problem, journal, log and scheduler inputs, and no hang (a trajectory
  of 1e7 s, a FIFO given as a log).
"""
from __future__ import annotations

import json
import math
import os
import socket
import sqlite3
import subprocess
import sys
import textwrap
import time
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flightsw.adapters.config import ConfigError, Settings, load_settings, settings_from_mapping
from flightsw.adapters.journal import Journal
from flightsw.control.policy import PolicyParams
from flightsw.pipeline import PipelineConfig
from flightsw.estimation.params import EstimatorParams
from flightsw.ouq.bounds import solve
from flightsw.ouq.monitor import MonitorParams
from flightsw.ouq.problems import OUQProblem, ProblemError, load_problem, problem_from_dict
from flightsw.vehicle import VehicleError, load_vehicle, shipped_vehicle_path, vehicle_from_dict
from sim_hil.scenario import ScenarioError, load_scenario, scenario_from_dict

CAMPAIGN = ('tracebacks', 'hangs', 'nan')  # checked invariants: tests/fault/conftest.py

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable
#: per-example ceiling of the fuzzers [ms]: a parse and a validation take a few ms
FUZZ_DEADLINE_MS = 3000


def _examples(n: int) -> int:
    """n examples in the suite's default profile, more under ``--hypothesis-profile=explore``."""
    return max(n, settings().max_examples)


#: the shipped Section VII sphere problem: the base the problem fuzzer mutates
SECTION7 = tomllib.loads((ROOT / "examples" / "ouq" / "section7_sphere_steady.toml").read_text())


# --- limits: config ------------------------------------------------------------------------------

@pytest.mark.parametrize("doc, key", [
    ({"monitor": {"epsilon": 5.0}}, "monitor.epsilon"),
    ({"monitor": {"epsilon": -0.5}}, "monitor.epsilon"),
    ({"monitor": {"speed_bracket_m_s": [25.0, 0.0]}}, "monitor.speed_bracket_m_s"),
    ({"monitor": {"irradiance_bounds_w_m2": [1000.0, 600.0]}}, "monitor.irradiance_bounds_w_m2"),
    ({"write": {"verify_rel_tol": 1e9}}, "write.verify_rel_tol"),
    ({"write": {"verify_abs_tol": 1e9}}, "write.verify_abs_tol"),
    ({"write": {"verify_rel_tol": 0.0}}, "write.verify_rel_tol"),
    ({"write": {"retries": 10**12}}, "write.retries"),
    ({"connection": {"heartbeat_timeout_s": math.inf}}, "connection.heartbeat_timeout_s"),
    ({"connection": {"param_timeout_s": 1e300}}, "connection.param_timeout_s"),
    ({"connection": {"telemetry_rate_hz": 1e9}}, "connection.telemetry_rate_hz"),
    ({"connection": {"executor_workers": 99999999999999999}}, "connection.executor_workers"),
    ({"connection": {"max_concurrent_calls": 10**9, "executor_workers": 64}}, "connection.max_concurrent_calls"),
    ({"journal": {"flush_interval_s": math.inf}}, "journal.flush_interval_s"),
    ({"service": {"min_write_interval_s": -1.0}}, "service.min_write_interval_s"),
    ({"bounds": {"MPC_XY_P": {"min": -1e308, "max": 1e308}}}, "bounds.MPC_XY_P.min"),
    ({"bounds": {"MPC_XY_VEL_MAX": {"min": -5.0, "max": 5.0}}}, "bounds.MPC_XY_VEL_MAX.min"),
    ({"bounds": {"MPC_XY_VEL_MAX": {"min": 100.0, "max": 200.0}}}, "bounds.MPC_XY_VEL_MAX"),
    ({"bounds": {"MPC_XY_P": {"min": 0.5, "max": 1.0, "max_step": 1e300}}}, "bounds.MPC_XY_P.max_step"),
    ({"estimator": {"stale_timeout_s": math.inf}}, "estimator.stale_timeout_s"),
    ({"policy": {"epsilon_fail": 1.0}}, "policy.epsilon_fail"),
    ({"policy": {"recover_dwell_s": math.inf}}, "policy.recover_dwell_s"),
])
def test_config_refuses_values_that_switch_safety_off(doc, key):
    with pytest.raises(ConfigError) as ei:
        settings_from_mapping(doc)
    assert key in [k for k, _ in ei.value.problems], str(ei.value)


def test_config_reports_every_problem_at_once():
    doc = {"monitor": {"epsilon": 5.0, "speed_bracket_m_s": [25.0, 0.0]},
           "write": {"verify_rel_tol": 1e9, "verify_abs_tol": -1.0},
           "connection": {"heartbeat_timeout_s": math.inf, "executor_workers": 99999999999999999},
           "bounds": {"MPC_XY_P": {"min": -1e308, "max": 1e308}}, "service": {"mood": "x"}}
    with pytest.raises(ConfigError) as ei:
        settings_from_mapping(doc)
    keys = [k for k, _ in ei.value.problems]
    for k in ("monitor.epsilon", "monitor.speed_bracket_m_s", "write.verify_rel_tol", "write.verify_abs_tol",
              "connection.heartbeat_timeout_s", "connection.executor_workers", "bounds.MPC_XY_P.min",
              "bounds.MPC_XY_P.max", "service.mood"):
        assert k in keys, (k, keys)
    assert str(ei.value).splitlines()[0].startswith(ei.value.key + ":")


def test_overrides_are_held_to_the_same_limits():
    with pytest.raises(ConfigError, match="connection.heartbeat_timeout_s"):
        load_settings(check_core=False).with_overrides(connection={"heartbeat_timeout_s": math.inf})


# --- limits: the core's own parameter classes ----------------------------------------------------

@pytest.mark.parametrize("cls, kw, field", [
    (MonitorParams, {"epsilon": 5.0}, "epsilon"),
    (MonitorParams, {"epsilon": 1.0}, "epsilon"),
    (MonitorParams, {"epsilon": -0.5}, "epsilon"),
    (MonitorParams, {"speed_bracket_m_s": (25.0, 0.0)}, "speed_bracket_m_s"),
    (MonitorParams, {"irradiance_bounds_w_m2": (1000.0, 600.0)}, "irradiance_bounds_w_m2"),
    (MonitorParams, {"irradiance_mean_w_m2": 100.0}, "irradiance_mean_w_m2"),
    (MonitorParams, {"sigma_multiple": math.inf}, "sigma_multiple"),
    (MonitorParams, {"pg_source": "guess"}, "pg_source"),
    (EstimatorParams, {"stale_timeout_s": math.inf}, "stale_timeout_s"),
    (EstimatorParams, {"max_dt_s": 1e300}, "max_dt_s"),
    (EstimatorParams, {"gate_chi2": math.inf}, "gate_chi2"),
    (PolicyParams, {"epsilon_fail": 1.0}, "epsilon_fail"),
    (PolicyParams, {"fail_confirm_s": math.inf}, "fail_confirm_s"),
    (PolicyParams, {"speed_margin": float("nan")}, "speed_margin"),
    (PipelineConfig, {"bounds": {"MPC_XY_VEL_MAX": (12.0, 1.0)}}, "MPC_XY_VEL_MAX"),   # the policy's envelope
    (PipelineConfig, {"bounds": {"NOT_A_PARAM": (0.0, 1.0)}}, "NOT_A_PARAM"),
])
def test_core_params_reject_out_of_range(cls, kw, field):
    with pytest.raises(ValueError, match=field):
        cls(**kw)
    cls()  # the defaults are inside every range


# --- limits: vehicle and scenario files -----------------------------------------------------------

def _vehicle_doc():
    from flightsw.userfiles import load_document
    return load_document(shipped_vehicle_path("section7-sphere"))


@pytest.mark.parametrize("path, value, key", [
    (("mass_kg",), 1e300, "mass_kg"),
    (("motor", "max_speed_rad_s"), 10**400, "motor.max_speed_rad_s"),
    (("rotors", "count"), 10**9, "rotors.count"),
    (("irradiance_w_m2",), 1e7, "irradiance_w_m2"),
    (("pv", "temp_coeff_isc_per_k"), 1e200, "pv.temp_coeff_isc_per_k"),
])
def test_vehicle_refuses_absurd_numbers_by_key(path, value, key):
    doc = _vehicle_doc()
    node = doc
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    with pytest.raises(VehicleError, match=key.replace(".", r"\.")):
        vehicle_from_dict(doc)


@pytest.mark.parametrize("doc, key", [
    ({"duration_s": math.inf}, "duration_s"),
    ({"irradiance": {"clouds": [{"t_start_s": math.inf, "duration_s": 1.0}]}}, r"irradiance\.clouds\[0\]\.t_start_s"),
    ({"irradiance": {"profile": "table", "table": [[0.0, math.nan]]}}, r"irradiance\.table"),
    ({"irradiance": {"random_clouds": {"rate_per_min": 1e12}}}, r"irradiance\.random_clouds\.rate_per_min"),
    ({"irradiance": {"random_clouds": {"duration_s": [60.0, 20.0]}}}, r"irradiance\.random_clouds\.duration_s"),
    ({"plant": {"rotor_torque_sign": ["x"]}}, r"plant\.rotor_torque_sign"),
    ({"seed": 10**30}, "seed"),
])
def test_scenario_refuses_absurd_numbers_by_key(doc, key):
    with pytest.raises(ScenarioError, match=key):
        scenario_from_dict(doc)


# --- OUQ problems ---------------------------------------------------------------------------------

def test_problem_file_cannot_import_a_module(tmp_path, monkeypatch):
    """A response naming module:function is refused before anything is imported or called."""
    marker = tmp_path / "imported"
    (tmp_path / "hostile_mod_h16.py").write_text(
        f"open({str(marker)!r}, 'w').write('x')\ndef f(**kw):\n    return 0.0\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    for spec in ("hostile_mod_h16:f", "os:getcwd", "builtins:eval", "os.path:join"):
        with pytest.raises(ProblemError, match="response"):
            problem_from_dict({**SECTION7, "response": spec})
    assert not marker.exists() and "hostile_mod_h16" not in sys.modules


def test_registered_entry_point_response_is_allowed(tmp_path, monkeypatch):
    """An installed package's entry point (group flightsw.ouq_responses) is the one way to add a response."""
    (tmp_path / "h16_responses.py").write_text("def ratio(pc_w, pg_w):\n    return pc_w / pg_w\n")
    dist = tmp_path / "h16_responses-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: h16-responses\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[flightsw.ouq_responses]\nh16_ratio = h16_responses:ratio\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    p = problem_from_dict({"response": "h16_ratio", "inputs": {"pc_w": {"bounds": [50.0, 150.0], "mean": 80.0},
                                                               "pg_w": {"bounds": [60.0, 120.0], "mean": 100.0}}})
    r = solve(p)
    assert 0.0 < r.upper_bound <= 1.0
    with pytest.raises(ProblemError, match="h16_ratio"):  # listed as registered when a name is unknown
        problem_from_dict({**SECTION7, "response": "nope"})


@pytest.mark.parametrize("change, key", [
    ({"constants": {"kd_f": 100.0, "t_end_s": 1e7}}, r"constants\.t_end_s"),
    ({"constants": {"kd_f": 100.0, "dt_s": 0.0}}, r"constants\.dt_s"),
    ({"constants": {"kd_f": 100.0, "dt_s": -1.0}}, r"constants\.dt_s"),
    ({"constants": {"kd_f": 100.0}, "inputs": {"kp_f": {"bounds": [50.0, 150.0]},
                                               "dt_s": {"bounds": [0.0, 0.01]}}}, r"inputs\.dt_s"),
])
def test_trajectory_work_is_bounded(change, key):
    doc = {"response": "trajectory_peak_power", "inputs": {"kp_f": {"bounds": [50.0, 150.0]}}, **change}
    with pytest.raises(ProblemError, match=key):
        problem_from_dict(doc)


def test_problem_needs_an_input_and_finite_sane_numbers():
    with pytest.raises(ProblemError, match="inputs"):
        problem_from_dict({"response": "power_ratio", "constants": {"pc_w": 1.0, "pg_w": 2.0}})
    with pytest.raises(ProblemError, match=r"inputs\.pc_w\.bounds"):
        problem_from_dict({"response": "power_ratio", "inputs": {"pc_w": {"bounds": [-1e308, 1e308]},
                                                                 "pg_w": {"bounds": [1.0, 2.0]}}})
    with pytest.raises(ProblemError, match=r"inverse\.tol"):
        problem_from_dict({**SECTION7, "inverse": {"tol": 0.0}})


# --- fuzzers --------------------------------------------------------------------------------------

_CONFIG_KEYS = ["connection", "can", "service", "journal", "write", "estimator", "monitor", "policy", "bounds",
                "url", "epsilon", "executor_workers", "heartbeat_timeout_s", "verify_rel_tol", "min", "max",
                "max_step", "mode", "path", "MPC_XY_P", "speed_bracket_m_s", "epsilon_fail", "retries"]
_scalars = st.one_of(
    st.booleans(), st.integers(), st.integers(-2**64, 2**64) | st.just(10**400),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1e308, -1e308, 5e-324, 0.5, 1.0]),
    st.text(max_size=12), st.sampled_from(["active", "udpin://127.0.0.1:1", "FULL", "", "\x00"]))
_keys = st.one_of(st.sampled_from(_CONFIG_KEYS), st.text(max_size=8))
_values = st.recursive(_scalars, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(_keys, inner, max_size=4),
                       max_leaves=12)


def _default_doc() -> dict:
    from flightsw.adapters.config import default_text
    return tomllib.loads(default_text())


@st.composite
def config_docs(draw):
    """A random document, or the defaults with a few keys set to random values (reaches the range checks)."""
    if draw(st.booleans()):
        return draw(st.dictionaries(_keys, _values, max_size=5))
    doc = _default_doc()
    for _ in range(draw(st.integers(1, 4))):
        sec = draw(st.sampled_from(sorted(doc) + ["bounds"]))
        table = doc.setdefault(sec, {})
        if sec == "bounds":
            name = draw(st.sampled_from(sorted(table)))
            table[name] = dict(table[name], **{draw(st.sampled_from(["min", "max", "max_step", "max_frac"])):
                                               draw(_scalars)})
        else:
            names = sorted(table) or ["epsilon", "epsilon_fail", "stale_timeout_s", "speed_bracket_m_s"]
            table[draw(st.sampled_from(names + ["bogus_key"]))] = draw(_values)
    return doc


def _toml(v) -> str:
    """TOML text of a value (inline tables, so any nesting)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml(x)}" for k, x in v.items()) + "}"


def _check_config_error(exc: ConfigError, touched: set[str], source: str) -> None:
    assert exc.problems, exc
    for key, why in exc.problems:
        assert isinstance(key, str) and key and isinstance(why, str) and why, exc.problems
        # the defaults are valid, so every problem is in a section the document touched (or the file itself)
        assert any(key == t or key.startswith(t + ".") for t in touched) or key in (source, "(top level)"), \
            (key, touched)


@settings(max_examples=_examples(150), deadline=FUZZ_DEADLINE_MS, suppress_health_check=[HealthCheck.too_slow])
@given(config_docs())
def test_fuzz_config_documents(doc):
    s, exc = _built_or_error(settings_from_mapping, doc, ConfigError)
    if exc is not None:
        _check_config_error(exc, {str(k) or '""' for k in doc}, "<fuzz>")
    else:
        assert isinstance(s, Settings)


def _built_or_error(build, doc, error: type[Exception]):
    """(object, None) or (None, the loader's own error); any other exception fails the test."""
    try:
        return build(doc, source="<fuzz>"), None
    except error as exc:
        return None, exc


@st.composite
def file_bytes(draw):
    """Raw bytes, a document as TOML text, or the default config with bytes spliced in."""
    kind = draw(st.integers(0, 3))
    if kind == 0:
        return draw(st.binary(max_size=200))
    if kind == 1:
        doc = draw(st.dictionaries(_keys, _values, max_size=4))
        return "\n".join(f"{json.dumps(str(k))} = {_toml(v)}" for k, v in doc.items()).encode("utf-8", "surrogatepass")
    if kind == 2:
        depth = draw(st.integers(1, 3000))
        return (b"a = " + b"[" * depth + b"]" * depth + b"\n") if draw(st.booleans()) else \
            (b"a = " + b"{b = " * depth + b"1" + b"}" * depth + b"\n")
    from flightsw.adapters.config import default_text
    text = default_text().encode()
    at = draw(st.integers(0, len(text)))
    return text[:at] + draw(st.binary(min_size=1, max_size=8)) + text[at + draw(st.integers(0, 8)):]


@settings(max_examples=_examples(120), deadline=FUZZ_DEADLINE_MS, suppress_health_check=[HealthCheck.too_slow,
                                                                               HealthCheck.function_scoped_fixture])
@given(file_bytes())
def test_fuzz_files_of_every_kind(tmp_path, data):
    """The same bytes as a config, problem, vehicle and scenario file: only each loader's own error."""
    for name, load, err in (("c.toml", load_settings, ConfigError), ("p.toml", load_problem, ProblemError),
                            ("p.json", load_problem, ProblemError), ("v.toml", load_vehicle, VehicleError),
                            ("s.toml", load_scenario, ScenarioError)):
        f = tmp_path / name
        f.write_bytes(data)
        try:
            load(f)
        except err as exc:
            assert str(exc).strip(), name
            assert "Traceback" not in str(exc)


_PROBLEM_KEYS = ["response", "threshold", "epsilon", "constants", "inputs", "inverse", "bounds", "mean",
                 "mean_max", "mean_min", "eta", "v_m_s", "t_end_s", "dt_s", "tol", "bracket", "variable"]
_responses = st.sampled_from(["steady_flight", "power_ratio", "power_balance", "pv_current",
                              "trajectory_peak_power", "os:getcwd", "builtins:eval", "subprocess:run", ""])
_numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**20, 10**20),
                     st.sampled_from([0.0, 1e-300, 1e12, 1e13, -1.0, 0.05, 10**400]))


@st.composite
def problem_docs(draw):
    """SECTION7 with some keys replaced: responses, numbers and shapes, or a random document."""
    if draw(st.integers(0, 4)) == 0:
        return draw(st.dictionaries(st.sampled_from(_PROBLEM_KEYS) | st.text(max_size=6), _values, max_size=5))
    doc = json.loads(json.dumps(SECTION7))
    for _ in range(draw(st.integers(1, 3))):
        what = draw(st.integers(0, 6))
        if what == 0:
            doc["response"] = draw(_responses)
        elif what == 1:
            doc["constants"][draw(st.sampled_from(sorted(doc["constants"]) + ["t_end_s", "dt_s", "kd_f"]))] = \
                draw(_numbers)
        elif what == 2 and isinstance(doc["inputs"], dict) and doc["inputs"] \
                and all(isinstance(v, dict) for v in doc["inputs"].values()):
            name = draw(st.sampled_from(sorted(doc["inputs"])))
            key = draw(st.sampled_from(["bounds", "mean", "mean_max", "mean_min"]))
            doc["inputs"][name][key] = draw(st.lists(_numbers, min_size=0, max_size=3)) if key == "bounds" \
                else draw(_numbers)
        elif what in (2, 3):
            doc["inputs"] = draw(st.sampled_from([{}, [], {"x": 1}, {"eta": {}}]))
        elif what == 4:
            doc["inverse"] = {"bracket": draw(st.lists(_numbers, max_size=3)), "tol": draw(_numbers),
                              "variable": draw(st.sampled_from(["v_m_s", "eta", "nope"])),
                              "direction": draw(st.sampled_from(["max", "min", "up"]))}
        elif what == 5:
            doc[draw(st.sampled_from(["threshold", "epsilon"]))] = draw(_numbers)
        else:
            doc[draw(st.sampled_from(_PROBLEM_KEYS))] = draw(_values)
    return doc


@settings(max_examples=_examples(200), deadline=FUZZ_DEADLINE_MS, suppress_health_check=[HealthCheck.too_slow])
@given(problem_docs())
def test_fuzz_problem_documents(doc):
    """A problem or a ProblemError naming the source and a key; a valid steady problem also solves."""
    p, exc = _built_or_error(problem_from_dict, doc, ProblemError)
    if exc is not None:
        msg = str(exc)
        assert msg.startswith("<fuzz>: ") and len(msg) > len("<fuzz>: ") + 3, msg
        return
    assert isinstance(p, OUQProblem)
    if p.response.name == "steady_flight":
        r = solve(p)
        assert 0.0 <= r.lower_bound <= 1.0 and 0.0 <= r.upper_bound <= 1.0, r


# --- the CLI, as an operator runs it ---------------------------------------------------------------

def _cli(*args, timeout=60, cwd=ROOT):
    t0 = time.monotonic()
    out = subprocess.run([PY, "-m", "flightsw", *map(str, args)], cwd=cwd, capture_output=True, text=True,
                         timeout=timeout, stdin=subprocess.DEVNULL)
    return out, time.monotonic() - t0


def _assert_clear_error(out, *, lines: int | None = 1, contains: str = ""):
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    assert "Traceback" not in out.stderr, out.stderr[-2000:]
    err = out.stderr.strip().splitlines()
    assert err and "error" in err[0], out.stderr
    if lines is not None:
        assert len(err) == lines, out.stderr
    assert contains in out.stderr, out.stderr


def test_cli_config_check_lists_every_problem(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text(textwrap.dedent("""\
        [monitor]
        epsilon = 5
        [write]
        verify_rel_tol = 1e9
        [connection]
        heartbeat_timeout_s = inf
        executor_workers = 99999999999999999
        [bounds.MPC_XY_P]
        min = -1e308
        max = 1e308
        """))
    out, _ = _cli("config", "--check", f)
    _assert_clear_error(out, lines=None)
    for key in ("monitor.epsilon", "write.verify_rel_tol", "connection.heartbeat_timeout_s",
                "connection.executor_workers", "bounds.MPC_XY_P.min", "bounds.MPC_XY_P.max"):
        assert key in out.stderr, (key, out.stderr)


@pytest.mark.parametrize("content", [b"\xff\xfe[service]\nmode = 'active'\n",
                                     b"a = " + b"[" * 5000 + b"]" * 5000 + b"\n"],
                         ids=["not-utf8", "deeply-nested"])
@pytest.mark.parametrize("command", ["config", "ouq", "replay"])
def test_cli_unreadable_toml(tmp_path, content, command):
    f = tmp_path / "f.toml"
    f.write_bytes(content)
    if command == "config":
        args = ("config", "--check", f)
    elif command == "ouq":
        args = ("ouq", f)
    else:
        log = tmp_path / "a.csv"
        log.write_text("t_s,battery_voltage_v,battery_current_a\n0,22,4\n1,22,4\n")
        args = ("replay", log, "--vehicle", "section7-sphere", "--out", tmp_path / "out", "--config", f)
    out, _ = _cli(*args)
    _assert_clear_error(out, contains=str(f))


@pytest.mark.parametrize("doc, key", [
    ('response = "os:getcwd"\n[inputs.x]\nbounds = [0, 1]\n', "response"),
    ('response = "trajectory_peak_power"\n[constants]\nkd_f = 100.0\ndt_s = 0.0\n[inputs.kp_f]\nbounds = [50, 150]\n',
     "constants.dt_s"),
    ('response = "trajectory_peak_power"\n[constants]\nkd_f = 100.0\nt_end_s = 1e7\n[inputs.kp_f]\n'
     'bounds = [50, 150]\n', "constants.t_end_s"),
    ('response = "power_ratio"\n[constants]\npc_w = 1.0\npg_w = 2.0\n', "inputs"),
], ids=["arbitrary-callable", "dt-zero", "t-end-1e7", "no-inputs"])
def test_cli_ouq_bad_problems(tmp_path, doc, key):
    f = tmp_path / "p.toml"
    f.write_text(doc)
    out, elapsed = _cli("ouq", f, timeout=60)
    _assert_clear_error(out, contains=key)
    assert elapsed < 30


def _journal_with_steps(path: Path) -> Path:
    sys.path.insert(0, str(ROOT / "tests"))
    try:
        from test_journal import make_step
    finally:
        sys.path.pop(0)
    with Journal(path) as j:
        for i in range(50):
            j.record_step(make_step(float(i)), mode="active")
        j.flush()
        j.save_originals({"MPC_XY_VEL_MAX": 12.0, "MPC_XY_P": 0.95})
        j.event("start", "hello")
    con = sqlite3.connect(path)
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    con.close()
    return path


def _damaged(tmp_path: Path, kind: str) -> Path:
    p = _journal_with_steps(tmp_path / f"{kind}.sqlite")
    if kind == "random-bytes":
        p.write_bytes(os.urandom(4096))
        return p
    if kind == "directory":
        for f in tmp_path.glob(f"{kind}.sqlite*"):
            f.unlink()
        p.mkdir()
        return p
    con = sqlite3.connect(p)
    if kind == "bad-utf8":
        con.execute("UPDATE originals SET name = CAST(X'fffe41' AS TEXT) WHERE name = 'MPC_XY_P'")
        con.execute("UPDATE decisions SET reason = CAST(X'fffe41' AS TEXT) WHERE step_id = 40")
    elif kind == "bad-json":
        con.execute("UPDATE decisions SET json = '{nope' WHERE step_id = 45")
    elif kind == "no-column":
        con.execute("ALTER TABLE originals DROP COLUMN restored_wall_s")
        con.execute("ALTER TABLE samples DROP COLUMN ground_speed_m_s")
    con.commit()
    con.close()
    return p


@pytest.mark.parametrize("kind", ["bad-utf8", "bad-json", "no-column"])
def test_cli_journal_on_damaged_file_says_what_is_readable(tmp_path, kind):
    p = _damaged(tmp_path, kind)
    out, _ = _cli("journal", p, "--tail", "0")
    _assert_clear_error(out, lines=None, contains=str(p))
    assert out.stderr.splitlines()[0].startswith("journal error:"), out.stderr
    assert "originals: 2 rows readable" in out.stderr or "originals: 1 rows readable, 1 unreadable" in out.stderr
    assert "samples: 50 rows readable" in out.stderr, out.stderr


@pytest.mark.parametrize("kind", ["random-bytes", "directory", "bad-utf8", "no-column"])
def test_cli_restore_refuses_a_damaged_journal_before_connecting(tmp_path, kind):
    """Nothing is restored from a journal whose originals cannot be read; exit 2 in seconds, not a link wait."""
    p = _damaged(tmp_path, kind)
    out, elapsed = _cli("restore", "--journal", p, "--connect", "udpin://127.0.0.1:9", timeout=60)
    _assert_clear_error(out, contains=str(p))
    if kind in ("bad-utf8", "no-column"):
        assert "originals" in out.stderr and "rows readable" in out.stderr and "nothing restored" in out.stderr
    assert elapsed < 15


def test_cli_replay_of_a_fifo_is_refused(tmp_path):
    fifo = tmp_path / "flight.tlog"
    os.mkfifo(fifo)
    out, elapsed = _cli("replay", fifo, "--vehicle", "section7-sphere", "--out", tmp_path / "out", timeout=30)
    _assert_clear_error(out, contains="not a regular file")
    assert elapsed < 15


def test_cli_replay_scheduler_on_a_closed_port_fails_fast(tmp_path):
    with socket.socket() as s:   # a port that was free a moment ago: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = tmp_path / "a.csv"
    log.write_text("t_s,battery_voltage_v,battery_current_a\n0,22,4\n1,22,4\n")
    out, elapsed = _cli("replay", log, "--vehicle", "section7-sphere", "--out", tmp_path / "out",
                        "--scheduler", f"tcp://127.0.0.1:{port}", "--quiet", timeout=60)
    _assert_clear_error(out, contains="--scheduler")
    assert elapsed < 10
