"""flightsw.physics: the paper's physics as pure functions (SI units).

- :mod:`flightsw.physics.pv`: single-diode PV model, Eq. (18)-(20);
- :mod:`flightsw.physics.motor`: DC motor and propeller, Eq. (5), (8)-(17);
- :mod:`flightsw.physics.rigid_body`: 6-DOF and Section VII 3-DOF dynamics, Eq. (1)-(6);
- :mod:`flightsw.physics.envelope`: solar-powered speed and the Fig. 11 bound, Section VI (Eq. 28-29).

Submodules are imported explicitly (``from flightsw.physics import pv``) so that
loading one does not pull in scipy for the others.
"""
