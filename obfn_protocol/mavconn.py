"""pymavlink `mavutil` connections that speak the OBFN dialect.

pymavlink's `mavutil` chooses a dialect by name only: `mavlink_connection(..., dialect=NAME)` and
`set_dialect(NAME)` import `pymavlink.dialects.v20.NAME` (or generate it into pymavlink's own
package directory). A dialect outside pymavlink can reach them only by being put into pymavlink's
package (a file in site-packages, or a `sys.modules` entry under `pymavlink.dialects.v20`): a global
change of someone else's package, which this project does not make.

The honest way is the one a `mavfile` is built on: it parses and encodes everything with its `.mav`
attribute, a `MAVLink` object of some dialect module. `attach(conn)` gives the connection an
`obfn.MAVLink` in place of the one mavutil made, carrying over the ids, callbacks and the
robust-parsing setting, and marks the link MAVLink 2 so mavutil's protocol auto-switch (which
would build a fresh common-dialect `.mav` on the first MAVLink 2 frame) never runs. mavutil's
module-level dialect stays pymavlink's `common`; it is used there only for common constants. Messages
received on the connection are then instances of `obfn_protocol.dialect.obfn` classes, and
`conn.mav.funnel_encode(...)` and the like exist.

`open_connection` does both steps; `mavutil` itself is imported on first use (it loads pymavlink's
"all" dialect, a noticeable part of a command line tool's start-up).
"""

from __future__ import annotations

import os
from typing import Any

from obfn_protocol.dialect import obfn


def _mavutil() -> Any:
    os.environ.setdefault("MAVLINK20", "1")  # mavutil's own dialect module: MAVLink 2
    # mavutil's default dialect would be pymavlink's "all": common is enough and loads faster.
    os.environ.setdefault("MAVLINK_DIALECT", "common")
    from pymavlink import mavutil

    return mavutil


def attach(conn: Any) -> Any:
    """Make a mavutil connection (`mavfile`) parse and encode with the OBFN dialect; returns it."""
    old = conn.mav
    mav = obfn.MAVLink(conn, srcSystem=old.srcSystem, srcComponent=old.srcComponent)
    mav.robust_parsing = old.robust_parsing
    mav.callback, mav.callback_args, mav.callback_kwargs = (
        old.callback,
        old.callback_args,
        old.callback_kwargs,
    )
    mav.send_callback, mav.send_callback_args, mav.send_callback_kwargs = (
        old.send_callback,
        old.send_callback_args,
        old.send_callback_kwargs,
    )
    conn.mav = mav
    conn.WIRE_PROTOCOL_VERSION = obfn.WIRE_PROTOCOL_VERSION  # "2.0": no auto-switch to a new .mav
    return conn


def open_connection(device: str, **kwargs: Any) -> Any:
    """`mavutil.mavlink_connection(device, **kwargs)` with the OBFN dialect attached."""
    mavutil = _mavutil()
    return attach(mavutil.mavlink_connection(device, **kwargs))


def mavutil_module() -> Any:
    """pymavlink's `mavutil` (imported with MAVLink 2 and the common dialect as its defaults)."""
    return _mavutil()
