"""Mission items → a smooth reference η_d, η̇_d, η̈_d (the paper's Assumption 2), leg by leg.

Items (MAV_FRAME_LOCAL_NED: x, y in metres × 1e4, z metres down; `autopilot.mavlink.mission`):
* MAV_CMD_DO_CHANGE_SPEED: param1 speed type (0/1 horizontal, 2 climb, 3 descent), param2 the
  speed in m/s (−1 no change, −2 the default). It sets the speeds of the legs that follow.
* MAV_CMD_NAV_WAYPOINT: x, y, z the target, param4 yaw in degrees (NaN: keep), param1 a hold time,
  param2 the acceptance radius: at a mission's start, a waypoint the vehicle is already within
  that radius of is reached at once (no transit; the reference starts from the waypoint itself).
* MAV_CMD_NAV_LOITER_TURNS: a helix about the vertical axis through (x, y), |param3| the radius,
  its sign the sense (MAVLink: positive clockwise seen from above, which is ω > 0 in `Helix`),
  param1 the turns, z the depth at its end. It turns at the horizontal speed (ω = v/R) and moves
  at the vertical speed towards z; it ends when the depth is reached or the turns are done,
  whichever comes first. Without a vertical speed set, the depth change is spread over the turns.
  It starts on the circle at the bearing of the previous position seen from the centre.

Joints are C2: each transit is a quintic per DOF (Fossen 2011, §10.2: polynomial reference models)
from the previous leg's end state (η, η̇, η̈) to the next leg's entry state, so η_d, η̇_d and η̈_d
are continuous at every joint. A helix is entered from rest at its entry point and speeds up along
itself (`HelixLeg`'s ramp, a time warp), so the reference never leaves the path to gain speed. One
exception, on purpose: a mission that starts at a helix's entry point at the helix's speed (the
vehicle there, or at a first waypoint there that it is within the acceptance radius of, moving with
the helix's entry velocity) starts on the helix at once, which is the paper's simulation (x_d = 2
sin 0.1t, y_d = 2 cos 0.1t + 2, z_d = 0.5144t from t = 0; the funnel absorbs the step in η̇_d).
After the last item a quintic brings η̇_d to rest and the reference holds there.

A transit quintic that starts and ends at rest peaks at 1.875× its mean speed; durations are
sized so that peak is the configured speed. Roll and pitch references are 0 throughout; yaw moves
by the shortest way and is left unwrapped (the controllers wrap angle errors).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from autopilot.control.types import Reference
from autopilot.guidance.helix import HeadingPolicy, Helix
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import MissionItem

QUINTIC_PEAK = 1.875  # peak/mean speed of a rest-to-rest quintic: 30/16
_SPEED_HORIZONTAL = (0, 1)
_SPEED_CLIMB, _SPEED_DESCENT = 2, 3
_NO_CHANGE, _DEFAULT = -1.0, -2.0


@dataclass(frozen=True)
class GuidanceConfig:
    horizontal_speed_m_s: float = 0.5  # the default for DO_CHANGE_SPEED −2 and before any
    vertical_speed_m_s: float = 0.25
    yaw_rate_rad_s: float = 0.2
    stop_accel_m_s2: float = 0.05  # braking to rest after the last leg
    failsafe_stop_accel_m_s2: float = 0.25  # SURFACE: braking before the ascent (≈ ¼ of the heave authority)
    entry_accel_m_s2: float = 0.1  # speeding up from rest into a helix
    min_leg_s: float = 1.0  # shortest transit
    helix_entry_tolerance_m: float = 0.01  # at the entry already...
    helix_entry_speed_tolerance_m_s: float = 0.05  # ...and at its speed: start the helix at once
    acceptance_radius_m: float = 0.1  # NAV_WAYPOINT with param2 = 0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"GuidanceConfig.{f.name} must be positive and finite, got {v!r}")


@dataclass(frozen=True)
class State6:
    """η, η̇, η̈ at one instant (a leg's boundary)."""

    eta: np.ndarray
    eta_dot: np.ndarray
    eta_ddot: np.ndarray

    @classmethod
    def of(cls, ref: Reference) -> State6:
        return cls(ref.eta_d.copy(), ref.eta_d_dot.copy(), ref.eta_d_ddot.copy())

    @classmethod
    def moving(cls, eta: np.ndarray, eta_dot: np.ndarray) -> State6:
        """A vehicle's pose and velocity as a plan's start: level, no angular rate, no acceleration."""
        e = np.asarray(eta, dtype=float).copy()
        e[3:5] = 0.0
        v = np.zeros(6)
        v[:3] = np.asarray(eta_dot, dtype=float)[:3]
        return cls(e, v, np.zeros(6))

    @classmethod
    def at_rest(cls, eta: np.ndarray) -> State6:
        return cls(np.asarray(eta, dtype=float).copy(), np.zeros(6), np.zeros(6))


class Quintic:
    """Per DOF p(τ) = Σ c_k τ^k, k ≤ 5, τ = t − t0 ∈ [0, T], meeting (p, ṗ, p̈) at both ends;
    after T it holds the end pose with the end velocity and acceleration (the next leg takes over)."""

    def __init__(self, t0: float, duration: float, start: State6, end: State6) -> None:
        if not (math.isfinite(duration) and duration > 0):
            raise ValueError(f"quintic duration must be positive, got {duration!r}")
        T = duration
        p0, v0, a0 = start.eta, start.eta_dot, start.eta_ddot
        p1, v1, a1 = end.eta, end.eta_dot, end.eta_ddot
        h = p1 - p0
        c = np.zeros((6, 6))  # rows: power 0..5
        c[0], c[1], c[2] = p0, v0, 0.5 * a0
        c[3] = (20.0 * h - (8.0 * v1 + 12.0 * v0) * T - (3.0 * a0 - a1) * T * T) / (2.0 * T**3)
        c[4] = (-30.0 * h + (14.0 * v1 + 16.0 * v0) * T + (3.0 * a0 - 2.0 * a1) * T * T) / (2.0 * T**4)
        c[5] = (12.0 * h - 6.0 * (v1 + v0) * T + (a1 - a0) * T * T) / (2.0 * T**5)
        self.t0, self.duration = float(t0), float(T)
        self._c = c
        self._dc = c[1:] * np.arange(1.0, 6.0)[:, None]  # derivative coefficients, powers 0..4
        self._ddc = self._dc[1:] * np.arange(1.0, 5.0)[:, None]  # powers 0..3
        self.end = end

    def reference(self, t: float) -> Reference:
        tau = min(max(t - self.t0, 0.0), self.duration)
        powers = tau ** np.arange(6.0)
        return Reference(powers @ self._c, powers[:5] @ self._dc, powers[:4] @ self._ddc)


class HelixLeg:
    """`Helix` over [t0, t0 + duration], optionally entered from rest along itself.

    The ramp is a time warp: the helix is flown at its own time s(τ), with ṡ rising from 0 to 1
    over ramp_s as the smoothstep 3u² − 2u³ (u = τ/ramp_s, so s̈ is 0 at both ends) and s = τ −
    ramp_s/2 after it. Then η_d = h(s), η̇_d = h'(s) ṡ, η̈_d = h''(s) ṡ² + h'(s) s̈: C2, starting at
    rest on the helix's own entry point, never off the path. The helix is built without an end
    (`duration_s` None) and the leg clamps the time, so its end state keeps the helix's velocity
    and acceleration exactly and the next leg starts from it."""

    def __init__(self, helix: Helix, duration: float, ramp_s: float = 0.0) -> None:
        if helix.duration_s is not None:
            raise ValueError("HelixLeg clamps the time itself: give it a helix without duration")
        if not (math.isfinite(ramp_s) and ramp_s >= 0):
            raise ValueError(f"ramp_s must be non-negative, got {ramp_s!r}")
        self.helix = helix
        self.t0 = helix.start_time_s
        self.ramp_s = float(ramp_s)
        self.duration = float(duration) + 0.5 * self.ramp_s  # the ramp covers ramp_s/2 of helix time

    def reference(self, t: float) -> Reference:
        tau = min(max(t - self.t0, 0.0), self.duration)
        T = self.ramp_s
        if tau >= T:
            return self.helix.reference(self.t0 + tau - 0.5 * T)
        u = tau / T
        s = T * (u**3 - 0.5 * u**4)  # helix time flown so far
        s_dot = u * u * (3.0 - 2.0 * u)
        s_ddot = 6.0 * u * (1.0 - u) / T
        h = self.helix.reference(self.t0 + s)
        return Reference(h.eta_d, h.eta_d_dot * s_dot, h.eta_d_ddot * (s_dot * s_dot) + h.eta_d_dot * s_ddot)

    def state(self, t: float) -> State6:
        return State6.of(self.reference(t))


class HoldLeg:
    def __init__(self, t0: float, eta: np.ndarray) -> None:
        self.t0 = float(t0)
        self.duration = math.inf
        z = np.zeros(6)
        self._ref = Reference(np.asarray(eta, dtype=float).copy(), z, z.copy())

    def reference(self, t: float) -> Reference:
        return self._ref


Leg = Quintic | HelixLeg | HoldLeg


@dataclass(frozen=True)
class PlannedLeg:
    leg: Leg
    seq: int  # the mission item this leg flies (−1: the final stop and hold)
    t_start: float
    t_end: float  # inf for the hold


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass
class _Speeds:
    horizontal: float
    vertical: float | None  # None: not set (a helix then spreads its depth change)


def _transit_duration(start: State6, end: State6, speeds: _Speeds, cfg: GuidanceConfig) -> float:
    d = end.eta - start.eta
    vertical = speeds.vertical if speeds.vertical is not None else cfg.vertical_speed_m_s
    times = (math.hypot(d[0], d[1]) / speeds.horizontal, abs(d[2]) / vertical, abs(d[5]) / cfg.yaw_rate_rad_s)
    return max(QUINTIC_PEAK * max(times), cfg.min_leg_s)


def _ramp_duration(entry: State6, cfg: GuidanceConfig) -> float:
    """A smoothstep speed-up peaks at 1.5 |v|/T of acceleration: T for entry_accel at the peak."""
    return max(1.5 * float(np.linalg.norm(entry.eta_dot[:3])) / cfg.entry_accel_m_s2, cfg.min_leg_s)


def _stop(t0: float, start: State6, cfg: GuidanceConfig, accel_m_s2: float) -> Quintic | None:
    """A quintic from a moving state to rest, braking at about accel_m_s2; None if at rest."""
    speed = float(np.linalg.norm(start.eta_dot[:3]))
    if speed == 0.0 and not np.any(start.eta_dot) and not np.any(start.eta_ddot):
        return None
    T = max(2.0 * speed / accel_m_s2, cfg.min_leg_s)
    end = State6.at_rest(start.eta + 0.5 * T * start.eta_dot)  # the distance a steady braking covers
    end.eta[3:5] = 0.0
    return Quintic(t0, T, start, end)


def build_plan(
    items: tuple[MissionItem, ...],
    t_start: float,
    start: State6,
    config: GuidanceConfig = GuidanceConfig(),
    first_seq: int = 0,
) -> tuple[PlannedLeg, ...]:
    """The legs flying `items` from `start` at `t_start`; ValueError for an item it cannot fly.
    `first_seq` is the mission sequence number of items[0] (a mission started part way)."""
    if not math.isfinite(t_start):
        raise ValueError(f"t_start must be finite, got {t_start!r}")
    speeds = _Speeds(config.horizontal_speed_m_s, None)
    legs: list[PlannedLeg] = []
    t, state = float(t_start), start
    moving = False  # no leg has moved the reference yet (a mission's start)
    for seq, item in enumerate(items, start=first_seq):
        cmd = item.command
        if cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            _change_speed(item, speeds, config)
            continue
        if item.frame != mavlink.MAV_FRAME_LOCAL_NED:
            raise ValueError(
                f"item {seq}: only MAV_FRAME_LOCAL_NED positions are flown, got frame {item.frame}"
            )
        north, east, down = item.north_east_down_m()
        if cmd == mavlink.MAV_CMD_NAV_WAYPOINT:
            yaw = float(state.eta[5])
            if not math.isnan(item.param4):  # the shortest turn to the item's heading
                yaw += _wrap(math.radians(item.param4) - yaw)
            target = State6.at_rest(np.array([north, east, down, 0.0, 0.0, yaw]))
            acceptance = item.param2 if item.param2 > 0 else config.acceptance_radius_m
            if not moving and np.linalg.norm(target.eta[:3] - state.eta[:3]) <= acceptance:
                legs.append(PlannedLeg(_Dwell(t, target.eta, 0.0), seq, t, t))  # there already: reached
                state = State6(target.eta, state.eta_dot.copy(), np.zeros(6))  # as the vehicle moves
            else:
                T = _transit_duration(state, target, speeds, config)
                legs.append(PlannedLeg(Quintic(t, T, state, target), seq, t, t + T))
                t, moving = t + T, True
                state = target
            if item.param1 > 0.0:  # hold time at the waypoint
                legs.append(PlannedLeg(_Dwell(t, target.eta, item.param1), seq, t, t + item.param1))
                t += item.param1
        elif cmd == mavlink.MAV_CMD_NAV_LOITER_TURNS:
            helix, duration = _helix(item, seq, state, speeds, config)
            entry = State6.of(_with_start(helix, 0.0).reference(0.0))
            near = np.linalg.norm(entry.eta[:3] - state.eta[:3]) <= config.helix_entry_tolerance_m
            on_speed = (
                np.linalg.norm(entry.eta_dot[:3] - state.eta_dot[:3])
                <= config.helix_entry_speed_tolerance_m_s
            )
            ramp = 0.0
            if moving or not (near and on_speed):  # (already on it, at its speed: straight on, the paper)
                if not near or np.any(state.eta_dot) or np.any(state.eta_ddot):
                    stop = State6.at_rest(entry.eta)
                    T = _transit_duration(state, stop, speeds, config)
                    legs.append(PlannedLeg(Quintic(t, T, state, stop), seq, t, t + T))
                    t += T
                ramp = _ramp_duration(entry, config)
            leg = HelixLeg(_with_start(helix, t), duration, ramp)
            legs.append(PlannedLeg(leg, seq, t, t + leg.duration))
            t += leg.duration
            state, moving = leg.state(t), True
        else:
            raise ValueError(f"item {seq}: command {cmd} is not one guidance flies")
    if moving and isinstance(legs[-1].leg, HelixLeg):  # still moving at the last item's end point
        legs[-1], stop_leg = _brake_into_end(legs[-1], config)
        legs.append(stop_leg)
        assert isinstance(stop_leg.leg, Quintic)  # _brake_into_end's stop is a quintic to rest
        t, state = stop_leg.t_end, stop_leg.leg.end
    legs.append(PlannedLeg(HoldLeg(t, state.eta), -1, t, math.inf))
    return tuple(legs)


def _brake_into_end(last: PlannedLeg, cfg: GuidanceConfig) -> tuple[PlannedLeg, PlannedLeg]:
    """A mission ending on the move comes to rest AT its last end point, never past it (a dive to
    the seabed stops at its end depth): the last leg is cut T/2 early and a quintic from there to
    rest on the end point (roll and pitch levelled) takes T = 2|v|/stop_accel. From a steady speed
    v it covers v T/2, the distance the cut removed, so it decelerates as a smoothstep (peak
    0.75 stop_accel) without overshoot. The item counts as reached when the vehicle has stopped."""
    leg = last.leg
    assert isinstance(leg, HelixLeg)
    end = State6.at_rest(leg.state(last.t_end).eta)
    end.eta[3:5] = 0.0
    speed = float(np.linalg.norm(leg.state(last.t_end).eta_dot[:3]))
    half = max(speed / cfg.stop_accel_m_s2, 0.5 * cfg.min_leg_s)
    t_cut = max(last.t_end - half, last.t_start + leg.ramp_s)  # never inside the entry ramp
    T = max(2.0 * (last.t_end - t_cut), cfg.min_leg_s)
    stop = Quintic(t_cut, T, leg.state(t_cut), end)
    return PlannedLeg(leg, last.seq, last.t_start, t_cut), PlannedLeg(stop, last.seq, t_cut, t_cut + T)


class _Dwell(HoldLeg):
    def __init__(self, t0: float, eta: np.ndarray, duration: float) -> None:
        super().__init__(t0, eta)
        self.duration = float(duration)


def _change_speed(item: MissionItem, speeds: _Speeds, cfg: GuidanceConfig) -> None:
    kind, value = int(item.param1), float(item.param2)
    if value == _NO_CHANGE:
        return
    if kind in _SPEED_HORIZONTAL:
        speeds.horizontal = cfg.horizontal_speed_m_s if value == _DEFAULT else value
    elif kind in (_SPEED_CLIMB, _SPEED_DESCENT):
        speeds.vertical = cfg.vertical_speed_m_s if value == _DEFAULT else value
    vertical_ok = speeds.vertical is None or speeds.vertical > 0
    if not (speeds.horizontal > 0 and vertical_ok):
        raise ValueError(f"DO_CHANGE_SPEED: speed must be positive, got {value}")


def _helix(
    item: MissionItem, seq: int, state: State6, speeds: _Speeds, cfg: GuidanceConfig
) -> tuple[Helix, float]:
    """The item's helix (without an end) and how long it is flown."""
    north, east, z_end = item.north_east_down_m()
    radius = abs(item.param3)
    if radius == 0.0:
        raise ValueError(f"item {seq}: LOITER_TURNS needs a non-zero radius")
    omega = math.copysign(speeds.horizontal / radius, item.param3)  # MAVLink: positive radius = clockwise
    phase = math.atan2(state.eta[1] - east, state.eta[0] - north)
    if math.hypot(state.eta[1] - east, state.eta[0] - north) == 0.0:
        phase = 0.0
    z0 = float(state.eta[2])
    dz = z_end - z0
    turns_time = 2.0 * math.pi * item.param1 / abs(omega)
    if speeds.vertical is None:
        duration = turns_time
        w = dz / duration if duration > 0 else 0.0
    else:
        w = math.copysign(speeds.vertical, dz) if dz != 0.0 else 0.0
        depth_time = abs(dz) / speeds.vertical
        duration = min(turns_time, depth_time) if item.param1 > 0 else depth_time
    helix = Helix(
        north, east, radius, omega, phase, z0, w, 0.0, None, HeadingPolicy.FIXED, float(state.eta[5])
    )
    return helix, duration


def _with_start(h: Helix, t0: float) -> Helix:
    return Helix(
        h.centre_north_m,
        h.centre_east_m,
        h.radius_m,
        h.rate_rad_s,
        h.phase_rad,
        h.start_depth_m,
        h.descent_rate_m_s,
        t0,
        h.duration_s,
        h.heading,
        h.heading_rad,
    )


@dataclass
class MissionProgress:
    leg_index: int
    seq: int
    new_leg: bool  # this call entered the leg of another item (re-arm the funnel); an item's own
    #                continuation (its dwell, the final stop onto its end point) is C2-joined: not new
    reached: int | None  # a mission item completed in this call (MISSION_ITEM_REACHED)
    complete: bool  # the last item is done (holding at the end)


class MissionGuidance:
    """Follows a plan: `update(t)` → (Reference, MissionProgress). Time must not go backwards."""

    def __init__(self, legs: tuple[PlannedLeg, ...]) -> None:
        if not legs or not isinstance(legs[-1].leg, HoldLeg):
            raise ValueError("a plan ends with a hold leg")
        self.legs = legs
        self._i = 0
        self._started = False
        self.last_seq = max((p.seq for p in legs), default=-1)

    @property
    def current(self) -> PlannedLeg:
        return self.legs[self._i]

    def update(self, t: float) -> tuple[Reference, MissionProgress]:
        i0 = self._i
        reached = None
        while t >= self.legs[self._i].t_end:
            done = self.legs[self._i].seq
            self._i += 1
            nxt = self.legs[self._i].seq
            if done >= 0 and done != nxt:
                reached = done
        p = self.legs[self._i]
        new_leg = (self._i != i0 and p.seq != self.legs[i0].seq) or not self._started
        self._started = True
        complete = p.seq < 0
        return p.leg.reference(t), MissionProgress(self._i, p.seq, new_leg, reached, complete)


def hold_reference(eta: np.ndarray) -> Reference:
    """Station keeping at η with roll and pitch levelled."""
    target = np.asarray(eta, dtype=float).copy()
    target[3:5] = 0.0
    z = np.zeros(6)
    return Reference(target, z, z.copy())


def surface_plan(
    t0: float, start: State6, ascent_m_s: float, config: GuidanceConfig = GuidanceConfig()
) -> MissionGuidance:
    """The SURFACE failsafe: stop (at failsafe_stop_accel), rise vertically to z = 0 at
    `ascent_m_s`, level, hold."""
    stop = _stop(t0, start, config, config.failsafe_stop_accel_m_s2)
    legs: list[PlannedLeg] = []
    t, state = t0, start
    if stop is not None:
        legs.append(PlannedLeg(stop, -1, t, t + stop.duration))
        t, state = t + stop.duration, stop.end
    top = State6.at_rest(np.array([state.eta[0], state.eta[1], 0.0, 0.0, 0.0, state.eta[5]]))
    T = max(QUINTIC_PEAK * abs(float(state.eta[2])) / ascent_m_s, config.min_leg_s)
    legs.append(PlannedLeg(Quintic(t, T, state, top), -1, t, t + T))
    legs.append(PlannedLeg(HoldLeg(t + T, top.eta), -1, t + T, math.inf))
    return MissionGuidance(tuple(legs))


def paper_spiral_items(turns: float = 10.0, descent_m_s: float = 0.5144) -> tuple[MissionItem, ...]:
    """x = 2 sin 0.1t, y = 2 cos 0.1t + 2, z = 0.5144t: a first waypoint at the spiral's top (0, 4, 0),
    yaw 0, acceptance 5 cm (the vehicle starts there); horizontal speed 0.2 m/s (R ω = 2 · 0.1),
    descent 0.5144 m/s; centre (0, 2), radius 2 counter-clockwise (ω = −0.1), ending after `turns`
    turns (2π/0.1 s each) at the depth those turns reach."""
    frame = mavlink.MAV_FRAME_LOCAL_NED
    end_depth = descent_m_s * turns * 2.0 * math.pi / 0.1
    return (
        MissionItem(mavlink.MAV_CMD_NAV_WAYPOINT, frame, 0.0, 0.05, 0.0, 0.0, 0, 4 * 10_000, 0.0),
        MissionItem(mavlink.MAV_CMD_DO_CHANGE_SPEED, frame, 1.0, 0.2, -1.0),
        MissionItem(mavlink.MAV_CMD_DO_CHANGE_SPEED, frame, 3.0, descent_m_s, -1.0),
        MissionItem(mavlink.MAV_CMD_NAV_LOITER_TURNS, frame, turns, 0.0, -2.0, 0.0, 0, 2 * 10_000, end_depth),
    )
