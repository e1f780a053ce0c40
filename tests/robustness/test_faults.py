"""Faults with a defined reaction: the command sender killed (every ESC stops within 200 ms), lost
and bursty CAN frames (counted, never a wrong command; a silent thruster is flagged, then offline),
a lost ground-station link (the GCS failsafe acts as configured)."""

from __future__ import annotations

import numpy as np
import pytest

from autopilot.mavlink.vehicle_api import Failsafe, GcsFailsafeAction
from testkit.mavlink_harness import Bench, mavlink
from testkit.robustness.procs import N
from testkit.robustness.runs import sender_kill
from testkit.robustness.targets import LossyRig as Rig
from thruster_bus.health import ThrusterHealth
from thruster_bus.nodes import ESC_COMMAND_TIMEOUT_S, ESC_NODE_IDS, OFFLINE_TIMEOUT_S
from thruster_bus.transport import RxError

# This shared virtual machine stops running a process now and then (its vCPU not scheduled: 10 to
# 200 ms, see BENCHMARKS.md), which even SCHED_FIFO inside the guest cannot prevent. The ESC's own
# part is judged here: it stops at its first poll after the time-out, never a poll late. The wall
# time from the kill to the stop, the host's wake-up included, is the benchmark's (median, worst).
STALL_LIMIT_S = 1.0


def test_killing_the_command_sender_stops_every_esc_at_its_first_poll_after_200_ms():
    """Two real processes on udp_multicast: the ESC nodes over the plant's thruster bank, and the
    autopilot's commander at 400 Hz. SIGKILL the commander: each ESC's output goes to zero 200 ms
    after the last command it had, at the first poll after that (the poll before it began before
    the time-out ran out), so 200 ms plus one poll after the kill when the host runs the process."""
    k = sender_kill()
    # commanded up to the kill: each ESC's last command at most a host stall before it was asked
    # for, or just after (the sender runs until the signal lands, the ESC stamps at its next poll)
    assert np.all(np.abs(k.last_command) <= STALL_LIMIT_S), k
    deadline = ESC_COMMAND_TIMEOUT_S - k.last_command  # per ESC, s after the kill
    assert np.all(k.zeroed >= deadline)  # the full time-out: no early stop
    assert np.all(k.poll_before < deadline), k  # and not a poll late
    assert np.all(k.zeroed <= ESC_COMMAND_TIMEOUT_S + STALL_LIMIT_S), k


def test_lost_repeated_and_reordered_frames_are_counted_and_never_make_a_wrong_command(request):
    rig = Rig(request.node.name, dict(drop=0.1, repeat=0.05, reorder=0.05), {})
    try:
        rig.run(10.0)
        errors = rig.escs.transport.errors
        assert rig.down.lost > 1000 and rig.down.repeated > 300 and rig.down.reordered > 300
        framing = (RxError.TRUNCATED_TRANSFER, RxError.TRANSFER_ID_ERROR, RxError.TOGGLE_ERROR)
        assert sum(errors[kind] for kind in framing) > 1000
        assert rig.wrong_commands == []
        # three frames per command: (0.9)^3 of them whole at worst; never 200 ms without one
        assert rig.commands_delivered > 0.6 * 4000 and rig.timeouts_delivered == 0
        assert [rig.escs.nodes[k].timeouts for k in range(N)] == [0] * N
    finally:
        rig.close()


def test_a_burst_longer_than_the_timeout_stops_the_escs_and_they_resume(request):
    rig = Rig(request.node.name, {}, {})
    try:
        rig.run(1.0)
        rig.down.silent_until = rig.t + 0.3  # 300 ms without a frame reaching the ESCs
        before = rig.commands_delivered
        rig.run(0.2 - 0.005)
        assert rig.timeouts_delivered == 0  # still inside the 200 ms
        rig.run(0.1)
        assert rig.timeouts_delivered == 1 and [n.command for n in rig.escs.nodes] == [0.0] * N
        assert [n.timeouts for n in rig.escs.nodes] == [1] * N  # each ESC counts it (Status.error_count)
        rig.run(0.1)
        assert rig.commands_delivered > before and all(n.command != 0.0 for n in rig.escs.nodes)
        assert rig.wrong_commands == []
    finally:
        rig.close()


def test_a_silent_thruster_is_flagged_then_offline_after_3_s_and_back_when_heard(request):
    silent = ESC_NODE_IDS[2]
    rig = Rig(request.node.name, {}, dict(only=lambda m: (m.arbitration_id & 0x7F) == silent))
    try:
        rig.run(1.0)
        assert rig.commander.state(2).health == ThrusterHealth.OK
        rig.up.silent_until = rig.t + 4.0
        start = rig.t
        flagged_at = offline_at = None
        while rig.t - start < 4.0:
            rig.step()
            h = rig.commander.state(2).health
            if flagged_at is None and h & ThrusterHealth.NO_TELEMETRY:
                flagged_at = rig.t - start
            if offline_at is None and h & ThrusterHealth.OFFLINE:
                offline_at = rig.t - start
            if h != ThrusterHealth.OK:
                assert rig.commander.weights[2] == 0.0  # the allocator stops using it at once
        # the last Status came up to 50 ms before the silence (20 Hz); flags are updated every tick
        assert flagged_at is not None and 0.45 <= flagged_at <= 0.51  # no Status for 0.5 s
        assert offline_at is not None and OFFLINE_TIMEOUT_S - 0.05 <= offline_at <= OFFLINE_TIMEOUT_S + 0.01
        assert all(rig.commander.state(k).health == ThrusterHealth.OK for k in range(N) if k != 2)
        rig.run(1.2)
        assert rig.commander.state(2).health == ThrusterHealth.OK and rig.commander.weights[2] == 1.0
    finally:
        rig.close()


@pytest.mark.parametrize("action", list(GcsFailsafeAction))
def test_a_lost_ground_station_link_acts_as_configured(action):
    b = Bench.loopback()
    try:
        g, server, vehicle = b.gcs[0], b.server, b.vehicle
        server.params.set("FS_GCS_ENABLE", int(action))
        server.params.set("FS_GCS_TIMEOUT", 2.0)
        g.heartbeat()
        b.until(lambda: server.failsafe.seen)
        b.collect(g, 1.9, dt=0.1)
        assert vehicle.failsafe_events == []
        got = b.collect(g, 0.5, dt=0.05)
        hb = b.expect(g, mavlink.MAVLINK_MSG_ID_HEARTBEAT, sim_dt=0.1)
        if action is GcsFailsafeAction.DISABLED:
            assert vehicle.failsafe_events == [] and hb.system_status == mavlink.MAV_STATE_STANDBY
            return
        (event,) = vehicle.failsafe_events
        assert (event.kind, event.action, event.active) == (Failsafe.GCS, action, True)
        assert hb.system_status == mavlink.MAV_STATE_CRITICAL
        texts = [m.text for m in got if m.get_msgId() == mavlink.MAVLINK_MSG_ID_STATUSTEXT]
        assert any(action.name.lower() in t for t in texts), texts
        g.heartbeat()
        b.until(lambda: len(vehicle.failsafe_events) == 2)
        assert not vehicle.failsafe_events[1].active
    finally:
        b.close()
