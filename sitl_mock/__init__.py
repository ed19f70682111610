"""sitl_mock: a lightweight kinematic MAVLink autopilot (ArduPilot or PX4 personality).

It stands in for a real autopilot and never imports :mod:`mavswarm`.
"""

__version__ = "0.1.0"
