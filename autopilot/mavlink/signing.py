"""MAVLink 2 message signing: the key, where it is kept, and what may pass unsigned.

The key (32 bytes) comes from a key file (64 hex digits, mode 0600, written atomically) or from
SETUP_SIGNING received on a link marked trusted; SETUP_SIGNING on any other link is refused. A key
of all zeros turns signing off and removes the file. Once a key is set:
- every outgoing frame is signed;
- an incoming frame must be signed with the key and carry a timestamp newer than the last one of
  its stream (link id, system, component); a new stream may not be older than 60 s;
- only RADIO_STATUS passes unsigned (a radio cannot sign; the vehicle ignores it), and on a
  trusted link SETUP_SIGNING too, so a lost key can be replaced where the key may be set.
  HEARTBEAT does not pass unsigned: a forged heartbeat could otherwise hold off the GCS failsafe.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from autopilot.mavlink.storage import BackgroundWriter
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.signing import KEY_FILE_MODE, KEY_LEN, read_key_file, signing_timestamp

log = logging.getLogger(__name__)


def _allow_unsigned(codec: mavlink.MAVLink, msg_id: int) -> bool:
    if msg_id == mavlink.MAVLINK_MSG_ID_RADIO_STATUS:
        return True
    return msg_id == mavlink.MAVLINK_MSG_ID_SETUP_SIGNING and getattr(codec, "trusted", False)


class SigningManager:
    """Owns the `MAVLinkSigning` state that every link's codec shares."""

    def __init__(self, key_file: Path | None, writer: BackgroundWriter | None) -> None:
        self.key_file = Path(key_file) if key_file is not None else None
        self.writer = writer
        self.state = mavlink.MAVLinkSigning()
        self.state.allow_unsigned_callback = _allow_unsigned
        if self.key_file is not None and self.key_file.exists():
            self._apply(read_key_file(self.key_file), 0)

    @property
    def enabled(self) -> bool:
        return self.state.secret_key is not None

    def _apply(self, key: bytes | None, initial_timestamp: int) -> None:
        s = self.state
        s.secret_key = key
        s.sign_outgoing = key is not None
        s.timestamp = max(s.timestamp, initial_timestamp, signing_timestamp(time.time()))
        s.stream_timestamps.clear()  # a new key starts every stream afresh

    def set_key(self, key: bytes, initial_timestamp: int = 0) -> str:
        """Install (or with all zeros, remove) the key; returns the event text."""
        if len(key) != KEY_LEN:
            raise ValueError(f"signing key must be {KEY_LEN} bytes")
        if not any(key):
            self._apply(None, 0)
            if self.key_file is not None:
                self.key_file.unlink(missing_ok=True)
            return "Signing disabled"
        self._apply(bytes(key), initial_timestamp)
        if self.key_file is not None and self.writer is not None:
            self.writer.submit(self.key_file, key.hex().encode() + b"\n", KEY_FILE_MODE)
        return "Signing key set"

    def tick(self, unix_now: float) -> None:
        """Keep the outgoing timestamp near real time (the spec's 10 µs clock since 2015)."""
        if self.state.secret_key is not None:
            self.state.timestamp = max(self.state.timestamp, signing_timestamp(unix_now))
