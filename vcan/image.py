"""The VM image for `make test-vcan`: host tools, Debian's stock kernel in the cache, the initramfs.

    python -m vcan.image --cache .cache/vcan          (what `make vcan-cache` runs)

* Host tools: `qemu-system-x86` and `busybox-static` from Debian, installed with
  `--no-install-recommends` when missing (`apt-get update` first).
* Kernel: the package `linux-image-amd64` depends on (`apt-cache depends`; the name changes with
  point releases), fetched with `apt-get download` into the cache and never installed. Of its
  ~400 MB only `boot/vmlinuz-*` and the modules the guest needs are unpacked: the dependency
  closure (read from each module's `.modinfo` "depends=") of MODULE_ROOTS.
* Initramfs: static busybox and its applet links, those modules with their load order, and
  vcan/init, as a gzip'd newc cpio written here (no cpio or kmod package needed). Its file name
  carries a hash of its inputs, so a changed init or kernel makes a new one.

The cache is `<cache>/debs/*.deb`, `<cache>/kernel/<version>/` (written whole, then renamed into
place) and `<cache>/initramfs-<hash>.cpio.gz`. A warm cache needs no network and no apt.
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import os
import re
import shutil
import subprocess
import tarfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

KERNEL_META_PACKAGE = "linux-image-amd64"
HOST_PACKAGES = ("qemu-system-x86", "busybox-static")
QEMU = "qemu-system-x86_64"
BUSYBOX = Path("/bin/busybox")
INIT_SCRIPT = Path(__file__).with_name("init")
# What the guest loads, in this order after their dependencies: virtio PCI transport, the two 9p
# shares, the tmpfs overlay over the read-only root, and SocketCAN with the vcan driver.
MODULE_ROOTS = ("virtio_pci", "9pnet_virtio", "9p", "overlay", "can_raw", "vcan")
FORMAT_VERSION = b"obfn-vcan-initramfs 1"
_MODULE_PATH = re.compile(r"^\./(?:usr/)?lib/modules/(?P<version>[^/]+)/(?P<rel>kernel/[^\x00]+\.ko)$")
_VMLINUZ_PATH = re.compile(r"^\./boot/vmlinuz-(?P<version>.+)$")
_DEPENDS = re.compile(rb"(?:^|\x00)depends=([^\x00]*)\x00")


class ImageError(RuntimeError):
    """The image cannot be made here (missing tool, no apt, a module missing from the kernel)."""


@dataclass(frozen=True)
class Kernel:
    """An unpacked kernel in the cache: vmlinuz and the guest's modules in load order."""

    version: str
    root: Path
    modules: tuple[str, ...]  # module names, dependencies first

    @property
    def vmlinuz(self) -> Path:
        return self.root / "vmlinuz"

    def module_file(self, name: str) -> Path:
        return self.root / "modules" / f"{name}.ko"


@dataclass(frozen=True)
class Image:
    kernel: Kernel
    initramfs: Path


def module_name(file_name: str) -> str:
    """The kernel's name for a module file: basename without .ko, '-' read as '_'."""
    return Path(file_name).name.removesuffix(".ko").replace("-", "_")


def modinfo_depends(blob: bytes) -> tuple[str, ...]:
    """The `depends=` list of a module's .modinfo section (empty when it has none)."""
    found = _DEPENDS.search(blob)
    if found is None or not found.group(1):
        return ()
    return tuple(module_name(n.decode()) for n in found.group(1).split(b","))


def module_closure(
    depends: Mapping[str, Sequence[str]], roots: Iterable[str], builtin: frozenset[str] = frozenset()
) -> tuple[str, ...]:
    """The modules `roots` need, each after its dependencies (a depth-first post-order).

    Built-in names need no module; a name that is neither a module nor built in is an ImageError.
    """
    order: list[str] = []
    seen: set[str] = set()

    def visit(name: str, chain: tuple[str, ...]) -> None:
        if name in seen or name in builtin:
            return
        if name in chain:
            raise ImageError(f"module dependency cycle: {' -> '.join(chain + (name,))}")
        if name not in depends:
            raise ImageError(f"kernel has no module {name!r} (needed by {' -> '.join(chain) or 'the guest'})")
        for dep in depends[name]:
            visit(dep, chain + (name,))
        seen.add(name)
        order.append(name)

    for root in roots:
        visit(module_name(root), ())
    return tuple(order)


# --- host tools -------------------------------------------------------------------------------


def _package_installed(name: str) -> bool:
    probe = subprocess.run(
        ["dpkg-query", "-W", "-f=${Status}", name], capture_output=True, text=True, check=False
    )
    return probe.returncode == 0 and probe.stdout.strip().endswith(" installed")


def missing_host_packages() -> tuple[str, ...]:
    have_qemu = shutil.which(QEMU) is not None
    have_busybox = shutil.which("dpkg-query") is not None and _package_installed("busybox-static")
    return tuple(p for p, ok in zip(HOST_PACKAGES, (have_qemu, have_busybox)) if not ok)


class _Apt:
    """apt-get, with `apt-get update` run once before the first thing that needs the lists."""

    def __init__(self) -> None:
        self._updated = False
        self.env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")

    def _check(self, what: str) -> None:
        if shutil.which("apt-get") is None:
            raise ImageError(f"{what} needs Debian's apt-get; install {' '.join(HOST_PACKAGES)} by hand")

    def update(self) -> None:
        self._check("fetching the guest kernel")
        if not self._updated:
            _run(["apt-get", "update", "-qq"], self.env)
            self._updated = True

    def install(self, packages: Sequence[str]) -> None:
        self._check(f"installing {' '.join(packages)}")
        if os.geteuid() != 0:
            raise ImageError(
                f"missing host packages {' '.join(packages)}: run as root, or "
                f"`apt-get install --no-install-recommends {' '.join(packages)}`"
            )
        self.update()
        print(f"vcan: installing {' '.join(packages)} (--no-install-recommends)", flush=True)
        _run(["apt-get", "install", "-y", "-qq", "--no-install-recommends", *packages], self.env)

    def kernel_package(self) -> str:
        """The versioned kernel package linux-image-amd64 currently depends on."""
        self.update()
        out = _run(["apt-cache", "depends", KERNEL_META_PACKAGE], self.env)
        names = re.findall(r"^\s*Depends:\s*(linux-image-\S+)$", out, re.MULTILINE)
        if not names:
            raise ImageError(f"`apt-cache depends {KERNEL_META_PACKAGE}` names no kernel package:\n{out}")
        return names[0]

    def download(self, package: str, into: Path) -> Path:
        into.mkdir(parents=True, exist_ok=True)
        before = set(into.glob("*.deb"))
        _run(["apt-get", "download", "-qq", package], self.env, cwd=into)
        new = sorted(set(into.glob(f"{package}_*.deb")) - before) or sorted(into.glob(f"{package}_*.deb"))
        if not new:
            raise ImageError(f"apt-get download {package} left no .deb in {into}")
        return new[-1]


def _run(argv: Sequence[str], env: Mapping[str, str] | None = None, cwd: Path | None = None) -> str:
    done = subprocess.run(list(argv), capture_output=True, text=True, env=env, cwd=cwd, check=False)
    if done.returncode != 0:
        raise ImageError(f"`{' '.join(argv)}` failed ({done.returncode}):\n{done.stderr.strip()}")
    return done.stdout


# --- kernel -----------------------------------------------------------------------------------


def _deb_members(deb: Path) -> Iterable[tuple[tarfile.TarInfo, tarfile.TarFile]]:
    """Stream the data tarball of a .deb (one decompression pass, nothing written to disk)."""
    proc = subprocess.Popen(
        ["dpkg-deb", "--fsys-tarfile", str(deb)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL
    )
    assert proc.stdout is not None
    read_to_end = False
    try:
        with tarfile.open(fileobj=proc.stdout, mode="r|") as tar:
            for member in tar:
                yield member, tar
        read_to_end = True
    finally:
        proc.stdout.close()  # a reader that stopped early ends dpkg-deb with a broken pipe
        if proc.wait() != 0 and read_to_end:
            raise ImageError(f"dpkg-deb --fsys-tarfile {deb} failed ({proc.returncode})")


def unpack_kernel(deb: Path, dest_parent: Path) -> Kernel:
    """Two streaming passes over the package: read every module's dependencies (and keep vmlinuz),
    then write out the closure of MODULE_ROOTS. The result is renamed into place when complete."""
    depends: dict[str, tuple[str, ...]] = {}
    paths: dict[str, str] = {}
    builtin: frozenset[str] = frozenset()
    version = ""
    tmp = dest_parent / f".unpack-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "modules").mkdir(parents=True)
    try:
        for member, tar in _deb_members(deb):
            if not member.isfile():
                continue
            if m := _VMLINUZ_PATH.match(member.name):
                version = m["version"]
                _extract(tar, member, tmp / "vmlinuz")
            elif m := _MODULE_PATH.match(member.name):
                name = module_name(m["rel"])
                blob = _read(tar, member)
                depends[name], paths[name] = modinfo_depends(blob), member.name
            elif member.name.endswith("/modules.builtin"):
                builtin = frozenset(module_name(line) for line in _read(tar, member).decode().split())
        if not version:
            raise ImageError(f"{deb.name} has no boot/vmlinuz-*")
        order = module_closure(depends, MODULE_ROOTS, builtin)
        wanted = {paths[n]: n for n in order}
        for member, tar in _deb_members(deb):
            if member.name in wanted:
                _extract(tar, member, tmp / "modules" / f"{wanted.pop(member.name)}.ko")
                if not wanted:
                    break
        (tmp / "load-order").write_text("\n".join(order) + "\n")
        (tmp / "package").write_text(deb.name + "\n")
        final = dest_parent / version
        shutil.rmtree(final, ignore_errors=True)
        tmp.rename(final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return load_kernel(final)


def _read(tar: tarfile.TarFile, member: tarfile.TarInfo) -> bytes:
    handle = tar.extractfile(member)
    if handle is None:
        raise ImageError(f"cannot read {member.name}")
    return handle.read()


def _extract(tar: tarfile.TarFile, member: tarfile.TarInfo, to: Path) -> None:
    to.write_bytes(_read(tar, member))


def load_kernel(root: Path) -> Kernel:
    order = tuple((root / "load-order").read_text().split())
    kernel = Kernel(root.name, root, order)
    missing = [p for p in (kernel.vmlinuz, *map(kernel.module_file, order)) if not p.is_file()]
    if missing:
        raise ImageError(f"incomplete kernel cache {root}: {', '.join(map(str, missing))}")
    return kernel


def cached_kernel(cache: Path) -> Kernel | None:
    """The kernel `cache/kernel/CURRENT` names, if it is there and complete."""
    current = cache / "kernel" / "CURRENT"
    if not current.is_file():
        return None
    try:
        return load_kernel(cache / "kernel" / current.read_text().strip())
    except (OSError, ImageError):
        return None


def fetch_kernel(cache: Path, apt: _Apt) -> Kernel:
    package = apt.kernel_package()
    debs = sorted((cache / "debs").glob(f"{package}_*.deb"))
    deb = debs[-1] if debs else apt.download(package, cache / "debs")
    print(f"vcan: unpacking vmlinuz and {len(MODULE_ROOTS)} modules' closure from {deb.name}", flush=True)
    (cache / "kernel").mkdir(parents=True, exist_ok=True)
    kernel = unpack_kernel(deb, cache / "kernel")
    (cache / "kernel" / "CURRENT").write_text(kernel.version + "\n")
    return kernel


# --- initramfs --------------------------------------------------------------------------------

_S_IFDIR, _S_IFREG, _S_IFLNK, _S_IFCHR = 0o040000, 0o100000, 0o120000, 0o020000


@dataclass(frozen=True)
class CpioEntry:
    name: str  # without a leading '/'
    mode: int  # type and permission bits
    data: bytes = b""  # file contents, or a symlink's target
    rdev: tuple[int, int] = (0, 0)  # device nodes: (major, minor)


def newc_archive(entries: Sequence[CpioEntry]) -> bytes:
    """A "newc" (SVR4, no CRC) cpio archive, owner root, mtime 0, as the kernel's initramfs reads it."""
    out = bytearray()

    def put(ino: int, e: CpioEntry) -> None:
        name = e.name.encode() + b"\0"
        fields = (
            ino,
            e.mode,
            0,
            0,
            2 if e.mode & _S_IFDIR == _S_IFDIR else 1,
            0,
            len(e.data),
            0,
            0,
            e.rdev[0],
            e.rdev[1],
            len(name),
            0,
        )
        out.extend(b"070701" + b"".join(b"%08X" % f for f in fields) + name)
        out.extend(b"\0" * (-len(out) % 4))
        out.extend(e.data)
        out.extend(b"\0" * (-len(out) % 4))

    for ino, entry in enumerate(entries, start=1):
        put(ino, entry)
    put(0, CpioEntry("TRAILER!!!", 0))
    return bytes(out)


def busybox_applets(busybox: Path = BUSYBOX) -> tuple[str, ...]:
    """The applets to link to busybox (its --list names busybox itself: linking that would
    overwrite the binary)."""
    names = _run([str(busybox), "--list"]).split()
    return tuple(sorted(n for n in names if n != "busybox" and "/" not in n))


def initramfs_entries(kernel: Kernel, init: bytes, busybox: bytes, applets: Sequence[str]) -> list[CpioEntry]:
    entries = [
        CpioEntry(d, _S_IFDIR | 0o755) for d in ("bin", "dev", "proc", "sys", "mnt", "lib", "lib/modules")
    ]
    entries.append(CpioEntry("dev/console", _S_IFCHR | 0o600, rdev=(5, 1)))
    entries.append(CpioEntry("bin/busybox", _S_IFREG | 0o755, busybox))
    entries.extend(CpioEntry(f"bin/{a}", _S_IFLNK | 0o777, b"busybox") for a in applets)
    entries.append(CpioEntry("init", _S_IFREG | 0o755, init))
    for name in kernel.modules:
        entries.append(
            CpioEntry(f"lib/modules/{name}.ko", _S_IFREG | 0o644, kernel.module_file(name).read_bytes())
        )
    entries.append(
        CpioEntry("lib/modules/load-order", _S_IFREG | 0o644, "\n".join(kernel.modules).encode() + b"\n")
    )
    return entries


def build_initramfs(
    kernel: Kernel, cache: Path, init_script: Path = INIT_SCRIPT, busybox: Path = BUSYBOX
) -> Path:
    """The cached initramfs for these inputs (made, atomically, only when absent)."""
    init, box = init_script.read_bytes(), busybox.read_bytes()
    applets = busybox_applets(busybox)
    entries = initramfs_entries(kernel, init, box, applets)
    digest = hashlib.sha256(FORMAT_VERSION)
    for e in entries:
        digest.update(e.name.encode() + b"\0" + b"%o" % e.mode + b"\0" + hashlib.sha256(e.data).digest())
    out = cache / f"initramfs-{kernel.version}-{digest.hexdigest()[:12]}.cpio.gz"
    if not out.is_file():
        tmp = out.with_suffix(f".tmp{os.getpid()}")
        tmp.write_bytes(gzip.compress(newc_archive(entries), compresslevel=6, mtime=0))
        tmp.rename(out)
        for stale in cache.glob("initramfs-*.cpio.gz"):
            if stale != out:
                stale.unlink()
    return out


def ensure_image(cache: Path, install: bool = True) -> Image:
    """Host tools present, kernel cached, initramfs built; apt is only touched for what is missing."""
    cache.mkdir(parents=True, exist_ok=True)
    apt = _Apt()
    missing = missing_host_packages()
    if missing:
        if not install:
            raise ImageError(f"missing host packages: {' '.join(missing)}")
        apt.install(missing)
    kernel = cached_kernel(cache) or fetch_kernel(cache, apt)
    return Image(kernel, build_initramfs(kernel, cache))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vcan.image", description=__doc__.split("\n\n")[0])
    parser.add_argument("--cache", type=Path, default=Path(".cache/vcan"))
    parser.add_argument("--no-install", action="store_true", help="fail instead of installing host packages")
    args = parser.parse_args(argv)
    try:
        image = ensure_image(args.cache, install=not args.no_install)
    except ImageError as exc:
        print(f"vcan: {exc}")
        return 1
    print(
        f"vcan: kernel {image.kernel.version} ({image.kernel.vmlinuz}), modules "
        f"{' '.join(image.kernel.modules)}\nvcan: initramfs {image.initramfs} "
        f"({image.initramfs.stat().st_size / 1e6:.1f} MB)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
