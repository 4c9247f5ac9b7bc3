"""Run commands on a real SocketCAN ``vcan0`` inside a QEMU micro-VM.

The machine the tests run on has no SocketCAN in its kernel, so this module boots a Debian
kernel that has it (``linux-image-amd64``'s current dependency, fetched with ``apt-get
download`` and cached), in ``qemu-system-x86_64`` under TCG, with a small busybox initramfs that
loads the modules (virtio PCI, 9p, CAN, CAN_RAW, vcan) in ``modules.dep`` order. The guest
mounts this machine's root read-only over 9p and chroots into it (proc, sys, dev, and a tmpfs on
``/tmp``, with this checkout and its virtual environment bound back when they live under the
host's ``/tmp``), so the host's python, virtual environment and can-utils run in the guest.
``vcan0`` is created and raised before the commands run. Results come back through a second,
writable 9p export (one JSON file per command, written as soon as it ends); the serial console
carries markers (``@@tiva-vm``) and is kept in the cache for diagnosis.

One boot runs several commands (:func:`run_many_in_vm`): boot once per test session. A
command marked ``background`` starts before the others and runs alongside them (the guest has
two vCPUs). The emulated CPU is some ten times slower than the host, and Python imports dominate
the guest's time: :func:`compile_sources` compiles a source tree on the host first, so the guest
(which cannot write the host root) does not compile every module again in every process.

Cache: ``$TIVA_HIL_CACHE_DIR`` or ``~/.cache/tiva-hil/`` (never the source tree) holds the kernel
and its modules (``kernel/<release>/``), the initramfs and the last console log.

Prerequisites (Debian packages): ``qemu-system-x86 busybox-static cpio can-utils``.

CLI::

    python tests/system/vcan_vm.py [--timeout S] [--accel tcg|kvm] -- CMD ARG...

prints the command's output, the kernel release seen in the guest and the boot time, and exits
with the command's status. Only the standard library is used (the module also runs in the guest
as the command runner).
"""

from __future__ import annotations

import argparse
import compileall
import dataclasses
import hashlib
import json
import lzma
import os
import re
import shlex
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any, Final, TextIO

#: Debian's metapackage whose dependency names the current kernel package
KERNEL_METAPACKAGE: Final = "linux-image-amd64"
#: the modules the guest needs; their dependencies come from modules.dep
GUEST_MODULES: Final = ("virtio_pci", "9pnet_virtio", "9p", "can", "can-raw", "vcan")
#: the Debian packages that provide the tools this module runs
APT_PACKAGES: Final = "qemu-system-x86 busybox-static cpio can-utils"
INSTALL_HINT: Final = f"apt-get install {APT_PACKAGES}"
#: where the static busybox of busybox-static lives
BUSYBOX: Final = Path("/bin/busybox")
QEMU: Final = "qemu-system-x86_64"
#: host tools the VM path needs (the can-utils ones run inside the guest from the host root)
REQUIRED_TOOLS: Final = (QEMU, "cpio", "candump", "cansend")
#: the SocketCAN interface the guest creates
VCAN: Final = "vcan0"
#: mount point of the writable results export inside the guest (under its tmpfs /tmp)
GUEST_IO_DIR: Final = "/tmp/vm-io"
#: the host folders under /tmp the guest needs (this checkout, its virtual environment), one a
#: line (often none) in GUEST_IO_DIR: the guest's tmpfs /tmp would hide them, so the init holds
#: them by a bind before that tmpfs is mounted and binds them back after, read-only
HOST_TMP_FILE: Final = "host-tmp"
#: console marker prefix written by the guest's init and runner
MARKER: Final = "@@tiva-vm"
#: guest memory, MiB, and virtual CPUs (two: a background command runs beside the others)
GUEST_MEMORY_MIB: Final = 2048
GUEST_CPUS: Final = 2
#: allowance for firmware, kernel, modules and mounts before the first command, s
BOOT_ALLOWANCE_S: Final = 90.0
#: 9p message size, bytes (larger than the default: fewer round trips for file reads)
NINEP_MSIZE: Final = 512 * 1024
#: the environment variables passed from the host to the guest commands
PASSED_ENV: Final = ("PATH", "CI", "LANG", "LC_ALL", "TZ")


class VmError(RuntimeError):
    """The VM could not be prepared or booted; the message says what to do."""


@dataclasses.dataclass(frozen=True, slots=True)
class VmCommand:
    """One command to run in the guest.

    Attributes
    ----------
    argv
        The program and its arguments (no shell; use ``("sh", "-c", ...)`` for one).
    timeout_s
        Wall-clock limit of the command inside the guest, s; it is killed past it.
    cwd
        Working directory in the guest (host paths are the same there, read-only).
    env
        Variables added to the guest environment.
    background
        Start it before the other commands and let it run alongside them; it is waited for
        after the last foreground command, and killed then if it is still running past its
        timeout (counted from its start).
    """

    argv: tuple[str, ...]
    timeout_s: float = 60.0
    cwd: str = dataclasses.field(default_factory=os.getcwd)
    env: Mapping[str, str] = dataclasses.field(default_factory=dict)
    background: bool = False

    def __post_init__(self) -> None:
        if not self.argv:
            raise ValueError("argv: empty, a command needs at least a program")
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s: {self.timeout_s!r} must be > 0 s")


@dataclasses.dataclass(frozen=True, slots=True)
class VmResult:
    """What one command did in the guest.

    Attributes
    ----------
    argv
        The command.
    returncode
        Its exit status; None if it did not finish (timed out, or the VM stopped first).
    stdout, stderr
        Its output (UTF-8, undecodable bytes replaced).
    elapsed_s
        Its wall-clock duration inside the guest, s (0 if it never ran).
    timed_out
        True if its timeout (or the VM's) ended it.
    """

    argv: tuple[str, ...]
    returncode: int | None
    stdout: str
    stderr: str
    elapsed_s: float
    timed_out: bool

    @property
    def ok(self) -> bool:
        """True if the command exited with status 0."""
        return self.returncode == 0


@dataclasses.dataclass(frozen=True, slots=True)
class VmSession:
    """One boot of the VM and the commands it ran.

    Attributes
    ----------
    results
        One result per command, in order.
    kernel_release
        ``uname -r`` in the guest.
    vcan_flags
        The flags of ``vcan0`` in the guest (``/sys/class/net/vcan0/flags``), e.g. ``0xc1``.
    boot_s
        Host wall time from starting QEMU to the guest runner's start, s.
    total_s
        Host wall time of the whole QEMU run, s.
    accel
        The accelerator used (``tcg`` or ``kvm``).
    console_log
        The saved serial console output.
    writable
        The host folder the guest could write (``$TIVA_HIL_VM_OUT`` in the guest), if any.
    """

    results: tuple[VmResult, ...]
    kernel_release: str
    vcan_flags: str
    boot_s: float
    total_s: float
    accel: str
    console_log: Path
    writable: Path | None = None


@dataclasses.dataclass(frozen=True, slots=True)
class VmImage:
    """A kernel and an initramfs ready to boot.

    Attributes
    ----------
    kernel
        The ``vmlinuz`` file.
    initramfs
        The cpio archive (busybox, init, modules).
    release
        The kernel release (``uname -r``).
    """

    kernel: Path
    initramfs: Path
    release: str


# ---------------------------------------------------------------------------------------------
# prerequisites and cache


def cache_dir() -> Path:
    """``$TIVA_HIL_CACHE_DIR``, else ``~/.cache/tiva-hil`` (created)."""
    configured = os.environ.get("TIVA_HIL_CACHE_DIR")
    path = Path(configured) if configured else Path.home() / ".cache" / "tiva-hil"
    path.mkdir(parents=True, exist_ok=True)
    return path


def is_static_elf(path: Path) -> bool:
    """True if ``path`` is an ELF64 executable without a program interpreter (static)."""
    try:
        with path.open("rb") as f:
            header = f.read(64)
            if len(header) < 64 or header[:4] != b"\x7fELF" or header[4] != 2:
                return False
            (phoff,) = struct.unpack_from("<Q", header, 32)
            phentsize, phnum = struct.unpack_from("<HH", header, 54)
            f.seek(phoff)
            table = f.read(phentsize * phnum)
    except OSError:
        return False
    pt_interp = 3
    return all(struct.unpack_from("<I", table, i * phentsize)[0] != pt_interp for i in range(phnum))


def missing_prerequisites() -> list[str]:
    """The missing host tools, as phrases (empty when the VM path can run)."""
    missing = [f"{tool} (not on PATH)" for tool in REQUIRED_TOOLS if shutil.which(tool) is None]
    if not is_static_elf(BUSYBOX):
        missing.append(f"a static busybox at {BUSYBOX} (package busybox-static)")
    return missing


def _run(argv: Sequence[str], *, cwd: Path | None = None, what: str) -> str:
    try:
        done = subprocess.run(argv, cwd=cwd, capture_output=True, text=True, check=False)
    except FileNotFoundError as exc:
        raise VmError(f"{what}: {argv[0]} not found ({INSTALL_HINT})") from exc
    if done.returncode != 0:
        raise VmError(
            f"{what}: `{shlex.join(argv)}` exited with {done.returncode}: "
            f"{(done.stderr or done.stdout).strip()[-2000:]}"
        )
    return done.stdout


def kernel_package_from_apt() -> str | None:
    """The package ``linux-image-amd64`` depends on (e.g. ``linux-image-6.1.0-58-amd64``).

    None when the package lists do not know the metapackage (``apt-get update`` not run).
    """
    try:
        done = subprocess.run(
            ["apt-cache", "depends", KERNEL_METAPACKAGE],
            capture_output=True,
            text=True,
            check=False,
        )
    except FileNotFoundError:
        return None
    found = re.findall(r"^\s*Depends:\s*(linux-image-\S+-amd64)\s*$", done.stdout, re.MULTILINE)
    return found[0] if found else None


def _release_of(package: str) -> str:
    return package.removeprefix("linux-image-")


def _cached_kernel(release: str) -> Path | None:
    directory = cache_dir() / "kernel" / release
    return directory if (directory / "load-order").is_file() else None


def module_load_order(modules_dep: str, wanted: Sequence[str]) -> list[str]:
    """The module files to insmod, dependencies first, for the ``wanted`` module names.

    Parameters
    ----------
    modules_dep
        The text of ``modules.dep`` (``path: dep dep ...``; its dependency lists are ordered so
        that the last one is loaded first, as modprobe does).
    wanted
        Module names (file names without ``.ko``), e.g. ``can-raw``.

    Returns
    -------
    list of str
        Paths relative to ``lib/modules/<release>/``, each once.
    """
    deps: dict[str, list[str]] = {}
    by_name: dict[str, str] = {}
    for line in modules_dep.splitlines():
        path, sep, rest = line.partition(":")
        if not sep:
            continue
        deps[path] = rest.split()
        by_name[Path(path).name.split(".ko")[0]] = path
    order: list[str] = []
    for name in wanted:
        if name not in by_name:
            raise VmError(f"module {name!r} is not in modules.dep (is it built in or missing?)")
        path = by_name[name]
        for item in [*reversed(deps[path]), path]:
            if item not in order:
                order.append(item)
    return order


def fetch_kernel(package: str | None = None) -> Path:
    """Download, unpack and cache the kernel and the guest's modules; returns their folder.

    The package is the current dependency of ``linux-image-amd64`` (``apt-get update`` is run
    first when the package lists do not know it). Only ``vmlinuz``, the needed modules
    (decompressed) and their ``load-order`` are kept.
    """
    if package is None:
        package = kernel_package_from_apt()
        if package is None:
            cached = sorted((cache_dir() / "kernel").glob("*/load-order"))
            if cached:
                return cached[-1].parent
            _run(["apt-get", "update", "-qq"], what="apt-get update (to find the kernel)")
            package = kernel_package_from_apt()
        if package is None:
            raise VmError(
                f"apt-cache does not know {KERNEL_METAPACKAGE}: run `apt-get update` (as root) "
                "on a Debian machine, then retry"
            )
    release = _release_of(package)
    cached_dir = _cached_kernel(release)
    if cached_dir is not None:
        return cached_dir
    target = cache_dir() / "kernel" / release
    with tempfile.TemporaryDirectory(prefix="kernel-", dir=cache_dir()) as tmp:
        work = Path(tmp)
        os.chmod(work, 0o755)  # so apt's sandbox user may write the download
        try:
            _run(["apt-get", "download", "-qq", package], cwd=work, what="fetching the kernel")
        except VmError as exc:
            raise VmError(
                f"{exc}. Run `apt-get update` (as root) and check that Debian's package "
                f"archive is reachable, then retry; or place an unpacked {package} under "
                f"{target}"
            ) from exc
        debs = list(work.glob(f"{package}_*.deb"))
        if len(debs) != 1:
            raise VmError(f"fetching the kernel: expected one {package}_*.deb, found {debs}")
        root = work / "root"
        _run(["dpkg", "-x", str(debs[0]), str(root)], what="unpacking the kernel")
        modules_root = _modules_root(root, release)
        if not (modules_root / "modules.dep").is_file():
            _run(
                [str(BUSYBOX), "depmod", "-b", str(modules_root.parents[2]), release],
                what="computing modules.dep",
            )
        order = module_load_order((modules_root / "modules.dep").read_text(), GUEST_MODULES)
        staging = work / "kernel"
        (staging / "modules").mkdir(parents=True)
        shutil.copy(root / "boot" / f"vmlinuz-{release}", staging / "vmlinuz")
        names = []
        for relative in order:
            source = modules_root / relative
            name = source.name.removesuffix(".xz")
            data = source.read_bytes()
            (staging / "modules" / name).write_bytes(
                lzma.decompress(data) if source.suffix == ".xz" else data
            )
            names.append(name)
        (staging / "load-order").write_text("\n".join(names) + "\n")
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(target, ignore_errors=True)
        staging.rename(target)
    return target


def _modules_root(root: Path, release: str) -> Path:
    for candidate in (root / "lib" / "modules" / release, root / "usr/lib/modules" / release):
        if candidate.is_dir():
            return candidate
    raise VmError(f"unpacking the kernel: no lib/modules/{release} in the package")


# ---------------------------------------------------------------------------------------------
# initramfs


def _init_script(modules: Sequence[str]) -> str:
    ninep = f"trans=virtio,version=9p2000.L,msize={NINEP_MSIZE}"
    mods = " ".join(modules)
    return f"""#!/bin/busybox sh
# init of the tiva-hil vcan micro-VM (generated by tests/system/vcan_vm.py)
/bin/busybox mkdir -p /sbin /usr/bin /usr/sbin /proc /sys /dev /mnt
/bin/busybox --install -s
fail() {{ echo "{MARKER} fail $*"; poweroff -f; }}
mount -t proc proc /proc && mount -t sysfs sys /sys && mount -t devtmpfs dev /dev || fail mounts
for m in {mods}; do insmod /modules/$m || fail "insmod $m"; done
mount -t 9p -o {ninep},ro,cache=loose hostroot /mnt || fail "mount hostroot"
mkdir -p /vmio && mount -t 9p -o {ninep},rw vmio /vmio || fail "mount vmio"
# host folders under /tmp: held by a bind before the guest's tmpfs hides them, bound back after
i=0
while read -r p; do
  i=$((i + 1)); mkdir -p /held/$i && mount -o bind "/mnt$p" /held/$i || fail "hold $p"
done < /vmio/{HOST_TMP_FILE}
mount -t proc proc /mnt/proc && mount -t sysfs sys /mnt/sys && mount -t devtmpfs dev /mnt/dev \\
  && mount -t tmpfs -o mode=1777 tmp /mnt/tmp && mkdir -p /mnt/dev/shm \\
  && mount -t tmpfs -o mode=1777 shm /mnt/dev/shm \\
  || fail "guest mounts"
mkdir -p /mnt{GUEST_IO_DIR} && mount -o bind /vmio /mnt{GUEST_IO_DIR} || fail "bind vmio"
i=0
while read -r p; do
  i=$((i + 1)); mkdir -p "/mnt$p" && mount -o bind /held/$i "/mnt$p" || fail "bind $p"
done < /vmio/{HOST_TMP_FILE}
if [ -f /mnt{GUEST_IO_DIR}/writable ]; then
  out=$(cat /mnt{GUEST_IO_DIR}/writable)
  mkdir -p "/mnt$out" && mount -t 9p -o {ninep},rw vmout "/mnt$out" || fail "mount $out"
fi
ip link set lo up
ip link add dev {VCAN} type vcan && ip link set {VCAN} mtu 72 && ip link set {VCAN} up \
  || fail "{VCAN} up (CAN FD MTU)"
echo "{MARKER} ready $(uname -r)"
chroot /mnt /bin/sh {GUEST_IO_DIR}/runner.sh
echo "{MARKER} done $?"
poweroff -f
"""


def build_initramfs(kernel_dir: Path) -> Path:
    """The cpio archive (newc) of busybox, the init script and the modules, cached by content."""
    modules = (kernel_dir / "load-order").read_text().split()
    init = _init_script(modules)
    digest = hashlib.sha256(init.encode())
    digest.update(BUSYBOX.read_bytes())
    for name in modules:
        digest.update((kernel_dir / "modules" / name).read_bytes())
    target = cache_dir() / f"initramfs-{kernel_dir.name}-{digest.hexdigest()[:16]}.cpio"
    if target.is_file():
        return target
    for stale in cache_dir().glob("initramfs-*.cpio"):
        stale.unlink()
    with tempfile.TemporaryDirectory(prefix="initramfs-", dir=cache_dir()) as tmp:
        root = Path(tmp) / "root"
        (root / "bin").mkdir(parents=True)
        shutil.copy(BUSYBOX, root / "bin" / "busybox")
        shutil.copytree(kernel_dir / "modules", root / "modules")
        (root / "init").write_text(init)
        (root / "init").chmod(0o755)
        listing = sorted(str(p.relative_to(root)) for p in root.rglob("*"))
        partial = Path(tmp) / "initramfs.cpio"
        with partial.open("wb") as out:
            done = subprocess.run(
                ["cpio", "-o", "-H", "newc", "--quiet"],
                input="\n".join(listing).encode(),
                stdout=out,
                stderr=subprocess.PIPE,
                cwd=root,
                check=False,
            )
        if done.returncode != 0:
            raise VmError(f"building the initramfs: cpio failed: {done.stderr.decode().strip()}")
        partial.rename(target)
    return target


def prepare_image() -> VmImage:
    """Check the prerequisites, fetch (or reuse) the kernel and build the initramfs."""
    missing = missing_prerequisites()
    if missing:
        raise VmError(f"missing {', '.join(missing)}: install them with `{INSTALL_HINT}`")
    kernel_dir = fetch_kernel()
    return VmImage(kernel_dir / "vmlinuz", build_initramfs(kernel_dir), kernel_dir.name)


def compile_sources(root: Path) -> None:
    """Compile the ``.py`` files under ``root`` (hidden folders such as ``.venv`` left out) to
    their ``__pycache__`` on the host.

    The guest sees the host root read-only: a module without a current ``.pyc`` is compiled on
    the emulated CPU at each import, in each guest process. Up-to-date files are left as they
    are; the ``.pyc`` files are checked against their source's time stamp and size as usual.
    """
    if not compileall.compile_dir(root, quiet=1, rx=re.compile(r"/\.")):
        raise VmError(f"compiling the Python sources under {root} failed (run compileall there)")


# ---------------------------------------------------------------------------------------------
# boot and run


def _qemu_escape(path: Path) -> str:
    return str(path).replace(",", ",,")  # QEMU's option syntax doubles a literal comma


def qemu_argv(image: VmImage, io_dir: Path, accel: str, writable: Path | None = None) -> list[str]:
    """The QEMU command line: TCG or KVM, serial console on stdio, no network, no reboot."""
    shared = []
    if writable is not None:
        shared = [
            "-fsdev",
            f"local,id=fs2,path={_qemu_escape(writable)},security_model=none",
            "-device",
            "virtio-9p-pci,fsdev=fs2,mount_tag=vmout",
        ]
    return [
        QEMU,
        "-accel",
        accel,
        "-cpu",
        "max" if accel == "tcg" else "host",
        "-m",
        str(GUEST_MEMORY_MIB),
        "-smp",
        str(GUEST_CPUS),
        "-nographic",
        "-vga",
        "none",
        "-no-reboot",
        "-net",
        "none",
        "-kernel",
        str(image.kernel),
        "-initrd",
        str(image.initramfs),
        "-append",
        "console=ttyS0 panic=-1 quiet",
        "-fsdev",
        "local,id=fs0,path=/,security_model=none,readonly=on,multidevs=remap",
        "-device",
        "virtio-9p-pci,fsdev=fs0,mount_tag=hostroot",
        "-fsdev",
        f"local,id=fs1,path={_qemu_escape(io_dir)},security_model=none",
        "-device",
        "virtio-9p-pci,fsdev=fs1,mount_tag=vmio",
        *shared,
    ]


def _guest_env(extra: Mapping[str, str], writable: Path | None) -> dict[str, str]:
    """The guest commands' environment: a few host variables, HOME and TMPDIR on the guest's
    tmpfs, the host's cache folder (read-only there: e.g. compiled solver libraries)."""
    env = {k: os.environ[k] for k in PASSED_ENV if k in os.environ}
    venv_bin = str(Path(sys.executable).parent)
    env["PATH"] = os.pathsep.join([venv_bin, env.get("PATH", "/usr/bin:/bin")])
    env.update(HOME="/tmp", TMPDIR="/tmp", PYTHONDONTWRITEBYTECODE="1", TIVA_HIL_IN_VM="1")
    env["XDG_CACHE_HOME"] = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    if writable is not None:
        env["TIVA_HIL_VM_OUT"] = str(writable.resolve())
    env.update(extra)
    return env


class _Console(threading.Thread):
    """Copies QEMU's stdout to a log file and notes when the guest runner starts."""

    def __init__(self, stream: IO[str], log: TextIO, started_s: float) -> None:
        super().__init__(daemon=True)
        self._stream, self._log, self._started_s = stream, log, started_s
        self.ready_after_s: float | None = None

    def run(self) -> None:
        for line in self._stream:
            self._log.write(line)
            if self.ready_after_s is None and f"{MARKER} ready" in line:
                self.ready_after_s = time.monotonic() - self._started_s


def _read_result(io_dir: Path, index: int, command: VmCommand) -> VmResult:
    path = io_dir / f"result-{index}.json"
    if not path.is_file():
        return VmResult(command.argv, None, "", "", 0.0, True)
    raw = json.loads(path.read_text())
    return VmResult(
        command.argv,
        raw["returncode"],
        raw["stdout"],
        raw["stderr"],
        raw["elapsed_s"],
        raw["timed_out"],
    )


def _tail(path: Path, lines: int = 40) -> str:
    text = path.read_text(errors="replace").splitlines()
    return "\n".join(text[-lines:])


def run_many_in_vm(
    commands: Sequence[VmCommand],
    *,
    writable: Path | None = None,
    accel: str | None = None,
    image: VmImage | None = None,
) -> VmSession:
    """Boot the VM once, run ``commands`` one after the other on ``vcan0``, power off.

    Parameters
    ----------
    commands
        What to run; each has its own timeout inside the guest. A command that times out is
        killed and the next one runs. The ``background`` ones start first and run alongside
        the others (see :class:`VmCommand`).
    writable
        A host folder the guest may write, shared at the same path (the rest of the host is
        read-only in the guest, and its ``/tmp`` is a tmpfs that vanishes at power-off): where
        commands leave files for the host to check.
    accel
        ``tcg`` (the default, or ``$TIVA_HIL_VM_ACCEL``) or ``kvm``.
    image
        A prepared image (default: :func:`prepare_image`).

    Returns
    -------
    VmSession
        The results and what the guest saw. A command the VM never finished has
        ``returncode`` None and ``timed_out`` True.

    Raises
    ------
    VmError
        Missing prerequisites, a failed kernel fetch, or a guest that did not boot (the
        message holds the console's last lines).
    """
    if not commands:
        raise ValueError("commands: empty, give at least one command")
    accel = accel or os.environ.get("TIVA_HIL_VM_ACCEL", "tcg")
    if accel not in ("tcg", "kvm"):
        raise ValueError(f"accel: {accel!r} is not one of tcg, kvm")
    image = image or prepare_image()
    console_path = cache_dir() / "last-console.log"
    limit_s = BOOT_ALLOWANCE_S + sum(c.timeout_s + 5.0 for c in commands)
    with tempfile.TemporaryDirectory(prefix="vm-io-") as tmp:
        io_dir = Path(tmp)
        spec = [
            {
                "argv": list(c.argv),
                "cwd": c.cwd,
                "env": _guest_env(c.env, writable),
                "timeout_s": c.timeout_s,
                "background": c.background,
            }
            for c in commands
        ]
        (io_dir / "commands.json").write_text(json.dumps(spec))
        if writable is not None:
            if not writable.is_dir() or "\n" in str(writable):
                raise ValueError(f"writable: {writable} is not a folder")
            (io_dir / "writable").write_text(str(writable.resolve()))
        needed = {Path(__file__).resolve().parents[2], Path(sys.prefix).resolve()}
        needed |= {Path(c.cwd).resolve() for c in commands}
        under_tmp = sorted(str(p) for p in needed if p.is_relative_to("/tmp"))
        (io_dir / HOST_TMP_FILE).write_text("".join(f"{p}\n" for p in under_tmp))
        runner = [sys.executable, "-S", str(Path(__file__).resolve()), "--guest-run", GUEST_IO_DIR]
        (io_dir / "runner.sh").write_text(f"exec {shlex.join(runner)}\n")
        started_s = time.monotonic()
        with console_path.open("w") as log:
            qemu = subprocess.Popen(
                qemu_argv(image, io_dir, accel, writable),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                errors="replace",
            )
            assert qemu.stdout is not None
            console = _Console(qemu.stdout, log, started_s)
            console.start()
            try:
                qemu.wait(timeout=limit_s)
            except subprocess.TimeoutExpired:
                qemu.kill()
                qemu.wait()
            console.join(timeout=5.0)
        total_s = time.monotonic() - started_s
        guest_path = io_dir / "guest.json"
        if not guest_path.is_file():
            raise VmError(
                f"the VM did not reach its command runner (QEMU exit {qemu.returncode}, "
                f"{total_s:.1f} s); console {console_path}:\n{_tail(console_path)}"
            )
        guest = json.loads(guest_path.read_text())
        results = tuple(_read_result(io_dir, i, c) for i, c in enumerate(commands))
    return VmSession(
        results=results,
        kernel_release=guest["kernel_release"],
        vcan_flags=guest["vcan_flags"],
        boot_s=console.ready_after_s if console.ready_after_s is not None else float("nan"),
        total_s=total_s,
        accel=accel,
        console_log=console_path,
        writable=None if writable is None else writable.resolve(),
    )


def run_in_vm(command: Sequence[str], timeout_s: float = 60.0) -> VmResult:
    """Boot the VM, run one command on ``vcan0`` (cwd: the current directory), power off."""
    return run_many_in_vm([VmCommand(tuple(command), timeout_s)]).results[0]


# ---------------------------------------------------------------------------------------------
# the guest side


@dataclasses.dataclass(slots=True)
class _Started:
    """A guest command started, with the files its output goes to and a thread that notes when
    it ends (a background command may end long before it is waited for)."""

    process: subprocess.Popen[bytes] | None  # None: it could not be started
    stdout: IO[bytes]
    stderr: IO[bytes]
    started_s: float
    ended_s: float | None = None
    waiter: threading.Thread | None = None

    def _wait(self) -> None:
        assert self.process is not None
        self.process.wait()
        self.ended_s = time.monotonic()


def _guest_start(index: int, spec: Mapping[str, Any]) -> _Started:
    argv: list[str] = spec["argv"]
    print(f"{MARKER} run {index}: {shlex.join(argv)}", flush=True)
    # closed by _guest_finish, once the command's output is read
    stdout, stderr = tempfile.TemporaryFile(), tempfile.TemporaryFile()  # noqa: SIM115
    started_s = time.monotonic()
    try:
        process: subprocess.Popen[bytes] | None = subprocess.Popen(
            argv,
            cwd=spec["cwd"],
            env=spec["env"],
            stdin=subprocess.DEVNULL,
            stdout=stdout,
            stderr=stderr,
        )
    except OSError as exc:
        process = None
        stderr.write(f"{argv[0]}: {exc}".encode())
    started = _Started(process, stdout, stderr, started_s)
    if process is not None:
        started.waiter = threading.Thread(target=started._wait, daemon=True)
        started.waiter.start()
    return started


def _guest_finish(io_dir: Path, index: int, timeout_s: float, started: _Started) -> None:
    """Wait for a started command (killed past its timeout); write ``result-<index>.json``."""
    returncode: int | None = 127
    timed_out = False
    if started.process is not None and started.waiter is not None:
        started.waiter.join(timeout=max(timeout_s - (time.monotonic() - started.started_s), 0.0))
        if started.waiter.is_alive():
            started.process.kill()
            started.waiter.join()
            timed_out = True
        returncode = None if timed_out else started.process.returncode
    elapsed_s = (started.ended_s or time.monotonic()) - started.started_s
    outputs = []
    for stream in (started.stdout, started.stderr):
        stream.seek(0)
        outputs.append(stream.read().decode(errors="replace"))
        stream.close()
    result = {
        "returncode": returncode,
        "stdout": outputs[0],
        "stderr": outputs[1],
        "elapsed_s": elapsed_s,
        "timed_out": timed_out,
    }
    (io_dir / f"result-{index}.json").write_text(json.dumps(result))


def _guest_run(io_dir: Path) -> int:
    """Run ``commands.json`` in the guest, writing ``result-<i>.json`` after each command: the
    background ones started first, the others one after the other, then the background ones
    waited for."""
    flags = Path(f"/sys/class/net/{VCAN}/flags")
    guest = {
        "kernel_release": os.uname().release,
        "vcan_flags": flags.read_text().strip() if flags.exists() else "",
    }
    (io_dir / "guest.json").write_text(json.dumps(guest))
    print(f"{MARKER} kernel {guest['kernel_release']}, {VCAN} flags {guest['vcan_flags']}")
    specs = json.loads((io_dir / "commands.json").read_text())
    background = {i: _guest_start(i, s) for i, s in enumerate(specs) if s["background"]}
    for index, spec in enumerate(specs):
        if not spec["background"]:
            _guest_finish(io_dir, index, spec["timeout_s"], _guest_start(index, spec))
    for index, started in background.items():
        _guest_finish(io_dir, index, specs[index]["timeout_s"], started)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="Run a command on vcan0 inside a QEMU micro-VM (host root shared read-only)."
    )
    parser.add_argument("--timeout", type=float, default=60.0, help="command timeout, s")
    parser.add_argument("--accel", choices=("tcg", "kvm"), default=None, help="default: tcg")
    parser.add_argument(
        "--writable", type=Path, help="a host folder the guest may write (same path there)"
    )
    parser.add_argument("--guest-run", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("command", nargs="*", help="the command, after --")
    args = parser.parse_args(argv)
    if args.guest_run is not None:
        return _guest_run(args.guest_run)
    if not args.command:
        parser.error("command: give the command to run after --")
    try:
        session = run_many_in_vm(
            [VmCommand(tuple(args.command), args.timeout)],
            writable=args.writable,
            accel=args.accel,
        )
    except VmError as exc:
        print(f"vcan_vm: {exc}", file=sys.stderr)
        return 2
    result = session.results[0]
    sys.stdout.write(result.stdout)
    sys.stderr.write(result.stderr)
    print(
        f"vcan_vm: kernel {session.kernel_release} ({session.accel}), {VCAN} flags "
        f"{session.vcan_flags}, boot {session.boot_s:.1f} s, command {result.elapsed_s:.1f} s, "
        f"total {session.total_s:.1f} s, exit {result.returncode}"
        + (" (timed out)" if result.timed_out else ""),
        file=sys.stderr,
    )
    return 124 if result.returncode is None else result.returncode


if __name__ == "__main__":
    raise SystemExit(main())
