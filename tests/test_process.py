"""The processes' real-time scheduling (`autopilot.process`): `obfn-autopilot` and `obfn-plant`
run their real-time loop under SCHED_FIFO by default (ArduPilot's Linux main-loop priority 12,
the plant 11), threads started later run under normal scheduling, and a bad priority is refused
at the command line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from autopilot import cli as autopilot_cli
from autopilot.process import PLANT_REALTIME_PRIORITY, REALTIME_PRIORITY
from sil_plant import cli as plant_cli

CAP_SYS_NICE = 23


def _may_use_fifo(priority: int) -> bool:
    """What the kernel will grant this user: CAP_SYS_NICE in the effective set, or an RTPRIO limit."""
    import resource

    with open("/proc/self/status", encoding="ascii") as f:
        cap = next(int(line.split()[1], 16) for line in f if line.startswith("CapEff:"))
    return bool(cap >> CAP_SYS_NICE & 1) or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= priority


@pytest.mark.skipif(sys.platform != "linux", reason="SCHED_FIFO and /proc are Linux's")
def test_the_loop_thread_gets_sched_fifo_and_threads_started_after_it_do_not() -> None:
    """In a child process (the test's own scheduling stays as it is): the loop's thread under
    SCHED_FIFO 12 when the kernel allows it, else normal scheduling with the refusal said; a thread
    started afterwards (a log writer opened late) never inherits the loop's priority."""
    script = textwrap.dedent("""
        import argparse, json, logging, os, threading
        from autopilot.process import enter_realtime
        said = enter_realtime(argparse.Namespace(rt_priority=12), logging.getLogger("t"))
        got = {}
        def later():
            got["policy"] = os.sched_getscheduler(0)
        t = threading.Thread(target=later); t.start(); t.join()
        print(json.dumps({"said": said, "loop": os.sched_getscheduler(0),
                          "prio": os.sched_getparam(0).sched_priority, "later": got["policy"]}))
    """)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    fifo = os.SCHED_FIFO | os.SCHED_RESET_ON_FORK
    if _may_use_fifo(REALTIME_PRIORITY):
        assert (r["said"], r["loop"], r["prio"]) == ("SCHED_FIFO 12", fifo, 12), r
    else:
        assert r["said"].startswith("normal scheduling (SCHED_FIFO 12 refused"), r
        assert r["loop"] == os.SCHED_OTHER, r
    assert r["later"] == os.SCHED_OTHER, r


def test_normal_scheduling_when_asked_for_priority_0() -> None:
    import argparse
    import logging

    from autopilot.process import enter_realtime

    before = os.sched_getscheduler(0)
    assert enter_realtime(argparse.Namespace(rt_priority=0), logging.getLogger("t")) == "normal scheduling"
    assert os.sched_getscheduler(0) == before


def test_the_defaults_are_ardupilots_main_loop_and_one_below_it_for_the_plant() -> None:
    assert autopilot_cli.build_parser().parse_args([]).rt_priority == REALTIME_PRIORITY == 12
    assert (
        plant_cli.build_parser().parse_args(["--scenario", "x"]).rt_priority == PLANT_REALTIME_PRIORITY == 11
    )


@pytest.mark.parametrize("value", ["100", "-1", "high"])
def test_a_priority_out_of_range_is_refused_at_the_command_line(
    value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    for parser in (autopilot_cli.build_parser(), plant_cli.build_parser()):
        with pytest.raises(SystemExit) as exc:
            parser.parse_args(["--rt-priority", value])
        assert exc.value.code == 2
        assert "--rt-priority" in capsys.readouterr().err
