"""The personalities by name, and :func:`make_vehicle`."""

from __future__ import annotations

from typing import Any

from .ardupilot import ArduPilotVehicle
from .px4 import PX4Vehicle
from .vehicle import MockVehicle

__all__ = ["PERSONALITIES", "make_vehicle"]

#: personality name -> vehicle class
PERSONALITIES = {"ardupilot": ArduPilotVehicle, "px4": PX4Vehicle}


def make_vehicle(personality: str, **kwargs: Any) -> MockVehicle:
    """Create a vehicle of the given personality (``"ardupilot"`` or ``"px4"``)."""
    cls = PERSONALITIES.get(personality)
    if cls is not None:
        return cls(**kwargs)
    raise ValueError(f"personality: expected 'ardupilot' or 'px4', got {personality!r}")
