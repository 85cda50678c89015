"""Link limits (issue 17): frames handled per datagram, and a restarted sender told from a network duplicate.
The Link is driven directly with real frames from our encoder and pymavlink's; its clock is injected."""
import os

from mavlink_bridge import messages as mm
from mavlink_bridge.codec import mavlink as M
from mavlink_bridge.link import DUPLICATE_WINDOW_S, MAX_FRAMES_PER_DATAGRAM, Link

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as pymav  # noqa: E402


def param_request_lists(n: int) -> bytes:
    """n PARAM_REQUEST_LIST frames in one datagram, as the issue's attacker packed them (14 bytes each)."""
    tx = Link(250, 1)
    return b"".join(tx.encode(M.MAVLink_param_request_list_message(1, 1)) for _ in range(n))


def test_a_datagram_of_571_param_request_lists_is_32_requests():
    data = param_request_lists(571)
    assert len(data) == 7994                     # the datagram, byte for byte in size
    rx = Link(1, 1)
    got = rx.receive_datagram(data)
    assert len(got) == MAX_FRAMES_PER_DATAGRAM == 32
    assert all(m.get_type() == "PARAM_REQUEST_LIST" for m in got)
    assert rx.stats.capped == 1 and rx.stats.errors == 1
    again = [m for m in rx.receive_datagram(param_request_lists(32)) if hasattr(m, "get_type")]
    assert len(again) == 32 and rx.stats.capped == 1          # exactly 32 frames: the whole datagram


def test_the_cap_counts_refused_frames_too():
    """A frame refused after its CRC (here: unknown to a signed link) cost a check: it counts against the cap."""
    from mavlink_bridge.signing import Signer
    rx = Link(1, 1, signer=Signer(bytes(32)))
    assert rx.receive_datagram(param_request_lists(40))[-1].reason == "unsigned_refused"
    assert rx.stats.unsigned_refused == 32 and rx.stats.capped == 1


def test_the_plant_largest_burst_fits_under_the_cap():
    # the largest datagram the plant sends holds each stream at most once (server._send_set): 19 builders since
    # the ground-station streams of issue 18; the factor 2 this had before left no room for them under 32
    from sitl_plant import telemetry
    assert len(telemetry.BUILDERS) + 8 <= MAX_FRAMES_PER_DATAGRAM


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def one_shot_command() -> bytes:
    """What a one-shot pymavlink client sends each run: a fresh MAVLink object, sequence 0, the same command."""
    mav = pymav.MAVLink(None, srcSystem=255, srcComponent=190)
    return pymav.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)


def test_a_restarted_one_shot_client_is_heard_every_time():
    clock = Clock()
    rx = Link(1, 1, clock=clock)
    frame = one_shot_command()
    assert one_shot_command() == frame           # byte for byte the same each run
    for _ in range(3):
        (cmd,) = rx.receive_datagram(frame)
        assert cmd.get_type() == "COMMAND_LONG"
        clock.t += 1.0                           # the next run of the client, a second later
    assert rx.stats.restarts == 2 and rx.stats.duplicates == 0 and rx.stats.lost == 0


def test_a_network_duplicate_is_still_dropped():
    clock = Clock()
    rx = Link(1, 1, clock=clock)
    frame = one_shot_command()
    assert len(rx.receive_datagram(frame)) == 1
    clock.t += DUPLICATE_WINDOW_S / 2            # the copy a network (or the plant's impairments) delivered twice
    assert rx.receive_datagram(frame) == []
    clock.t += DUPLICATE_WINDOW_S / 2
    assert rx.receive_datagram(frame + frame) == []      # within the window of the last copy, twice
    assert rx.stats.duplicates == 3 and rx.stats.restarts == 0


def test_a_sender_restarting_mid_stream_is_not_counted_as_loss():
    clock = Clock()
    rx, tx = Link(1, 1, clock=clock), Link(245, 190)
    for _ in range(57):
        rx.receive_datagram(tx.encode(mm.heartbeat()))
        clock.t += 0.004
    clock.t += 2.0
    restarted = Link(245, 190)                   # sequence 0 again
    assert len(rx.receive_datagram(restarted.encode(mm.heartbeat()))) == 1
    assert rx.stats.lost == 0 and rx.stats.restarts == 1
    assert len(rx.receive_datagram(restarted.encode(mm.heartbeat()))) == 1 and rx.stats.lost == 0
