"""Diurnal energy model and the infinite-endurance OUQ certificate (issue 17).

One file per idea, all pure (no I/O, clocks or module state beyond a memo of pure functions):

    sun.py          the time grid from a date, a latitude and a longitude; sun position and clear-sky
                    irradiance from pvlib (``solarposition``, ``Location.get_clearsky``)
    geometry.py     the PV surface of the hull as flat facets (sphere, flat top, curved top) and the
                    plane-of-array irradiance on each from pvlib (``irradiance.get_total_irradiance``),
                    with pvlib's Faiman cell temperature
    pv_power.py     PV power on the bus: overall efficiency, cell temperature, MPPT efficiency
    consumption.py  the flight profile's consumption (station keeping against a wind, or a cruise at a
                    speed; drag power of Section VI, Eq. 28-29)
    battery.py      battery state of charge with charge/discharge efficiency and a charge-power limit
    margins.py      the AtlantikSolar margins (excess time, charge margin), minimum SoC, 24 h balance
    model.py        EnduranceSpec (validated inputs, errors name the key) and simulate()
    response.py     the OUQ response ``endurance_soc_deficit`` registered in flightsw.ouq.responses
    certificate.py  the certificate U = sup P[min SoC < reserve] (Eq. 21-23), L, the extremal scenario,
                    the inverse questions (largest wind / cruise speed, date window) and the map

This package's ``__init__`` imports nothing, so that ``flightsw.ouq.responses`` can register the
endurance response without importing pvlib (pvlib is imported when a profile is first computed).
"""
