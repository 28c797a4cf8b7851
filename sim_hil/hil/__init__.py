"""Hardware in the loop: sim_hil's plant flown by a real flight controller (issue 15).

- :mod:`sim_hil.hil.profile`   per-vehicle HIL profile (frame, buoyancy, motor order) and parameter files
- :mod:`sim_hil.hil.world`     the plant stepped by actuator commands, with the sensors a firmware reads
- :mod:`sim_hil.hil.ardupilot_json`  ArduPilot SITL ``--model JSON`` physics backend (UDP, lockstep)
- :mod:`sim_hil.hil.px4_simulator`   PX4's simulator MAVLink API (HIL_SENSOR / HIL_GPS / HIL_ACTUATOR_CONTROLS)
- :mod:`sim_hil.hil.sitl`      starting a user's SITL binary against a bridge (nothing here builds firmware)
- :mod:`sim_hil.hil.ground`    a small pymavlink ground station and the HIL flight plan, scored on the truth
- :mod:`sim_hil.hil.flight`    bridge + firmware + ground station wired for one flight
"""
