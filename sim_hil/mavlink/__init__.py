"""The simulated vehicle as a PX4-like MAVLink 2 endpoint, one module per protocol.

* :mod:`~sim_hil.mavlink.endpoint`: :class:`MavlinkVehicle`, the loop that paces the plant, reads
  input and sends what is due (the module docstring lists the protocol coverage);
* :mod:`~sim_hil.mavlink.transport`: UDP/TCP links by pymavlink-style address, loopback unless allowed;
* :mod:`~sim_hil.mavlink.identity`: PX4's ids, modes, default stream rates, capabilities, version;
* :mod:`~sim_hil.mavlink.telemetry`: the telemetry table (each message from the measured state);
* :mod:`~sim_hil.mavlink.params`, :mod:`~sim_hil.mavlink.commands`, :mod:`~sim_hil.mavlink.mission`:
  the parameter, command (offboard, timesync) and mission protocols;
* :mod:`~sim_hil.mavlink.values`: field encodings (PX4's bytewise INT32 parameters, quaternions).
"""
from sim_hil.mavlink.endpoint import MavlinkVehicle
from sim_hil.mavlink.identity import (DEFAULT_RATES_HZ, PX4_AUTO_LOITER, PX4_AUTO_TAKEOFF, PX4_MAIN_AUTO,
                                      px4_custom_mode, px4_mode_from_custom)
from sim_hil.mavlink.transport import AddressError, open_link, parse_address
from sim_hil.mavlink.values import decode_param_value, encode_param_value

__all__ = ["MavlinkVehicle", "AddressError", "open_link", "parse_address", "encode_param_value", "decode_param_value",
           "DEFAULT_RATES_HZ", "PX4_AUTO_LOITER", "PX4_AUTO_TAKEOFF", "PX4_MAIN_AUTO", "px4_custom_mode",
           "px4_mode_from_custom"]
