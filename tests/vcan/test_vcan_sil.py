"""The SIL end to end over a real SocketCAN vcan0: `obfn-plant` and `obfn-autopilot` as separate
processes, a short spiral in lockstep with perfect sensors, against the same run over udp_multicast
made outside (on the host, before the VM booted: tests/vcan/sil_spiral.py).

Tolerance: lockstep makes a run a function of its inputs alone, and both buses carry the same
DroneCAN bytes, so the runs may differ only by floating-point differences between the host's CPU
and the emulated one (BLAS picks its kernels by CPU). The pose must agree within 1 µm and 1 µrad
per DOF over the whole run, and every thruster command within one int14 step (1/8191).
"""

from __future__ import annotations

import numpy as np
from sil_spiral import DURATION_S, RATE_HZ, reference_dir, run_spiral

from obfn_protocol.modes import FlightMode
from obfn_protocol.record_log import read_record_log
from thruster_bus.messages import COMMAND_SCALE

POSE_TOLERANCE = 1e-6  # m (x, y, z) and rad (φ, θ, ψ)


def test_a_short_spiral_over_vcan0_is_the_udp_multicast_run_outside(tmp_path, vcan_config):
    ref = reference_dir()
    ref_truth, _ = read_record_log(ref / "truth.bin")
    ref_log, _ = read_record_log(ref / "autopilot.bin")
    # No bus flags: both programs resolve socketcan vcan0 from python-can's environment.
    run = run_spiral(tmp_path, mission=ref / "mission.waypoints")
    assert f"CAN {vcan_config.kind.value} {vcan_config.channel}" in run.plant_out, run.plant_out
    n = round(DURATION_S * RATE_HZ) + 1
    assert len(run.truth) == len(ref_truth) == n
    assert f"({n - 1} commands received" in run.plant_out  # one RawCommand over vcan0 per lockstep tick
    np.testing.assert_array_equal(run.truth["t"], ref_truth["t"])
    log = run.log[:n]
    assert log["armed"].all() and (log["mode"] == FlightMode.AUTO).all()  # flying the spiral throughout
    assert np.abs(run.truth["eta"][-1, :3] - run.truth["eta"][0, :3]).max() > 0.1  # and it did move
    pose = np.abs(run.truth["eta"] - ref_truth["eta"]).max(axis=0)
    assert np.all(pose <= POSE_TOLERANCE), f"socketcan vs udp_multicast, max |Δη| per DOF: {pose}"
    commands = np.abs(log["commands"] - ref_log["commands"][:n]).max()
    assert commands <= 1.0 / COMMAND_SCALE + 1e-12, commands
    print(
        f"vcan SIL: {n} lockstep ticks in {run.wall_s:.1f} s wall; max |Δη| vs udp_multicast {pose.max():.3g}, "
        f"max |Δu| {commands:.3g}\n{run.plant_out.strip()}\n{run.autopilot_out.strip()}"
    )
