"""`obfn-autopilot`: the vehicle program.

    obfn-autopilot --lockstep --sensors perfect --sensor-port 4560 --can-interface udp_multicast \\
                   --can-port 43210 --mission spiral.waypoints --arm auto --log out/autopilot.bin

Links: the sensor link (udp 127.0.0.1:--sensor-port, from obfn-plant), the thruster bus (python-can,
`thruster_bus.bus`), and MAVLink to ground stations (default udpout 127.0.0.1:14550 and :14540,
`--mavlink URL` adds more, `--no-mavlink` none). Parameters come from `--param-file` (MAVProxy
format) when given: the loop rate, the controller and its gains (`autopilot.params_store`).

Clock: `--lockstep` (default) ticks once per sensor frame, on the plant's simulated time (while no
frame comes, its NodeStatus goes out every 0.5 s of wall time: the plant starts when it hears it);
`--realtime` ticks every 1/rate s of the monotonic clock. `--arm auto|hold` arms in that mode as
soon as the pre-arm checks pass (what a ground station would do with COMPONENT_ARM_DISARM and
DO_SET_MODE); while they fail, every 30 s it says why, one `PreArm: ...` STATUSTEXT per failed
check, as ArduPilot does; `--duration` stops after that much loop time. Between ticks (and frames) the loop waits on
the MAVLink sockets and answers what arrives (`autopilot.loop.SocketWait`). SIGINT and SIGTERM stop
cleanly: the last command sent is zero thrust and the log is flushed.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from autopilot.app import (
    ESTIMATED_STATE_LOOP,
    VEHICLE_LOOP,
    Autopilot,
    AutopilotConfig,
    EstimatorKind,
    FaultAllocation,
)
from autopilot.control import (
    AdaptiveGains,
    ControllerKind,
    FunnelSpec,
    PIDGains,
    PPATCGains,
    RbfSpec,
)
from autopilot.estimation import SensorProcessing
from autopilot.loop import (
    FixedRateLoop,
    LoopTiming,
    SocketWait,
    Stage,
    TickTimer,
    run_lockstep,
)
from autopilot.mavlink.links import DEFAULT_LINKS, LinkSpec
from autopilot.mavlink.server import MavlinkConfig, MavlinkServer
from autopilot.mavlink.vehicle_api import FunnelFailsafeAction
from autopilot.params_store import ParamStore, estimator_params
from autopilot.process import (
    add_process_arguments,
    configure_logging,
    enter_realtime,
    freeze_heap,
    start_process,
)
from autopilot.sensor_link import (
    DEFAULT_SENSOR_PORT,
    ClockMode,
    SensorLinkConfig,
    SensorLinkReceiver,
)
from obfn_protocol import params as P
from obfn_protocol.mission import from_wpl
from obfn_protocol.modes import FlightMode
from obfn_protocol.params import ParamFileError
from thruster_bus.bus import (
    add_bus_arguments,
    config_from_args,
    describe_bus,
    open_bus,
)
from thruster_bus.commander import ThrusterCommander
from thruster_bus.health import ThrusterCurve
from thruster_bus.messages import NODE_STATUS, NodeStatus
from thruster_bus.nodes import PRIORITY_NODE_STATUS

log = logging.getLogger("obfn-autopilot")
# The health detector's thruster: the T200's datasheet figures, its spin-up lag anywhere from 0 (a
# SIL world's instantaneous thrusters, as the paper's τ = B0 u) to the datasheet's 50 ms.
ESC_CURVE = ThrusterCurve(time_constant_min_s=0.0)

IDLE_NODE_STATUS_S = (
    0.5  # lockstep, waiting for frames: NodeStatus on the wall clock (the plant waits for it)
)
CONTROLLERS = {k.value: k for k in ControllerKind}
CTL_TYPE_KINDS = tuple(ControllerKind(v) for v in P.CONTROLLER_KINDS)  # CTL_TYPE value = index


class SimClock:
    """The loop's notion of now: simulated time in lockstep, set by each frame."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def gains_from_params(store: ParamStore, kind: ControllerKind, funnel: FunnelSpec):
    """The controller gains the parameter store holds (PPA_*), with the funnel given."""
    if kind is ControllerKind.PID:
        return PIDGains()
    adaptive = AdaptiveGains(
        lam=store.get(P.PPA_LAMBDA),
        k2=store.get(P.PPA_K2),
        sigma=store.get(P.PPA_SIGMA),
        tau_w=store.get(P.PPA_TAU_W),
        tau_mu=store.get(P.PPA_TAU_MU),
        beta=store.get(P.PPA_BETA),
        gamma=store.get(P.PPA_GAMMA),
        rbf=RbfSpec(width=store.get(P.PPA_RBF_B)),
    )
    return PPATCGains(adaptive=adaptive, funnel=funnel)


def funnel_from_params(store: ParamStore) -> FunnelSpec:
    """The requested funnel: PPA_RHO_INF, PPA_RHO_K, PPA_DELTA (δ at least 1e-3, Remark 3) for
    every DOF, ρ0_min at least 3 ρ∞ (eq. 5 must decrease from the smallest ρ0)."""
    rho_inf = store.get(P.PPA_RHO_INF)
    return FunnelSpec(
        rho_inf=rho_inf,
        k=store.get(P.PPA_RHO_K),
        delta=max(store.get(P.PPA_DELTA), 1e-3),
        rho0_min=max(FunnelSpec().rho0_min[0], 3.0 * rho_inf),
    )


def write_timing(path: Path, s: LoopTiming) -> None:
    """The loop's figures as JSON (seconds): per stage, core, whole tick, jitter, overruns."""
    pct = lambda p: {"p50": p.p50_s, "p99": p.p99_s, "max": p.max_s}
    doc = {
        "rate_hz": s.rate_hz,
        "ticks": s.ticks,
        "window": s.window,
        "overruns": s.overruns,
        "missed": s.missed,
        "stages": {st.name.lower(): pct(s.stage(st)) for st in Stage},
        "core": pct(s.core),
        "compute": pct(s.compute),
        "jitter": pct(s.jitter),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1) + "\n")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="obfn-autopilot", description="The OBFN autopilot.")
    timing = p.add_mutually_exclusive_group()
    timing.add_argument("--lockstep", action="store_true", help="tick on the plant's sensor frames (default)")
    timing.add_argument("--realtime", action="store_true", help="tick on the monotonic clock")
    p.add_argument("--rate", type=float, default=None, help="loop rate, Hz (default: LOOP_RATE_HZ, 400)")
    p.add_argument(
        "--sensors",
        choices=("perfect", "default"),
        default="default",
        help="perfect: the plant's exact state; default: the navigation filter",
    )
    p.add_argument("--sensor-port", type=int, default=DEFAULT_SENSOR_PORT)
    p.add_argument(
        "--surface-calibration",
        type=float,
        default=1.0,
        metavar="S",
        help="take the mean pressure of the first S seconds as the surface (0: standard atmosphere)",
    )
    p.add_argument("--controller", choices=sorted(CONTROLLERS), default=None, help="default: CTL_TYPE")
    p.add_argument("--fault-allocation", choices=[f.value for f in FaultAllocation], default="reallocate")
    p.add_argument("--mission", type=Path, default=None, help="QGC WPL 110 mission to load at start")
    p.add_argument("--arm", choices=("auto", "hold"), default=None, help="arm in this mode once ready")
    p.add_argument("--duration", type=float, default=math.inf, help="stop after this much loop time, s")
    p.add_argument(
        "--log", type=Path, default=None, help="tick log (read with obfn_protocol.record_log.read_record_log)"
    )
    p.add_argument(
        "--timing-json", type=Path, default=None, help="write the loop's timing figures here at exit"
    )
    p.add_argument("--mavlink", action="append", default=[], metavar="URL", help="another MAVLink link")
    p.add_argument("--no-mavlink", action="store_true", help="no MAVLink links at all")
    p.add_argument("--no-default-links", action="store_true", help="only the --mavlink links")
    p.add_argument("--param-file", type=Path, default=None)
    p.add_argument("--mission-file", type=Path, default=None, help="where uploaded missions are kept")
    add_process_arguments(p)
    add_bus_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(args)
    params = ParamStore()
    try:
        if args.param_file is not None and args.param_file.exists():
            for warning in params.load_file(args.param_file):
                log.warning("%s", warning)
        rate = float(args.rate) if args.rate is not None else float(params.get(P.LOOP_RATE_HZ))
        kind = CONTROLLERS[args.controller] if args.controller else CTL_TYPE_KINDS[params.get(P.CTL_TYPE)]
        estimator = EstimatorKind.PERFECT if args.sensors == "perfect" else EstimatorKind.NAV_FILTER
        funnel = funnel_from_params(params)  # every sensor mode; the loop widens it to the navigation's σ
        loop = replace(
            VEHICLE_LOOP if estimator is EstimatorKind.PERFECT else ESTIMATED_STATE_LOOP,
            command_delay_ticks=params.get(P.PPA_CMD_DELAY),
        )
        config = AutopilotConfig(
            rate_hz=rate,
            controller=kind,
            gains=gains_from_params(params, kind, funnel),
            estimator=estimator,
            estimator_params=estimator_params(params),
            fault_allocation=FaultAllocation(args.fault_allocation),
            fs_funnel=FunnelFailsafeAction(params.get(P.FS_FUNNEL)),
            funnel_nsigma=params.get(P.PPA_RHO_NSIG),
            funnel_widen=bool(params.get(P.PPA_RHO_NAV)),
            loop=loop,
            sensor_processing=SensorProcessing(surface_calibration_s=args.surface_calibration),
        )
        mission = (
            from_wpl(args.mission.read_text(encoding="ascii"), str(args.mission)) if args.mission else None
        )
        links = () if args.no_mavlink else (() if args.no_default_links else DEFAULT_LINKS)
        links += tuple(LinkSpec.parse(u) for u in args.mavlink)
        bus_config = config_from_args(args)
        link_config = SensorLinkConfig(port=args.sensor_port)
        if not args.duration > 0:
            raise ValueError(f"--duration must be positive, got {args.duration}")
    except (ValueError, ParamFileError, OSError) as exc:
        print(f"obfn-autopilot: {exc}")
        return 2
    lockstep = not args.realtime
    stop = start_process()

    sim = SimClock()
    t_start = time.monotonic()
    clock = sim if lockstep else (lambda: time.monotonic() - t_start)
    try:
        receiver = SensorLinkReceiver(
            link_config, ClockMode.LOCKSTEP if lockstep else ClockMode.REALTIME, clock
        )
    except OSError as exc:
        print(
            f"obfn-autopilot: cannot open the sensor link on udp {link_config.host}:{link_config.port}: {exc}"
        )
        return 1
    try:
        commander = ThrusterCommander(open_bus(bus_config), clock=clock, curve=ESC_CURVE)
    except OSError as exc:
        receiver.close()
        print(f"obfn-autopilot: cannot open the thruster bus: {exc}")
        return 1
    timer = TickTimer(rate)
    app = Autopilot(config, receiver, commander, timer, args.log)
    app.params = params  # FS_FUNNEL, PPA_RHO_NSIG, PPA_RHO_NAV live (the server holds the same store)
    server = None
    if links:
        server = MavlinkServer(
            app,
            MavlinkConfig(links=links, param_file=args.param_file, mission_file=args.mission_file),
            params,
        )
        app.telemetry = server
        if server.mission:
            app.mission_changed(server.mission)
    if mission is not None:
        app.mission_changed(mission)
    if args.arm is not None:
        app.autostart = FlightMode.AUTO if args.arm == "auto" else FlightMode.HOLD
    print(
        f"obfn-autopilot: {'lockstep' if lockstep else 'real time'} at {rate:g} Hz, {kind.value}, sensors "
        f"{args.sensors}; sensor link udp {receiver.address[0]}:{receiver.address[1]}, CAN "
        f"{describe_bus(bus_config)}; MAVLink {', '.join(s.url for s in links) or 'off'}",
        flush=True,
    )

    duration = args.duration
    freeze_heap()
    try:
        if lockstep:
            last = -math.inf
            announced = -math.inf

            def wait_frame(timeout: float) -> float | None:
                nonlocal last, announced
                t = receiver.wait_frame(timeout)
                if t is None or t <= last:  # nothing, or a repeated frame: keep the links alive
                    if t is not None:
                        receiver.take()
                    wall = time.monotonic()
                    if wall - announced >= IDLE_NODE_STATUS_S:  # the plant starts when it hears us
                        announced = wall
                        commander.transport.broadcast(
                            NODE_STATUS,
                            NodeStatus(uptime_sec=int(sim.now)).encode(),
                            commander.node_id,
                            PRIORITY_NODE_STATUS,
                        )
                    commander.poll(defer_telemetry=True)  # ESC telemetry waits for the tick it belongs to
                    if server is not None:
                        server.poll(sim.now)
                    return None
                last = t
                sim.now = t
                return t

            between = SocketWait(server, frame_fd=receiver.fileno()) if server is not None else None
            run_lockstep(
                wait_frame, app.tick, lambda: stop.is_set() or sim.now >= duration, timer, between=between
            )
        else:  # between ticks: MAVLink answered as it arrives (a mission item per round trip, not per tick)
            print(f"obfn-autopilot: loop under {enter_realtime(args, log)}", flush=True)
            FixedRateLoop(
                rate, timer, clock=clock, between=SocketWait(server) if server is not None else None
            ).run(app.tick, lambda: stop.is_set() or app.now >= duration)
    finally:
        commander.send(np.zeros(8))
        app.close()
        if server is not None:
            server.close()
        commander.close()
        receiver.close()
    s = timer.summary()
    if args.timing_json is not None:
        write_timing(args.timing_json, s)
    stages = ", ".join(f"{st.name.lower()} {s.stage(st).p50_s * 1e6:.0f}" for st in Stage)
    print(
        f"obfn-autopilot: stopped at t = {app.now:.3f} s after {s.ticks} ticks; tick p50 "
        f"{s.compute.p50_s * 1e6:.0f} µs ({stages} µs), core p99 {s.core.p99_s * 1e6:.0f} µs; "
        f"jitter p99 {s.jitter.p99_s * 1e6:.0f} µs; overruns {s.overruns}",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
