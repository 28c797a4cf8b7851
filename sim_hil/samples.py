"""VehicleState -> flightsw.records.Sample (what the estimator consumes)."""
from __future__ import annotations

from flightsw.records import Sample

from sim_hil.simulation import VehicleState


def state_to_sample(state: VehicleState, source: str = "sim") -> Sample:
    """The Sample an onboard pipeline would see for ``state`` (truth or measured).

    ``pv_current_a`` is the MPPT output current into the bus (Eq. 16's I_PV);
    fields the state lacks stay None.
    """
    return Sample(
        t_s=state.t_s,
        battery_voltage_v=state.battery_voltage_v,
        battery_current_a=state.battery_current_a,
        battery_remaining_frac=state.battery_remaining_frac,
        pv_current_a=state.pv_current_a,
        pv_voltage_v=state.pv_voltage_v,
        motor_duty=state.motor_duty,
        rotor_speed_rad_s=state.rotor_speed_rad_s,
        esc_current_a=state.esc_current_a,
        position_ned_m=state.position_ned_m,
        velocity_ned_m_s=state.velocity_ned_m_s,
        attitude_rpy_rad=state.attitude_rpy_rad,
        airspeed_m_s=state.airspeed_m_s,
        irradiance_w_m2=None,  # no pyranometer on the simulated vehicle
        source=source,
    )
