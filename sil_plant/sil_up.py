"""obfn-sil up: the plant and the autopilot as two processes, on links of their own.

The thruster bus is python-can's udp_multicast on a port nobody else uses (a private bus), unless
flags or python-can's own configuration (CAN_INTERFACE / CAN_CHANNEL / CAN_CONFIG, can.rc,
~/.canrc) name one; the sensor link and the ground-truth output get free UDP ports too. `up` waits
for the autopilot's first HEARTBEAT, prints the links a ground station connects to, and then
waits: Ctrl-C or SIGTERM stops both processes cleanly (SIGTERM to each, a kill after 5 s).

example:
  obfn-sil up --lockstep --speedup 1 --sensors perfect --mission spiral.waypoints --arm auto
  obfn-sil up --realtime --scenario scenarios/default_usbl_outage.toml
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
import threading
import time
from pathlib import Path

import can
import can.util

from obfn_protocol.dialect import obfn as mavlink
from thruster_bus.bus import MULTICAST_GROUP, BusKind, free_udp_port

HEARTBEAT_TIMEOUT_S = 30.0
STOP_GRACE_S = 5.0
GCS_LINKS = (
    "127.0.0.1:14550 (ground station, udpout from the vehicle)",
    "127.0.0.1:14540 (API, MAVSDK's default)",
)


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


def _bus_args(args: argparse.Namespace) -> tuple[list[str], str]:
    """The CAN flags both children get, and how to describe the bus."""
    named = args.can_interface or args.can_channel or args.can_port or _python_can_configured()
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
    port = free_udp_port()
    return [
        "--can-interface",
        "udp_multicast",
        "--can-port",
        str(port),
    ], f"udp_multicast {MULTICAST_GROUP}:{port}"


def _wait_heartbeat(
    sock: socket.socket, timeout: float, children: list[subprocess.Popen], stop: threading.Event
) -> bool:
    deadline = time.monotonic() + timeout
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
        if any(isinstance(m, mavlink.MAVLink_heartbeat_message) for m in msgs):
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
    can_flags, can_text = _bus_args(args)
    sensor_port, truth_port = free_udp_port(), free_udp_port()
    watch = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    watch.bind(("127.0.0.1", 0))
    watch_url = f"udpout:127.0.0.1:{watch.getsockname()[1]}"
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
    if args.log_dir is not None:
        args.log_dir.mkdir(parents=True, exist_ok=True)
        autopilot += ["--log", str(args.log_dir / "autopilot.bin")]
        plant += ["--record", str(args.log_dir / "truth.bin")]

    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    children: list[subprocess.Popen] = []
    try:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        children.append(subprocess.Popen(autopilot, env=env))
        children.append(subprocess.Popen(plant, env=env))
        if not _wait_heartbeat(watch, args.heartbeat_timeout, children, stop):
            if stop.is_set():
                return 0
            print(
                f"obfn-sil up: no HEARTBEAT from the autopilot within {args.heartbeat_timeout:g} s",
                flush=True,
            )
            return 1
        links = ([] if args.no_default_links else list(GCS_LINKS)) + list(args.mavlink)
        print("obfn-sil up: autopilot is up. MAVLink: " + "; ".join(links), flush=True)
        print(
            f"obfn-sil up: thruster bus {can_text}; sensor link udp 127.0.0.1:{sensor_port}; "
            f"ground truth udp 127.0.0.1:{truth_port}; "
            + (
                "real time"
                if args.realtime
                else f"lockstep x{args.speedup:g}"
                if args.speedup
                else "lockstep"
            ),
            flush=True,
        )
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
