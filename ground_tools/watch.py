"""`obfn-gcs watch`: a live view of the vehicle, drawn with plain ANSI (clear, home) each refresh.

`WatchState.update(msg)` keeps the last of each message the vehicle streams (see
autopilot/mavlink/README.md); `render()` draws one frame as a string, so the view is tested
without a terminal:

    OBFN  system 1  AUTO  ARMED  ACTIVE              t = 123.4 s   loop 400 Hz p99 310 µs
    position  N 1.234  E 3.456  D 12.345 m   roll 0.6  pitch -1.1  yaw 28.6 deg
    DOF     error        lower        upper    use
    surge   +0.00120    -0.00035    +0.00350   ████████░░  34%
    ...
    thrusters  T1 +0.25  T2 -0.10 ...     (SERVO_OUTPUT_RAW: 1500 + 400 u µs)
    ESC        T1 ok 1200 rpm 1.5 A 30 °C ...
    mission    item 3 of 4, ACTIVE
    EVENT       (last five: sequence, code, arguments)
    STATUSTEXT  (last five)

"use" is e / bound on the side the error is on: 100 % is the funnel's edge (paper eq. 6).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from typing import TextIO

import numpy as np

from obfn_protocol import events as wire
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.dof import DOF_NAMES
from obfn_protocol.modes import FlightMode
from obfn_protocol.thrusters import ESCS_PER_MESSAGE, N_THRUSTERS, pwm_to_command

CLEAR_HOME = "\x1b[2J\x1b[H"
BAR = 10

Msg = mavlink.MAVLink_message


def funnel_arrays(m: Msg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(error, lower, upper) of a FUNNEL, per DOF."""
    return (
        np.asarray(m.error, dtype=float),
        np.asarray(m.lower, dtype=float),
        np.asarray(m.upper, dtype=float),
    )


def funnel_rearms(m: Msg) -> tuple[np.ndarray, np.ndarray]:
    """(re-arms since arming per DOF, ρ∞ flown per DOF) of a FUNNEL."""
    return np.asarray(m.rearms, dtype=float), np.asarray(m.rho_inf, dtype=float)


def is_funnel(m: Msg) -> bool:
    return m.get_msgId() == mavlink.MAVLINK_MSG_ID_FUNNEL


class WatchState:
    """The latest of each streamed message and the last STATUSTEXTs."""

    def __init__(self, keep_texts: int = 5) -> None:
        self.latest: dict[str, Msg] = {}
        self.esc_status: dict[int, Msg] = {}  # by index (0, 4)
        self.esc_info: dict[int, Msg] = {}
        self.loop: dict[str, float] = {}
        self.texts: deque[tuple[int, str]] = deque(maxlen=keep_texts)
        self.events: deque[wire.WireEvent] = deque(maxlen=keep_texts)
        self.funnel: Msg | None = None

    def update(self, m: Msg) -> None:
        kind = m.get_type()
        if kind == "HEARTBEAT" and m.type == mavlink.MAV_TYPE_GCS:
            return  # another station (or ourselves, looped back)
        if is_funnel(m):
            self.funnel = m
        elif kind == "ESC_STATUS":
            self.esc_status[m.index] = m
        elif kind == "ESC_INFO":
            self.esc_info[m.index] = m
        elif kind == "NAMED_VALUE_FLOAT":
            name = m.name if isinstance(m.name, str) else bytes(m.name).decode("ascii", "replace")
            self.loop[name.rstrip("\x00")] = float(m.value)
        elif kind == "STATUSTEXT":
            self.texts.append((m.severity, m.text))
        elif kind == "EVENT":
            self.events.append(wire.decode(m))
        self.latest[kind] = m

    # --- pieces ----------------------------------------------------------------------------------
    def _header(self) -> str:
        hb = self.latest.get("HEARTBEAT")
        if hb is None:
            return "OBFN  waiting for the vehicle's HEARTBEAT"
        try:
            mode = FlightMode(hb.custom_mode).name
        except ValueError:
            mode = f"mode {hb.custom_mode}"
        armed = "ARMED" if hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED else "disarmed"
        state = mavlink.enums["MAV_STATE"][hb.system_status].name.removeprefix("MAV_STATE_")
        pos = self.latest.get("LOCAL_POSITION_NED")
        t = f"t = {pos.time_boot_ms / 1000.0:.1f} s" if pos is not None else "t = ?"
        loop = ""
        if "LOOP_HZ" in self.loop:
            loop = (
                f"   loop {self.loop['LOOP_HZ']:.0f} Hz p99 {self.loop.get('LOOP_P99', math.nan):.0f} µs"
                f" overruns {self.loop.get('LOOP_OVRN', 0):.0f}"
            )
        return f"OBFN  system {hb.get_srcSystem()}  {mode}  {armed}  {state}   {t}{loop}"

    def _position(self) -> str:
        pos, att = self.latest.get("LOCAL_POSITION_NED"), self.latest.get("ATTITUDE")
        p = (
            f"N {pos.x:8.3f}  E {pos.y:8.3f}  D {pos.z:8.3f} m"
            if pos is not None
            else "no LOCAL_POSITION_NED"
        )
        a = ""
        if att is not None:
            a = (
                f"   roll {math.degrees(att.roll):6.2f}  pitch {math.degrees(att.pitch):6.2f}"
                f"  yaw {math.degrees(att.yaw):7.2f} deg"
            )
        return f"position  {p}{a}"

    def _funnel(self) -> list[str]:
        if self.funnel is None:
            return ["funnel    no FUNNEL yet"]
        e, lo, hi = funnel_arrays(self.funnel)
        if not np.all(lo < hi):
            return ["funnel    not engaged (disarmed or not flying)"]
        extra = funnel_rearms(self.funnel)
        rows = [f"{'DOF':<7} {'error':>11} {'lower':>11} {'upper':>11}   use" + "        re-arms"]
        for i, name in enumerate(DOF_NAMES):
            bound = hi[i] if e[i] >= 0 else lo[i]
            use = e[i] / bound if bound != 0 and math.isfinite(bound) else math.nan
            filled = 0 if not math.isfinite(use) else round(min(max(use, 0.0), 1.0) * BAR)
            flag = "  OUTSIDE" if not lo[i] < e[i] < hi[i] else ""
            bar = "█" * filled + "░" * (BAR - filled)
            count = f"   {extra[0][i]:5.0f}"
            rows.append(
                f"{name:<7} {e[i]:+11.5f} {lo[i]:+11.5f} {hi[i]:+11.5f}   {bar} {100 * use:4.0f}%{count}{flag}"
            )
        return rows

    def _thrusters(self) -> list[str]:
        servo = self.latest.get("SERVO_OUTPUT_RAW")
        out = []
        if servo is not None:
            u = [pwm_to_command(getattr(servo, f"servo{k}_raw")) for k in range(1, N_THRUSTERS + 1)]
            out.append("thrusters " + " ".join(f"T{k + 1} {v:+.2f}" for k, v in enumerate(u)))
        else:
            out.append("thrusters no SERVO_OUTPUT_RAW yet")
        cells = []
        for k in range(N_THRUSTERS):
            info, status = (
                self.esc_info.get(k - k % ESCS_PER_MESSAGE),
                self.esc_status.get(k - k % ESCS_PER_MESSAGE),
            )
            if info is None:
                cells.append(f"T{k + 1} ?")
                continue
            j = k % ESCS_PER_MESSAGE
            online = bool(info.info & (1 << j))
            health = "ok" if online and info.failure_flags[j] == 0 else ("FAIL" if online else "OFFLINE")
            rpm = f" {status.rpm[j]:.0f}rpm {status.current[j]:.1f}A" if status is not None else ""
            temp = info.temperature[j]
            cells.append(
                f"T{k + 1} {health}{rpm} {temp / 100.0:.0f}°C" if temp != 32767 else f"T{k + 1} {health}{rpm}"
            )
        out.append("ESC       " + "  ".join(cells))
        return out

    def _mission(self) -> str:
        mc = self.latest.get("MISSION_CURRENT")
        if mc is None:
            return "mission   no MISSION_CURRENT yet"
        state = mavlink.enums["MISSION_STATE"].get(getattr(mc, "mission_state", 0))
        name = state.name.removeprefix("MISSION_STATE_") if state is not None else "?"
        return f"mission   item {mc.seq} of {getattr(mc, 'total', '?')}, {name}"

    def render(self) -> str:
        lines = [
            self._header(),
            self._position(),
            *self._funnel(),
            *self._thrusters(),
            self._mission(),
            "EVENT",
            *(f"  #{e.sequence} {_event_name(e)}{_event_args(e)}" for e in self.events),
            "STATUSTEXT",
        ]
        lines += [
            f"  [{mavlink.enums['MAV_SEVERITY'][s].name.removeprefix('MAV_SEVERITY_')}] {t}"
            for s, t in self.texts
        ]
        return "\n".join(lines) + "\n"

    def as_json(self) -> dict:
        """The same state for scripts."""
        out: dict = {}
        hb = self.latest.get("HEARTBEAT")
        if hb is not None:
            out["armed"] = bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            out["custom_mode"] = hb.custom_mode
            out["system_status"] = mavlink.enums["MAV_STATE"][hb.system_status].name
        pos = self.latest.get("LOCAL_POSITION_NED")
        if pos is not None:
            out["position_ned_m"] = [pos.x, pos.y, pos.z]
        att = self.latest.get("ATTITUDE")
        if att is not None:
            out["attitude_rad"] = [att.roll, att.pitch, att.yaw]
        if self.funnel is not None:
            e, lo, hi = funnel_arrays(self.funnel)
            out["funnel"] = {"error": e.tolist(), "lower": lo.tolist(), "upper": hi.tolist()}
        servo = self.latest.get("SERVO_OUTPUT_RAW")
        if servo is not None:
            out["thruster_command"] = [
                pwm_to_command(getattr(servo, f"servo{k}_raw")) for k in range(1, N_THRUSTERS + 1)
            ]
        if self.loop:
            out["loop"] = dict(self.loop)
        out["events"] = [
            {"sequence": e.sequence, "code": _event_name(e), "severity": e.severity, "arguments": _used(e)}
            for e in self.events
        ]
        out["statustext"] = [t for _, t in self.texts]
        return out


def _event_name(e: wire.WireEvent) -> str:
    return e.code.value if e.code is not None else f"unknown id {e.event_id}"


def _used(e: wire.WireEvent) -> list[int]:
    """The arguments up to the last non-zero one."""
    n = max((k + 1 for k, v in enumerate(e.arguments) if v), default=0)
    return list(e.arguments[:n])


def _event_args(e: wire.WireEvent) -> str:
    used = _used(e)
    return f" ({', '.join(map(str, used))})" if used else ""


def run_watch(
    poll: Callable[[float], object],
    state: WatchState,
    out: TextIO,
    refresh_hz: float = 4.0,
    duration_s: float = math.inf,
    ansi: bool = True,
) -> int:
    """Redraw `state` every 1/refresh_hz s while `poll(timeout)` reads messages; frames drawn."""
    if not refresh_hz > 0:
        raise ValueError(f"refresh rate must be positive, got {refresh_hz}")
    period = 1.0 / refresh_hz
    end = time.monotonic() + duration_s
    frames = 0
    next_frame = time.monotonic()
    while True:
        now = time.monotonic()
        if now >= next_frame:
            out.write((CLEAR_HOME if ansi else "") + state.render())
            out.flush()
            frames += 1
            next_frame = now + period
        if now >= end:
            return frames
        poll(min(next_frame, end) - now)
