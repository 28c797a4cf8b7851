"""flightsw: energy-aware companion-computer flight software for solar-powered,
buoyancy-assisted multirotor UAVs (Khoshnoud et al., "Self-powered Solar Aerial
Vehicles: Towards Infinite Endurance UAVs").

Layers: ``physics`` (pure, paper equations), ``estimation`` (power Kalman
filter), ``ouq`` (optimal bounds on P[P_non > 1]), ``control`` (gain maps,
policy, autopilot parameters), ``pipeline`` (the one object live and replay
share), ``adapters`` (all I/O), ``service`` / ``replay`` / ``cli``.
"""
__version__ = "0.1.0"
