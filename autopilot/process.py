"""What `obfn-autopilot` and `obfn-plant` each do as a process, once, around their loop: the
common flags (`--rt-priority`, `-v`), logging, a stop event set by SIGINT and SIGTERM, freezing
the heap built at start-up so that the loop's garbage collections stay small, and SCHED_FIFO for
the loop's thread in real time (by default, as ArduPilot's Linux HAL runs its main loop)."""

from __future__ import annotations

import argparse
import gc
import logging
import signal
import threading

from autopilot.loop import set_realtime_priority

REALTIME_PRIORITY = 12  # ArduPilot's Linux HAL: APM_LINUX_MAIN_PRIORITY, its main loop's SCHED_FIFO
PLANT_REALTIME_PRIORITY = 11  # the simulated world one below the vehicle's loop


def _priority(text: str) -> int:
    n = int(text)
    if not 0 <= n <= 99:
        raise argparse.ArgumentTypeError(f"SCHED_FIFO priority must be 0 (off) or 1..99, got {n}")
    return n


def add_process_arguments(p: argparse.ArgumentParser, default_rt_priority: int = REALTIME_PRIORITY) -> None:
    p.add_argument(
        "--rt-priority",
        type=_priority,
        default=default_rt_priority,
        metavar="N",
        help=f"with --realtime, run the loop under SCHED_FIFO at priority N (1..99; needs CAP_SYS_NICE; "
        f"refused, the run goes on with a warning); 0: normal scheduling; default {default_rt_priority} "
        "(lockstep: unused)",
    )
    p.add_argument("-v", "--verbose", action="store_true")


def configure_logging(args: argparse.Namespace) -> None:
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(name)s: %(message)s"
    )


def start_process() -> threading.Event:
    """The stop event SIGINT and SIGTERM set."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def enter_realtime(args: argparse.Namespace, log: logging.Logger) -> str:
    """Just before a real-time loop starts, on its thread (the log writers already run, under normal
    scheduling): SCHED_FIFO at `--rt-priority` (0: none). Returns what the loop runs under, for the
    start-up line; a refusal is a warning and the run goes on (lockstep runs never call this)."""
    priority = args.rt_priority
    if not priority:
        return "normal scheduling"
    refused = set_realtime_priority(priority)
    if refused:
        log.warning("%s; running with normal scheduling", refused)
        return f"normal scheduling ({refused})"
    return f"SCHED_FIFO {priority}"


def freeze_heap() -> None:
    """Everything built so far is permanent: collect once, then keep it out of later collections."""
    gc.collect()
    gc.freeze()
