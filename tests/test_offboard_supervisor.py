"""The app's vehicle-loss rule and its kernel warm-up, without sockets: a `_Flight` on a stub connection, clock
values passed in."""
from __future__ import annotations

import pytest

from mavlink_bridge import px4
from mavlink_bridge.px4 import Px4Mode
from offboard.app import HEARTBEAT_LOST_S, SILENCE_LOST_S, Cause, FlightSetup, _Flight, warm_up
from offboard.controllers import CONTROLLERS, make_controller
from offboard.setpoints import SetpointMode
from offboard.trajectories import from_spec
from sitl_plant.vehicle.params import load_vehicle


class StubConnection:
    def send(self, msg) -> bool:
        return True


def setup(controller: str = "amrise", mode: SetpointMode = SetpointMode.ACTUATOR, lockstep: bool = False):
    nominal = load_vehicle("os4")
    return FlightSetup(endpoint="udpin:127.0.0.1:14540", nominal=nominal,
                       controller=make_controller(controller, nominal), trajectory=from_spec("helix:z=2"),
                       duration_s=30.0, mode=mode, lockstep=lockstep)


def flight(armed: bool = True, lockstep: bool = False) -> tuple[_Flight, list[str]]:
    lines: list[str] = []
    f = _Flight(setup(lockstep=lockstep), StubConnection(), None, lines.append)
    f.status.on_heartbeat(px4.heartbeat(Px4Mode.OFFBOARD, armed), 0.0)
    return f, lines


def test_a_heartbeat_gap_with_live_telemetry_is_a_counted_warning_not_a_loss():
    f, lines = flight()
    late = HEARTBEAT_LOST_S + 0.1
    for now in (late, late + 0.02, late + 0.5):       # telemetry keeps arriving all along
        f._last_rx_s = now - 0.004
        f.check_heartbeat(now, armed=True)
    assert f._cause is None and f.summary.heartbeat_gaps == 1
    assert lines == ["no HEARTBEAT for 1.6 s, but telemetry still arrives: heartbeats lost on the link"]
    f.status.on_heartbeat(px4.heartbeat(Px4Mode.OFFBOARD, True), 2.0)     # the next one arrives ...
    f.check_heartbeat(2.01, armed=True)
    f._last_rx_s = 2.0 + late
    f.check_heartbeat(2.0 + late, armed=True)                               # ... and another gap follows
    assert f._cause is None and f.summary.heartbeat_gaps == 2


def test_no_heartbeat_and_no_message_at_all_is_a_lost_vehicle():
    f, lines = flight()
    f._last_rx_s = 0.8
    f.check_heartbeat(0.8 + SILENCE_LOST_S + 0.01, armed=True)      # silent, but the heartbeat is only 1.3 s old
    assert f._cause is None
    f.check_heartbeat(HEARTBEAT_LOST_S + 0.1, armed=True)
    assert f._cause is Cause.LOST and f._reason == "vehicle lost: no HEARTBEAT for 1.6 s, no message for 0.80 s"


def test_on_the_ground_disarmed_a_silent_vehicle_is_given_time():
    f, lines = flight(armed=False)
    f._last_rx_s = 0.0
    f.check_heartbeat(60.0, armed=False)                 # a plant compiling its kernels on first use
    assert f._cause is None and f.summary.heartbeat_gaps == 0 and lines == []    # silent: not a link gap
    f.check_heartbeat(121.0, armed=False)
    assert f._cause is Cause.LOST


def test_in_lockstep_silence_counts_from_the_setpoint_still_unanswered():
    f, _ = flight(lockstep=True)
    f._last_rx_s, f._last_tx_s = 5.0, 4.0                # answered: a pause for a command is not silence
    assert f.silence_s(9.0) == 0.0
    f._last_tx_s = 6.0
    assert f.silence_s(9.0) == 3.0


@pytest.mark.parametrize("controller", list(CONTROLLERS))
@pytest.mark.parametrize("mode", list(SetpointMode))
def test_warm_up_runs_every_per_step_call_of_each_controller_and_mode(controller, mode):
    s = setup(controller, mode)
    warm_up(s)
    assert s.controller.signals()          # the controller was run (and is reset again when it takes over)
