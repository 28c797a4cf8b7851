"""monitor and advise never touch the vehicle: no parameter, command or mission setter is called.

The service runs its own wiring (``Service.run``: pipeline, mode handling, writer, journal, shutdown)
against a recording link in place of MAVSDK, on a synthetic cloud that makes the policy act.  The
active run is the control: the same input does make the service write, so the monitor / advise
checks cannot pass for lack of a decision.
"""
from __future__ import annotations

import asyncio
import io

import numpy as np
import pytest

from flightsw.adapters.config import load_settings
from flightsw.records import Sample
from flightsw.vehicle import load_vehicle

VEHICLE = load_vehicle("section7-sphere")
PARAMS = {"MPC_XY_P": 0.95, "MPC_XY_VEL_P_ACC": 1.8, "MPC_XY_VEL_I_ACC": 0.8, "MPC_XY_VEL_D_ACC": 0.0,
          "MPC_XY_VEL_MAX": 6.0, "MPC_XY_CRUISE": 5.0, "MPC_VEL_MANUAL": 6.0, "MPC_ACC_HOR": 1.0,
          "MPC_ACC_HOR_MAX": 2.0}
#: the link's read-only surface; every other public call is a setter and is recorded
READS = {"connect", "close", "on_event", "next_sample", "get_param", "send_named_value_float", "send_statustext"}


def cloud_samples(n: int = 240, dt_s: float = 0.5, cloud_at_s: float = 40.0) -> list[Sample]:
    rng = np.random.default_rng(1)
    v_bus = 46.0
    out = []
    for i in range(n):
        t = 10.0 + i * dt_s
        sun = 0.25 if t >= 10.0 + cloud_at_s else 1.0
        ipv = VEHICLE.solar_power_w * sun / v_bus
        p_load = 0.5 * 1.2 * 1.0 * VEHICLE.hull.frontal_area_m2 * 4.0**3 / 0.6 + VEHICLE.avionics_power_w
        out.append(Sample(t_s=t, battery_voltage_v=v_bus + rng.normal(0, 0.05),
                          battery_current_a=p_load / v_bus - ipv + rng.normal(0, 0.1), battery_remaining_frac=0.8,
                          pv_current_a=ipv + rng.normal(0, 0.05), pv_voltage_v=30.0,
                          velocity_ned_m_s=(4.0 + rng.normal(0, 0.05), 0.0, 0.0), source="synthetic"))
    return out


class RecordingLink:
    """The service's view of MAVSDK: samples in, parameters read; every setter call recorded."""

    autopilot = "px4"
    stream_errors: list = []
    link_losses = reboots = generation = 0
    conflict = ""

    def __init__(self, *_a, **_kw):
        self.connected = False
        self.params = dict(PARAMS)
        self.samples = cloud_samples()
        self.setter_calls: list[tuple[str, tuple]] = []
        RecordingLink.last = self

    async def connect(self):
        self.connected = True

    async def close(self, *_a, **_kw):
        self.connected = False
        return True

    def on_event(self, _cb):
        pass

    async def next_sample(self, timeout_s=None):
        await asyncio.sleep(0)
        if not self.samples:
            await asyncio.sleep(0.05)
            return None
        return self.samples.pop(0), 0

    async def get_param(self, name):
        return self.params[name]

    async def send_named_value_float(self, *_a):
        pass

    async def send_statustext(self, *_a, **_kw):
        pass

    async def set_param(self, name, value):
        self.setter_calls.append(("set_param", (name, value)))
        self.params[name] = float(value)
        return float(value)

    def __getattr__(self, name):  # any other call (set_current_speed, missions, commands, ...) is a setter
        if name.startswith("_") or name in READS:
            raise AttributeError(name)

        async def record(*args, **_kw):
            self.setter_calls.append((name, args))
        return record


def run_service(mode: str, tmp_path, monkeypatch):
    import flightsw.adapters.mavsdk_link as mavsdk_link
    from flightsw.service import Service

    monkeypatch.setattr(mavsdk_link, "MavsdkLink", RecordingLink)
    settings = load_settings().with_overrides(
        service={"mode": mode, "status_line": False, "min_write_interval_s": 0.0, "ground_reports": False},
        journal={"path": str(tmp_path / f"{mode}.sqlite"), "synchronous": "NORMAL"})
    svc = Service(settings, VEHICLE, out=io.StringIO(), install_signal_handlers=False)
    summary = asyncio.run(asyncio.wait_for(svc.run(until_t_s=cloud_samples()[-1].t_s), 120))
    return summary, RecordingLink.last


@pytest.mark.parametrize("mode", ["monitor", "advise", "active"])
def test_only_active_mode_calls_a_setter(mode, tmp_path, monkeypatch):
    summary, link = run_service(mode, tmp_path, monkeypatch)
    assert summary.steps > 200, summary.error
    assert summary.decisions_acting > 0, "the cloud must make the policy act, or this test shows nothing"
    if mode == "active":
        assert any(c[0] == "set_param" for c in link.setter_calls)   # the control: the input does write
    else:
        assert link.setter_calls == [], link.setter_calls
        assert summary.transactions == 0 and link.params == PARAMS
