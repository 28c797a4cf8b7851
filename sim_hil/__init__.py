"""sim_hil: the paper's vehicle as a MAVLink vehicle (plant, autopilot emulation, endpoint, CAN feed)."""
