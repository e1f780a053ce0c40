"""`obfn-plant`: the simulated OBFN as its own process.

    obfn-plant --scenario scenarios/paper_abrupt.toml --lockstep --rate 400 --duration 60 \\
               --sensor-port 4560 --can-interface udp_multicast --can-port 43210 --record out/truth.bin

Physics, current, model error and the fault schedule come from the scenario (`sil_plant.scenarios.scenario`);
its eight ESCs are DroneCAN nodes 20..27 on the thruster bus (`sil_plant.io.escs`); its sensors go to
the autopilot over the MAVLink sensor link and ground truth to a separate port
(`sil_plant.io.sensor_link`).

Lockstep (`--lockstep`, the default): the plant waits until it hears the autopilot's node on the
bus (its NodeStatus: its CAN socket is open, so it will hear the ESCs' first NodeStatus at t = 0),
then for k = 0, 1, ... publishes the ESCs' telemetry at t_k, sends the sensor frame of t_k, waits
for the RawCommand that answers it, and integrates to t_k+1 = (k+1)/rate. Frame 0 is repeated every
50 ms until the first command comes (the autopilot may start later; it drops repeated frames); no
later frame is ever repeated, so a command always answers the frame just sent. `--speedup X` paces
that at X times real time (0: as fast as the two processes go). `--hold-fd` puts the run behind a
scenario runner's clock gate (`sil_plant.io.sim_gate`): it holds at the frames the runner names, so
the runner's MAVLink actions land on exact frames. Real time (`--realtime`): every
1/rate s of the monotonic clock the plant takes the commands that arrived, integrates to the
elapsed time and sends a frame; nothing waits.

Emulated real-time timing (lockstep only; `sil_plant.io.command_timing`): with the scenario's
[plant] command_delay_ticks / dropped_command_rate / timing_seed, or `--command-delay-ticks MIN
MAX`, `--dropped-command-rate P`, `--timing-seed N` (which override them), the command answering
frame k still arrives before the plant integrates from t_k (the handshake is unchanged), but the
ESC nodes hear it only at frame k + d_k, d_k seeded per command, or never (dropped). The counts
go to `--stats-json` ("command_timing") and the settings to the truth record's header. Real time
refuses them: it has timing of its own.

In perfect-sensor mode the exact pose is sampled at least at the frame rate (the scenario's
pose_rate_hz is raised to it), so every tick gets the state of its own instant.

`--record PATH` writes the truth of every frame (`TRUTH_DTYPE`): a DataFlash log for `.bin` (messages
SIM, SIM2, STAU, STHR, SEFF, SCMD of `obfn_protocol.dataflash.TRUTH_MESSAGES`, as ArduPilot's SITL
logs SIM/SIM2), else the legacy record log; both read with `obfn_protocol.record_log.read_record_log`.
SIGINT and SIGTERM stop the run cleanly.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from autopilot.loop import DEFAULT_TIMING_CAPACITY, FixedRateLoop, Percentiles, open_log
from autopilot.process import (
    PLANT_REALTIME_PRIORITY,
    add_process_arguments,
    configure_logging,
    enter_realtime,
    freeze_heap,
    start_process,
)
from autopilot.sensor_link import DEFAULT_SENSOR_PORT, DEFAULT_TRUTH_PORT
from obfn_protocol.dataflash import TRUTH_MESSAGES
from sil_plant.io.command_timing import CommandTiming, DelayedCommands
from sil_plant.io.escs import BankEscBackend
from sil_plant.io.sensor_link import SensorLinkSender
from sil_plant.io.sim_gate import PlantGate
from sil_plant.scenarios.scenario import (
    Scenario,
    ScenarioError,
    default_scenario,
    load_scenario,
    sensor_mode,
    with_sensor_mode,
)
from sil_plant.world.plant import Plant
from sil_plant.world.sensors import SensorMode
from thruster_bus.bus import add_bus_arguments, config_from_args, describe_bus, open_bus
from thruster_bus.esc_node import SimulatedEscs
from thruster_bus.messages import NODE_STATUS
from thruster_bus.nodes import AUTOPILOT_NODE_ID
from thruster_bus.transport import RxTransfer

log = logging.getLogger("obfn-plant")

STALL_WARN_S = 5.0  # lockstep: say so when the autopilot has not answered for this long
HOLD_POLL_S = 0.005  # lockstep, held by the gate: the bus is answered at least this often

TRUTH_DTYPE = np.dtype(
    [
        ("t", "f8"),
        ("eta", "f8", (6,)),
        ("nu", "f8", (6,)),
        ("eta_dot", "f8", (6,)),
        ("thrust", "f8", (8,)),
        ("tau", "f8", (6,)),
        ("effectiveness", "f8", (8,)),
        ("commands", "f8", (8,)),
        ("current", "f8", (3,)),
    ]
)


class _BatchedBackend(BankEscBackend):
    """The bank behind the ESC nodes, told once per RawCommand instead of once per ESC: each node
    stores its value and `flush()` hands all eight to the bank before the plant integrates."""

    def __init__(self, bank) -> None:
        super().__init__(bank)
        self._dirty = False

    def set_command(self, index: int, value: float) -> None:
        self._u[index] = value
        self._dirty = True

    def flush(self) -> None:
        if self._dirty:
            self.bank.set_commands(self._u)
            self._dirty = False


class PlantProcess:
    """The plant, its ESC nodes and its sensor link, stepped by frames."""

    def __init__(
        self,
        scenario: Scenario,
        escs_bus_factory,
        sender: SensorLinkSender,
        rate_hz: float,
        record: Path | None = None,
        gate: PlantGate | None = None,
    ) -> None:
        cfg = scenario.plant
        if cfg.sensors.mode is SensorMode.PERFECT and cfg.sensors.pose_rate_hz < rate_hz:
            cfg = replace(cfg, sensors=replace(cfg.sensors, pose_rate_hz=rate_hz))
        self.plant = Plant(cfg)
        bank = self.plant.thrusters
        self._backend = _BatchedBackend(bank)
        self.escs = SimulatedEscs(escs_bus_factory(), self._backend, range(bank.n), clock=lambda: bank.t)
        self.sender = sender
        self.rate_hz = rate_hz
        self.dt = 1.0 / rate_hz
        self.k = 0
        self.lockstep_started = math.nan
        # lockstep: each frame's own work, the command in hand to the next sensor frame sent
        self._frame_work = np.zeros(DEFAULT_TIMING_CAPACITY)
        self._frames_timed = 0
        self.frame_sent = 0.0  # perf_counter when the last sensor frame went out
        self.autopilot_heard = threading.Event()
        self.gate = gate  # lockstep: a scenario runner holds the run at the frames it names
        self.escs.transport.on_message(NODE_STATUS, self._on_node_status)
        meta = {"scenario": scenario.name, "rate_hz": rate_hz}
        self.delayed: DelayedCommands | None = None  # lockstep: the emulated real-time timing
        if scenario.command_timing is not None:
            self.delayed = DelayedCommands(scenario.command_timing, cfg.seed, self.escs.hear, lambda: self.k)
            self.escs.intercept = self.delayed.receive
            lo, hi = scenario.command_timing.delay_ticks
            meta["command_timing"] = {
                "delay_ticks": [lo, hi],
                "dropped_rate": scenario.command_timing.dropped_rate,
                "timing_seed": self.delayed.seed,
            }
        self._log = open_log(record, TRUTH_DTYPE, TRUTH_MESSAGES, meta=meta) if record is not None else None

    def _on_node_status(self, rx: RxTransfer) -> None:
        if rx.source == AUTOPILOT_NODE_ID:
            self.autopilot_heard.set()

    def publish(self) -> None:
        """ESC telemetry, then the sensor frame (the autopilot starts its tick), then the truth (when
        due) and the record, all at t_k: the last two overlap the autopilot's tick."""
        p = self.plant
        self.escs.poll()
        t = p.t
        self.sender.send_frame(t, p.sensor_frame())
        self.frame_sent = time.perf_counter()  # the autopilot's tick starts; what follows overlaps it
        if self._log is not None or self.sender.truth_due(t):
            truth = p.truth()
            if self.sender.truth_due(t):
                self.sender.send_truth(truth)
            if self._log is not None:
                r = self._log.row()
                r["t"], r["eta"], r["nu"], r["eta_dot"] = t, truth.eta, truth.nu, truth.eta_dot
                r["thrust"], r["tau"], r["effectiveness"] = truth.thrust_N, truth.tau, truth.effectiveness
                r["commands"], r["current"] = p.thrusters.commands, truth.current_ned

    def run_lockstep(self, duration_s: float, stop: threading.Event, speedup: float = 0.0) -> bool:
        """True if the run reached its end (False: stopped)."""
        while not self.autopilot_heard.is_set():  # its CAN socket is open: it will hear t = 0
            if stop.is_set():
                return False
            self.escs.transport.poll(timeout=0.05)
        n = math.inf if not math.isfinite(duration_s) else round(duration_s * self.rate_hz)
        wall0 = time.monotonic()
        escs = self.escs
        work = 0.0
        while True:
            if self.k == 1:
                self.lockstep_started = time.monotonic()  # frame 0 waited for the autopilot to start
            if speedup > 0:
                wait = wall0 + self.plant.t / speedup - time.monotonic()
                if wait > 0:
                    stop.wait(wait)
            started = time.perf_counter()
            self.publish()
            if self.k > 0:
                work += self.frame_sent - started
                self._frame_work[self._frames_timed % self._frame_work.size] = work
                self._frames_timed += 1
            if self.k >= n or stop.is_set():
                return self.k >= n
            before = escs.commands_received
            asked = time.monotonic()
            warned = False
            while escs.commands_received == before:  # the RawCommand answering this frame
                if stop.is_set():
                    return False
                escs.transport.poll(timeout=0.05)
                if self.k == 0 and escs.commands_received == before:
                    self.sender.resend()  # until the autopilot is up (it ignores repeated frames)
                if not warned and time.monotonic() - asked > STALL_WARN_S:
                    log.warning(
                        "lockstep: no thruster command for frame t = %.4f s after %.0f s",
                        self.plant.t,
                        STALL_WARN_S,
                    )
                    warned = True
            if self.gate is not None and self.gate.must_hold(self.k):
                if not self._hold(stop):
                    return False
                wall0 = time.monotonic() - self.plant.t / speedup if speedup > 0 else wall0
            started = time.perf_counter()
            if self.delayed is not None:  # the ESCs hear what is due from frame k (it acts from t_k)
                self.delayed.release(self.k, self.escs.clock())
            self.k += 1
            self._backend.flush()
            self.plant.advance_to(self.k * self.dt)
            work = time.perf_counter() - started

    def frame_work(self) -> Percentiles:
        """Lockstep: the plant's own work per frame [s] before the autopilot can start its tick
        (integrating to t_k+1, the ESCs' telemetry, the sensor frame), over the last frames kept. Its
        wait for the command (the autopilot's tick, the transports, reading the command off the bus)
        is not in it, nor the truth and record that follow the frame."""
        return Percentiles.of(self._frame_work[: min(self._frames_timed, self._frame_work.size)])

    def _hold(self, stop: threading.Event) -> bool:
        """Stay at frame k (published, answered) while the gate says so, the ESC nodes answering
        the bus (a fault injection's GetSet); False if stopped meanwhile."""
        assert self.gate is not None
        while self.gate.must_hold(self.k):
            if stop.is_set():
                return False
            self.escs.transport.poll(timeout=HOLD_POLL_S)
        return True

    def run_realtime(self, duration_s: float, stop: threading.Event) -> bool:
        if self.delayed is not None:
            raise ValueError("emulated command timing is for lockstep runs; real time has its own")
        loop = FixedRateLoop(self.rate_hz)
        t0 = loop.clock()

        def tick(now: float) -> None:
            self.escs.poll()  # commands that arrived act from the plant's present time on
            self._backend.flush()
            self.plant.advance_to(max(now - t0, self.plant.t))
            self.publish()

        loop.run(tick, lambda: stop.is_set() or self.plant.t >= duration_s)
        return self.plant.t >= duration_s

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
        self.escs.close()
        self.sender.close()
        if self.gate is not None:
            self.gate.close()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="obfn-plant", description="The simulated OBFN: physics, ESCs, sensors.")
    p.add_argument(
        "--scenario",
        type=Path,
        default=None,
        help="scenario TOML (see sil_plant/scenarios/scenario.py); default: the built-in one",
    )
    p.add_argument(
        "--sensors", choices=("perfect", "default"), default=None, help="override the scenario's sensor mode"
    )
    timing = p.add_mutually_exclusive_group()
    timing.add_argument("--lockstep", action="store_true", help="step with the autopilot (default)")
    timing.add_argument("--realtime", action="store_true", help="run on the wall clock")
    p.add_argument("--speedup", type=float, default=0.0, help="lockstep pacing: X times real time (0: free)")
    p.add_argument("--rate", type=float, default=400.0, help="frame rate, Hz (the autopilot's loop rate)")
    p.add_argument(
        "--duration", type=float, default=math.inf, help="simulated seconds (default: until stopped)"
    )
    p.add_argument(
        "--sensor-port", type=int, default=DEFAULT_SENSOR_PORT, help="autopilot's sensor link port"
    )
    p.add_argument(
        "--truth-port", type=int, default=DEFAULT_TRUTH_PORT, help="ground-truth output port (0: off)"
    )
    p.add_argument("--truth-rate", type=float, default=50.0, help="ground-truth messages per second")
    p.add_argument("--record", type=Path, default=None, help="write the truth of every frame here")
    p.add_argument("--stats-json", type=Path, default=None, help="write the run's frame count and speed here")
    p.add_argument(
        "--hold-fd",
        type=int,
        default=None,
        metavar="FD",
        help="lockstep: hold at the frames a scenario runner names on this inherited socket "
        "(sil_plant.io.sim_gate); the run holds at frame 0 until told more",
    )
    emu = p.add_argument_group("emulated real-time timing (lockstep; overrides the scenario's [plant] keys)")
    emu.add_argument(
        "--command-delay-ticks",
        type=int,
        nargs=2,
        metavar=("MIN", "MAX"),
        default=None,
        help="each command is heard MIN..MAX frames after the frame it answers (seeded)",
    )
    emu.add_argument(
        "--dropped-command-rate",
        type=float,
        default=None,
        metavar="P",
        help="probability that a command is lost (the ESCs keep the last one heard)",
    )
    emu.add_argument(
        "--timing-seed",
        type=int,
        default=None,
        metavar="N",
        help="seed of the delay and drop draws (default: the scenario's seed, own stream)",
    )
    add_process_arguments(p, PLANT_REALTIME_PRIORITY)
    add_bus_arguments(p)
    return p


def with_timing_overrides(scenario: Scenario, args: argparse.Namespace) -> Scenario:
    """The scenario with the command-line timing flags applied over its own [plant] keys."""
    flags = {
        "delay_ticks": None if args.command_delay_ticks is None else tuple(args.command_delay_ticks),
        "dropped_rate": args.dropped_command_rate,
        "seed": args.timing_seed,
    }
    flags = {k: v for k, v in flags.items() if v is not None}
    if not flags:
        return scenario
    base = scenario.command_timing if scenario.command_timing is not None else CommandTiming()
    try:
        return replace(scenario, command_timing=replace(base, **flags))
    except ValueError as exc:
        raise ValueError(
            str(exc)
            .replace("command_delay_ticks", "--command-delay-ticks")
            .replace("dropped_command_rate", "--dropped-command-rate")
            .replace("timing_seed", "--timing-seed")
        ) from None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(args)
    try:
        scenario = load_scenario(args.scenario) if args.scenario is not None else default_scenario()
        if args.sensors is not None:
            scenario = with_sensor_mode(scenario, sensor_mode(args.sensors))
        scenario = with_timing_overrides(scenario, args)
        if args.realtime and scenario.command_timing is not None:
            raise ValueError(
                f"{scenario.source}: emulated command timing (command_delay_ticks, dropped_command_rate, "
                "timing_seed) is for lockstep runs; real time has timing of its own"
            )
        if not (math.isfinite(args.rate) and args.rate > 0):
            raise ValueError(f"--rate must be positive, got {args.rate}")
        if not (args.duration > 0):
            raise ValueError(f"--duration must be positive, got {args.duration}")
        if not (math.isfinite(args.speedup) and args.speedup >= 0):
            raise ValueError(f"--speedup must be >= 0, got {args.speedup}")
        bus_config = config_from_args(args)
        if args.hold_fd is not None and args.realtime:
            raise ValueError("--hold-fd is for lockstep runs")
        gate = PlantGate.from_fd(args.hold_fd) if args.hold_fd is not None else None
    except (ScenarioError, ValueError, OSError) as exc:
        print(f"obfn-plant: {exc}")
        return 2
    stop = start_process()
    truth = ("127.0.0.1", args.truth_port) if args.truth_port else None
    sender = SensorLinkSender(
        ("127.0.0.1", args.sensor_port),
        truth,
        args.truth_rate,
        scenario.outages,
        sensors=scenario.plant.sensors,
    )
    try:
        proc = PlantProcess(scenario, lambda: open_bus(bus_config), sender, args.rate, args.record, gate)
    except OSError as exc:
        sender.close()
        if gate is not None:
            gate.close()
        print(
            f"obfn-plant: cannot open the thruster bus ({bus_config.kind.value} {bus_config.channel}): {exc}"
        )
        return 1
    mode = "real time" if args.realtime else "lockstep" + (f" x{args.speedup:g}" if args.speedup else "")
    if proc.delayed is not None:
        mode += f" with emulated timing ({scenario.command_timing.describe()}, seed {proc.delayed.seed})"
    print(
        f"obfn-plant: scenario {scenario.name!r}, {mode} at {args.rate:g} Hz, sensors "
        f"{'perfect' if scenario.perfect else 'default'}; sensor link udp 127.0.0.1:{args.sensor_port}, "
        f"truth {f'udp 127.0.0.1:{args.truth_port}' if truth else 'off'}, CAN {describe_bus(bus_config)}",
        flush=True,
    )
    freeze_heap()
    try:
        if args.realtime:
            print(f"obfn-plant: loop under {enter_realtime(args, log)}", flush=True)
            done = proc.run_realtime(args.duration, stop)
        else:
            done = proc.run_lockstep(args.duration, stop, args.speedup)
    finally:
        proc.close()
    speed, rate = "", math.nan
    if not args.realtime and proc.k > 1:
        rate = (proc.k - 1) / (time.monotonic() - proc.lockstep_started)
        speed = f", lockstep {rate:.0f} ticks per wall second ({rate / args.rate:.1f}x real time)"
    if args.stats_json is not None:
        args.stats_json.parent.mkdir(parents=True, exist_ok=True)
        work = proc.frame_work()
        args.stats_json.write_text(
            json.dumps(
                {
                    "frames": proc.k,
                    "t": proc.plant.t,
                    "ticks_per_wall_s": rate,
                    "finished": done,
                    "frame_work": {"p50": work.p50_s, "p99": work.p99_s, "max": work.max_s},
                    "command_timing": proc.delayed.stats() if proc.delayed is not None else None,
                }
            )
            + "\n"
        )
    heard = ""
    if proc.delayed is not None:
        st = proc.delayed.stats()
        heard = (
            f"; emulated timing: {st['applied']} heard, {st['dropped']} dropped, {st['superseded']} superseded, "
            f"applied delay {st['applied_delay']}"
        )
    print(
        f"obfn-plant: {'finished' if done else 'stopped'} at t = {proc.plant.t:.3f} s "
        f"({proc.escs.commands_received} commands received{speed}{heard})",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
