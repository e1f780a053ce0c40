"""`make test-vcan`'s harness on the host, without booting a VM: the guest's report and the
verdict drawn from it, the runner with a fake qemu (no report is a failure, a time-out is a
failure, only this run's report counts), the job script's quoting, the kernel-module closure,
the initramfs archive, and that the guest tests are never collected (so never passed) here."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import textwrap
from itertools import pairwise
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # vcan/ is the repository's tooling, not an installed package

from vcan import image, run  # noqa: E402
from vcan.report import GUEST_SETUP_FAILED, ReportError, Verdict, judge, parse_report  # noqa: E402

NONCE = "5f2a9c0e"


def report(**fields: object) -> str:
    base: dict[str, object] = {
        "nonce": NONCE,
        "exit_code": 0,
        "stage": "job",
        "job_start_s": 3.25,
        "job_end_s": 61.5,
        "kernel": "6.1.0-58-amd64",
    }
    base.update(fields)
    return "".join(f"{k}={v}\n" for k, v in base.items() if v is not None)


# --- the report and the verdict ---------------------------------------------------------------


def test_a_good_report_parses():
    r = parse_report(report(exit_code=3), NONCE)
    assert (r.exit_code, r.stage, r.kernel) == (3, "job", "6.1.0-58-amd64")
    assert r.job_s == pytest.approx(58.25)


@pytest.mark.parametrize(
    "text",
    [
        report(nonce="0000"),  # another run's report
        report(exit_code=None),
        report(kernel=None),
        report(exit_code="one"),
        report(exit_code=256),
        report(job_start_s=70.0),  # ends before it starts
        report() + "exit_code=0\n",  # a field twice
        "garbage\n" + report(),
        "",
    ],
)
def test_a_bad_report_is_refused(text):
    with pytest.raises(ReportError):
        parse_report(text, NONCE)


def test_verdicts():
    assert judge(report(), NONCE, 0).verdict is Verdict.PASSED and judge(report(), NONCE, 0).exit_code == 0
    failed = judge(report(exit_code=2), NONCE, 0)
    assert (failed.verdict, failed.exit_code) == (Verdict.FAILED, 2)
    setup = judge(report(exit_code=GUEST_SETUP_FAILED, stage="modules", job_start_s="nan"), NONCE, 0)
    assert (setup.verdict, setup.exit_code) == (Verdict.GUEST_SETUP_FAILED, 1)
    # qemu exits 0 whatever the guest did: no report is a failure, whatever qemu said.
    for status in (0, 1):
        assert (judge(None, NONCE, status).verdict, judge(None, NONCE, status).exit_code) == (
            Verdict.NO_REPORT,
            1,
        )
    assert judge(None, NONCE, 124).verdict is Verdict.TIMED_OUT and judge(None, NONCE, 124).exit_code == 1
    assert judge(report(nonce="stale"), NONCE, 0).verdict is Verdict.BAD_REPORT
    assert all(not v.ok for v in Verdict if v is not Verdict.PASSED)


# --- the runner with a fake qemu --------------------------------------------------------------

FAKE_QEMU = textwrap.dedent("""\
    #!{python}
    # Stands in for qemu-system-x86_64: finds the results share in its -virtfs arguments, as the
    # guest's init would mount it, and does what FAKE_GUEST says.
    import os, pathlib, subprocess, sys, time
    args = sys.argv[1:]
    shares = dict(
        (dict(kv.split("=", 1) for kv in a.split(",")[1:] if "=" in kv)["mount_tag"],
         pathlib.Path(dict(kv.split("=", 1) for kv in a.split(",")[1:] if "=" in kv)["path"]))
        for flag, a in zip(args, args[1:]) if flag == "-virtfs")
    res = shares["results"]
    mode = os.environ["FAKE_GUEST"]
    if mode == "silent":  # the guest died before reporting
        sys.exit(0)
    if mode == "hang":
        time.sleep(60)
    nonce = (res / "nonce").read_text().strip() if mode != "stale" else "from-another-run"
    job = subprocess.run(["sh", str(res / "job.sh")], capture_output=True, text=True)
    (res / "log").write_text(job.stdout + job.stderr)
    (res / "report").write_text(
        f"nonce={{nonce}}\\nexit_code={{job.returncode}}\\nstage=job\\njob_start_s=1.0\\njob_end_s=2.0\\nkernel=fake\\n")
""").format(python=sys.executable)


@pytest.fixture
def fake_vm(tmp_path, monkeypatch):
    """vcan.run.main with a fake qemu and a fake image; the job runs on the host, in tmp_path."""
    qemu = tmp_path / "fake-qemu"
    qemu.write_text(FAKE_QEMU)
    qemu.chmod(0o755)
    kernel = image.Kernel("6.1.0-fake", tmp_path, ())
    monkeypatch.setattr(
        run, "ensure_image", lambda cache: image.Image(kernel, tmp_path / "initramfs.cpio.gz")
    )
    monkeypatch.setattr(run, "precompile", lambda: None)
    monkeypatch.setattr(run, "GUEST_MOUNT", str(tmp_path / "share-in-guest"))

    def main(guest: str, cmd: str, timeout: float = 60.0) -> int:
        monkeypatch.setenv("FAKE_GUEST", guest)
        return run.main(
            [
                "--mode",
                "vm",
                "--qemu",
                str(qemu),
                "--cmd",
                cmd,
                "--before",
                "",
                "--cache",
                str(tmp_path / "cache"),
                "--timeout",
                str(timeout),
            ]
        )

    return main


def test_the_runner_passes_only_on_this_runs_report_of_exit_0(fake_vm, capsys):
    assert fake_vm("ok", "true") == 0
    assert "PASSED" in capsys.readouterr().out
    assert fake_vm("ok", "exit 7") == 7  # a broken guest command fails make test-vcan
    assert fake_vm("silent", "true") == 1  # no report: a failure, though qemu exited 0
    assert "NO REPORT" in capsys.readouterr().out
    assert fake_vm("stale", "true") == 1  # a report with another run's nonce
    assert "BAD REPORT" in capsys.readouterr().out


def test_a_guest_that_hangs_is_killed_by_timeout_and_fails(fake_vm, capsys):
    assert fake_vm("hang", "true", timeout=1.0) == 1
    assert "TIMED OUT" in capsys.readouterr().out


def test_the_job_script_runs_the_command_verbatim_with_the_vcan_environment(tmp_path):
    cmd = """printf '%s|%s|%s\\n' "a b" "$CAN_INTERFACE" "$OBFN_VCAN" > out.txt; exit 3"""
    script = tmp_path / "job.sh"
    script.write_text(
        run.job_script(cmd, tmp_path, run.guest_env({"OPENBLAS_CORETYPE": "Haswell", "SECRET": "x"}))
    )
    assert subprocess.run(["sh", str(script)], env={}, check=False).returncode == 3
    assert (tmp_path / "out.txt").read_text() == "a b|socketcan|1\n"
    text = script.read_text()
    assert "export OPENBLAS_CORETYPE=Haswell" in text and "SECRET" not in text  # only named host variables


def test_qemu_runs_under_timeout_with_tcg_one_cpu_and_no_network(tmp_path):
    img = image.Image(image.Kernel("v", tmp_path, ()), tmp_path / "i.gz")
    argv = run.qemu_argv(img, tmp_path / "share", run.VmConfig(timeout_s=90))
    assert argv[:3] == ["timeout", "--kill-after=10", "90"]
    opts = dict(pairwise(argv[3:]))
    assert opts["-machine"] == "q35,accel=tcg" and opts["-smp"] == "1" and opts["-nic"] == "none"
    shares = [a for flag, a in pairwise(argv) if flag == "-virtfs"]
    assert any("mount_tag=hostroot" in s and "readonly=on" in s and "path=/," in s for s in shares)
    assert any(
        "mount_tag=results" in s and f"path={tmp_path / 'share'}," in s and "readonly" not in s
        for s in shares
    )
    with pytest.raises(ValueError):
        run.VmConfig(timeout_s=0)


# --- the image --------------------------------------------------------------------------------


def test_module_closure_orders_dependencies_first_and_skips_built_ins():
    deps = {
        "vcan": (),
        "can_raw": ("can",),
        "can": (),
        "9p": ("9pnet", "netfs", "fscache"),
        "9pnet": (),
        "netfs": (),
        "fscache": ("netfs",),
        "9pnet_virtio": ("9pnet", "virtio_ring", "virtio"),
        "virtio_ring": (),
        "virtio": (),
    }
    order = image.module_closure(
        deps, ("9pnet_virtio", "9p", "can-raw", "vcan"), builtin=frozenset({"virtio"})
    )
    assert set(order) == set(deps) - {"virtio"}
    assert all(order.index(d) < order.index(m) for m in order for d in deps[m] if d != "virtio")
    with pytest.raises(image.ImageError, match="no module 'overlay'"):
        image.module_closure(deps, ("overlay",))
    with pytest.raises(image.ImageError, match="cycle"):
        image.module_closure({"a": ("b",), "b": ("a",)}, ("a",))


def test_modinfo_depends_is_read_from_the_modinfo_strings():
    blob = b"\x7fELF...\x00license=GPL\x00depends=can-dev,can\x00retpoline=Y\x00name=vcan\x00"
    assert image.modinfo_depends(blob) == ("can_dev", "can")
    assert image.modinfo_depends(b"\x00depends=\x00name=can\x00") == ()


def read_newc(data: bytes) -> list[tuple[str, int, bytes, tuple[int, int]]]:
    """An independent reader of the newc format (header: magic + 13 eight-digit hex fields)."""
    out, pos = [], 0
    while True:
        assert data[pos : pos + 6] == b"070701"
        f = [int(data[pos + 6 + 8 * i : pos + 14 + 8 * i], 16) for i in range(13)]
        mode, size, rdev, namesize = f[1], f[6], (f[9], f[10]), f[11]
        name = data[pos + 110 : pos + 110 + namesize - 1].decode()
        pos = (pos + 110 + namesize + 3) & ~3
        if name == "TRAILER!!!":
            return out
        out.append((name, mode, data[pos : pos + size], rdev))
        pos = (pos + size + 3) & ~3


def test_the_initramfs_archive_holds_init_busybox_links_modules_and_a_console(tmp_path):
    root = tmp_path / "k"
    (root / "modules").mkdir(parents=True)
    for name in ("can", "vcan"):
        (root / "modules" / f"{name}.ko").write_bytes(name.encode() * 3)
    kernel = image.Kernel("v", root, ("can", "vcan"))
    fake_busybox = tmp_path / "busybox"
    fake_busybox.write_text("#!/bin/sh\nprintf 'busybox\\nsh\\ninsmod\\nmount\\n'\n")
    fake_busybox.chmod(0o755)
    applets = image.busybox_applets(fake_busybox)
    assert applets == ("insmod", "mount", "sh")  # never a link named busybox over the binary
    entries = read_newc(image.newc_archive(image.initramfs_entries(kernel, b"#!/bin/sh\n", b"ELF", applets)))
    by_name = {name: (mode, data, rdev) for name, mode, data, rdev in entries}
    assert by_name["init"][1] == b"#!/bin/sh\n" and by_name["init"][0] & 0o111
    assert by_name["bin/busybox"][1] == b"ELF"
    assert by_name["bin/sh"][0] & 0o170000 == 0o120000 and by_name["bin/sh"][1] == b"busybox"
    assert by_name["dev/console"][0] & 0o170000 == 0o020000 and by_name["dev/console"][2] == (5, 1)
    assert by_name["lib/modules/vcan.ko"][1] == b"vcanvcanvcan"
    assert by_name["lib/modules/load-order"][1] == b"can\nvcan\n"
    assert struct.calcsize("=IB3x8s") == 16  # struct can_frame, as the guest tests write it


# --- the guest tests stay out of `make test` ----------------------------------------------------


def _collect(env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", "tests/vcan"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )


def test_the_guest_tests_are_not_collected_without_opting_in():
    env = {k: v for k, v in os.environ.items() if k != "OBFN_VCAN"}
    done = _collect(env)
    assert done.returncode == 5, done.stdout + done.stderr  # pytest: no tests collected (not "passed")


def test_opting_in_without_a_usable_vcan0_is_an_error():
    done = _collect({**os.environ, "OBFN_VCAN": "1"})
    if run.vcan_present():  # a CAN host with vcan0: they are collected and will really run
        assert done.returncode == 0 and "test_vcan_sil.py" in done.stdout, done.stdout + done.stderr
    else:
        assert done.returncode == 4 and "vcan0 is not usable" in done.stderr, done.stdout + done.stderr
