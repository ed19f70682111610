"""A rebooted vehicle is not sent its old boot's set-point again.

Seen on real ArduCopter SITL (bench/faults_sitl.py, fault ``reboot``): while a rejoin waited for GUIDED and the
arming, :meth:`Vehicle.keep_setpoint_alive` kept resending the set-point of the vehicle's previous boot; a velocity
set-point in GUIDED cancels ArduCopter's takeoff, so NAV_TAKEOFF was accepted, the vehicle stayed on the ground and
disarmed itself 10 s later, and the rejoin timed out ("climbing")."""

from __future__ import annotations

from mavswarm.clock import VirtualClock
from mavswarm.vehicle import Transport, Vehicle


class Capture(Transport):
    def __init__(self):
        self.sent = []

    def recv(self) -> bytes:
        return b""

    def write(self, data: bytes) -> None:
        self.sent.append(data)


def test_a_reboot_forgets_the_last_setpoint():
    clock = VirtualClock()
    link = Capture()
    v = Vehicle("follower2", link, clock, target_system=3, dialect="ardupilot")
    v.send_velocity_ned(5.0, 5.0, 0.0)
    clock.advance(0.5)
    v.keep_setpoint_alive()
    assert len(link.sent) == 2  # before the reboot: resent
    v._forget_boot()
    clock.advance(0.5)
    v.keep_setpoint_alive()
    assert len(link.sent) == 2 and v.last_setpoint is None
