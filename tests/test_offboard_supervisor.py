"""The app's link supervisor (offboard.flight.core.supervisor), driven directly: observations and clock values in, verdicts
out; no socket, no flight object, no private field."""
from __future__ import annotations

import dataclasses

import pytest

from mavlink_bridge.px4 import Px4Mode
from offboard.flight.core.supervisor import (GROUND_SILENCE_S, HEARTBEAT_LOST_S, SILENCE_LOST_S, TAKEOVER_CONFIRM_S,
                                             TELEMETRY_LOST_S, TELEMETRY_STALE_S, HeartbeatGate, LinkObservation,
                                             LinkSupervisor, Verdict)


def seen(now: float, armed: bool = True, **changes) -> LinkObservation:
    """A vehicle heard from in every way at `now` (heartbeat, datagram, ODOMETRY, HIGHRES_IMU), with `changes`."""
    obs = LinkObservation(armed=armed, last_rx_s=now, last_tx_s=now - 0.002, heartbeat_rx_s=now,
                          odometry_usec=int(now * 1e6), odometry_rx_s=now, imu_rx_s=now)
    return dataclasses.replace(obs, **changes)


def verdicts(findings) -> list[Verdict]:
    return [f.verdict for f in findings]


def test_a_vehicle_heard_from_gives_no_verdict():
    sup = LinkSupervisor(lockstep=False)
    assert sup.check(1.0, seen(1.0)) == [] and not sup.stale and sup.heartbeat_gaps == 0


def test_a_heartbeat_gap_with_live_telemetry_is_a_counted_warning_not_a_loss():
    sup = LinkSupervisor(lockstep=False)
    late = HEARTBEAT_LOST_S + 0.1
    found = [sup.check(now, seen(now, heartbeat_rx_s=0.0)) for now in (late, late + 0.02, late + 0.5)]
    assert [verdicts(f) for f in found] == [[Verdict.HEARTBEAT_GAP], [], []]     # once per gap
    assert found[0][0].text == "no HEARTBEAT for 1.6 s, but telemetry still arrives: heartbeats lost on the link"
    assert sup.check(2.01, seen(2.01, heartbeat_rx_s=2.0)) == []                  # the next one arrives ...
    now = 2.0 + late
    assert verdicts(sup.check(now, seen(now, heartbeat_rx_s=2.0))) == [Verdict.HEARTBEAT_GAP]   # ... another gap
    assert sup.heartbeat_gaps == 2


def test_no_heartbeat_and_no_message_at_all_is_a_lost_vehicle():
    sup = LinkSupervisor(lockstep=False)
    quiet = seen(0.8, heartbeat_rx_s=0.0)          # the last of everything at 0.8 s, the last heartbeat at 0
    now = 0.8 + SILENCE_LOST_S + 0.01              # silent, but the heartbeat is only 1.31 s old: telemetry lost
    assert verdicts(sup.check(now, quiet)) == [Verdict.LOST, Verdict.STALE]
    assert sup.check(now, quiet)[0].text.startswith("telemetry lost: no ODOMETRY for 0.51 s")
    sup = LinkSupervisor(lockstep=False)
    found = sup.check(HEARTBEAT_LOST_S + 0.1, quiet)
    assert found[0].verdict is Verdict.LOST
    assert found[0].text == "vehicle lost: no HEARTBEAT for 1.6 s, no message for 0.80 s"


def test_on_the_ground_disarmed_before_any_telemetry_a_silent_vehicle_is_given_time():
    sup = LinkSupervisor(lockstep=False)
    booting = LinkObservation(armed=False, last_rx_s=0.0, last_tx_s=-1.0, heartbeat_rx_s=0.0, odometry_rx_s=60.0,
                              imu_rx_s=60.0)         # (the odometry times only keep the telemetry rules quiet)
    assert sup.check(60.0, booting) == [] and sup.heartbeat_gaps == 0     # a plant compiling its kernels
    found = sup.check(GROUND_SILENCE_S + 1.0, booting)
    assert found[0].verdict is Verdict.LOST and found[0].text.startswith("vehicle lost: no HEARTBEAT for 121.0 s")
    flowing = dataclasses.replace(booting, odometry_usec=0)         # once telemetry flowed, the normal limits
    assert Verdict.LOST in verdicts(LinkSupervisor(lockstep=False).check(HEARTBEAT_LOST_S + 0.1, flowing))


def test_stale_telemetry_holds_then_releases_with_one_line_each():
    sup = LinkSupervisor(lockstep=False, held="the last thrust, zero torques")
    now = 1.0 + TELEMETRY_STALE_S + 0.01
    found = sup.check(now, seen(now, odometry_rx_s=1.0))
    assert verdicts(found) == [Verdict.STALE] and sup.stale
    assert found[0].text == "telemetry stale: no ODOMETRY for 110 ms, holding the last thrust, zero torques"
    assert sup.check(now + 0.02, seen(now + 0.02, odometry_rx_s=1.0)) == []        # said once
    assert verdicts(sup.check(now + 0.04, seen(now + 0.04))) == [Verdict.FRESH] and not sup.stale


def test_stale_while_disarmed_says_it_waits():
    sup = LinkSupervisor(lockstep=False)
    found = sup.check(1.2, seen(1.2, armed=False, odometry_rx_s=1.0))
    assert [f.text for f in found] == ["no ODOMETRY for 200 ms: waiting for the vehicle (disarmed)"]


def test_refused_samples_are_named_in_the_telemetry_loss():
    sup = LinkSupervisor(lockstep=False)
    now = 1.0 + TELEMETRY_LOST_S + 0.01
    obs = seen(now, odometry_rx_s=1.0, refusing=frozenset({"ODOMETRY"}), last_refusal="ODOMETRY: position nan")
    assert sup.check(now, obs)[0].text == ("telemetry lost: no valid ODOMETRY (ODOMETRY: position nan) for "
                                           "0.51 s")


def test_in_real_time_the_older_of_odometry_and_imu_is_lost_but_only_odometry_holds():
    sup = LinkSupervisor(lockstep=False)
    now = 1.0 + TELEMETRY_LOST_S + 0.01
    found = sup.check(now, seen(now, imu_rx_s=1.0))        # no HIGHRES_IMU: the estimator flies on ODOMETRY
    assert verdicts(found) == [Verdict.LOST] and "no HIGHRES_IMU" in found[0].text and not sup.stale


def test_in_lockstep_silence_counts_from_the_setpoint_still_unanswered():
    sup = LinkSupervisor(lockstep=True)
    answered = seen(5.0, last_tx_s=4.0, heartbeat_usec=5_000_000)   # answered: a pause for a command is not silence
    assert sup.silence_s(9.0, answered) == 0.0 and sup.telemetry_age_s(9.0, answered) == 0.0
    assert sup.check(9.0, answered) == []
    unanswered = dataclasses.replace(answered, last_tx_s=6.0)
    assert sup.silence_s(9.0, unanswered) == 3.0
    assert Verdict.LOST in verdicts(sup.check(9.0, unanswered))


def test_in_lockstep_the_heartbeat_age_is_telemetry_time():
    sup = LinkSupervisor(lockstep=True)
    obs = seen(100.0, heartbeat_rx_s=0.0, heartbeat_usec=9_000_000, odometry_usec=10_000_000)
    assert sup.heartbeat_age_s(100.0, obs) == pytest.approx(1.0)   # 100 s of wall time: a slow lockstep
    assert sup.check(100.0, obs) == []


@pytest.mark.parametrize("armed, mode, what", [
    (False, Px4Mode.OFFBOARD, "disarmed"), (True, Px4Mode.AUTO_LAND, "left OFFBOARD for AUTO.LAND")])
def test_a_vehicle_that_leaves_offboard_after_having_been_in_it_was_taken_over(armed, mode, what):
    sup = LinkSupervisor(lockstep=False)
    assert sup.on_heartbeat(0.0, True, armed, mode, 0, "track") is None    # not yet seen in OFFBOARD: nothing inferred
    assert sup.on_heartbeat(1.0, True, True, Px4Mode.OFFBOARD, 0, "track") is None
    assert sup.on_heartbeat(2.0, False, armed, mode, 0, "land") is None    # not controlling: the app's own landing
    assert sup.on_heartbeat(3.0, True, armed, mode, 0, "track") is None    # one heartbeat is not enough ...
    assert sup.on_heartbeat(4.0, True, armed, mode, 0, "track") is None
    found = sup.on_heartbeat(3.0 + TAKEOVER_CONFIRM_S, True, armed, mode, 0, "track")   # ... every one for 1.5 s
    assert found.verdict is Verdict.TAKEN_OVER
    assert found.text == f"the vehicle {what} during the track: its failsafe or another client took over"


def test_a_forged_heartbeat_between_genuine_ones_is_overruled():
    """A spoofed "disarmed" HEARTBEAT, even repeated, never spans a genuine one (1 Hz) in its window."""
    sup = LinkSupervisor(lockstep=False)
    for k in range(10):
        assert sup.on_heartbeat(float(k), True, True, Px4Mode.OFFBOARD, 0, "track") is None      # genuine
        assert sup.on_heartbeat(k + 0.3, True, False, Px4Mode.OFFBOARD, 0, "track") is None     # forged
        assert sup.on_heartbeat(k + 0.9, True, False, Px4Mode.OFFBOARD, 0, "track") is None     # forged


def test_missed_deadlines_are_warned_about_once_within_two_seconds():
    from offboard.flight.core.supervisor import DeadlineWatch
    watch = DeadlineWatch(0.004)
    assert watch.observe(0.2, 0) is None and watch.observe(0.6, 10) is None      # 10 of 125 slots: 8 %, quiet
    found = watch.observe(1.0, 0)                                                # window [0.5, 1.0): quiet
    assert found is None
    found = [watch.observe(t, missed) for t, missed in ((1.1, 20), (1.5, 0))]     # 20 of 125: 16 %
    assert found[0] is None and found[1].verdict is Verdict.DEADLINES
    assert found[1].text.startswith("missing control deadlines: 16% of the slots at t = 1.5 s; the machine is too "
                                    "busy for 250 Hz in real time: fly in lockstep (--lockstep)")
    assert watch.observe(2.1, 60) is None                                        # said once


def test_starvation_hands_over_after_a_bounded_number_of_misses():
    """Issue 28: 100 slots at 250 Hz missed within any 1 s is the hand-over (STARVED, once); a 300 ms stall (75
    slots, the issue-17 case) is not."""
    from offboard.flight.core.supervisor import DeadlineWatch
    watch = DeadlineWatch(0.004)
    assert watch.starved_limit == 100
    first = watch.observe(1.0, 75)                # a 300 ms stall: at most the warning
    assert first is None or first.verdict is Verdict.DEADLINES
    for k in range(1, 200):                      # then one miss per wake-up, 24 ms apart: 25 in the 0.6 s after
        found = watch.observe(1.0 + 0.024 * k, 1)
        if found is not None and found.verdict is Verdict.STARVED:
            break
    assert found.verdict is Verdict.STARVED and 75 + k == 100, k
    assert found.text.startswith("starved of CPU: 100 of the last 250 control slots missed at t = 1.6 s: handing "
                                 "the vehicle to AUTO.LAND")
    assert watch.observe(1.7, 50) is None                                        # once
    old = DeadlineWatch(0.004)
    old.observe(1.0, 75)
    old.observe(2.1, 60)                          # the 75 of a second earlier have left the window
    assert not old.starved


# --- the heartbeat gate: one heartbeat never changes the mode, an impostor's is ignored --------------------------
OFFBOARD = (Px4Mode.OFFBOARD, Px4Mode.OFFBOARD.custom_mode)
LAND = (Px4Mode.AUTO_LAND, Px4Mode.AUTO_LAND.custom_mode)


def test_one_heartbeat_with_another_mode_changes_nothing_two_in_a_row_do():
    gate = HeartbeatGate()
    assert gate.mode(0.0, *OFFBOARD) == OFFBOARD and gate.notice is None       # the first is taken as it is
    assert gate.mode(0.5, *LAND) == OFFBOARD and gate.notice is None           # one forged or corrupted ...
    assert gate.mode(1.0, *OFFBOARD) == OFFBOARD                                # ... overruled by the next
    assert gate.notice.verdict is Verdict.HEARTBEAT_IGNORED
    assert gate.notice.text == "one HEARTBEAT said mode AUTO.LAND, the next did not: ignored (1 so far)"
    assert gate.mode(2.0, *LAND) == OFFBOARD
    assert gate.mode(3.0, *LAND) == LAND and gate.notice is None               # two in a row
    assert gate.unconfirmed == 1


def test_a_mode_change_is_confirmed_by_the_next_heartbeat_whenever_it_comes():
    gate = HeartbeatGate()
    gate.mode(0.0, *OFFBOARD)
    assert gate.mode(1.0, *LAND) == OFFBOARD
    assert gate.mode(4.0, *LAND) == LAND and gate.unconfirmed == 0      # a slow lockstep: seconds of wall time
    assert gate.mode(10.0, None, 0x1234) == LAND                        # an undefined mode: the same rule
    assert gate.mode(10.5, *OFFBOARD) == LAND and gate.unconfirmed == 1  # neither said twice: LAND stands
    assert gate.mode(11.0, *OFFBOARD) == OFFBOARD


def test_a_heartbeat_of_the_vehicles_system_from_another_component_is_ignored_and_counted():
    gate = HeartbeatGate()
    assert gate.admit(None, 1, 7, 0.0)                                          # before the vehicle is known
    assert gate.admit((1, 1), 1, 1, 0.1) and gate.notice is None
    assert not gate.admit((1, 1), 1, 2, 0.2) and gate.impostors == 1
    assert gate.notice.text == "ignored a HEARTBEAT from 1/2: the vehicle's autopilot is 1/1 (1 so far)"
    assert not gate.admit((1, 1), 1, 2, 0.3) and gate.notice is None           # one line a second at most
    assert not gate.admit((1, 1), 1, 2, 1.3) and gate.notice is not None and gate.impostors == 3
    assert not gate.admit((1, 1), 255, 190, 1.4) and gate.impostors == 3       # another system: not an impostor


@pytest.mark.parametrize("share", [0.1, 0.47, 1.0])
def test_deadline_misses_from_any_moment_are_warned_about_within_two_seconds(share):
    """The rule, at 250 Hz with one wake-up per slot: misses that begin at any moment T and go on at `share` of the
    slots (issue 17 measured 47 % under a load of 2-7) are warned about by T + 2 s."""
    from offboard.flight.core.supervisor import DeadlineWatch
    period = 0.004
    for start in (0.0, 0.37, 1.9, 12.26):
        watch, t, owed, warned_at = DeadlineWatch(period), 0.0, 0.0, None
        while warned_at is None and t < start + 5.0:
            t += period
            missed = 0
            if t >= start:
                owed += share
                missed, owed = int(owed), owed - int(owed)
            if watch.observe(t, missed) is not None:
                warned_at = t
        assert warned_at is not None and warned_at - start <= 2.0, (start, share, warned_at)
