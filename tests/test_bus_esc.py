"""The ESC-node side: commands to the backend, the 200 ms stop, Status/NodeStatus rates, GetSet."""

from __future__ import annotations

import math
from types import SimpleNamespace

import can
import numpy as np
import pytest

from thruster_bus.commander import InjectionState, ThrusterCommander
from thruster_bus.esc_node import ESC_PARAMS, SimulatedEscs
from thruster_bus.messages import (
    ESC_STATUS,
    KELVIN_OFFSET,
    NODE_STATUS,
    PARAM_GETSET,
    RAW_COMMAND,
    EscStatus,
    GetSetRequest,
    GetSetResponse,
    NodeHealth,
    NodeStatus,
    encode_raw_command,
)
from thruster_bus.nodes import AUTOPILOT_NODE_ID, ESC_COMMAND_TIMEOUT_S, ESC_NODE_IDS, PRIORITY_SERVICE
from thruster_bus.transport import RxError, RxTransfer, Transport

DT = 0.0025  # one 400 Hz tick
KNOWN_KINDS = {0, 1, 2, 4, 5, 7}  # what this stand-in accepts, as the plant's FaultKind does


class FakeBackend:
    """Thrusters that deliver their command at once; remembers commands and faults."""

    def __init__(self) -> None:
        self.u = np.zeros(8)
        self.faults: list[tuple] = []

    def set_command(self, index: int, value: float) -> None:
        self.u[index] = value

    def telemetry(self, index: int):
        s = abs(self.u[index])
        return SimpleNamespace(
            rpm=math.copysign(3500.0 * math.sqrt(s), self.u[index]),
            current_A=0.1 + 24 * s**1.5,
            voltage_V=16.0,
            temperature_C=12.5 + index,
            power_pct=100 * s**1.5,
        )

    def set_fault(self, index, kind, loss, tau_s, period_s, duty) -> None:
        if kind not in KNOWN_KINDS:
            raise ValueError(f"kind {kind}")
        self.faults.append((index, kind, loss, tau_s, period_s, duty))


class Sim:
    """Autopilot, ESC nodes and a listening monitor on one virtual channel, on one test clock."""

    def __init__(self, channel: str) -> None:
        self.t = 0.0
        clock = lambda: self.t
        self.backend = FakeBackend()
        self.escs = SimulatedEscs(can.Bus(interface="virtual", channel=channel), self.backend, clock=clock)
        self.ap = ThrusterCommander(can.Bus(interface="virtual", channel=channel), clock=clock)
        self.monitor = Transport(can.Bus(interface="virtual", channel=channel), [], clock)
        self.heard: list[RxTransfer] = []
        self.monitor.on_any(self.heard.append)

    def step(self, u: np.ndarray | None) -> None:
        self.t += DT
        if u is not None:
            self.ap.send(u)
        self.escs.poll()
        self.ap.poll()
        self.monitor.poll()

    def close(self) -> None:
        for x in (self.escs, self.ap, self.monitor):
            x.close()


@pytest.fixture
def sim(request):
    s = Sim(request.node.name)
    yield s
    s.close()


def test_commands_reach_each_esc_in_order(sim):
    u = np.array([-1.0, -0.75, -0.25, 0.0, 0.1, 0.5, 0.9, 1.0])
    sim.step(u)
    assert np.allclose(sim.backend.u, np.rint(u * 8191) / 8191, atol=0, rtol=0)


def test_a_short_command_is_refused(sim):
    tx = Transport(can.Bus(interface="virtual", channel="short-cmd"), [AUTOPILOT_NODE_ID])
    escs = SimulatedEscs(can.Bus(interface="virtual", channel="short-cmd"), sim.backend)
    tx.broadcast(RAW_COMMAND, encode_raw_command([8191] * 4), AUTOPILOT_NODE_ID, 8)
    escs.poll()
    assert escs.commands_received == 0 and not sim.backend.u.any()
    assert escs.transport.errors[RxError.MALFORMED_PAYLOAD] == 1
    tx.close()
    escs.close()


def test_stop_sending_and_the_escs_stop_within_200_ms_plus_a_tick(sim):
    u = np.full(8, 0.6)
    for _ in range(100):
        sim.step(u)
    last_command = sim.t
    while sim.backend.u.any():
        sim.step(None)
        assert sim.t - last_command <= ESC_COMMAND_TIMEOUT_S + DT + 1e-9, "still running"
    assert sim.t - last_command >= ESC_COMMAND_TIMEOUT_S - 1e-9  # and not early
    assert all(n.timeouts == 1 for n in sim.escs.nodes)
    for _ in range(400):  # the stopped ESC says so in NodeStatus (a warning, not an error)
        sim.step(None)
    assert sim.ap.state(0).node_status.health is NodeHealth.WARNING
    assert sim.ap.state(0).status.error_count == 1


def test_status_and_node_status_rates_and_content(sim):
    u = np.linspace(-0.8, 0.8, 8)
    steps = round(3.0 / DT)
    for _ in range(steps):
        sim.step(u)
    for k, node_id in enumerate(ESC_NODE_IDS):
        statuses = [r for r in sim.heard if r.spec is ESC_STATUS and r.source == node_id]
        node_statuses = [r for r in sim.heard if r.spec is NODE_STATUS and r.source == node_id]
        assert len(statuses) >= 10 * 3 - 1  # >= 10 Hz (20 Hz by default)
        assert 3 <= len(node_statuses) <= 4  # 1 Hz
        s = EscStatus.decode(statuses[-1].payload)
        t = sim.backend.telemetry(k)
        assert s.esc_index == k and abs(s.rpm - t.rpm) <= 0.5
        assert s.temperature_K == pytest.approx(
            t.temperature_C + KELVIN_OFFSET, abs=0.125
        )  # float16 step 0.25
        assert s.current_A == pytest.approx(t.current_A, rel=1e-3)
        assert NodeStatus.decode(node_statuses[-1].payload).uptime_sec == 2
    ap_status = [r for r in sim.heard if r.spec is NODE_STATUS and r.source == AUTOPILOT_NODE_ID]
    assert 3 <= len(ap_status) <= 4
    assert sim.ap.transport.errors.total == 0 and sim.escs.transport.errors.total == 0
    assert sim.escs.transport.reassembler.own_frames == 0  # virtual buses do not echo


def getset(sim: Sim, esc: int, req: GetSetRequest) -> GetSetResponse:
    tid = sim.ap.transport.request(
        PARAM_GETSET, req.encode(), AUTOPILOT_NODE_ID, ESC_NODE_IDS[esc], PRIORITY_SERVICE
    )
    sim.escs.poll()
    sim.monitor.poll()
    answer = [r for r in sim.heard if r.spec is PARAM_GETSET and not r.is_request and r.transfer_id == tid]
    assert len(answer) == 1 and answer[0].source == ESC_NODE_IDS[esc] and answer[0].dest == AUTOPILOT_NODE_ID
    sim.heard.clear()
    return GetSetResponse.decode(answer[0].payload)


def test_getset_reads_writes_and_refuses(sim):
    tau = getset(sim, 3, GetSetRequest("FAULT_TAU"))
    assert (tau.name, tau.value, tau.default_value, tau.max_value) == ("FAULT_TAU", 5.0, 5.0, 1000.0)
    assert tau.min_value == pytest.approx(0.01)
    assert getset(sim, 3, GetSetRequest("FAULT_LOSS", 0.25)).value == 0.25
    assert getset(sim, 3, GetSetRequest("FAULT_LOSS", 1.5)).value == 0.25  # out of range: unchanged
    assert getset(sim, 3, GetSetRequest("FAULT_LOSS", "x")).value == 0.25  # wrong type: unchanged
    assert getset(sim, 3, GetSetRequest("FAULT_TYPE", 3)).value == 0  # the backend refuses kind 3
    assert getset(sim, 3, GetSetRequest("NO_SUCH")).name == ""
    names = [getset(sim, 3, GetSetRequest("", index=i)).name for i in range(len(ESC_PARAMS) + 1)]
    assert names == [p.name for p in ESC_PARAMS] + [""]
    assert getset(sim, 2, GetSetRequest("FAULT_LOSS")).value == 0.5  # another node's parameters
    assert getset(sim, 3, GetSetRequest("FAULT_TYPE", 5)).value == 5
    assert sim.backend.faults == [(3, 5, 0.25, 5.0, 2.0, 0.5)]


def test_fault_injection_round_trip(sim):
    done: list = []
    job = sim.ap.start_fault_injection(6, 4, loss=0.3, tau_s=2.0, on_done=done.append)
    while not job.done:
        sim.step(np.zeros(8))
    assert job.state is InjectionState.CONFIRMED and done == [job]
    assert sim.backend.faults == [(6, 4, pytest.approx(0.3), 2.0, 2.0, 0.5)]  # float32 on the wire
    clear = sim.ap.start_fault_injection(6, 0)
    while not clear.done:
        sim.step(np.zeros(8))
    assert clear.confirmed and sim.backend.faults[-1][:2] == (6, 0)
    refused = sim.ap.start_fault_injection(6, 3)
    while not refused.done:
        sim.step(np.zeros(8))
    assert refused.state is InjectionState.REJECTED and refused.last_response.value == 0


def test_fault_injection_times_out_and_retries_without_an_esc(request):
    t = [0.0]
    ap = ThrusterCommander(can.Bus(interface="virtual", channel=request.node.name), clock=lambda: t[0])
    monitor = Transport(can.Bus(interface="virtual", channel=request.node.name), [], lambda: t[0])
    requests: list[RxTransfer] = []
    monitor.on_any(requests.append)
    job = ap.start_fault_injection(1, 1, timeout_s=0.5)
    while not job.done:
        t[0] += DT
        ap.poll()
        monitor.poll()
    assert job.state is InjectionState.TIMED_OUT and 0.5 <= t[0] <= 0.5 + 2 * DT
    assert 4 <= len([r for r in requests if r.spec is PARAM_GETSET and r.is_request]) <= 6  # every 0.1 s
    with pytest.raises(ValueError):
        ap.start_fault_injection(8, 1)
    with pytest.raises(ValueError):
        ap.start_fault_injection(0, 1, loss=1.5)
    with pytest.raises(ValueError):
        ap.start_fault_injection(0, 1, tau_s=0.0)
    ap.close()
    monitor.close()


def test_fault_injection_completes_when_the_round_trip_is_longer_than_the_retry(request):
    """A slow link (here 0.15 s from ESC to autopilot, longer than the 0.1 s retry): the answer
    that arrives is to an earlier copy of the request; it must still count (writes are idempotent)."""
    t = [0.0]
    clock = lambda: t[0]
    esc_side, ap_side = f"{request.node.name}-esc", f"{request.node.name}-ap"
    backend = FakeBackend()
    escs = SimulatedEscs(can.Bus(interface="virtual", channel=esc_side), backend, clock=clock)
    ap = ThrusterCommander(can.Bus(interface="virtual", channel=ap_side), clock=clock)
    relay_esc = can.Bus(interface="virtual", channel=esc_side)
    relay_ap = can.Bus(interface="virtual", channel=ap_side)
    delayed: list[tuple[float, can.Message]] = []
    try:
        job = ap.start_fault_injection(2, 4, loss=0.5, tau_s=5.0, timeout_s=3.0)
        while not job.done:
            t[0] += DT
            while (m := relay_ap.recv(timeout=0)) is not None:  # autopilot -> ESC at once
                relay_esc.send(m)
            escs.poll()
            while (m := relay_esc.recv(timeout=0)) is not None:  # ESC -> autopilot 0.15 s late
                delayed.append((t[0] + 0.15, m))
            while delayed and delayed[0][0] <= t[0]:
                relay_ap.send(delayed.pop(0)[1])
            ap.poll()
        assert job.state is InjectionState.CONFIRMED
        # a retried FAULT_TYPE write may land twice: it sets the same fault (idempotent)
        assert set(backend.faults) == {(2, 4, 0.5, 5.0, 2.0, 0.5)}
    finally:
        for x in (escs, ap):
            x.close()
        relay_esc.shutdown()
        relay_ap.shutdown()


def test_between_lockstep_ticks_esc_telemetry_waits_for_the_tick_and_getset_does_not(sim):
    """The lockstep autopilot polls the bus between ticks too (to answer a fault injection while
    the plant is held). ESC telemetry read there is kept and judged on the next tick's clock, so
    the health monitor's input does not depend on when the host woke the process; the GetSet
    answer is handled at once."""
    for _ in range(40):  # 0.1 s: Status heard from every ESC
        sim.step(np.full(8, 0.5))
    heard = [sim.ap.state(k).status for k in range(8)]
    assert all(s is not None for s in heard)
    job = sim.ap.start_fault_injection(2, 4, loss=0.5)
    sim.t += 0.05  # the ESCs' next Status is due
    between = sim.t
    for _ in range(20):  # between ticks, the clock still: the Status goes out, each GetSet is answered
        sim.escs.poll()
        sim.ap.poll(defer_telemetry=True)
    assert job.confirmed
    assert [sim.ap.state(k).status for k in range(8)] == heard  # no Status taken in yet
    assert all(sim.ap.state(k).status is heard[k] for k in range(8))
    assert (sim.ap.monitor._last_status < between).all()
    sim.t += DT  # the next tick
    sim.ap.poll()
    assert all(sim.ap.state(k).status is not heard[k] for k in range(8))
    assert (sim.ap.monitor._last_status == sim.t).all()  # judged on the tick's clock, not the arrival's
