"""Flight-log analysis, pure (numpy + dataclasses, no I/O): what a log measured, and battery health.

measured.py        energy [Wh] and charge [mAh] per battery, mean / peak power, flight time, minimum cell voltage
battery_health.py  internal resistance by recursive least squares on V and I (PX4's battery library's method),
                   sag-compensated voltage, state of charge and remaining flight time that do not jump
"""
