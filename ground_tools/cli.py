"""`obfn-gcs`: the OBFN ground station on the command line, a thin layer over `GroundStation`.

Every command that talks to the vehicle first waits for its heartbeat on --connect (default
udpin:127.0.0.1:14550, where the autopilot sends) and says what it heard if none came. --tlog
records everything sent and received while the command runs; --json prints one JSON object for
scripts (errors too); progress bars go to stderr (off with --quiet or --json), redrawn in place on
a terminal and a line now and then in a log (`obfn_protocol.progress`). A mission or parameter
file given to `mission upload` / `param load` is read and checked against the vehicle's tables
before the heartbeat is waited for: a bad one fails at once (exit code 6, bad_file) naming the
line and the field.

One-shot commands do not send GCS heartbeats (their exit would look like a lost ground station
to the vehicle's GCS failsafe); `watch` and `record` do, as a ground station that stays does.
"""

from __future__ import annotations

import argparse
import fnmatch
import io
import json
import math
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, redirect_stderr, redirect_stdout
from pathlib import Path
from typing import TextIO

from ground_tools.connection import (
    DEFAULT_TLOG_FLUSH_S,
    DEFAULT_URL,
    ExitCode,
    GcsError,
    Refused,
    json_safe,
)
from ground_tools.faults import FaultType, check_thruster
from ground_tools.missions import (
    SpiralSpec,
    describe_items,
    item_as_json,
    paper_spiral,
    read_mission,
    spiral_items,
    write_mission,
)
from ground_tools.station import GroundStation, load_or_create_key
from obfn_protocol.modes import FlightMode
from obfn_protocol.progress import progress_bar
from obfn_protocol.thrusters import N_THRUSTERS

PROG = "obfn-gcs"

EXIT_CODES = "\n".join(f"  {c.value:>3}  {c.name.lower()}" for c in ExitCode)
EXIT_CODES_SHORT = ", ".join(f"{c.value} {c.name.lower()}" for c in ExitCode)


class Output:
    """Human text or one JSON object; progress bars unless quiet."""

    def __init__(self, as_json: bool, quiet: bool, out: TextIO, err: TextIO) -> None:
        self.as_json, self.quiet, self.out, self.err = as_json, quiet or as_json, out, err
        self.data: dict = {}

    def say(self, text: str) -> None:
        if not self.as_json:
            print(text, file=self.out, flush=True)

    def put(self, **values: object) -> None:
        self.data.update(values)

    @contextmanager
    def progress(self, what: str, unit: str = "item") -> Iterator[Callable[[int, int], None]]:
        if self.quiet:
            yield lambda done, total: None
            return
        bar = progress_bar(desc=what, unit=unit, file=self.err, leave=False, dynamic_ncols=True)

        def update(done: int, total: int) -> None:
            if bar.total != total:
                bar.total = total
                bar.refresh()
            bar.update(done - bar.n)

        try:
            yield update
        finally:
            bar.close()


# --- commands that need the vehicle ---------------------------------------------------------------
def cmd_status(gs: GroundStation, args: argparse.Namespace, o: Output) -> None:
    st = gs.status(args.window)
    o.put(status=st.as_json())
    o.say(f"vehicle: {st.vehicle.describe()}\n{st.text}")


def cmd_watch(gs: GroundStation, args: argparse.Namespace, o: Output) -> None:
    from ground_tools.watch import run_watch

    frames = run_watch(gs.conn.poll, gs.watch, o.out, args.refresh, args.duration, ansi=not args.plain)
    o.put(frames=frames, status=gs.watch.as_json())


def cmd_record(gs: GroundStation, args: argparse.Namespace, o: Output) -> None:
    """Record until --duration (wall s) or Ctrl-C; first asks for the funnel's parameters so the
    log has them (`report` and `plot` read them back)."""
    if args.rate is not None:
        from obfn_protocol.dialect import obfn as mavlink

        for msg_id in (
            mavlink.MAVLINK_MSG_ID_FUNNEL,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            mavlink.MAVLINK_MSG_ID_ATTITUDE,
            mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
        ):
            gs.commands.set_message_interval(msg_id, args.rate)
    gs.fetch_run_parameters()
    end = time.monotonic() + args.duration
    with o.progress("recording", unit="s") as progress:
        try:
            while (left := end - time.monotonic()) > 0:
                gs.conn.poll(min(left, 0.5))
                if math.isfinite(args.duration):
                    progress(int(args.duration - left), int(args.duration))
        except KeyboardInterrupt:
            o.say("stopped")
    frames = gs.conn.tlog.frames if gs.conn.tlog is not None else 0
    o.put(frames=frames)
    o.say(f"{frames} frames recorded")


def cmd_mission(gs: GroundStation, args: argparse.Namespace, o: Output) -> None:
    action = args.action
    if action == "upload":
        items = args.checked_file
        with o.progress(f"upload {args.file.name}") as progress:
            gs.missions.upload(items, progress)
        o.put(uploaded=len(items))
        o.say(f"uploaded {len(items)} items from {args.file}")
    elif action in ("download", "show"):
        with o.progress("download") as progress:
            items = gs.missions.download(progress)
        if action == "download" and args.file is not None:
            write_mission(args.file, items)
            o.say(f"downloaded {len(items)} items to {args.file}")
        else:
            o.say(describe_items(items))
        o.put(items=[item_as_json(k, it) for k, it in enumerate(items)])
    elif action == "clear":
        gs.missions.clear()
        o.put(cleared=True)
        o.say("mission cleared")
    elif action == "spiral":
        items = _spiral(args)
        with o.progress("upload spiral") as progress:
            gs.missions.upload(items, progress)
        o.put(uploaded=len(items), items=[item_as_json(k, it) for k, it in enumerate(items)])
        o.say(describe_items(items) + f"\nuploaded {len(items)} items")


def cmd_arm(gs: GroundStation, args: argparse.Namespace, o: Output) -> None:
    r = gs.commands.arm(args.force) if args.command == "arm" else gs.commands.disarm(args.force)
    o.put(**r.as_json())
    o.say(f"{args.command}: {r.result_name}")


def cmd_mode(gs: GroundStation, args: argparse.Namespace, o: Output) -> None:
    r = gs.commands.set_mode(FlightMode[args.name.upper()])
    o.put(**r.as_json())
    o.say(f"mode {args.name.upper()}: {r.result_name}")


def cmd_start(gs: GroundStation, args: argparse.Namespace, o: Output) -> None:
    r = gs.commands.start_mission(args.first, args.last)
    o.put(**r.as_json())
    o.say(f"mission start: {r.result_name}")


def cmd_fault(gs: GroundStation, args: argparse.Namespace, o: Output) -> None:
    if args.action == "inject":
        r = gs.faults.inject(args.thruster, FaultType.parse(args.type), args.loss, args.tau)
    else:
        r = gs.faults.clear(args.thruster)
    o.put(**r.as_json())
    o.say(
        f"fault {args.action} on thruster {args.thruster or 'all'}: {r.command.result_name}"
        + "".join(f"\n  {t}" for t in r.command.statustexts)
    )


def cmd_param(gs: GroundStation, args: argparse.Namespace, o: Output) -> None:
    from obfn_protocol.params import format_text as format_value

    action = args.action
    if action == "list":
        with o.progress("parameters", unit="param") as progress:
            values = gs.params.fetch_all(progress)
        shown = {k: v for k, v in values.items() if fnmatch.fnmatch(k.upper(), args.pattern.upper())}
        o.put(params=shown)
        o.say("\n".join(f"{k:<16} {format_value(v)}" for k, v in shown.items()))
    elif action == "get":
        v = gs.params.get(args.name)
        o.put(name=args.name, value=v)
        o.say(f"{args.name:<16} {format_value(v)}")
    elif action == "set":
        v = gs.params.set(args.name, args.value)
        o.put(name=args.name, value=v)
        o.say(f"{args.name:<16} {format_value(v)}")
    elif action == "save":
        with o.progress("parameters", unit="param") as progress:
            values = gs.params.save(args.file, progress)
        o.put(saved=len(values), file=str(args.file))
        o.say(f"saved {len(values)} parameters to {args.file}")
    elif action == "load":
        with o.progress(f"load {args.file.name}", unit="param") as progress:
            rep = gs.params.load(args.file, progress, args.checked_file)
        o.put(**rep.as_json())
        for name, (old, new) in rep.changed.items():
            o.say(f"{name:<16} {format_value(old)} -> {format_value(new)}")
        for name in rep.unknown:
            o.say(f"{name:<16} not on this vehicle, skipped")
        o.say(f"loaded {args.file}: {len(rep.changed)} changed, {rep.unchanged} already set")


def cmd_signing(gs: GroundStation, args: argparse.Namespace, o: Output) -> None:
    key = load_or_create_key(args.key_file, args.generate)
    gs.setup_signing(key)
    o.put(signing=True, key_file=str(args.key_file))
    o.say(f"signing on with {args.key_file}: the vehicle's heartbeat is signed with it")


# --- commands that need no vehicle ---------------------------------------------------------------
def _spiral(args: argparse.Namespace):
    if args.paper is not None:
        return spiral_items(paper_spiral(args.paper))
    missing = [n for n in ("radius", "descent", "end_depth") if getattr(args, n) is None]
    if missing:
        raise ValueError(
            "mission spiral needs " + ", ".join("--" + m.replace("_", "-") for m in missing) + " (or --paper)"
        )
    return spiral_items(
        SpiralSpec(
            args.centre[0],
            args.centre[1],
            args.radius,
            args.descent,
            args.end_depth,
            angular_rate_rad_s=args.rate,
            speed_m_s=args.speed,
            clockwise=args.turn == "cw",
            start_depth_m=args.start_depth,
            entry_bearing_deg=args.entry_bearing,
            yaw_deg=args.yaw,
        )
    )


def offline_spiral(args: argparse.Namespace, o: Output) -> None:
    items = _spiral(args)
    if args.out is not None:
        write_mission(args.out, items)
        o.say(f"wrote {len(items)} items to {args.out}")
    else:
        o.say(describe_items(items))
    o.put(items=[item_as_json(k, it) for k, it in enumerate(items)])


def offline_report(args: argparse.Namespace, o: Output) -> None:
    from ground_tools.connection import FileFormatError
    from ground_tools.report import format_report, report
    from ground_tools.tlog import read_tlog

    truth = None
    if args.truth is not None:
        from obfn_protocol.record_log import read_record_log

        try:
            truth = read_record_log(args.truth)[0]
        except (OSError, ValueError) as exc:
            raise FileFormatError(f"{args.truth}: not a truth record: {exc}") from None
        if not truth.size or "eta" not in (truth.dtype.names or ()):
            raise FileFormatError(f"{args.truth}: not a plant truth record (no rows with eta)")
    r = report(read_tlog(args.tlog), truth)
    o.put(report=r)
    o.say(format_report(r))


def offline_plot(args: argparse.Namespace, o: Output) -> None:
    from ground_tools.report import plot_run
    from ground_tools.tlog import read_tlog
    from obfn_protocol.dataflash import is_dataflash

    if args.tlog.is_file() and is_dataflash(args.tlog):  # the onboard log (autopilot.bin)
        from ground_tools.onboard_log import run_from_onboard_log

        run = run_from_onboard_log(args.tlog, args.truth)
    elif args.truth is not None:
        raise ValueError("plot --truth goes with an onboard log (autopilot.bin), not a tlog")
    else:
        run = read_tlog(args.tlog)
    paths = plot_run(run, args.out)
    o.put(figures=[str(p) for p in paths])
    o.say("\n".join(str(p) for p in paths))


def offline_fleet(args: argparse.Namespace, o: Output) -> None:
    """`fleet`: its own link, every vehicle heard on it (not one vehicle, as the other commands)."""
    from ground_tools.fleet import Fleet, fleet_missions, read_targets

    systems = [int(x) for x in args.systems.split(",")] if args.systems else None
    targets = read_targets(args.targets) if args.action == "upload" else None  # a bad file fails first
    key = load_or_create_key(args.key_file, create=False) if args.key_file is not None else None
    fleet = Fleet.connect(
        args.connect,
        args.timeout,
        args.count,
        source_system=args.source_system,
        tlog=args.tlog,
        tlog_flush_s=args.tlog_flush,
    )
    try:
        if key is not None:
            fleet.conn.sign_with(key)
        chosen = fleet.pick(systems)
        if args.action == "status":
            rows = [r for r in fleet.status(args.window) if r["system"] in chosen]
            o.put(vehicles=rows)
            o.say(
                "\n".join(
                    r["describe"]
                    + (
                        f", NED {' '.join(f'{v:.2f}' for v in r['position_ned_m'])} m"
                        if r["position_ned_m"]
                        else ""
                    )
                    for r in rows
                )
            )
            return
        results = {}
        if args.action == "upload":
            assert targets is not None
            for system, items in fleet_missions(targets, chosen).items():
                fleet.station(system).missions.upload(items)
                results[system] = {"uploaded": len(items)}
                o.say(f"system {system}: uploaded {len(items)} items")
        elif args.action == "start":
            for system in chosen:
                gs = fleet.station(system)
                if args.arm:
                    gs.commands.arm()
                r = gs.commands.start_mission()
                results[system] = r.as_json()
                o.say(f"system {system}: mission start: {r.result_name}")
        elif args.action == "inject":
            for system in chosen:
                r = fleet.station(system).faults.inject(
                    args.thruster, FaultType.parse(args.type), args.loss, args.tau
                )
                results[system] = r.as_json()
                o.say(
                    f"system {system}: fault {args.type} on thruster {args.thruster or 'all'}: {r.command.result_name}"
                )
        o.put(vehicles={str(k): v for k, v in results.items()})
    finally:
        fleet.close()


def offline_log_merge(args: argparse.Namespace, o: Output) -> None:
    from ground_tools.onboard_log import merge

    n = merge(args.log, args.truth, args.out)
    o.put(merged=str(args.out), messages=n)
    o.say(f"{args.out}: {n} messages (autopilot, plant truth and TRUE)")


# --- the parser -----------------------------------------------------------------------------------
def _output_options() -> argparse.ArgumentParser:
    """--json and --quiet, taken before or after the command (`obfn-gcs status --json`); SUPPRESS
    keeps a command's parser from resetting what was given before it."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--json", action="store_true", default=argparse.SUPPRESS, help="print one JSON object")
    p.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress bars")
    return p


_OUTPUT_OPTIONS = _output_options()


def _sub(sub, name: str, help_: str, example: str, **kw) -> argparse.ArgumentParser:
    parents = [_OUTPUT_OPTIONS] if kw.get("add_help", True) else []
    return sub.add_parser(
        name,
        help=help_,
        description=help_,
        epilog=f"example:\n  {example}\n\nexit codes: {EXIT_CODES_SHORT}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        parents=parents,
        **kw,
    )


def _finite(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text} is not a finite number")
    return v


def _thruster(text: str) -> int:
    """A --thruster argument, refused before any wait for a vehicle: 1..N, 0 for all."""
    try:
        v = int(text)
        check_thruster(v)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            str(exc) if "thruster" in str(exc) else f"{text!r} is not a thruster number"
        ) from None
    return v


def _positive(text: str) -> float:
    v = _finite(text)
    if not v > 0.0:
        raise argparse.ArgumentTypeError(f"{text} is not positive")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description=__doc__.split("\n\n")[0].split(": ", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=f"examples:\n  {PROG} status\n  {PROG} --connect udpin:127.0.0.1:14551 --tlog dive.tlog mission spiral --paper 200"
        f"\n  {PROG} report dive.tlog\n\nexit codes:\n{EXIT_CODES}",
    )
    p.add_argument(
        "--connect", default=DEFAULT_URL, metavar="URL", help=f"MAVLink link (default {DEFAULT_URL})"
    )
    p.add_argument("--timeout", type=_finite, default=5.0, help="seconds to wait for the vehicle's heartbeat")
    p.add_argument(
        "--system", type=int, default=None, help="the vehicle's system id (default: the first heard)"
    )
    p.add_argument("--source-system", type=int, default=255, help="this station's system id (default 255)")
    p.add_argument("--tlog", type=Path, default=None, help="record what this command sends and receives")
    p.add_argument(
        "--tlog-flush",
        type=_positive,
        default=DEFAULT_TLOG_FLUSH_S,
        metavar="S",
        help=f"write the tlog to disk at least this often, s (default {DEFAULT_TLOG_FLUSH_S:g}): "
        "a kill -9 loses at most the last S seconds",
    )
    p.add_argument("--key-file", type=Path, default=None, help="sign with this key (64 hex digits)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = _sub(
        sub,
        "status",
        "the vehicle's mode, pose, funnel, thrusters and last messages",
        f"{PROG} status --json",
    )
    s.add_argument("--window", type=_finite, default=1.2, help="seconds of telemetry to gather")
    s.set_defaults(run=cmd_status)
    s = _sub(sub, "watch", "live terminal view, redrawn in place", f"{PROG} watch --refresh 2")
    s.add_argument("--refresh", type=_finite, default=4.0, help="frames per second")
    s.add_argument("--duration", type=_finite, default=math.inf, help="stop after this many seconds")
    s.add_argument("--plain", action="store_true", help="no ANSI screen clearing (frames one after another)")
    s.set_defaults(run=cmd_watch, heartbeats=True)
    s = _sub(
        sub,
        "record",
        "record a tlog until --duration or Ctrl-C",
        f"{PROG} record --tlog dive.tlog --duration 120 --rate 50",
    )
    s.add_argument("--tlog", dest="record_tlog", type=Path, default=None, help="the tlog to write")
    s.add_argument("--duration", type=_finite, default=math.inf, help="wall seconds to record")
    s.add_argument(
        "--rate", type=_finite, default=None, help="ask for FUNNEL, pose and thrusters at this rate, Hz"
    )
    s.set_defaults(run=cmd_record, heartbeats=True)

    m = _sub(
        sub,
        "mission",
        "build, upload, download, clear and show missions",
        f"{PROG} mission upload dive.waypoints",
    )
    msub = m.add_subparsers(dest="action", required=True, metavar="ACTION")
    s = _sub(
        msub,
        "spiral",
        "a descending spiral as standard items (uploads unless --out)",
        f"{PROG} mission spiral --centre 0 2 --radius 2 --rate 0.1 --turn ccw --descent 0.5144 "
        "--end-depth 102.88 --entry-bearing 90",
    )
    s.add_argument(
        "--paper",
        type=_finite,
        nargs="?",
        const=200.0,
        default=None,
        metavar="SECONDS",
        help="the paper's spiral x = 2 sin 0.1t, y = 2 cos 0.1t + 2, z = 0.5144t (default 200 s)",
    )
    s.add_argument("--centre", type=_finite, nargs=2, default=(0.0, 0.0), metavar=("NORTH", "EAST"), help="m")
    s.add_argument("--radius", type=_finite, help="m")
    rate = s.add_mutually_exclusive_group()
    rate.add_argument("--rate", type=_finite, help="angular rate, rad/s")
    rate.add_argument("--speed", type=_finite, help="speed along the circle, m/s")
    s.add_argument("--turn", choices=("cw", "ccw"), default="cw", help="sense seen from above")
    s.add_argument("--descent", type=_finite, help="descent rate, m/s")
    s.add_argument("--end-depth", type=_finite, help="m")
    s.add_argument("--start-depth", type=_finite, default=0.0, help="m (default 0)")
    s.add_argument(
        "--entry-bearing",
        type=_finite,
        default=None,
        help="a waypoint on the circle at this bearing first, deg",
    )
    s.add_argument(
        "--yaw", type=_finite, default=math.nan, help="heading at the entry waypoint, deg (default: keep)"
    )
    s.add_argument(
        "--out", type=Path, default=None, help="write a .waypoints or .plan file instead of uploading"
    )
    s = _sub(
        msub, "upload", "upload a .waypoints (QGC WPL 110) or .plan file", f"{PROG} mission upload dive.plan"
    )
    s.add_argument("file", type=Path)
    s = _sub(
        msub,
        "download",
        "download the vehicle's mission (to FILE, .plan or .waypoints)",
        f"{PROG} mission download stored.waypoints",
    )
    s.add_argument("file", type=Path, nargs="?", default=None)
    _sub(msub, "clear", "clear the vehicle's mission", f"{PROG} mission clear")
    _sub(msub, "show", "download and print the vehicle's mission", f"{PROG} mission show")
    m.set_defaults(run=cmd_mission)

    for name, what in (("arm", "arm (pre-arm failures are shown)"), ("disarm", "disarm")):
        s = _sub(sub, name, what, f"{PROG} {name}")
        s.add_argument("--force", action="store_true", help="skip the vehicle's checks (MAVLink 21196)")
        s.set_defaults(run=cmd_arm)
    s = _sub(sub, "mode", "set the flight mode", f"{PROG} mode hold")
    s.add_argument("name", choices=[m.name.lower() for m in FlightMode], type=str.lower)
    s.set_defaults(run=cmd_mode)
    s = _sub(sub, "start", "start the stored mission (MISSION_START)", f"{PROG} start")
    s.add_argument("--first", type=int, default=0)
    s.add_argument("--last", type=int, default=-1, help="-1: to the end")
    s.set_defaults(run=cmd_start)

    f = _sub(
        sub,
        "fault",
        "inject or clear a thruster fault (needs SYS_FAILURE_EN = 1 on the vehicle)",
        f"{PROG} fault inject --thruster 1 --type incipient --loss 0.5 --tau 5",
    )
    fsub = f.add_subparsers(dest="action", required=True, metavar="ACTION")
    s = _sub(
        fsub,
        "inject",
        "MAV_CMD_INJECT_FAILURE on a thruster",
        f"{PROG} fault inject --thruster 1 --type abrupt --loss 0.5",
    )
    s.add_argument("--thruster", type=_thruster, required=True, help=f"1..{N_THRUSTERS}, 0 = all")
    s.add_argument("--type", required=True, choices=[t.name.lower() for t in FaultType], type=str.lower)
    s.add_argument("--loss", type=_finite, default=None, help="thrust fraction lost, sets FI_SEVERITY first")
    s.add_argument("--tau", type=_finite, default=None, help="incipient time constant s, sets FI_TAU first")
    s = _sub(fsub, "clear", "clear thruster faults", f"{PROG} fault clear --thruster 1")
    s.add_argument("--thruster", type=_thruster, default=0, help=f"1..{N_THRUSTERS}, 0 = all (default)")
    f.set_defaults(run=cmd_fault)

    fl = _sub(
        sub,
        "fleet",
        "many vehicles on one link at once: status, upload a fleet plan, start, inject",
        f"{PROG} fleet status\n  {PROG} fleet upload targets.csv\n  {PROG} fleet start --arm\n"
        f"  {PROG} fleet --systems 2 inject --thruster 1 --type abrupt",
    )
    fl.add_argument("--count", type=int, default=None, help="wait until this many vehicles are heard")
    fl.add_argument(
        "--systems", default=None, help="comma-separated system ids (default: every vehicle heard)"
    )
    flsub = fl.add_subparsers(dest="action", required=True, metavar="ACTION")
    s = _sub(flsub, "status", "each vehicle heard: mode, armed, position", f"{PROG} fleet status --json")
    s.add_argument("--window", type=_positive, default=1.2, help="seconds to listen")
    s = _sub(
        flsub,
        "upload",
        "each vehicle its own spiral to its own target (CSV target_x,target_y,target_z, a row per node)",
        f"{PROG} fleet upload targets.csv",
    )
    s.add_argument("targets", type=Path)
    s = _sub(
        flsub,
        "start",
        "MISSION_START on each vehicle (arming it first with --arm)",
        f"{PROG} fleet start --arm",
    )
    s.add_argument("--arm", action="store_true", help="arm each vehicle first")
    s = _sub(
        flsub,
        "inject",
        "MAV_CMD_INJECT_FAILURE on each chosen vehicle",
        f"{PROG} fleet --systems 3 inject --thruster 1 --type abrupt",
    )
    s.add_argument("--thruster", type=_thruster, required=True, help=f"1..{N_THRUSTERS}, 0 = all")
    s.add_argument("--type", required=True, choices=[t.name.lower() for t in FaultType], type=str.lower)
    s.add_argument("--loss", type=_finite, default=None, help="thrust fraction lost, sets FI_SEVERITY first")
    s.add_argument("--tau", type=_finite, default=None, help="incipient time constant s, sets FI_TAU first")
    fl.set_defaults(offline=offline_fleet)

    pr = _sub(
        sub,
        "param",
        "list, get, set, save and load parameters (MAVProxy's file format)",
        f"{PROG} param set PPA_K2 40",
    )
    psub = pr.add_subparsers(dest="action", required=True, metavar="ACTION")
    s = _sub(psub, "list", "every parameter, or those matching PATTERN", f"{PROG} param list 'PPA_*'")
    s.add_argument("pattern", nargs="?", default="*")
    s = _sub(psub, "get", "one parameter", f"{PROG} param get SYS_FAILURE_EN")
    s.add_argument("name")
    s = _sub(
        psub,
        "set",
        "set one parameter (a refusal shows the vehicle's reason)",
        f"{PROG} param set SYS_FAILURE_EN 1",
    )
    s.add_argument("name")
    s.add_argument("value", type=_finite)
    s = _sub(psub, "save", "write every parameter to FILE", f"{PROG} param save vehicle.parm")
    s.add_argument("file", type=Path)
    s = _sub(psub, "load", "set the parameters of FILE that differ", f"{PROG} param load vehicle.parm")
    s.add_argument("file", type=Path)
    pr.set_defaults(run=cmd_param)

    s = _sub(sub, "signing", "MAVLink 2 signing", f"{PROG} signing setup --key-file obfn.key --generate")
    ssub = s.add_subparsers(dest="action", required=True, metavar="ACTION")
    t = _sub(
        ssub,
        "setup",
        "send the key (SETUP_SIGNING, trusted link) and check the vehicle signs with it",
        f"{PROG} signing setup --key-file obfn.key",
    )
    t.add_argument("--key-file", dest="key_file", type=Path, required=True)
    t.add_argument(
        "--generate", action="store_true", help="write a new random key if the file does not exist"
    )
    s.set_defaults(run=cmd_signing)

    s = _sub(
        sub,
        "plot",
        "the paper's figures from a tlog or the onboard DataFlash log (autopilot.bin)",
        f"{PROG} plot dive.tlog --out figures/\n  {PROG} plot run/autopilot.bin --truth run/truth.bin --out figures/",
    )
    s.add_argument("tlog", type=Path, help="a tlog, or the autopilot's onboard log (.bin)")
    s.add_argument("--out", type=Path, required=True)
    s.add_argument(
        "--truth", type=Path, default=None, help="with an onboard log: the plant's truth.bin (the true pose)"
    )
    s.set_defaults(offline=offline_plot)
    s = _sub(
        sub,
        "log-merge",
        "the autopilot's and the plant's DataFlash logs as one .bin, with the true error per DOF (TRUE)",
        f"{PROG} log-merge run/autopilot.bin run/truth.bin --out run/flight.bin",
    )
    s.add_argument("log", type=Path, help="the autopilot's onboard log (autopilot.bin)")
    s.add_argument("truth", type=Path, help="the plant's truth log (truth.bin)")
    s.add_argument("--out", type=Path, required=True)
    s.set_defaults(offline=offline_log_merge)
    s = _sub(
        sub,
        "report",
        "the run judged against the funnel its parameters declare (re-arms counted)",
        f"{PROG} report dive.tlog --json\n  {PROG} report run/gcs.tlog --truth run/truth.bin",
    )
    s.add_argument("tlog", type=Path)
    s.add_argument(
        "--truth",
        type=Path,
        default=None,
        help="the plant's truth record (obfn-plant --record): judge the true error, not the estimated one",
    )
    s.set_defaults(offline=offline_report)
    s = _sub(
        sub,
        "mavlogdump",
        "pymavlink's mavlogdump.py on a tlog, with the OBFN dialect (ESC_INFO, ESC_STATUS, FUNNEL)",
        f"{PROG} mavlogdump run.tlog --types FUNNEL,ESC_STATUS",
        add_help=False,
    )
    s.add_argument("rest", nargs=argparse.REMAINDER)
    return p


def _check_files(args: argparse.Namespace) -> None:
    """Read and check the file a command will send (syntax, then the ranges the vehicle applies:
    its mission item table, its parameter table) before any vehicle is waited for; a bad file is a
    FileFormatError naming the line and the field, and nothing is sent."""
    args.checked_file = None
    if args.command == "mission" and args.action == "upload":
        args.checked_file = read_mission(args.file)
    elif args.command == "param" and args.action == "load":
        from ground_tools.params_client import read_file

        args.checked_file = read_file(args.file)


def _connect(args: argparse.Namespace) -> GroundStation:
    tlog = getattr(args, "record_tlog", None) or args.tlog
    if args.command == "record" and tlog is None:
        raise ValueError("record needs --tlog FILE")
    key = (
        load_or_create_key(args.key_file, create=False)
        if args.key_file is not None and args.command != "signing"
        else None
    )
    return GroundStation.connect(
        args.connect,
        args.timeout,
        system=args.system,
        tlog=tlog,
        key=key,
        heartbeats=getattr(args, "heartbeats", False),
        source_system=args.source_system,
        tlog_flush_s=args.tlog_flush,
    )


def _error(o: Output, exc: BaseException, code: ExitCode) -> int:
    o.put(ok=False, error=str(exc), exit_code=int(code), exit=code.name.lower())
    if isinstance(exc, Refused):
        o.put(result=exc.result_name, statustext=list(exc.statustexts))
    if not o.as_json:
        print(f"{PROG}: {exc}", file=o.err, flush=True)
    return int(code)


def main(argv: Sequence[str] | None = None, out: TextIO | None = None, err: TextIO | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    out, err = out or sys.stdout, err or sys.stderr
    parser = build_parser()
    if "mavlogdump" in argv:  # pymavlink's mavlogdump.py with the OBFN dialect, arguments passed through
        from ground_tools.mavlogdump import main as mavlogdump

        return mavlogdump(argv[argv.index("mavlogdump") + 1 :])
    wants_json = "--json" in argv[: argv.index("--")] if "--" in argv else "--json" in argv
    usage = io.StringIO() if wants_json else err
    try:
        with redirect_stdout(out), redirect_stderr(usage):  # argparse prints help and usage errors itself
            args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        if exc.code in (0, None):
            return int(ExitCode.OK)
        if wants_json:  # --json: the usage error as one JSON object too
            message = usage.getvalue().strip().splitlines()
            print(
                json.dumps(
                    {
                        "ok": False,
                        "error": message[-1] if message else "usage error",
                        "exit_code": int(ExitCode.USAGE),
                        "exit": ExitCode.USAGE.name.lower(),
                    }
                ),
                file=out,
                flush=True,
            )
        return int(ExitCode.USAGE)
    o = Output(args.json, args.quiet, out, err)
    code = ExitCode.OK
    try:
        if getattr(args, "offline", None) is not None:
            args.offline(args, o)
        elif args.command == "mission" and args.action == "spiral" and args.out is not None:
            offline_spiral(args, o)
        else:
            _check_files(args)
            gs = _connect(args)
            try:
                o.put(vehicle=gs.vehicle.describe())
                args.run(gs, args, o)
            finally:
                gs.close()
    except GcsError as exc:
        code = ExitCode(_error(o, exc, exc.exit_code))
    except ValueError as exc:
        code = ExitCode(_error(o, exc, ExitCode.USAGE))
    except KeyboardInterrupt:
        code = ExitCode(_error(o, KeyboardInterrupt("interrupted"), ExitCode.INTERRUPTED))
    except OSError as exc:
        code = ExitCode(_error(o, exc, ExitCode.ERROR))
    else:
        o.put(ok=True)
    if o.as_json:
        print(json.dumps(json_safe(o.data), allow_nan=False, default=str), file=out, flush=True)
    return int(code)


if __name__ == "__main__":
    sys.exit(main())
