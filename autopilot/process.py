"""What `obfn-autopilot` and `obfn-plant` each do as a process, once, around their loop: the
common flags (`--rt-priority`, `-v`), logging, SCHED_FIFO, a stop event set by SIGINT and SIGTERM,
and freezing the heap built at start-up so that the loop's garbage collections stay small."""

from __future__ import annotations

import argparse
import gc
import logging
import signal
import threading

from autopilot.loop import set_realtime_priority


def add_process_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run under SCHED_FIFO at priority N (1..99; needs CAP_SYS_NICE); 0: normal scheduling",
    )
    p.add_argument("-v", "--verbose", action="store_true")


def configure_logging(args: argparse.Namespace) -> None:
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(name)s: %(message)s"
    )


def start_process(args: argparse.Namespace, log: logging.Logger) -> threading.Event:
    """SCHED_FIFO if `--rt-priority` asks (a warning if refused: the run goes on), and the stop
    event SIGINT and SIGTERM set."""
    if args.rt_priority:
        refused = set_realtime_priority(args.rt_priority)
        if refused:
            log.warning("%s; running with normal scheduling", refused)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def freeze_heap() -> None:
    """Everything built so far is permanent: collect once, then keep it out of later collections."""
    gc.collect()
    gc.freeze()
