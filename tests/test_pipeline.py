"""The pipeline is written once (issue 17): the in-process campaign's path (sil_plant/experiments/campaign.py,
`make_pipeline` + `Pipeline.step`) and the autopilot's (autopilot/app.py `Autopilot.tick`, with stand-in
sensors and bus, no processes) give bit-identical thruster commands for the same state sequence.

The sequence is recorded from a short closed-loop campaign run on the plant: two waypoints (a new
mission leg about 1.5 s in), the realistic loop (the T200's lag, one tick of state delay), and an
abrupt 50 % loss of T-1 at 1.2 s. It is then replayed into an `Autopilot` armed in AUTO on the same
mission."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.app import Autopilot, AutopilotConfig, EstimatorKind, FaultAllocation
from autopilot.control import ControllerKind
from autopilot.estimation import PerfectState
from autopilot.guidance.mission import GuidanceConfig, MissionGuidance, State6, build_plan
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import MissionItem
from obfn_protocol.modes import FlightMode
from sil_plant.experiments.campaign import (
    LOOPS,
    PaperCase,
    RunSpec,
    gains_for,
    loop_spec,
    make_pipeline,
    vehicle_for,
)
from sil_plant.world.plant import Plant, PlantConfig
from sil_plant.world.sensors import SensorMode, SensorSuiteConfig
from sil_plant.world.thrusters import FaultKind, ThrusterFault
from thruster_bus.commander import EscState
from thruster_bus.health import ThrusterHealth

RATE = 400.0
TICKS = 1200  # 3 s
FAULT_S = 1.2
ETA0 = (0.02, -0.02, 0.52, 0.01, -0.01, 0.01)


def _waypoint(x: float, y: float, z: float) -> MissionItem:
    frame = mavlink.MAV_FRAME_LOCAL_NED
    return MissionItem(
        mavlink.MAV_CMD_NAV_WAYPOINT, frame, 0.0, 0.05, 0.0, 0.0, round(x * 1e4), round(y * 1e4), z
    )


MISSION = (_waypoint(0.15, 0.0, 0.6), _waypoint(0.15, 0.12, 0.6))


def _spec(controller: ControllerKind) -> RunSpec:
    loop = LOOPS["realistic"]
    return RunSpec(PaperCase.ABRUPT, controller, RATE, lag_s=loop.lag_s, delay_ticks=loop.delay_ticks)


def campaign_run(controller: ControllerKind) -> tuple[list[PerfectState], np.ndarray, list]:
    """The campaign's path in closed loop on the plant: the states handed to the pipeline (tick 0:
    the state before arming), the commands it gave (ticks 1..), and its mission progress."""
    spec = _spec(controller)
    vehicle = vehicle_for(spec)
    fault = ThrusterFault(FaultKind.ABRUPT, onset_s=FAULT_S, loss=0.5)
    plant = Plant(
        PlantConfig(
            seed=3,
            eta0=ETA0,
            sensors=SensorSuiteConfig(mode=SensorMode.PERFECT),
            thruster_time_constant_s=spec.lag_s,
            faults=((0, fault),),
            vehicle=vehicle,
        )
    )
    dt = 1.0 / RATE
    d = spec.delay_ticks
    truth = plant.truth()
    states = [PerfectState(0.0, truth.eta, truth.eta_dot)]  # tick 0: disarmed, the plan starts here
    s0 = states[0]
    plan = MissionGuidance(build_plan(MISSION, 0.0, State6.moving(s0.eta, s0.eta_dot), GuidanceConfig()))
    pipeline = make_pipeline(spec, vehicle, plan)
    history = [(truth.eta.copy(), truth.eta_dot.copy())]
    commands, progress = [], []
    plant.set_commands(np.zeros(8))
    for i in range(1, TICKS + 1):
        t = i * dt
        plant.advance_to(t)
        truth = plant.truth()
        history.append((truth.eta.copy(), truth.eta_dot.copy()))
        eta, eta_dot = history[max(0, i - d)]  # the state of d ticks ago, stamped now
        state = PerfectState(t, eta, eta_dot)
        states.append(state)
        out = pipeline.step((state,), t)
        commands.append(out.u.copy())
        progress.append(out.progress)
        plant.set_commands(out.u)
    return states, np.array(commands), progress


class Sensors:
    """Hands the autopilot one recorded PerfectState per tick."""

    def __init__(self) -> None:
        self.next: list = []
        self.now = -math.inf

    def poll(self, now: float = math.nan) -> int:
        return 1

    def take(self) -> list:
        out, self.next = self.next, []
        return out

    def last_arrival(self, kind) -> float:
        return self.now

    @property
    def last_perfect_arrival(self) -> float:
        return self.now

    @property
    def clock_offset_s(self) -> float:
        return 0.0


class Bus:
    weights = np.ones(8)

    def __init__(self) -> None:
        self.sent: list[np.ndarray] = []

    def send(self, u: np.ndarray) -> bool:
        self.sent.append(u.copy())
        return True

    def poll(self, timeout: float = 0.0) -> None:
        pass

    def state(self, k: int) -> EscState:
        return EscState(k, 10 + k, ThrusterHealth.OK, 1.0, math.nan, None, None)


def autopilot_run(controller: ControllerKind, states: list[PerfectState]) -> tuple[np.ndarray, Autopilot]:
    """The autopilot's path: `Autopilot.tick` on the recorded states, armed in AUTO after tick 0."""
    spec = _spec(controller)
    config = AutopilotConfig(
        rate_hz=RATE,
        controller=controller,
        gains=gains_for(spec),
        estimator=EstimatorKind.PERFECT,
        fault_allocation=FaultAllocation.PAPER,  # the campaign's: faults are the controller's
        vehicle=vehicle_for(spec),
        loop=loop_spec(spec),
    )
    sensors, bus = Sensors(), Bus()
    app = Autopilot(config, sensors, bus)
    app.mission_changed(MISSION)
    assert app.set_mode(FlightMode.AUTO) == []
    for i, s in enumerate(states):
        sensors.next = [s]
        sensors.now = s.t
        app.tick(s.t)
        if i == 0:
            assert app.arm(force=True) == [] and app.mode is FlightMode.AUTO
    return np.array(bus.sent[1:]), app


@pytest.mark.parametrize("controller", [ControllerKind.PPATC, ControllerKind.ATC, ControllerKind.PID])
def test_the_campaign_and_the_autopilot_give_bit_identical_commands(controller: ControllerKind) -> None:
    states, campaign_u, progress = campaign_run(controller)
    autopilot_u, app = autopilot_run(controller, states)
    assert campaign_u.shape == autopilot_u.shape == (TICKS, 8)
    new_legs = [i for i, p in enumerate(progress) if p is not None and p.new_leg and i > 0]
    assert new_legs and new_legs[0] < FAULT_S * RATE < TICKS  # a leg change, then the fault, in the run
    assert app.guidance is not None and app.guidance.current.seq != 0
    assert np.abs(campaign_u).max() > 0.05  # the thrusters work (not an all-zero comparison)
    assert np.array_equal(campaign_u, autopilot_u)
