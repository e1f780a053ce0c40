"""obfn-sil up: the plant and the autopilot as two processes, on links of their own.

The thruster bus is python-can's udp_multicast on a port nobody else uses (a private bus), unless
flags or python-can's own configuration (CAN_INTERFACE / CAN_CHANNEL / CAN_CONFIG, can.rc,
~/.canrc) name one; the sensor link and the ground-truth output get free UDP ports too. `up` waits
for the autopilot's first HEARTBEAT, prints the links a ground station connects to, and then
waits: Ctrl-C or SIGTERM stops both processes cleanly (SIGTERM to each, a kill after 5 s).

`--count N` starts N vehicles, as ArduPilot's SITL does with `--count N --auto-sysid`: a plant
and an autopilot each, each on a thruster bus of its own (its own udp_multicast port; hop_limit 0),
system ids 1..N (MAV_SYSID from a boot parameter file), and each vehicle's MAVLink on ports offset
by 10 per instance (instance i = sysid − 1: udpout 127.0.0.1:14550 + 10 i), while every vehicle
also sends to the default ground-station port 127.0.0.1:14550 and the API port :14540, so
QGroundControl, MAVProxy (`vehicle N`) and MAVSDK see the whole fleet with no configuration.
Logs go to LOG_DIR/vehicleN/ with --log-dir.

example:
  obfn-sil up --lockstep --speedup 1 --sensors perfect --mission spiral.waypoints --arm auto
  obfn-sil up --realtime --scenario scenarios/default_usbl_outage.toml
  obfn-sil up --count 4 --lockstep --speedup 1
"""

from __future__ import annotations

import argparse
import math
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can
import can.util

from ground_tools.params_client import to_text
from obfn_protocol.dialect import obfn as mavlink
from thruster_bus.bus import MULTICAST_GROUP, BusKind, free_udp_port

HEARTBEAT_TIMEOUT_S = 30.0
STOP_GRACE_S = 5.0
GCS_LINKS = (
    "127.0.0.1:14550 (ground station, udpout from the vehicle)",
    "127.0.0.1:14540 (API, MAVSDK's default)",
)
GCS_PORT = 14550
INSTANCE_PORT_OFFSET = 10  # ArduPilot's SITL: every port of instance i is the base + 10 i
MAX_COUNT = 250  # system ids 1..250 (MAV_SYSID's range)


def instance_port(system: int, base: int = GCS_PORT) -> int:
    """The vehicle's own ground-station port (udpout from it): base + 10 (sysid − 1)."""
    return base + INSTANCE_PORT_OFFSET * (system - 1)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scenario", type=Path, default=None, help="scenario TOML (default: the built-in one)"
    )
    timing = parser.add_mutually_exclusive_group()
    timing.add_argument("--lockstep", action="store_true", help="plant and autopilot step together (default)")
    timing.add_argument("--realtime", action="store_true", help="each on its own clock")
    parser.add_argument(
        "--speedup",
        type=float,
        default=1.0,
        help="lockstep: simulated seconds per wall second (0: as fast as possible)",
    )
    parser.add_argument("--sensors", choices=("perfect", "default"), default="default")
    parser.add_argument("--rate", type=float, default=400.0, help="loop rate, Hz")
    parser.add_argument("--mission", type=Path, default=None, help="QGC WPL 110 mission for the autopilot")
    parser.add_argument(
        "--arm", choices=("auto", "hold"), default=None, help="arm once the pre-arm checks pass"
    )
    parser.add_argument("--mavlink", action="append", default=[], metavar="URL", help="another MAVLink link")
    parser.add_argument(
        "--no-default-links",
        action="store_true",
        help="not the default 127.0.0.1:14550 and :14540, only the --mavlink links",
    )
    parser.add_argument(
        "--log-dir", type=Path, default=None, help="autopilot tick log and plant truth record here"
    )
    parser.add_argument("--heartbeat-timeout", type=float, default=HEARTBEAT_TIMEOUT_S)
    parser.add_argument(
        "--count", type=int, default=1, help="vehicles (system ids 1..N, ports offset by 10 per instance)"
    )
    parser.add_argument(
        "--base-port",
        type=int,
        default=GCS_PORT,
        help=f"--count: vehicle N's own link is udpout to this + 10 (N − 1) (default {GCS_PORT})",
    )
    group = parser.add_argument_group("thruster bus (default: a private udp_multicast port)")
    group.add_argument("--can-interface", choices=[k.value for k in BusKind], default=None)
    group.add_argument("--can-channel", default=None)
    group.add_argument("--can-port", type=int, default=None)


def _python_can_configured() -> bool:
    """python-can's own configuration names an interface (can.rc, CAN_* variables, ~/.canrc)."""
    return any(
        source.get("interface") or source.get("bustype")
        for source in (can.rc, can.util.load_environment_config(), can.util.load_file_config())
    )


def _multicast_args(port: int) -> tuple[list[str], str]:
    """The CAN flags of a udp_multicast bus on port, and its description."""
    return [
        "--can-interface",
        "udp_multicast",
        "--can-port",
        str(port),
    ], f"udp_multicast {MULTICAST_GROUP}:{port}"


def _bus_args(args: argparse.Namespace, instance: int = 0) -> tuple[list[str], str]:
    """The CAN flags both children of one vehicle get, and how to describe the bus. Vehicles of a
    fleet never share a bus: a named udp_multicast port is offset by 10 per instance, and any other
    named bus is refused for more than one vehicle."""
    named = args.can_interface or args.can_channel or args.can_port or _python_can_configured()
    if named and args.count > 1:
        if (
            args.can_interface not in (None, "udp_multicast")
            or args.can_channel is not None
            or (args.can_port is None)
        ):
            raise ValueError(
                "with --count > 1 name no bus, or a udp_multicast --can-port (offset per vehicle)"
            )
        return _multicast_args(args.can_port + INSTANCE_PORT_OFFSET * instance)
    if named:
        flags = []
        for flag, value in (
            ("--can-interface", args.can_interface),
            ("--can-channel", args.can_channel),
            ("--can-port", args.can_port),
        ):
            if value is not None:
                flags += [flag, str(value)]
        return flags, "as configured (" + (" ".join(flags) or "python-can environment") + ")"
    return _multicast_args(free_udp_port())


def _wait_heartbeat(
    sock: socket.socket,
    timeout: float,
    children: list[subprocess.Popen],
    stop: threading.Event,
    systems: frozenset[int] | None = None,
) -> bool:
    """A vehicle HEARTBEAT on the watch socket (from every one of `systems`, if given)."""
    deadline = time.monotonic() + timeout
    waiting = set(systems or ())
    while not stop.is_set() and time.monotonic() < deadline:
        if any(c.poll() is not None for c in children):
            return False
        ready, _, _ = select.select([sock], [], [], 0.1)
        if not ready:
            continue
        data = sock.recv(65535)
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        try:
            msgs = parser.parse_buffer(data) or []
        except mavlink.MAVError:
            continue
        beats = [m for m in msgs if isinstance(m, mavlink.MAVLink_heartbeat_message)]
        if beats and systems is None:
            return True
        waiting -= {m.get_srcSystem() for m in beats}
        if systems is not None and not waiting:
            return True
    return False


def _stop(children: list[subprocess.Popen]) -> None:
    for c in children:
        if c.poll() is None:
            c.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + STOP_GRACE_S
    for c in children:
        try:
            c.wait(timeout=max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            c.kill()
            c.wait()


def main(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.rate) and args.rate > 0) or not (
        math.isfinite(args.speedup) and args.speedup >= 0
    ):
        print("obfn-sil up: --rate must be positive and --speedup non-negative")
        return 2
    if not 1 <= args.count <= MAX_COUNT:
        print(f"obfn-sil up: --count must be 1..{MAX_COUNT}")
        return 2
    try:
        buses = [_bus_args(args, i) for i in range(args.count)]
    except ValueError as exc:
        print(f"obfn-sil up: {exc}")
        return 2
    watch = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    watch.bind(("127.0.0.1", 0))
    watch_url = f"udpout:127.0.0.1:{watch.getsockname()[1]}"
    if args.count == 1:
        vehicles = [_vehicle(args, buses[0], watch_url, None)]
    else:
        param_dir = args.log_dir if args.log_dir is not None else Path(tempfile.mkdtemp(prefix="obfn-fleet-"))
        vehicles = [_vehicle(args, buses[k - 1], watch_url, k, param_dir) for k in range(1, args.count + 1)]
    return _run(args, vehicles, watch)


def _vehicle(
    args: argparse.Namespace,
    bus: tuple[list[str], str],
    watch_url: str,
    system: int | None,
    param_dir: Path | None = None,
) -> tuple[list[str], list[str], str]:
    """(autopilot argv, plant argv, description) of one vehicle; system None: the single vehicle
    of a plain `up` (its parameters and log paths as before)."""
    can_flags, can_text = bus
    sensor_port, truth_port = free_udp_port(), free_udp_port()
    timing = ["--realtime"] if args.realtime else ["--lockstep"]
    common = [
        *timing,
        "--rate",
        str(args.rate),
        "--sensors",
        args.sensors,
        "--sensor-port",
        str(sensor_port),
        *can_flags,
    ]
    autopilot = [sys.executable, "-m", "autopilot.cli", *common, "--mavlink", watch_url]
    if args.no_default_links:
        autopilot.append("--no-default-links")
    for url in args.mavlink:
        autopilot += ["--mavlink", url]
    if args.mission is not None:
        autopilot += ["--mission", str(args.mission)]
    if args.arm is not None:
        autopilot += ["--arm", args.arm]
    plant = [sys.executable, "-m", "sil_plant.cli", *common, "--truth-port", str(truth_port)]
    if args.scenario is not None:
        plant += ["--scenario", str(args.scenario)]
    if not args.realtime:
        plant += ["--speedup", str(args.speedup)]
    log_dir = args.log_dir
    text = f"thruster bus {can_text}; sensor link udp 127.0.0.1:{sensor_port}; ground truth udp 127.0.0.1:{truth_port}"
    if system is not None:
        assert param_dir is not None
        vdir = param_dir / f"vehicle{system}"
        vdir.mkdir(parents=True, exist_ok=True)
        parm = vdir / "boot.parm"
        parm.write_text(to_text({"MAV_SYSID": float(system)}), encoding="ascii")
        autopilot += ["--param-file", str(parm), "--mission-file", str(vdir / "mission.waypoints")]
        own = instance_port(system, args.base_port)
        if own != GCS_PORT or args.no_default_links:
            autopilot += ["--mavlink", f"udpout:127.0.0.1:{own}"]
        log_dir = vdir if args.log_dir is not None else None
        text = f"vehicle {system}: MAVLink udpout 127.0.0.1:{own}; " + text
    if log_dir is not None:
        log_dir.mkdir(parents=True, exist_ok=True)
        autopilot += ["--log", str(log_dir / "autopilot.bin")]
        plant += ["--record", str(log_dir / "truth.bin")]
    return autopilot, plant, text


def _run(
    args: argparse.Namespace, vehicles: list[tuple[list[str], list[str], str]], watch: socket.socket
) -> int:
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    children: list[subprocess.Popen] = []
    try:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        for autopilot, plant, _ in vehicles:
            children.append(subprocess.Popen(autopilot, env=env))
            children.append(subprocess.Popen(plant, env=env))
        systems = frozenset(range(1, args.count + 1)) if args.count > 1 else None
        if not _wait_heartbeat(watch, args.heartbeat_timeout, children, stop, systems):
            if stop.is_set():
                return 0
            print(
                f"obfn-sil up: no HEARTBEAT from the autopilot within {args.heartbeat_timeout:g} s",
                flush=True,
            )
            return 1
        links = ([] if args.no_default_links else list(GCS_LINKS)) + list(args.mavlink)
        up = (
            "autopilot is up"
            if args.count == 1
            else f"{args.count} vehicles are up (system ids 1..{args.count})"
        )
        print(f"obfn-sil up: {up}. MAVLink: " + "; ".join(links), flush=True)
        timing = (
            "real time" if args.realtime else f"lockstep x{args.speedup:g}" if args.speedup else "lockstep"
        )
        if args.count == 1:
            print(f"obfn-sil up: {vehicles[0][2]}; {timing}", flush=True)
        else:
            for _, _, text in vehicles:
                print(f"obfn-sil up: {text}", flush=True)
            print(f"obfn-sil up: {timing}", flush=True)
        while not stop.is_set():
            if any(c.poll() is not None for c in children):
                break
            ready, _, _ = select.select([watch], [], [], 0.2)
            if ready:
                watch.recv(65535)  # keep the watch link drained
        codes = [c.poll() for c in children]
        if not stop.is_set():
            print(f"obfn-sil up: a process ended (exit codes {codes}); stopping the other", flush=True)
        return 0 if stop.is_set() or all(c == 0 for c in codes if c is not None) else 1
    finally:
        _stop(children)
        watch.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
