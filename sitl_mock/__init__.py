"""sitl_mock: a lightweight kinematic MAVLink autopilot (ArduPilot or PX4 personality).

It stands in for a real autopilot and never imports :mod:`mavswarm`.

Library API::

    from sitl_mock import VirtualClock, Fleet, MockConfig
    clock = VirtualClock()
    fleet = Fleet(count=3, personality="ardupilot", clock=clock)
    link = fleet.memory_link(0)      # link.write(bytes) / link.read() -> bytes
    fleet.step(0.02)

See ``docs/sitl-mock.md``.
"""

from .clock import VirtualClock, WallClock
from .config import ConfigError, MockConfig, load_config
from .fleet import DEFAULT_HOME, Fleet, MemoryLink, signing_key_from_text
from .server import UdpFleetServer
from .ardupilot import ArduPilotVehicle
from .px4 import PX4Vehicle, px4_custom_mode, px4_mode_name
from .vehicle import MockVehicle

__version__ = "0.1.0"

__all__ = [
    "VirtualClock", "WallClock", "Fleet", "MemoryLink", "MockConfig", "ConfigError", "load_config",
    "UdpFleetServer", "MockVehicle", "ArduPilotVehicle", "PX4Vehicle", "DEFAULT_HOME",
    "signing_key_from_text", "px4_custom_mode", "px4_mode_name",
]
