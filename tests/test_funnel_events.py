"""The autopilot's funnel events (issue 16): a re-arm is counted, timed and announced (rate-limited),
new legs re-engage only the DOFs outside the funnel, FS_FUNNEL warns, holds or surfaces, and the
funnel is sized from (or refused by) the navigation filter's σ. Fast: the loop is ticked with stand-in
sensors, bus and estimator, no processes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.app import (
    REARM_TEXT_PERIOD_S,
    Autopilot,
    AutopilotConfig,
    EstimatorKind,
    flight_funnel,
    funnel_refusal,
)
from autopilot.control import FunnelSpec, PPATCGains
from autopilot.estimation import NavEstimate
from autopilot.estimation.health import NavHealth
from autopilot.events import Event, EventCode, Severity
from autopilot.guidance.mission import hold_reference
from autopilot.mavlink.telemetry import Encoder, GeoOrigin
from autopilot.mavlink.vehicle_api import Failsafe, FunnelFailsafeAction
from autopilot.params_store import ParamStore
from ground_tools.missions import paper_spiral, spiral_items
from ground_tools.watch import funnel_rearms
from obfn_protocol import params as P
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.modes import FlightMode
from thruster_bus.commander import EscState
from thruster_bus.health import ThrusterHealth

RATE = 100.0


class Sensors:
    def __init__(self) -> None:
        self.now = 0.0

    def poll(self, now: float = math.nan) -> int:
        return 0

    def take(self) -> list:
        return []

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

    def send(self, u: np.ndarray) -> bool:
        return True

    def poll(self, timeout: float = 0.0) -> None:
        pass

    def state(self, k: int) -> EscState:
        return EscState(k, 10 + k, ThrusterHealth.OK, 1.0, math.nan, None, None)


class Estimator:
    """Reports `eta` at rest (zero velocity) with the covariance `cov`."""

    aligns = False  # fed and read only (the Estimator interface), never aligned
    initialized = True

    def predict(self, t: float, tau: np.ndarray) -> None:
        pass  # holds `eta` whatever the time

    def __init__(self, sigma: float = 0.0) -> None:
        self.eta = np.zeros(6)
        self.t = 0.0
        self.cov = np.eye(12) * sigma**2

    def preprocess(self, records: list) -> list:
        return records

    def set_attitude(self, phi: float, theta: float) -> None:
        pass

    def feed(self, r) -> None:
        pass

    def estimate(self) -> NavEstimate:
        return NavEstimate(self.t, self.eta.copy(), np.zeros(6), self.cov, True)

    def health(self) -> NavHealth:
        return NavHealth(self.t, True, True, True, 0.0, 0.0, 0.0, (), ())


class Announcements:
    def __init__(self) -> None:
        self.texts: list[tuple[int, str]] = []
        self.wire_events: list[tuple[EventCode, int, tuple]] = []

    def poll(self, now: float) -> int:
        return 0

    def announce(self, severity: int, text: str) -> None:
        self.texts.append((severity, text))

    def report_event(self, code: EventCode, severity: int, data: tuple, t_s: float) -> None:
        self.wire_events.append((code, severity, data))

    def item_reached(self, seq: int) -> None:
        pass

    def containing(self, word: str) -> list[tuple[int, str]]:
        return [t for t in self.texts if word in t[1]]


FAILSAFE_CODES = frozenset({EventCode.FUNNEL_LOST, EventCode.FAILSAFE_RAISED, EventCode.FAILSAFE_CLEARED})
FUNNEL_SIZE_CODES = frozenset({EventCode.FUNNEL_WIDENED, EventCode.FUNNEL_DECLARED})


def codes(app: Autopilot, which: frozenset[EventCode]) -> list[Event]:
    """The typed events of kinds `which` the app reported (autopilot.events), oldest first."""
    return [e for e in app.typed_events if e.code in which]


def vehicle(
    fs: FunnelFailsafeAction = FunnelFailsafeAction.WARN,
    funnel: FunnelSpec = FunnelSpec(),
    sigma: float = 0.0,
    widen: bool = True,
) -> tuple[Autopilot, Estimator, Announcements]:
    estimator = EstimatorKind.PERFECT if sigma == 0.0 else EstimatorKind.NAV_FILTER
    config = AutopilotConfig(
        rate_hz=RATE, gains=PPATCGains(funnel=funnel), estimator=estimator, fs_funnel=fs, funnel_widen=widen
    )
    app = Autopilot(config, Sensors(), Bus())
    est = Estimator(sigma)
    app.estimator = est  # type: ignore[assignment]
    app.telemetry = tel = Announcements()
    return app, est, tel


def run(app: Autopilot, est: Estimator, t0: float, t1: float) -> None:
    for k in range(round((t1 - t0) * RATE)):
        t = t0 + k / RATE
        est.t = app.sensors.now = t  # type: ignore[attr-defined]
        app.tick(t)


def armed_in_hold(app: Autopilot, est: Estimator) -> None:
    run(app, est, 0.0, 0.05)  # an estimate first: HOLD holds where the vehicle is
    assert app.arm(force=True) == []
    run(app, est, 0.05, 1.0)
    assert app.snapshot().funnel_rearms.sum() == 0


def test_a_rearm_is_announced_at_warning_counted_per_dof_and_rate_limited() -> None:
    app, est, tel = vehicle()
    armed_in_hold(app, est)
    est.eta[0] = 0.3  # surge far outside the funnel: the sample leaves it, the DOF is re-armed
    run(app, est, 1.0, 1.2)
    texts = tel.containing("Funnel:")
    assert texts == [
        (
            mavlink.MAV_SEVERITY_WARNING,
            "Funnel: surge left the funnel at t=1.00 s, re-armed (1 since engagement)",
        )
    ]
    est.eta[4] = 0.4  # pitch too, within the second: counted, held back
    run(app, est, 1.2, 1.5)
    assert len(tel.containing("Funnel:")) == 1
    snap = app.snapshot()
    assert snap.funnel_rearms.tolist() == [1, 0, 0, 0, 1, 0]
    run(app, est, 1.5, 1.0 + REARM_TEXT_PERIOD_S + 0.2)  # the held one is summarised once the second is over
    last = tel.containing("Funnel:")[-1]
    assert last[0] == mavlink.MAV_SEVERITY_WARNING
    assert last[1] == "Funnel: 1 more re-arms (pitch), the last at t=1.20 s (2 since engagement)"
    assert app.mode is FlightMode.HOLD and not app.failsafe  # FS_FUNNEL = 0: warn and fly on


def test_held_rearms_are_counted_in_the_next_message() -> None:
    app, est, tel = vehicle()
    armed_in_hold(app, est)
    for t, new in ((2.0, [1, 0, 0, 0, 0, 0]), (2.5, [0, 1, 1, 0, 0, 0]), (3.1, [0, 0, 0, 0, 0, 1])):
        app.pipeline.count_rearms(t, np.array(new), EventCode.FUNNEL_EDGE_REARM)
        app.report(app.pipeline.take_events())
    texts = [t for _, t in tel.containing("Funnel:")]
    assert texts == [
        "Funnel: surge left the funnel at t=2.00 s, re-armed (1 since engagement)",
        "Funnel: yaw left the funnel at t=3.10 s, re-armed (4 since engagement; 2 more since the last "
        "message (sway, heave))",
    ]


def test_the_funnel_stream_and_the_log_carry_the_cumulative_count(tmp_path) -> None:
    app, est, _ = vehicle()
    armed_in_hold(app, est)
    est.eta[0] = 0.3
    run(app, est, 1.0, 1.1)
    snap = app.snapshot()
    enc = Encoder(GeoOrigin(), lambda: 0, lambda: 0)
    (msg,) = enc.funnel(snap)
    assert msg.get_type() == "FUNNEL" and sum(msg.rearms) == 1
    rearms, rho = funnel_rearms(msg)
    assert rearms.tolist() == [1, 0, 0, 0, 0, 0]
    assert rho == pytest.approx([0.0035] * 6)
    codec = mavlink.MAVLink(None, 1, 1)  # what a ground station decodes: the same counts
    heard = codec.decode(bytearray(msg.pack(codec)))
    assert heard.get_type() == "FUNNEL" and funnel_rearms(heard)[0].tolist() == [1, 0, 0, 0, 0, 0]


@pytest.mark.parametrize(
    ("fs", "mode", "word"),
    [
        (FunnelFailsafeAction.HOLD, FlightMode.HOLD, "holding position"),
        (FunnelFailsafeAction.SURFACE, FlightMode.SURFACE, "surfacing"),
    ],
)
def test_fs_funnel_holds_or_surfaces_once_at_critical(fs, mode, word) -> None:
    app, est, tel = vehicle(fs)
    app.mission_changed(spiral_items(paper_spiral(60.0)))
    app.mode = FlightMode.AUTO
    run(app, est, 0.0, 0.05)
    assert app.arm(force=True) == [] and app.mode is FlightMode.AUTO
    run(app, est, 0.05, 1.0)
    assert not codes(app, FAILSAFE_CODES)
    est.eta[1] = 0.5  # sway knocked far out
    run(app, est, 1.0, 1.5)
    (lost,) = codes(app, FAILSAFE_CODES)
    assert (lost.code, lost.severity, lost.data, lost.t) == (
        EventCode.FUNNEL_LOST,
        Severity.CRITICAL,
        (fs,),
        1.0,
    )
    assert tel.containing("Failsafe")[-1] == (mavlink.MAV_SEVERITY_CRITICAL, lost.text)  # what is announced
    assert tel.wire_events[-1] == (EventCode.FUNNEL_LOST, Severity.CRITICAL, (fs,))  # and its EVENT
    assert lost.text.endswith(word)
    assert app.mode is mode and app.failsafe & Failsafe.FUNNEL
    if mode is FlightMode.HOLD:  # at the pose it was at when it happened, levelled
        assert app.pipeline.ref.eta_d.tolist() == pytest.approx(hold_reference(est.eta).eta_d.tolist())
    est.eta[2] = 1.0  # another loss: announced, no second failsafe
    run(app, est, 1.5, 2.0)
    assert codes(app, FAILSAFE_CODES) == [lost]
    assert (
        app.set_mode(FlightMode.HOLD) == [] and not app.failsafe & Failsafe.FUNNEL
    )  # the operator clears it
    cleared = codes(app, FAILSAFE_CODES)[-1]
    assert (cleared.code, cleared.severity, cleared.data) == (
        EventCode.FAILSAFE_CLEARED,
        Severity.CRITICAL,
        (Failsafe.FUNNEL,),
    )


def test_fs_funnel_is_a_validated_parameter_read_live() -> None:
    store = ParamStore()
    assert store.get(P.FS_FUNNEL) == 0
    assert not store.set("FS_FUNNEL", 3).ok and not store.set("FS_FUNNEL", 1.5).ok
    app, est, _tel = vehicle()
    app.params = store
    assert store.set("FS_FUNNEL", 2).ok
    armed_in_hold(app, est)
    est.eta[0] = 0.3
    run(app, est, 1.0, 1.1)
    assert app.mode is FlightMode.SURFACE


def test_a_new_leg_rearms_only_the_dofs_outside_the_funnel_and_is_no_failsafe() -> None:
    app, est, tel = vehicle(FunnelFailsafeAction.SURFACE)
    armed_in_hold(app, est)
    f = app.controller.funnel
    rho0 = f.rho0
    ref = hold_reference(np.array([0.0, 0.3, 0.0, 0.0, 0.0, 0.0]))  # the new leg's reference: sway jumps
    app.pipeline.new_leg(1.0, type("S", (), {"eta": est.eta})(), ref, f)
    (ev,) = app.pipeline.take_events()
    assert ev.code is EventCode.FUNNEL_LEG_REARM
    app.report([ev])
    assert f.events.tolist() == [0, 1, 0, 0, 0, 0]
    assert f.rho0[1] == pytest.approx(0.3 / f.spec.z_engage) and np.delete(f.rho0, 1) == pytest.approx(
        np.delete(rho0, 1)
    )
    assert app.snapshot().funnel_rearms.tolist() == [0, 1, 0, 0, 0, 0]
    assert tel.containing("Funnel:")[-1][1].startswith(
        "Funnel: sway outside the funnel at a new leg at t=1.00 s"
    )
    assert not app.failsafe and app.mode is FlightMode.HOLD
    app.pipeline.new_leg(
        1.01, type("S", (), {"eta": est.eta})(), hold_reference(est.eta), f
    )  # continuous: nothing
    assert app.pipeline.take_events() == ()
    assert f.events.tolist() == [0, 1, 0, 0, 0, 0]


def test_the_paper_spiral_joins_its_legs_without_a_rearm() -> None:
    app, est, tel = vehicle(FunnelFailsafeAction.SURFACE)
    app.mission_changed(spiral_items(paper_spiral(30.0)))
    app.mode = FlightMode.AUTO
    run(app, est, 0.0, 0.05)
    assert app.arm(force=True) == []
    legs = set()
    for k in range(round(40.0 * RATE)):  # the stand-in vehicle is exactly on its reference
        t = 0.05 + k / RATE
        est.t = app.sensors.now = t
        app.tick(t)
        ref = app.pipeline.ref
        est.eta[:] = ref.eta_d + ref.eta_d_dot / RATE  # where the next tick's reference is
        legs.add(app.guidance.current.seq)
    assert len(legs) >= 2  # waypoint, then LOITER_TURNS
    assert not tel.containing("Funnel:"), tel.texts
    assert app.snapshot().funnel_rearms.sum() == 0


def test_flight_funnel_widens_to_n_sigma_per_dof() -> None:
    req = FunnelSpec()  # ρ∞ 3.5 mm, δ 0.1
    sigma = np.array([0.024, 0.024, 0.004, 0.002, 0.002, 0.01])
    spec = flight_funnel(req, sigma, 3.0)
    assert spec.rho_inf == pytest.approx([0.072, 0.072, 0.012, 0.006, 0.006, 0.03])
    assert spec.delta == pytest.approx([1.0] * 6)  # the narrow side is n_σ σ too
    assert all(r0 > r for r0, r in zip(spec.rho0_min, spec.rho_inf))
    assert flight_funnel(req, np.zeros(6), 3.0) is req  # perfect state: as requested
    loose = FunnelSpec(rho_inf=0.1, delta=1.0, rho0_min=0.3)
    assert flight_funnel(loose, sigma, 3.0) is loose


def test_a_funnel_tighter_than_the_navigation_is_refused_with_the_figure() -> None:
    sigma = np.array([0.024, 0.024, 0.004, 0.002, 0.002, 0.01])
    assert funnel_refusal(0.0035, sigma, 3.0) == (
        "PPA_RHO_INF 0.0035 m tighter than 3 sigma = 0.072 m of the "
        "navigation in x (and in y, z, roll, pitch, yaw)"
    )
    assert funnel_refusal(0.1, sigma, 3.0) == ""
    app, est, _tel = vehicle(sigma=0.024, widen=False)
    run(app, est, 0.0, 0.2)  # the filter's σ sampled
    assert app.funnel_failures() == [funnel_refusal(0.0035, np.full(6, 0.024), 3.0)]
    assert app.check_param("PPA_RHO_INF", 0.001).startswith(
        "PPA_RHO_INF = 0.001: PPA_RHO_INF 0.001 m tighter"
    )
    assert app.check_param("PPA_RHO_INF", 0.08) == ""
    assert app.check_param("PPA_RHO_NSIG", 0.1) == ""  # 0.1 σ = 2.4 mm: 3.5 mm is wide enough
    assert app.check_param("FS_FUNNEL", 1) == ""
    assert app.funnel_failures()[0] in app.arm()  # PreArm (the stand-in ESCs are silent too)
    app.mission_changed(spiral_items(paper_spiral(30.0)))
    assert app.arm(force=True) == []
    assert app.set_mode(FlightMode.AUTO) == app.funnel_failures()  # engaging AUTO refused, with the figure
    assert app.start_mission() == app.funnel_failures()
    assert app.set_mode(FlightMode.SURFACE) == [] and app.mode is FlightMode.SURFACE  # never a safe mode
    wide, est2, _ = vehicle(sigma=0.024)  # PPA_RHO_NAV = 1: widened, announced, never refused
    run(wide, est2, 0.0, 0.2)
    assert wide.funnel_failures() == [] and wide.check_param("PPA_RHO_INF", 0.001) == ""
    assert wide.arm(force=True) == []
    run(wide, est2, 0.2, 0.3)
    assert wide.controller.funnel.spec.rho_inf == pytest.approx([0.072] * 6)
    assert wide.snapshot().funnel_rho_inf == pytest.approx([0.072] * 6)
    (widened,) = codes(wide, FUNNEL_SIZE_CODES)
    assert widened.code is EventCode.FUNNEL_WIDENED and widened.data[0] is False  # provisional
    assert widened.data[1] == pytest.approx([0.072] * 6)
    est2.cov = np.eye(12) * 0.02**2  # the filter settles at a smaller σ: the funnel is declared on it
    run(wide, est2, 0.3, 6.0)
    assert wide.navigation_settled() and not wide.pipeline.funnel_provisional
    assert wide.controller.funnel.spec.rho_inf == pytest.approx([0.06] * 6)
    declared = codes(wide, FUNNEL_SIZE_CODES)[-1]
    assert declared.code is EventCode.FUNNEL_DECLARED and declared.data[0] == pytest.approx([0.06] * 6)
    assert wide.snapshot().funnel_rearms.sum() == 0


def test_a_param_set_the_navigation_cannot_fly_is_refused_over_mavlink() -> None:
    from autopilot.mavlink.params import ParamService

    store = ParamStore()
    sent, texts = [], []
    service = ParamService(
        store,
        lambda e, m: None,
        sent.append,
        lambda s, t: texts.append(t),
        lambda r: None,
        lambda name, value: "too tight" if name == "PPA_RHO_INF" and value < 0.01 else "",
    )
    service.set(mavlink.MAVLink_param_set_message(1, 1, b"PPA_RHO_INF", 0.001, mavlink.MAV_PARAM_TYPE_REAL32))
    assert store.get(P.PPA_RHO_INF) == pytest.approx(0.0035) and texts == ["Refused too tight"]
    assert sent[-1].param_value == pytest.approx(0.0035)  # the old value echoed
    service.set(mavlink.MAVLink_param_set_message(1, 1, b"PPA_RHO_INF", 0.02, mavlink.MAV_PARAM_TYPE_REAL32))
    assert store.get(P.PPA_RHO_INF) == pytest.approx(0.02)
