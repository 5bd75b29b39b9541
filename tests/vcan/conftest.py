"""Fixtures for tests that need REAL SocketCAN (a live vcan interface), never a mock.

Where the kernel has vcan (probe car, developer laptop, the VM of run_vm_tests.sh) the fixtures
bring the interface up, or use it if it already exists. Where it cannot be had, the tests FAIL
when CI is set (a CI run that silently skipped the live path would be green and worthless)
and skip with the reason otherwise. On a host whose kernel has no CAN, run them in the VM:

    tests/vcan/run_vm_tests.sh            # boots Debian's kernel once, runs pytest tests/vcan
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import socket
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest


def _iface_for_this_process() -> str:
    """vcan0, or $PARKAGENT_VCAN; under pytest-xdist each worker gets its own interface
    (gw0 vcan0, gw1 vcan1, ...), since several tests take theirs down or delete it."""
    given = os.environ.get("PARKAGENT_VCAN")
    if given:
        return given
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    n = worker[2:] if worker.startswith("gw") and worker[2:].isdigit() else "0"
    return f"vcan{n}"


VCAN_IFACE = _iface_for_this_process()
# Helpers started outside a fixture (a module's prestart) read it from here.
os.environ["PARKAGENT_VCAN"] = VCAN_IFACE
ARPHRD_CAN = 280  # /sys/class/net/<if>/type of a CAN interface (linux/if_arp.h)
IFF_UP = 0x1
HERE = Path(__file__).resolve().parent
DATA_DIR = HERE.parent / "data"
VM_HINT = "on a kernel without CAN run: tests/vcan/run_vm_tests.sh"


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "vcan: needs live SocketCAN (a vcan interface on a kernel with CAN); fails in CI "
        "when that is missing. Run them with tests/vcan/run_vm_tests.sh on a kernel without CAN.",
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # Every test in this folder is a live-CAN test, so `-m "not vcan"` takes them all out
    # (the hook sees the whole session's items: mark only ours).
    for item in items:
        if HERE in Path(str(item.path)).resolve().parents:
            item.add_marker(pytest.mark.vcan)


def pytest_collection_finish(session: pytest.Session) -> None:
    """A test module may define ``prestart()``: it is called once, after collection and
    before the first test, so that a slow start (a daemon's imports take a minute and more
    in the VM) overlaps the tests that run before that module. Only for selected tests, and
    not under pytest-xdist: every worker collects every test, so each would start one, and
    there the other workers' tests overlap the start anyway."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        return
    seen = set()
    for item in session.items:
        mod = getattr(item, "module", None)
        if mod is not None and id(mod) not in seen and hasattr(mod, "prestart"):
            seen.add(id(mod))
            mod.prestart()


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def unavailable(reason: str) -> None:
    """Fail in CI, skip elsewhere: the live path must never be skipped silently in CI."""
    message = f"live SocketCAN unavailable: {reason} ({VM_HINT})"
    if in_ci():
        pytest.fail(message, pytrace=False)
    pytest.skip(message)


def _run(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, capture_output=True, text=True, timeout=30, check=False)


def _sysfs(iface: str, name: str) -> str | None:
    try:
        return (Path("/sys/class/net") / iface / name).read_text().strip()
    except OSError:
        return None


def iface_is_up(iface: str) -> bool:
    flags = _sysfs(iface, "flags")
    return flags is not None and bool(int(flags, 16) & IFF_UP)


def _probe_bind(iface: str) -> str | None:
    """None if a CAN_RAW socket can be bound to iface, else why not."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((iface,))
    except OSError as e:
        if e.errno == errno.EAFNOSUPPORT:
            return "the kernel has no CAN (socket(PF_CAN) fails with EAFNOSUPPORT)"
        return f"cannot bind a CAN_RAW socket to {iface}: {e}"
    return None


def bring_up(iface: str) -> tuple[str | None, bool]:
    """Make iface a live vcan interface. Returns (why not, or None; whether we created it)."""
    created = False
    if _sysfs(iface, "type") is None:
        # modprobe may fail harmlessly (vcan built in, or already loaded): ip link tells.
        if shutil.which("modprobe"):
            _run("modprobe", "vcan")
            _run("modprobe", "can-raw")
        if not shutil.which("ip"):
            return "no `ip` command (iproute2)", False
        r = _run("ip", "link", "add", "dev", iface, "type", "vcan")
        if r.returncode != 0:
            return f"`ip link add dev {iface} type vcan` failed: {r.stderr.strip()}", False
        created = True
    elif _sysfs(iface, "type") != str(ARPHRD_CAN):
        return f"{iface} exists but is not a CAN interface", False
    if not iface_is_up(iface):
        r = _run("ip", "link", "set", "up", iface)
        if r.returncode != 0:
            return f"`ip link set up {iface}` failed: {r.stderr.strip()}", created
    return _probe_bind(iface), created


def _delete(iface: str) -> None:
    _run("ip", "link", "del", "dev", iface)


@pytest.fixture(scope="session")
def vcan_iface() -> Iterator[str]:
    """Name of a live, up vcan interface (vcan0, or $PARKAGENT_VCAN)."""
    reason, created = bring_up(VCAN_IFACE)
    if reason is not None:
        if created:
            _delete(VCAN_IFACE)
        unavailable(reason)
    yield VCAN_IFACE
    if created:
        # Leave a developer's machine as we found it; in the VM it does not matter.
        _delete(VCAN_IFACE)


@pytest.fixture
def vcan(vcan_iface: str) -> str:
    """vcan_iface, checked up again for each test (a test may take the link down)."""
    if not iface_is_up(vcan_iface):
        r = _run("ip", "link", "set", "up", vcan_iface)
        assert r.returncode == 0, f"could not bring {vcan_iface} back up: {r.stderr}"
    return vcan_iface


@pytest.fixture
def make_vcan(vcan_iface: str) -> Iterator[Callable[[str], str]]:
    """Create extra, throw-away vcan interfaces (for tests that delete or rename links)."""
    made: list[str] = []

    def make(name: str) -> str:
        assert len(name) <= 15, "interface names are at most 15 characters"
        if _sysfs(name, "type") is not None:
            _delete(name)
        reason, created = bring_up(name)
        if created:
            made.append(name)
        if reason is not None:
            unavailable(reason)
        return name

    yield make
    for name in made:
        with contextlib.suppress(Exception):
            _delete(name)


@pytest.fixture(scope="session")
def can_utils() -> dict[str, str]:
    """Paths of the can-utils programs the tests drive (Debian package can-utils)."""
    found = {}
    for tool in ("cansend", "canplayer", "cangen", "candump"):
        path = shutil.which(tool)
        if path is None:
            unavailable(f"`{tool}` not found (apt-get install can-utils)")
        found[tool] = path
    return found


@pytest.fixture(scope="session")
def ars408_candump() -> Path:
    path = DATA_DIR / "ars408" / "candump.log"
    if not path.is_file():
        # Real data is part of the checkout (tests/data); missing is an error.
        pytest.fail(f"missing corpus file {path}", pytrace=False)
    return path


@pytest.fixture(scope="session", autouse=True)
def numpy_sorts_correctly() -> None:
    """Refuse to run on a CPU (or emulator) where numpy's argsort is wrong.

    QEMU 7.2's software emulation (TCG) of AVX2 breaks numpy 2.x's vectorised argsort
    (x86-simd-sort): wrong permutations from 10 elements up, and a segfault inside the
    detector. np.sort is unaffected and NPY_DISABLE_CPU_FEATURES does not reach that code.
    Booting the guest kernel with ``noxsave`` turns AVX off for user space, and numpy takes
    its SSE paths. Without this check the symptom is a harness that disagrees with itself.
    """
    import numpy as np

    a = np.random.default_rng(1).standard_normal(1000)
    if not np.all(np.diff(a[np.argsort(a)]) >= 0):
        pytest.exit(
            "numpy's argsort returns wrong results on this CPU (QEMU TCG AVX2 emulation): "
            "boot the VM kernel with `noxsave` (PARKAGENT_VM_APPEND)",
            returncode=3,
        )
