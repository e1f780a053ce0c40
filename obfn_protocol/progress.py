"""One progress bar for every command line of the project (the demo, the campaign, `obfn-gcs`).

On a terminal it is tqdm's bar, redrawn in place (tqdm's own 0.1 s pace). When the stream is not a
terminal (a log file, a pipe, CI) tqdm would still write each redraw after a carriage return, so a
log would hold thousands of frames on one line; here the bar then prints one plain line at most
every `LOG_INTERVAL_S` seconds (and at the end), each ending in a newline. tqdm is imported only
when a bar is made.
"""

from __future__ import annotations

import sys
from typing import Any, TextIO

LOG_INTERVAL_S = 5.0  # not a terminal: at most one line this often
TERMINAL_INTERVAL_S = 0.1  # a terminal: tqdm's default redraw period


def is_terminal(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a closed or a bare stream
        return False


class _Lines:
    """A stream for tqdm that turns each redraw ("\\r" + bar) into one line of its own."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream

    def write(self, text: str) -> None:
        line = text.replace("\r", "").strip()
        if line:  # a clear ("\r" + spaces) or a bare newline writes nothing
            self.stream.write(line + "\n")

    def flush(self) -> None:
        self.stream.flush()


def progress_bar(*, file: TextIO | None = None, **kwargs: Any) -> Any:
    """A `tqdm.tqdm(**kwargs)` on `file` (default stderr) that redraws in place on a terminal and
    prints a line now and then otherwise (see the module docstring)."""
    from tqdm import tqdm

    stream = sys.stderr if file is None else file
    if is_terminal(stream):
        kwargs.setdefault("mininterval", TERMINAL_INTERVAL_S)
        return tqdm(file=stream, **kwargs)
    kwargs.setdefault("mininterval", LOG_INTERVAL_S)
    kwargs.setdefault("maxinterval", max(10.0, kwargs["mininterval"]))
    kwargs["dynamic_ncols"] = False
    kwargs.setdefault("ncols", 100)
    kwargs.setdefault("ascii", True)  # a log viewer may not show the block characters
    return tqdm(file=_Lines(stream), **kwargs)
