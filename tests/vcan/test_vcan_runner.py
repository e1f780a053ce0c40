"""vcan/run.py's host path, run where a kernel with CAN really is: inside the VM. (The host suite's
tests/test_vcan_harness.py covers the VM path with a fake qemu; this covers the other branch.)"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
VCAN0 = Path("/sys/class/net/vcan0")
# What the command sees: vcan0 up, python-can's variables naming it, the opt-in, the buffer limit.
CHECK = (
    'test -d /sys/class/net/vcan0 && test "$CAN_INTERFACE" = socketcan && test "$CAN_CHANNEL" = vcan0 '
    '&& test "$OBFN_VCAN" = 1 && test "$(cat /proc/sys/net/core/rmem_max)" -ge 16777216 && exit 3'
)


def runner(tmp_path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "vcan.run", "--cmd", CHECK, "--cache", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_on_a_kernel_with_can_the_runner_makes_vcan0_runs_the_command_and_removes_it(tmp_path):
    subprocess.run(["ip", "link", "delete", "vcan0"], check=True)
    try:
        done = runner(tmp_path)
        assert done.returncode == 3, done.stdout + done.stderr  # the command's own status comes back
        assert "running on a new vcan0" in done.stdout
        assert not VCAN0.exists()  # it leaves the host as it found it
    finally:
        if not VCAN0.exists():
            subprocess.run(["ip", "link", "add", "dev", "vcan0", "type", "vcan"], check=True)
            subprocess.run(["ip", "link", "set", "up", "vcan0"], check=True)


def test_an_existing_vcan0_is_used_and_kept(tmp_path):
    done = runner(tmp_path)
    assert done.returncode == 3, done.stdout + done.stderr
    assert "running on the existing vcan0" in done.stdout and VCAN0.exists()
