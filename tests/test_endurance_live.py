"""Live / replay endurance (issue 17): the margins and the night certificate in the pipeline, the
policy's night speed action, the ground names, the journal and the replay summary."""
from __future__ import annotations

import dataclasses
import datetime as dt
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_pipeline import PARAMS, _samples  # noqa: E402

from flightsw.adapters.config import ConfigError, core_params, load_settings, settings_from_mapping  # noqa: E402
from flightsw.control.autopilot_params import ParamMap  # noqa: E402
from flightsw.control.policy import NightLimit, PolicyParams, RetunePolicy  # noqa: E402
from flightsw.endurance.certificate import Uncertainty, certify  # noqa: E402
from flightsw.endurance.live import LiveEndurance, LiveEnduranceParams, closed_form_u, parse_utc  # noqa: E402
from flightsw.endurance.model import simulate, spec_from_vehicle  # noqa: E402
from flightsw.pipeline import Pipeline, PipelineConfig  # noqa: E402
from flightsw.records import Action, Estimate, Margin, Sample, Step  # noqa: E402
from flightsw.vehicle import load_vehicle  # noqa: E402

SPHERE = load_vehicle("section7-sphere")
DRAG = 0.5 * SPHERE.air_density_kg_m3 * SPHERE.hull.drag_coefficient * SPHERE.hull.frontal_area_m2


def _estimate(pc: float, t: float = 3600.0) -> Estimate:
    return Estimate(t_s=t, ipv_a=1.0, ipv_std_a=0.1, pg_w=100.0, pg_std_w=1.0, pc_w=pc, pc_std_w=1.0,
                    pnon=pc / 100.0, pnon_std=0.01, bus_voltage_v=46.0, ipv_bounds_a=(0.0, 2.0),
                    pg_bounds_w=(90.0, 110.0), pc_bounds_w=(0.95 * pc, 1.05 * pc), converged=True)


@pytest.mark.parametrize("pc,soc", [(40.0, 0.8), (40.8, 0.8), (41.6, 0.8), (44.0, 0.8), (60.0, 0.5), (25.0, 0.3)])
def test_live_equals_the_framework_certificate_and_margins(pc, soc):
    """Same problem through certificate.certify / model.simulate: U on the safe side within 1e-4, margins equal."""
    p = LiveEnduranceParams()
    r = LiveEndurance(SPHERE, p).evaluate_now(_estimate(pc), Sample(t_s=3600.0), soc=soc, speed_m_s=1.0)
    utc = parse_utc(p.utc_at_t0) + 3600.0
    k = int(((utc - 0.47 / 15 * 3600) % 86400) // 600)
    spec = spec_from_vehicle(SPHERE, lat_deg=51.5, lon_deg=-0.47, date=dt.date(2025, 6, 21), days=1.5, step_s=600,
                             start_solar_hour=k / 6, initial_soc=soc, profile="cruise", airspeed_m_s=1.0,
                             avionics_w=pc - DRAG, reserve_soc=0.1, clearness=0.7)
    c = certify(spec, {"clearness": Uncertainty(0.3, 1.0, 0.7), "consumption_factor": Uncertainty(0.95, 1.05),
                       "eta": Uncertainty(0.9 * spec.eta, 1.1 * spec.eta),
                       "battery_wh": Uncertainty(0.95 * spec.battery_wh, spec.battery_wh)}, epsilon=0.01)
    m = simulate(spec).margins
    assert c.result.upper_bound_max - 1e-9 <= r.night_u <= c.result.upper_bound_max + 1e-4
    assert r.excess_time_s == pytest.approx(m.excess_time_s, rel=1e-9, abs=1e-6)
    assert r.charge_margin_s == pytest.approx(m.charge_margin_s, rel=1e-9, abs=1e-6)
    assert r.min_soc == pytest.approx(m.min_soc, abs=1e-12)


def test_closed_form_against_brute_force_two_point_measures():
    """U of one mean-constrained monotone input: >= every admissible two-point measure's P, and close to the best."""
    thr = 0.55   # min SoC >= reserve iff k >= thr

    def msoc(k):
        return np.where(np.asarray(k) >= thr, 0.2, 0.0)
    u, lo, hi = closed_form_u(msoc, lower=0.3, upper=1.0, mean=0.7, reserve=0.1)
    best = 0.0
    for x in np.linspace(0.3, 0.7, 401):
        for y in np.linspace(0.7, 1.0, 301):
            if y > x:
                w = (y - 0.7) / (y - x)          # weight on x so the mean is 0.7
                best = max(best, w * (x < thr) + (1 - w) * (y < thr))
    assert lo < thr <= hi and u >= best - 1e-12 and u - best < 2e-3
    assert closed_form_u(msoc, lower=0.6, upper=1.0, mean=0.7, reserve=0.1)[0] == 0.0
    assert closed_form_u(msoc, lower=0.3, upper=1.0, mean=0.5, reserve=0.1)[0] == 1.0


def _run(vehicle, cfg, samples):
    p = Pipeline(vehicle, cfg)
    p.note_params(PARAMS)
    return p, [p.step(s) for s in samples]


def test_pipeline_fields_at_the_period_carried_and_identical_across_runs():
    cfg = PipelineConfig(margin_period_s=1.0, endurance=LiveEnduranceParams(period_s=60.0))
    s = _samples(400, dt_s=0.5)      # 200 s
    _, a = _run(SPHERE, cfg, s)
    _, b = _run(SPHERE, cfg, s)
    # the sphere's sky is computed 64 facets per step: 27 steps (13.5 s here) of NaN, then values
    ready = 1728 // 64
    for f in ("excess_time_s", "charge_margin_s", "night_certificate_u"):
        va, vb = [getattr(x, f) for x in a], [getattr(x, f) for x in b]
        assert np.array_equal(va, vb, equal_nan=True), f
        assert all(math.isnan(v) for v in va[:ready]) and all(math.isfinite(v) for v in va[ready:]), f
    # fresh at the first step with the sky, then once per 60 s: the estimate moves, so the value changes there
    t0 = a[ready].sample.t_s
    ex = [x.excess_time_s for x in a]
    changes = {a[i].sample.t_s for i in range(ready + 1, len(a)) if ex[i] != ex[i - 1]}
    assert changes and changes <= {t0 + 60.0, t0 + 120.0, t0 + 180.0}


def test_no_pv_vehicle_and_disabled_give_nan():
    gen = load_vehicle("generic-multirotor")
    assert not gen.has_pv
    _, st = _run(gen, PipelineConfig(), _samples(10))
    _, st2 = _run(SPHERE, PipelineConfig(endurance=LiveEnduranceParams(enabled=False)), _samples(10))
    for x in st + st2:
        assert math.isnan(x.excess_time_s) and math.isnan(x.charge_margin_s) and math.isnan(x.night_certificate_u)


def test_gps_fix_and_time_override_the_config():
    le = LiveEndurance(SPHERE, LiveEnduranceParams())
    est = _estimate(40.0)
    cfg_r = le.evaluate_now(est, Sample(t_s=3600.0), soc=0.8, speed_m_s=1.0)
    dec = parse_utc("2025-12-21T13:00:00Z")
    gps_r = le.evaluate_now(est, Sample(t_s=3600.0, time_utc_s=dec, lat_deg=51.5, lon_deg=-0.47), soc=0.8, speed_m_s=1.0)
    far = le.evaluate_now(est, Sample(t_s=3600.0, lat_deg=-40.0, lon_deg=-0.47), soc=0.8, speed_m_s=1.0)
    assert "config time, config place" in cfg_r.note and "GPS time, GPS fix" in gps_r.note
    assert gps_r.excess_time_s < cfg_r.excess_time_s - 3600     # December nights are longer
    assert far.excess_time_s != cfg_r.excess_time_s


def test_gps_time_and_fix_held_between_gps_messages_forgotten_on_reset():
    """SYSTEM_TIME goes stale 2 s after the last one (1 Hz on PX4): an evaluation between two, or after a
    GPS dropout, keeps the GPS date (a clock offset stays true) instead of the config's other season."""
    le = LiveEndurance(SPHERE, LiveEnduranceParams())
    est = _estimate(40.0)
    dec = parse_utc("2025-12-21T13:00:00Z")
    le.note_sample(Sample(t_s=3000.0, time_utc_s=dec - 600.0, lat_deg=10.0, lon_deg=20.0))
    later = le.evaluate_now(est, Sample(t_s=3600.0), soc=0.8, speed_m_s=1.0)
    gps_r = le.evaluate_now(est, Sample(t_s=3600.0, time_utc_s=dec, lat_deg=10.0, lon_deg=20.0), soc=0.8, speed_m_s=1.0)
    assert "GPS time, GPS fix" in later.note
    assert later.excess_time_s == gps_r.excess_time_s and later.night_u == gps_r.night_u
    assert le.now(Sample(t_s=7200.0))[:3] == (dec + 3600.0, 10.0, 20.0)
    le.reset()
    assert le.now(Sample(t_s=7200.0))[1:] == (51.5, -0.47, "config time, config place")


def test_pipeline_keeps_the_gps_date_of_earlier_samples():
    cfg = PipelineConfig(margin_period_s=1.0, endurance=LiveEnduranceParams(period_s=60.0))
    dec = parse_utc("2025-12-21T13:00:00Z")
    s = _samples(400, dt_s=0.5)
    # GPS time only in the first 5 samples (then the GPS is lost): December, not the config's June
    s = [dataclasses.replace(x, time_utc_s=dec + x.t_s) if i < 5 else x for i, x in enumerate(s)]
    p, _ = _run(SPHERE, cfg, s)
    q, _ = _run(SPHERE, cfg, [dataclasses.replace(x, time_utc_s=None) for x in s])
    dec_r, june_r = p.night_report, q.night_report
    assert dec_r.note.startswith("GPS time") and june_r.note.startswith("config time")
    assert dec_r.t_s == june_r.t_s and dec_r.min_soc < june_r.min_soc - 0.5   # December nights are longer


def test_config_endurance_section_is_validated():
    s = load_settings()
    assert core_params(s, "endurance") == LiveEnduranceParams(utc_at_t0="2025-06-21T12:00:00Z")
    for bad in ({"period_s": 0.0}, {"step_s": 700.0}, {"utc_at_t0": "noon"}, {"clearness_mean": 0.2},
                {"horizon_days": 1.01}, {"unknown_key": 1}):
        with pytest.raises(ConfigError, match="endurance"):
            settings_from_mapping({"endurance": bad})
    with pytest.raises(ConfigError, match="night_speed_limit"):
        settings_from_mapping({"policy": {"night_speed_limit": "yes"}})


# --- the policy's night speed action -----------------------------------------------------------------

def _ok_margin(t):
    return Margin(t_s=t, upper_bound=0.0, lower_bound=0.0, epsilon=0.05, pnon_sup=0.7, ok=True)


def _policy(enabled: bool, bounds=None):
    pm = ParamMap("px4").with_limits(bounds or {})
    return RetunePolicy(PolicyParams(night_speed_limit=enabled), pm, SPHERE.mass_kg), pm


@pytest.mark.parametrize("speed", [2.37, 0.4, None])
def test_policy_night_limit_writes_the_certified_speed_inside_the_bounds(speed):
    bounds = {"MPC_XY_VEL_MAX": (1.0, 12.0), "MPC_XY_CRUISE": (1.0, 12.0)}
    pol, pm = _policy(True, bounds)
    cur = dict(PARAMS)
    night = NightLimit(t_s=0.0, upper_bound=0.5, epsilon=0.01, speed_m_s=speed)
    acts = []
    for i in range(40):
        t = i * 0.5
        d = pol.decide(_ok_margin(t), _estimate(40.0, t), Sample(t_s=t, battery_remaining_frac=0.8), cur, night=night)
        if d.writes:
            acts.append(d)
            cur.update({w.name: w.value for w in d.writes})
    assert len(acts) == 1 and acts[0].action is Action.LIMIT_SPEED
    want = 1.0 if speed is None or speed < 1.0 else speed
    for w in acts[0].writes:
        lo, hi = bounds[w.name]
        assert lo <= w.value <= hi
        assert w.value <= max(want, lo) + 1e-9 and w.value >= want - pm.resolution(w.name) - 1e-9
    assert "night certificate" in acts[0].reason


def test_policy_night_limit_never_when_disabled_or_certified():
    for enabled, u in ((False, 0.5), (True, 0.0)):
        pol, _ = _policy(enabled)
        cur = dict(PARAMS)
        night = NightLimit(t_s=0.0, upper_bound=u, epsilon=0.01, speed_m_s=2.0)
        for i in range(40):
            t = i * 0.5
            d = pol.decide(_ok_margin(t), _estimate(40.0, t), Sample(t_s=t), cur, night=night)
            assert not d.writes, (enabled, u, d.reason)


def test_pipeline_scenario_night_limit_lowers_speed_inside_bounds_only_when_enabled():
    """Sphere cruising at 4 m/s in sun (instantaneous margin fine) with a night the battery cannot cover at
    that speed: with the action on, LIMIT_SPEED to the night certificate's speed, clamped to [bounds] min."""
    samples = _samples(240, dt_s=0.5)
    bounds = {"MPC_XY_VEL_MAX": (2.5, 12.0), "MPC_XY_CRUISE": (2.5, 12.0)}
    end = LiveEnduranceParams(period_s=30.0, propulsive_efficiency=0.6)
    for enabled in (True, False):
        cfg = PipelineConfig(policy=PolicyParams(night_speed_limit=enabled), endurance=end, bounds=bounds,
                             assume_writes_applied=True, margin_period_s=1.0)
        p, st = _run(SPHERE, cfg, samples)
        writes = [w for x in st for w in x.decision.writes]
        assert all(x.night_certificate_u > 0.01 for x in st[27:])      # the night fails at 4 m/s (sky: 27 steps)
        if not enabled:
            assert not writes
            continue
        night = [x for x in st if x.decision.action is Action.LIMIT_SPEED]
        assert night and "night certificate" in night[0].decision.reason
        allowed = night[0].decision.numbers.get("night_speed_m_s")
        assert allowed is not None and allowed < 2.5                  # the certificate asks for less ...
        for w in writes:                                              # ... the bounds hold it at 2.5
            spec = p.param_map.spec(w.name)
            assert spec.lo <= w.value <= spec.hi
            if w.name in bounds:
                assert bounds[w.name][0] <= w.value <= bounds[w.name][1]
        assert p.params["MPC_XY_VEL_MAX"] == pytest.approx(2.5) and p.params["MPC_XY_CRUISE"] == pytest.approx(2.5)


# --- ground, journal, replay summary ----------------------------------------------------------------

def test_ground_names_and_nan_not_sent():
    from flightsw.service.loops import ENDURANCE_NAMES, endurance_values
    assert all(len(n) <= 10 for n, _, _ in ENDURANCE_NAMES)
    _, st = _run(SPHERE, PipelineConfig(), _samples(3))
    _, st = _run(SPHERE, PipelineConfig(), _samples(40))
    vals = dict(endurance_values(st[-1]))
    assert set(vals) == {"EXCESS_H", "CHG_MRG_H", "NIGHT_U"}
    assert vals["EXCESS_H"] == pytest.approx(st[-1].excess_time_s / 3600)
    nan_step = dataclasses.replace(st[-1], excess_time_s=math.nan, night_certificate_u=math.nan)
    assert set(dict(endurance_values(nan_step))) == {"CHG_MRG_H"}


def test_journal_keeps_the_endurance_fields(tmp_path):
    from flightsw.adapters.journal import Journal, JournalReader
    _, st = _run(SPHERE, PipelineConfig(), _samples(40))
    st = st[-5:]
    st[1] = dataclasses.replace(st[1], night_certificate_u=math.nan)
    with Journal(tmp_path / "j.sqlite") as j:
        for x in st:
            j.record_step(x)
        j.flush()
    rows = JournalReader(tmp_path / "j.sqlite").steps()
    assert [r["excess_time_s"] for r in rows] == pytest.approx([x.excess_time_s for x in st])
    assert rows[1]["night_certificate_u"] is None and rows[0]["night_certificate_u"] == st[0].night_certificate_u


def test_replay_summary_reports_worst_and_last():
    from flightsw.replay.summary import _endurance_lines, endurance_summary
    c = {"t_s": [0.0, 1.0, 2.0, 3.0], "excess_time_s": [math.nan, 7200.0, 3600.0, 5400.0],
         "charge_margin_s": [100.0, 50.0, 80.0, 90.0], "night_certificate_u": [0.0, 0.2, 0.1, math.nan]}
    e = endurance_summary(c)
    assert e["excess_time_s"] == {"worst": 3600.0, "worst_at_s": 2.0, "last": 5400.0, "evaluated_steps": 3}
    assert e["charge_margin_s"]["worst"] == 50.0 and e["night_certificate_u"]["worst"] == 0.2
    assert e["night_certificate_u"]["last"] == 0.1
    assert endurance_summary({"t_s": [0.0]}) is None
    assert any("excess time" in ln for ln in _endurance_lines(e))


def test_certificate_says_when_its_step_is_too_coarse():
    spec = spec_from_vehicle(SPHERE, lat_deg=51.5, lon_deg=-0.47, date=dt.date(2025, 6, 21), days=1.0)
    unc = {"clearness": Uncertainty(0.3, 1.0, 0.7)}
    assert not any("optimistic" in n for n in certify(spec, unc).result.notes)
    coarse = certify(spec.replace(step_s=3600.0), unc).result.notes
    assert any("step 3600 s > 600 s" in n for n in coarse), coarse


def test_step_defaults_are_nan():
    s = Step(Sample(t_s=0.0), _estimate(1.0), _ok_margin(0.0), None)  # type: ignore[arg-type]
    assert math.isnan(s.excess_time_s) and math.isnan(s.charge_margin_s) and math.isnan(s.night_certificate_u)


# --- live vs replay: the audit's recorded flight ----------------------------------------------------

from test_audit import flight  # noqa: E402,F401  (the module-scoped recorded live run)


@pytest.mark.e2e
def test_audit_replay_reproduces_the_journaled_endurance_fields(flight, monkeypatch):  # noqa: F811
    """The live service journaled the Step's endurance fields; the audit's replay of the recording
    computes the same numbers step by step (audit.py compares the four records; this the three fields)."""
    from flightsw.adapters.journal import JournalReader
    from flightsw.replay.audit import audit_flight
    settings, _cfg, journal, tlog, vehicle, _summary = flight
    seen = []
    orig = Pipeline.step

    def step(self, sample):
        st = orig(self, sample)
        seen.append(st)
        return st
    monkeypatch.setattr(Pipeline, "step", step)
    rep = audit_flight(tlog, journal, settings, vehicle)
    assert rep.first_difference is None, str(rep.first_difference)
    first = int(JournalReader(journal).meta().get("record_first_step", "1"))
    rows = [r for r in JournalReader(journal).steps() if r["step_id"] >= first]
    assert len(rows) == len(seen) > 100
    for f in ("excess_time_s", "charge_margin_s", "night_certificate_u"):
        live = np.array([math.nan if r[f] is None else r[f] for r in rows])
        replay = np.array([getattr(s, f) for s in seen])
        assert np.isfinite(live).sum() > 100, f
        assert np.array_equal(live, replay, equal_nan=True), f
