"""Record the whole thruster bus with python-can's rotating logger (candump `.log`, or .asc/.blf).

The recorder is one more listener on the bus with its own connection and python-can's `Notifier`
thread, so logging never runs in a node's loop; on every interface it hears all nodes' frames
(udp_multicast and socketcan deliver every frame to every socket, the virtual bus to every other
instance). Text logs (.log, .asc, .csv) are line-buffered, so a killed run keeps every frame but
the one being written (a .blf loses its open compressed block). Read it back with `can.LogReader`
or `python -m thruster_bus.decode FILE`.
"""

from __future__ import annotations

import argparse
import io
import signal
import sys
import threading
from pathlib import Path
from types import TracebackType

import can

from thruster_bus.bus import BusConfig, add_bus_arguments, config_from_args, open_bus

DEFAULT_MAX_BYTES = 64 * 1024 * 1024  # rotate at 64 MiB (about 25 min of a 400 Hz run)


class _Writer(can.Listener):
    """Hands frames to the logger and makes each text log file line-buffered.

    Line buffering (set again on every file the rotation opens) writes each frame's line through
    to the file as it is logged, so a killed run keeps every frame but the one being written. Its
    `stop` leaves the logger open, so that `BusRecorder.stop` can still write the frames queued
    when the Notifier thread ended.
    """

    def __init__(self, logger: can.SizedRotatingLogger) -> None:
        self.logger = logger
        self._prepared: object = None

    def on_message_received(self, msg: can.Message) -> None:
        self.logger.on_message_received(msg)
        writer = self.logger.writer
        if writer is not self._prepared:
            file = getattr(writer, "file", None)
            if isinstance(file, io.TextIOWrapper):
                file.reconfigure(line_buffering=True)
                file.flush()
            self._prepared = writer

    def stop(self) -> None:
        pass


class BusRecorder:
    """`with BusRecorder(config, "run/can.log"):` logs every frame until the block ends."""

    def __init__(self, config: BusConfig, path: str | Path, max_bytes: int = DEFAULT_MAX_BYTES) -> None:
        if max_bytes < 0:
            raise ValueError("max_bytes must be >= 0 (0: never rotate)")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.bus = open_bus(config)
        self.logger = can.SizedRotatingLogger(base_filename=str(self.path), max_bytes=max_bytes)
        self._writer = _Writer(self.logger)
        self.notifier = can.Notifier(self.bus, [self._writer], timeout=0.1)

    def stop(self) -> None:
        """Stop the listener thread, write what the bus still holds, close the file."""
        self.notifier.stop()
        while True:
            try:
                msg = self.bus.recv(0.0)
            except can.CanOperationError:  # a datagram that is not a frame
                continue
            if msg is None:
                break
            self.logger.on_message_received(msg)
        self.logger.stop()
        self.bus.shutdown()

    def __enter__(self) -> BusRecorder:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    """`python -m thruster_bus.recorder OUT.log [--max-bytes N] [bus flags]`: record until stopped."""
    parser = argparse.ArgumentParser(prog="can-record", description="Record the thruster bus (candump .log).")
    parser.add_argument("out", help="log file; the suffix picks the format (.log, .asc, .blf, .csv)")
    parser.add_argument(
        "--max-bytes", type=int, default=DEFAULT_MAX_BYTES, help="rotate at this size (0: never)"
    )
    add_bus_arguments(parser)
    args = parser.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        recorder = BusRecorder(config_from_args(args), args.out, args.max_bytes)
    except (ValueError, can.CanError, OSError) as exc:
        print(f"can-record: {exc}", file=sys.stderr)
        return 2
    try:
        stop.wait()
    finally:
        recorder.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
