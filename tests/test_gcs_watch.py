"""`obfn-gcs watch`: one frame rendered from the messages the vehicle streams."""

from __future__ import annotations

import io

import numpy as np
from gcs_support import ConfirmingVehicle, VehicleThread

from ground_tools import cli
from ground_tools.watch import CLEAR_HOME, WatchState, run_watch
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.modes import FlightMode


def frame_of(messages) -> str:
    state = WatchState()
    for m in messages:
        m.pack(mavlink.MAVLink(None, 1, 1))  # as received: header fields set
        state.update(m)
    return state.render()


def telemetry(error: np.ndarray) -> list:
    return [
        mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_SUBMARINE,
            mavlink.MAV_AUTOPILOT_GENERIC,
            mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            FlightMode.AUTO,
            mavlink.MAV_STATE_CRITICAL,
            3,
        ),
        mavlink.MAVLink_local_position_ned_message(42_500, 1.25, 3.5, 12.75, 0.1, 0.2, 0.5),
        mavlink.MAVLink_attitude_message(42_500, 0.0, 0.0, np.pi / 2, 0.0, 0.0, 0.0),
        mavlink.MAVLink_funnel_message(
            42_500_000, error.tolist(), [-0.002] * 6, [0.004] * 6, [0.0035] * 6, [0] * 6
        ),
        mavlink.MAVLink_servo_output_raw_message(0, 0, 1100, 1300, 1500, 1600, 1700, 1800, 1900, 1500),
        mavlink.MAVLink_esc_info_message(
            4,
            0,
            1,
            8,
            mavlink.ESC_CONNECTION_TYPE_CAN,
            0b0111,
            [0, mavlink.ESC_FAILURE_GENERIC, 0, 0],
            [0] * 4,
            [3000] * 4,
        ),
        mavlink.MAVLink_esc_status_message(4, 0, [1200, 0, 0, 0], [16.0] * 4, [1.5] * 4),
        mavlink.MAVLink_named_value_float_message(0, b"LOOP_HZ", 400.0),
        mavlink.MAVLink_named_value_float_message(0, b"LOOP_P99", 312.0),
        mavlink.MAVLink_mission_current_message(3, 4, mavlink.MISSION_STATE_ACTIVE, 1),
        mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_CRITICAL, b"GCS failsafe: surfacing", 0, 0),
    ]


def test_a_frame_shows_mode_pose_funnel_thrusters_escs_loop_and_texts() -> None:
    error = np.array([0.002, -0.001, 0.0045, 0.0, 0.0, 0.0])
    frame = frame_of(telemetry(error))
    lines = frame.splitlines()
    assert (
        "AUTO  ARMED  CRITICAL" in lines[0] and "t = 42.5 s" in lines[0] and "loop 400 Hz p99 312" in lines[0]
    )
    assert "N    1.250  E    3.500  D   12.750 m" in lines[1] and "yaw   90.00" in lines[1]
    surge, sway, heave = (next(ln for ln in lines if ln.startswith(n)) for n in ("surge", "sway", "heave"))
    assert "50%" in surge and "OUTSIDE" not in surge  # 0.002 of an upper bound 0.004
    assert "50%" in sway  # -0.001 of a lower bound -0.002
    assert "OUTSIDE" in heave  # 0.0045 > 0.004
    assert "T1 -1.00" in frame and "T7 +1.00" in frame
    assert "T5 ok 1200rpm 1.5A 30°C" in frame and "T6 FAIL" in frame and "T8 OFFLINE" in frame
    assert "item 3 of 4, ACTIVE" in frame and "[CRITICAL] GCS failsafe: surfacing" in frame


def test_a_disarmed_vehicle_has_no_funnel_to_show() -> None:
    msgs = telemetry(np.zeros(6))
    msgs[3] = mavlink.MAVLink_funnel_message(0, [0.0] * 6, [0.0] * 6, [0.0] * 6, [0.0] * 6, [0] * 6)
    assert "not engaged" in frame_of(msgs)
    assert "waiting for the vehicle's HEARTBEAT" in WatchState().render()


def test_run_watch_redraws_in_place_with_ansi() -> None:
    out = io.StringIO()
    assert run_watch(lambda timeout: None, WatchState(), out, refresh_hz=4.0, duration_s=0.0) == 1
    assert out.getvalue().startswith(CLEAR_HOME)


def test_cli_watch_draws_frames_of_the_live_vehicle() -> None:
    vt = VehicleThread(ConfirmingVehicle(), ["udpin:127.0.0.1:0"]).start()
    try:
        out, err = io.StringIO(), io.StringIO()
        code = cli.main(
            [
                "--connect",
                f"udpout:127.0.0.1:{vt.port}",
                "watch",
                "--plain",
                "--refresh",
                "5",
                "--duration",
                "0.5",
            ],
            out,
            err,
        )
        assert code == 0, err.getvalue()
        frames = out.getvalue().count("OBFN  system 1")
        assert 2 <= frames <= 4 and "surge" in out.getvalue() and CLEAR_HOME not in out.getvalue()
        assert vt.server.failsafe.seen  # watch stays, so it sends GCS heartbeats
    finally:
        vt.stop()
