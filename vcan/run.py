"""`make test-vcan`: run a command with a real SocketCAN vcan0, on the host if its kernel has CAN,
else inside a small qemu VM whose kernel has (vcan/README.md).

    python -m vcan.run [--mode auto|host|vm] [--cmd 'COMMAND'] [--before 'COMMAND'] [--timeout S]

`--before` runs first, on the host (default with the default command: the SIL reference run over
udp_multicast that tests/vcan/test_vcan_sil.py compares against). Both run from the repository
root under `sh -c`, with OBFN_VCAN_SHARE naming a directory both see (the VM's results share).
The command gets OBFN_VCAN=1 (it opts the tests under tests/vcan in), CAN_INTERFACE=socketcan and
CAN_CHANNEL=vcan0 (python-can's own variables, which `thruster_bus.bus.BusConfig.resolve` reads).
Exit status: the command's (or the host step's, if that failed), or 1 when the VM gave no
trustworthy report (`vcan.report`).
"""

from __future__ import annotations

import argparse
import os
import secrets
import shlex
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Self, TextIO

from vcan.image import QEMU, Image, ImageError, ensure_image
from vcan.report import Outcome, judge

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CMD = ".venv/bin/python -m pytest -q -rA -p no:cacheprovider -p no:hypothesispytest tests/vcan"
DEFAULT_BEFORE = ".venv/bin/python tests/vcan/sil_spiral.py --reference"
VCAN = "vcan0"
# NUMBA_DISABLE_JIT: the guest runs eq. (1)'s kernels as the Python they are compiled from
# (autopilot/vehicle/kernels.py; bit for bit the same, tests/test_kernels.py): the host's compiled
# cache is for the host's CPU, and compiling under TCG emulation would take minutes per process.
GUEST_ENV = {"OBFN_VCAN": "1", "CAN_INTERFACE": "socketcan", "CAN_CHANNEL": VCAN, "NUMBA_DISABLE_JIT": "1"}
GUEST_BASE_ENV = {
    "PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
    "HOME": "/root",
    "LANG": "C.UTF-8",
    "TERM": "dumb",
    "OPENBLAS_NUM_THREADS": "1",
}
PASS_ENV = ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "CI", "PYTHONHASHSEED")  # host values the guest keeps
GUEST_MOUNT = "/run/obfn-vcan"  # where vcan/init mounts the results share inside the guest
KEEP_RUNS = 3
PROJECT_SOURCES = (
    "autopilot",
    "obfn_protocol",
    "sil_plant",
    "thruster_bus",
    "ground_tools",
    "testkit",
    "tests",
    "vcan",
    "bench",
)
RMEM_MAX = Path("/proc/sys/net/core/rmem_max")
RMEM_MAX_BYTES = 16 * 1024 * 1024  # what vcan/init sets: lets open_bus's SO_RCVBUF take effect


class VcanUnavailable(RuntimeError):
    """--mode host on a host that has no vcan0 and cannot make one."""


class Mode(Enum):
    AUTO = "auto"  # host if it has (or can make) vcan0, else VM
    HOST = "host"
    VM = "vm"


@dataclass(frozen=True)
class VmConfig:
    timeout_s: float = 1200.0
    memory_mb: int = 1536
    qemu: str = QEMU
    kill_after_s: float = 10.0
    cpu: str = "max"  # the emulated CPU model (qemu -cpu)

    def __post_init__(self) -> None:
        if not self.timeout_s > 0:
            raise ValueError(f"timeout must be positive, got {self.timeout_s}")
        if self.memory_mb < 256:
            raise ValueError(f"guest memory must be at least 256 MB, got {self.memory_mb}")


# --- host path --------------------------------------------------------------------------------


def kernel_has_can() -> bool:
    """A CAN_RAW socket opens (the kernel loads `can` on demand if it is a module)."""
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError):
        return False
    return True


def vcan_present(name: str = VCAN) -> bool:
    return (Path("/sys/class/net") / name).exists()


def _ip(*args: str) -> bool:
    return subprocess.run(["ip", "link", *args], capture_output=True, check=False).returncode == 0


def make_vcan(name: str = VCAN) -> bool:
    """Create and bring up vcan `name` (root); False if this kernel or user cannot."""
    if not _ip("add", "dev", name, "type", "vcan"):
        return False
    if not _ip("set", "up", name):
        _ip("delete", name)
        return False
    return True


class _RaisedRmemMax:
    """net.core.rmem_max raised to RMEM_MAX_BYTES for the run (as in the guest), then put back."""

    def __init__(self) -> None:
        self.old: int | None = None

    def __enter__(self) -> Self:
        try:
            current = int(RMEM_MAX.read_text())
            if current < RMEM_MAX_BYTES:
                RMEM_MAX.write_text(str(RMEM_MAX_BYTES))
                self.old = current
        except OSError:
            print(
                f"vcan: cannot raise {RMEM_MAX} (not root): bursts may overflow the bus's receive buffer",
                flush=True,
            )
        return self

    def __exit__(self, *_: object) -> None:
        if self.old is not None:
            RMEM_MAX.write_text(str(self.old))


def run_host(cmd: str, before: str | None, share: Path, made: bool, timeout_s: float) -> int:
    """Run `before` and then `cmd` (under `timeout`) over the host's vcan0 (removed after if `made`
    for this run)."""
    print(
        f"vcan: host kernel has CAN; running on {'a new' if made else 'the existing'} {VCAN}: {cmd}",
        flush=True,
    )
    env = {**os.environ, "OBFN_VCAN_SHARE": str(share)}
    try:
        with _RaisedRmemMax():
            if before and (status := run_before(before, share)) != 0:
                return status
            return subprocess.run(
                ["timeout", "--kill-after=10", f"{timeout_s:g}", "sh", "-c", cmd],
                cwd=ROOT,
                env={**env, **GUEST_ENV},
                check=False,
            ).returncode
    finally:
        if made:
            _ip("delete", VCAN)


def run_before(before: str, share: Path) -> int:
    """The host step, with OBFN_VCAN_SHARE=share; its status (0: go on)."""
    print(f"vcan: host step: {before}", flush=True)
    status = subprocess.run(
        ["sh", "-c", before],
        cwd=ROOT,
        env={**os.environ, "OBFN_VCAN_SHARE": str(share)},
        stdin=subprocess.DEVNULL,
        check=False,
    ).returncode
    if status != 0:
        print(f"vcan: FAILED: the host step exited {status}", flush=True)
    return status


# --- VM path ----------------------------------------------------------------------------------


def job_script(cmd: str, cwd: Path, env: Mapping[str, str]) -> str:
    """The script vcan/init runs chrooted in the guest (from the results share)."""
    exports = "\n".join(f"export {k}={shlex.quote(v)}" for k, v in sorted(env.items()))
    return (
        f"#!/bin/sh\n# written by vcan/run.py for one VM run\n{exports}\n"
        f"cd {shlex.quote(str(cwd))} || exit 125\nexec /bin/sh -c {shlex.quote(cmd)}\n"
    )


def guest_env(host_env: Mapping[str, str]) -> dict[str, str]:
    passed = {k: host_env[k] for k in PASS_ENV if k in host_env}
    return {**GUEST_BASE_ENV, **passed, **GUEST_ENV, "OBFN_VCAN_SHARE": GUEST_MOUNT, "OBFN_VCAN_VM": "1"}


def qemu_argv(image: Image, run_dir: Path, cfg: VmConfig) -> list[str]:
    """qemu under `timeout`: TCG (KVM hangs here), one CPU, no network, the host's / read-only and
    the run directory writable over virtio-9p, console on stdio."""
    return [
        "timeout",
        f"--kill-after={cfg.kill_after_s:g}",
        f"{cfg.timeout_s:g}",
        cfg.qemu,
        "-machine",
        "q35,accel=tcg",
        "-cpu",
        cfg.cpu,
        "-smp",
        "1",
        "-m",
        str(cfg.memory_mb),
        "-nodefaults",
        "-no-user-config",
        "-display",
        "none",
        "-monitor",
        "none",
        "-serial",
        "stdio",
        "-no-reboot",
        "-nic",
        "none",
        "-kernel",
        str(image.kernel.vmlinuz),
        "-initrd",
        str(image.initramfs),
        "-append",
        "console=ttyS0 quiet panic=-1",
        "-virtfs",
        "local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap,id=hostroot",
        "-virtfs",
        f"local,path={str(run_dir).replace(',', ',,')},mount_tag=results,security_model=none,id=results",
    ]


def new_run_dir(cache: Path) -> Path:
    """A fresh directory for one run (the VM's results share), the last KEEP_RUNS kept."""
    runs = cache / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    for old in sorted(runs.iterdir(), key=lambda d: d.stat().st_mtime)[: -(KEEP_RUNS - 1) or None]:
        shutil.rmtree(old, ignore_errors=True)
    return Path(tempfile.mkdtemp(prefix=time.strftime("%Y%m%dT%H%M%S-"), dir=runs))


def boot(argv: Sequence[str], run_dir: Path, nonce: str, out: TextIO = sys.stdout) -> Outcome:
    """Run qemu (`argv`), echo the job's log as it grows, and judge the report it left."""
    log = run_dir / "log"
    shown = 0

    def echo() -> None:
        nonlocal shown
        if log.is_file():
            with log.open("rb") as f:
                f.seek(shown)
                chunk = f.read()
            shown += len(chunk)
            out.write(chunk.decode(errors="replace"))
            out.flush()

    proc = subprocess.Popen(list(argv), stdin=subprocess.DEVNULL)
    try:
        while True:
            try:
                status = proc.wait(timeout=0.5)
                break
            except subprocess.TimeoutExpired:
                echo()
    finally:
        if proc.poll() is None:  # interrupted: `timeout` passes SIGTERM on to qemu
            proc.terminate()
            try:
                proc.wait(timeout=15.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    echo()
    report = run_dir / "report"
    return judge(report.read_text() if report.is_file() else None, nonce, status)


def run_vm(cmd: str, run_dir: Path, image: Image, cfg: VmConfig, cwd: Path = ROOT) -> Outcome:
    nonce = secrets.token_hex(16)
    (run_dir / "nonce").write_text(nonce + "\n")
    (run_dir / "job.sh").write_text(job_script(cmd, cwd, guest_env(os.environ)))
    print(
        f"vcan: booting kernel {image.kernel.version} under qemu TCG (-smp 1, no network, time-out "
        f"{cfg.timeout_s:g} s); guest runs: {cmd}",
        flush=True,
    )
    return boot(qemu_argv(image, run_dir, cfg), run_dir, nonce)


def precompile() -> None:
    """Byte-compile the project's sources on the host (as its Python would, into __pycache__): the
    guest's root is read-only, so what it compiles lives only in its tmpfs overlay, for one boot,
    and compiling under emulation costs seconds per process."""
    dirs = [d for d in PROJECT_SOURCES if (ROOT / d).is_dir()]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    subprocess.run(
        [sys.executable, "-m", "compileall", "-q", "-j", "0", *dirs],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        env=env,
        check=False,
    )


def choose_mode(mode: Mode) -> tuple[Mode, bool]:
    """Where to run, and whether vcan0 was created for this run (host mode only)."""
    if mode is Mode.VM:
        return mode, False
    if vcan_present():
        return Mode.HOST, False
    if (mode is Mode.HOST or kernel_has_can()) and make_vcan():
        return Mode.HOST, True
    if mode is Mode.HOST:
        raise VcanUnavailable(
            f"cannot create {VCAN} (needs root and CONFIG_CAN_VCAN); by hand:\n"
            f"  sudo ip link add dev {VCAN} type vcan && sudo ip link set up {VCAN}\n"
            "or boot the VM: --mode vm"
        )
    return Mode.VM, False


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vcan.run", description=__doc__.split("\n\n")[0])
    parser.add_argument("--mode", choices=[m.value for m in Mode], default=Mode.AUTO.value)
    parser.add_argument("--cmd", default=None, help=f"command to run (default: {DEFAULT_CMD})")
    parser.add_argument(
        "--before",
        default=None,
        help=f"host step first (default with the default command: {DEFAULT_BEFORE}; '' for none)",
    )
    parser.add_argument("--timeout", type=float, default=VmConfig.timeout_s, help="VM wall-clock limit, s")
    parser.add_argument("--memory", type=int, default=VmConfig.memory_mb, help="guest memory, MB")
    parser.add_argument("--cache", type=Path, default=ROOT / ".cache" / "vcan")
    parser.add_argument("--cpu", default=VmConfig.cpu, help="emulated CPU model (qemu -cpu)")
    parser.add_argument("--qemu", default=QEMU, help=argparse.SUPPRESS)  # the harness test's fake qemu
    args = parser.parse_args(argv)
    cmd = DEFAULT_CMD if args.cmd is None else args.cmd
    before = (DEFAULT_BEFORE if args.cmd is None else "") if args.before is None else args.before
    if not cmd.strip():
        parser.error("--cmd must not be empty")
    try:
        cfg = VmConfig(args.timeout, args.memory, args.qemu, cpu=args.cpu)
    except ValueError as exc:
        parser.error(str(exc))
    t0 = time.monotonic()
    cache = args.cache.resolve()
    try:
        mode, made = choose_mode(Mode(args.mode))
    except VcanUnavailable as exc:
        print(f"vcan: {exc}", flush=True)
        return 1
    run_dir = new_run_dir(cache)
    print(f"vcan: shared directory {run_dir}", flush=True)
    if mode is Mode.HOST:
        return run_host(cmd, before.strip() or None, run_dir, made, cfg.timeout_s)
    try:
        image = ensure_image(cache)
    except ImageError as exc:
        print(f"vcan: FAILED: cannot build the VM: {exc}", flush=True)
        return 1
    if before.strip() and (status := run_before(before, run_dir)) != 0:
        return status
    precompile()
    outcome = run_vm(cmd, run_dir, image, cfg)
    guest = (
        f"; guest: job started {outcome.report.job_start_s:.1f} s after boot, ran {outcome.report.job_s:.1f} s"
        if outcome.report is not None and outcome.report.stage == "job"
        else ""
    )
    print(
        f"vcan: {outcome.verdict.value.upper()}: {outcome.message} ({time.monotonic() - t0:.1f} s wall{guest})",
        flush=True,
    )
    return outcome.exit_code


if __name__ == "__main__":
    raise SystemExit(main())
