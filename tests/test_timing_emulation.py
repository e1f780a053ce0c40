"""Emulated real-time timing in lockstep (`sil_plant.io.command_timing`): a seeded per-command delay of
d_min..d_max frames and a rate of dropped commands, applied on the plant's side between the bus and
the ESC nodes.

- the ring on its own: a command for frame k is heard at k + d (FIFO: never before the one ahead of
  it; the newest wins at a frame), a dropped one never; the counts are the seed's draws;
- at the plant/ESC level (real ESC nodes and thruster bank on a virtual bus): the thrust follows the
  command of frame k only from frame k + d; the ESC's 200 ms time-out counts from when it heard;
- the world file's keys and the plant's flags: refused when wrong, and in real time;
- over the full SIL (two processes, lockstep): another timing seed gives another run, and delay
  [0, 0] with no drops is today's run bit for bit. That one seed is the same run bit for bit over the
  full SIL is tests/test_sim_gate.py's (two runs of one seed, with ground-station actions), not flown
  a second time here.
"""

from __future__ import annotations

from pathlib import Path

import can
import numpy as np
import pytest

from autopilot.guidance.mission import paper_spiral_items
from autopilot.vehicle.params import ThrusterSpec
from obfn_protocol.mission import to_wpl
from obfn_protocol.record_log import read_record_log
from sil_plant import cli as plant_cli
from sil_plant.io.command_timing import TIMING_STREAM, CommandTiming, DelayedCommands
from sil_plant.io.escs import plant_escs
from sil_plant.scenarios.scenario import ScenarioError, parse_scenario
from sil_plant.world.thrusters import ThrusterBank
from testkit.lockstep_sil import fly_lockstep
from thruster_bus.commander import ThrusterCommander
from thruster_bus.nodes import ESC_COMMAND_TIMEOUT_S

ROOT = Path(__file__).resolve().parents[1]
PAPER_WORLD = ROOT / "scenarios" / "paper_abrupt.toml"
DT = 0.0025


def replicate(seed: int, n: int, lo: int, hi: int, p: float) -> tuple[np.ndarray, np.ndarray]:
    """The documented stream, drawn independently of the implementation: (d, dropped) per command."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(TIMING_STREAM,)))
    d, lost = np.zeros(n, dtype=int), np.zeros(n, dtype=bool)
    for i in range(n):
        d[i] = rng.integers(lo, hi + 1)
        lost[i] = rng.random() < p
    return d, lost


def expected_sources(d: np.ndarray, lost: np.ndarray, n_frames: int) -> np.ndarray:
    """For each frame j, the frame whose command is in effect from t_j on (-1: none yet): FIFO
    (heard at max(k + d_k, the previous one's frame)), the newest heard wins."""
    heard_at = np.full(d.size, -1)
    last = -1
    for k in range(d.size):
        if not lost[k]:
            last = heard_at[k] = max(k + d[k], last)
    src = np.full(n_frames, -1)
    cur = -1
    for j in range(n_frames):
        due = np.flatnonzero((heard_at >= 0) & (heard_at <= j))
        if due.size:
            cur = max(cur, int(due.max()))
        src[j] = cur
    return src


# -- the ring -------------------------------------------------------------------------------------------
class Recorder:
    def __init__(self) -> None:
        self.k = 0
        self.heard: list[tuple[int, int]] = []  # (frame heard at, the frame's command answered)

    def hear(self, cmd, now: float) -> None:
        self.heard.append((self.k, cmd[0]))


def drive(timing: CommandTiming, n: int, seed: int = 0) -> tuple[DelayedCommands, np.ndarray]:
    """One command per frame (its value = its frame), released every frame; the source per frame."""
    rec = Recorder()
    ring = DelayedCommands(timing, seed, rec.hear, lambda: rec.k)
    src = np.full(n, -1)
    cur = -1
    for k in range(n):
        rec.k = k
        ring.receive([k] * 8, k * DT)
        if ring.release(k, k * DT):
            cur = rec.heard[-1][1]
            assert rec.heard[-1][0] == k
        src[k] = cur
    return ring, src


@pytest.mark.parametrize(
    ("lo", "hi", "p"), [(0, 0, 0.0), (0, 2, 0.01), (1, 3, 0.2), (2, 2, 0.0), (0, 5, 0.5)]
)
def test_each_command_is_heard_at_its_drawn_frame_in_order_and_the_counts_are_the_seeds(lo, hi, p) -> None:
    n = 4000
    ring, src = drive(CommandTiming((lo, hi), p, seed=11), n)
    d, lost = replicate(11, n, lo, hi, p)
    assert np.array_equal(src, expected_sources(d, lost, n))
    assert ring.received == n and ring.dropped == int(lost.sum())
    assert ring.stats()["delay_drawn"] == {str(v): int(np.sum((d == v) & ~lost)) for v in range(lo, hi + 1)}
    assert ring.applied + ring.superseded + ring.pending == n - ring.dropped
    assert sum(ring.stats()["applied_delay"].values()) == ring.applied
    assert all(
        lo <= int(a) <= hi for a, c in ring.stats()["applied_delay"].items() if c
    )  # FIFO keeps the bound
    age = np.arange(n) - src  # frames since the command in effect answered its frame
    want_age = {str(a): int(np.sum(age[src >= 0] == a)) for a in np.unique(age[src >= 0])}
    assert ring.stats()["command_age"] == want_age
    if hi == 0 and p == 0.0:
        assert np.array_equal(src, np.arange(n))  # emulation at zero: every command at its own frame
    if p > 0:
        assert 0.5 * p * n < ring.dropped < 1.5 * p * n


def test_the_scenario_seed_is_the_default_and_an_own_seed_gives_other_draws() -> None:
    t = CommandTiming((0, 2), 0.1)
    a, _ = drive(t, 2000, seed=1)
    b, _ = drive(CommandTiming((0, 2), 0.1, seed=1), 2000, seed=99)
    c, _ = drive(CommandTiming((0, 2), 0.1, seed=2), 2000, seed=1)
    assert a.stats() == b.stats() and a.seed == b.seed == 1
    assert (
        a.stats()["dropped"] != c.stats()["dropped"] or a.stats()["delay_drawn"] != c.stats()["delay_drawn"]
    )
    # the timing stream is none of the plant's three (model error, current, sensors)
    plant_streams = np.random.SeedSequence(1).spawn(3)
    first = t.rng(1).random(4)
    assert not any(np.array_equal(first, np.random.default_rng(s).random(4)) for s in plant_streams)


def test_a_late_command_never_overtakes_and_the_newest_wins() -> None:
    """Frame 0's command drawn 2 late, frame 1's 0 late, frame 2's 1 late: the bus is a FIFO, so
    frame 1's waits behind frame 0's until frame 2, where both are due and frame 1's wins; frame
    2's is heard at frame 3."""
    rec = Recorder()
    ring = DelayedCommands(CommandTiming((0, 2)), 0, rec.hear, lambda: rec.k)
    draws = iter([2, 0, 1])
    ring._rng = type("R", (), {"integers": lambda self, a, b: next(draws), "random": lambda self: 1.0})()
    for k in range(4):
        rec.k = k
        if k < 3:
            ring.receive([k] * 8)
        ring.release(k, 0.0)
    assert rec.heard == [(2, 1), (3, 2)]
    assert ring.superseded == 1 and ring.applied == 2
    assert ring.stats()["applied_delay"] == {"0": 0, "1": 2, "2": 0}


# -- at the plant/ESC level ---------------------------------------------------------------------------------
class EscLoop:
    """The plant's frame loop without the network: the autopilot's command for frame k goes out on
    a virtual bus, the plant's ESC nodes receive it, the ring releases what is due at k, the bank
    integrates t_k → t_k+1 (instant thrust, so the thrust over the frame is its command's)."""

    def __init__(self, channel: str, timing: CommandTiming | None, seed: int = 0) -> None:
        self.bank = ThrusterBank(ThrusterSpec(), 8, time_constant_s=0.0)
        self.escs = plant_escs(can.Bus(interface="virtual", channel=channel), self.bank)
        self.ap = ThrusterCommander(can.Bus(interface="virtual", channel=channel), clock=lambda: self.bank.t)
        self.k = 0
        self.ring = None
        if timing is not None:
            self.ring = DelayedCommands(timing, seed, self.escs.hear, lambda: self.k)
            self.escs.intercept = self.ring.receive

    def frame(self, u: np.ndarray | None) -> np.ndarray:
        """One frame; the thrust delivered over it."""
        self.escs.poll()
        if u is not None:
            before = self.escs.commands_received
            self.ap.send(u)
            while self.escs.commands_received == before:
                self.escs.poll(timeout=0.01)
        if self.ring is not None:
            self.ring.release(self.k, self.escs.clock())
        self.k += 1
        self.bank.step(DT, self.bank.t)
        return self.bank.thrust_N.copy()

    def close(self) -> None:
        self.escs.close()
        self.ap.close()


def commands(n: int) -> np.ndarray:
    k = np.arange(n)[:, None]
    return 0.6 * np.sin(0.05 * k + np.arange(8))  # a different command every frame, on every thruster


def test_the_thrust_follows_the_command_of_frame_k_only_from_frame_k_plus_d(request) -> None:
    n, timing = 600, CommandTiming((0, 3), 0.05, seed=4)
    u = commands(n)
    ref = EscLoop(request.node.name + "-ref", None)
    emu = EscLoop(request.node.name + "-emu", timing)
    try:
        plain = np.array([ref.frame(u[k]) for k in range(n)])  # today's path: thrust of frame k's command
        late = np.array([emu.frame(u[k]) for k in range(n)])
    finally:
        ref.close()
        emu.close()
    d, lost = replicate(4, n, 0, 3, 0.05)
    src = expected_sources(d, lost, n)
    assert src[0] == -1 or src[0] == 0
    for j in range(n):
        want = plain[src[j]] if src[j] >= 0 else np.zeros(8)
        assert np.array_equal(late[j], want), f"frame {j}: heard frame {src[j]}'s command"
    assert (src < np.arange(n)).sum() > n // 2  # most frames really fly an older command
    assert emu.ring.dropped == int(lost.sum()) > 0


def test_the_esc_hears_a_delayed_command_when_it_is_applied_and_its_timeout_counts_from_then(request) -> None:
    """Commands 2 frames late, then the autopilot falls silent after frame K: its last command is
    heard at K + 2, and the ESC stops the thruster 200 ms after that, not after its arrival."""
    lp = EscLoop(request.node.name, CommandTiming((2, 2)))
    try:
        big = 400
        for _ in range(big):
            lp.frame(np.full(8, 0.5))
        last_arrival = lp.bank.t - DT  # frame K = big - 1's command arrived at t_K
        node = lp.escs.nodes[0]
        assert node.last_command_time == pytest.approx(last_arrival, abs=1e-12)  # hearing frame K - 2's then
        frames = 0
        while lp.bank.commands.any():
            lp.frame(None)
            frames += 1
            assert frames < 1000
        heard_last = last_arrival + 2 * DT
        stopped = lp.bank.t - DT  # the frame whose ESC tick zeroed it
        assert (
            heard_last + ESC_COMMAND_TIMEOUT_S - 1e-9
            <= stopped
            <= heard_last + ESC_COMMAND_TIMEOUT_S + DT + 1e-9
        )
    finally:
        lp.close()


# -- the world file and the plant's flags ------------------------------------------------------------------
BASE = PAPER_WORLD.read_text(encoding="utf-8")


def world(extra: str) -> str:
    return BASE.replace("[plant]\n", "[plant]\n" + extra + "\n", 1)


def test_the_world_file_keys_set_the_timing_and_their_absence_leaves_it_off() -> None:
    assert parse_scenario(BASE).command_timing is None
    sc = parse_scenario(world("command_delay_ticks = [0, 2]\ndropped_command_rate = 0.01\ntiming_seed = 9"))
    assert sc.command_timing == CommandTiming((0, 2), 0.01, 9)
    assert parse_scenario(world("dropped_command_rate = 0.02")).command_timing == CommandTiming((0, 0), 0.02)
    assert sc.plant == parse_scenario(BASE).plant  # the plant's own configuration is untouched


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("command_delay_ticks = 2", "plant.command_delay_ticks must be two integers [min, max]"),
        ("command_delay_ticks = [0, 1.5]", "plant.command_delay_ticks must be two integers"),
        ("command_delay_ticks = [2, 1]", "0 <= min <= max <= 1000"),
        ("command_delay_ticks = [-1, 1]", "0 <= min <= max"),
        ("command_delay_ticks = [0, 5000]", "max <= 1000"),
        ("dropped_command_rate = 1.0", "plant.dropped_command_rate must be a probability in [0, 1)"),
        ("dropped_command_rate = -0.1", "must be a probability in [0, 1)"),
        ('dropped_command_rate = "1%"', "plant.dropped_command_rate must be a number"),
        ("timing_seed = -3", "plant.timing_seed must be a non-negative integer"),
        ("timing_seed = 1.5", "plant.timing_seed must be an integer"),
        ("command_delay = [0, 2]", "unknown key 'command_delay'"),
    ],
)
def test_bad_timing_keys_are_refused_naming_the_key(extra: str, message: str) -> None:
    with pytest.raises(ScenarioError, match=None) as info:
        parse_scenario(world(extra), "w.toml")
    assert message in str(info.value) and str(info.value).startswith("w.toml:")


def test_the_plant_refuses_emulated_timing_in_real_time_and_bad_flags(tmp_path: Path, capsys) -> None:
    timed = tmp_path / "timed.toml"
    timed.write_text(world("command_delay_ticks = [0, 2]"), encoding="utf-8")
    assert plant_cli.main(["--scenario", str(timed), "--realtime"]) == 2
    assert "emulated command timing" in capsys.readouterr().out
    assert (
        plant_cli.main(["--scenario", str(PAPER_WORLD), "--realtime", "--dropped-command-rate", "0.01"]) == 2
    )
    assert "is for lockstep runs" in capsys.readouterr().out
    assert plant_cli.main(["--scenario", str(PAPER_WORLD), "--command-delay-ticks", "3", "1"]) == 2
    assert "--command-delay-ticks must be [min, max]" in capsys.readouterr().out
    assert plant_cli.main(["--scenario", str(PAPER_WORLD), "--dropped-command-rate", "2"]) == 2
    assert "--dropped-command-rate must be a probability" in capsys.readouterr().out


def test_the_flags_override_the_world_keys() -> None:
    sc = parse_scenario(world("command_delay_ticks = [0, 2]\ndropped_command_rate = 0.01"))
    args = plant_cli.build_parser().parse_args(["--timing-seed", "5", "--command-delay-ticks", "1", "1"])
    assert plant_cli.with_timing_overrides(sc, args).command_timing == CommandTiming((1, 1), 0.01, 5)
    none = plant_cli.build_parser().parse_args([])
    assert plant_cli.with_timing_overrides(parse_scenario(BASE), none).command_timing is None


# -- over the full SIL -----------------------------------------------------------------------------------
SIL_S = 2.5  # simulated seconds per run
RATE_HZ = 400.0


def sil_run(d: Path, world_text: str) -> tuple[np.ndarray, dict]:
    """obfn-plant + obfn-autopilot in lockstep on the paper's spiral (armed in AUTO at once)."""
    d.mkdir()
    (d / "world.toml").write_text(world_text, encoding="utf-8")
    (d / "mission.waypoints").write_text(to_wpl(paper_spiral_items(1.0)), encoding="ascii")
    run = fly_lockstep(d, d / "world.toml", d / "mission.waypoints", SIL_S, RATE_HZ, plant_timeout_s=180.0)
    return run.truth, run.stats


@pytest.mark.slow
def test_over_the_sil_another_timing_seed_is_another_run_and_zero_timing_is_todays_run(
    tmp_path: Path,
) -> None:
    timed = "command_delay_ticks = [0, 2]\ndropped_command_rate = 0.01\ntiming_seed = {}"
    today, s_today = sil_run(tmp_path / "today", BASE)
    zero, s_zero = sil_run(
        tmp_path / "zero", world("command_delay_ticks = [0, 0]\ndropped_command_rate = 0.0")
    )
    a1, s_a1 = sil_run(tmp_path / "a1", world(timed.format(5)))
    b, _ = sil_run(tmp_path / "b", world(timed.format(6)))
    n = int(SIL_S * RATE_HZ) + 1
    assert all(len(r) == n for r in (today, zero, a1, b))
    assert s_today["command_timing"] is None
    assert (
        s_zero["command_timing"]["applied_delay"] == {"0": n - 1} and s_zero["command_timing"]["dropped"] == 0
    )
    assert np.array_equal(today, zero)  # the emulation at zero is today's run, every field of every frame
    assert not np.array_equal(a1["commands"], b["commands"])  # another seed: other timing, another run
    assert not np.array_equal(a1["commands"], today["commands"])
    assert np.array_equal(a1["current"], today["current"])  # the current's draws are untouched by the timing
    # the counts are the seed's draws over the commands the plant received (one per frame)
    st = s_a1["command_timing"]
    d, lost = replicate(5, st["received"], 0, 2, 0.01)
    assert st["received"] == n - 1 and st["dropped"] == int(lost.sum())
    assert st["delay_drawn"] == {str(v): int(np.sum((d == v) & ~lost)) for v in range(3)}
    meta = read_record_log(tmp_path / "a1" / "truth.bin")[1]
    assert meta["command_timing"] == {"delay_ticks": [0, 2], "dropped_rate": 0.01, "timing_seed": 5}
    assert "command_timing" not in read_record_log(tmp_path / "today" / "truth.bin")[1]
