"""MAVLink 2 signing conventions both ends share: the timestamp clock and the key file format.

The timestamp is 10 µs units since 2015-01-01 00:00:00 UTC (MAVLink 2 signing spec). A key file
holds the 32-byte key as 64 hex digits (mode 0600); the vehicle keeps its key in one, and
`obfn-gcs` reads the same format.
"""

from __future__ import annotations

from pathlib import Path

SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01 00:00:00 UTC
KEY_LEN = 32
KEY_FILE_MODE = 0o600


def signing_timestamp(unix_s: float) -> int:
    """MAVLink signing timestamp: 10 µs units since 2015-01-01."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * 100_000))


def read_key_file(path: Path) -> bytes:
    """The key in a key file; ValueError if the file is not 64 hex digits."""
    text = Path(path).read_text(encoding="ascii", errors="replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ValueError(f"signing key file {path}: not hexadecimal") from None
    if len(key) != KEY_LEN:
        raise ValueError(f"signing key file {path}: {len(key)} bytes, need {KEY_LEN}")
    return key
