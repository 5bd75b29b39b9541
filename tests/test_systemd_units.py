"""The shipped systemd files: systemd-analyze verify and security, the network file, the
example config, and the unit's sandbox (seccomp allow list, address families,
MemoryDenyWriteExecute) applied to the agent's own imports and I/O.

systemd-analyze comes from the Debian/Ubuntu package ``systemd``. Outside CI a machine
without it skips those tests; in CI (``$CI`` set) a missing tool is a failure, since a
skipped check there would pass a broken unit.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SYSTEMD = REPO / "systemd"
UNIT = SYSTEMD / "parkagent.service"
NETWORK = SYSTEMD / "80-can0.network"
EXAMPLE = SYSTEMD / "parkagent.toml.example"
SYSCTL = SYSTEMD / "60-parkagent-can.conf"
EXEC_PATH = "/opt/parkagent/bin/parkagent"
MAX_EXPOSURE = 2.5


def _analyze() -> str:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        msg = "systemd-analyze is missing (apt-get install systemd)"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return tool


def _parse_unit(path: Path) -> dict[str, list[tuple[str, str]]]:
    """Sections to (key, value) in order: unit files repeat keys, configparser can't."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), [])
            continue
        key, _, value = line.partition("=")
        assert current is not None, f"{path}: {raw!r} outside a section"
        current.append((key.strip(), value.strip()))
    return sections


def _values(sections, section: str, key: str) -> list[str]:
    return [v for k, v in sections.get(section, []) if k == key]


def _one(sections, section: str, key: str) -> str:
    vals = _values(sections, section, key)
    assert len(vals) == 1, f"[{section}] {key}: {vals}"
    return vals[0]


def test_unit_verifies(tmp_path):
    """`verify` also checks that ExecStart's binary exists, which it does not on a build
    machine: the check runs on a copy whose ExecStart names a stub at a temporary path
    (everything else byte for byte the same), and the real path is checked apart."""
    tool = _analyze()
    text = UNIT.read_text()
    exec_line = re.compile(rf"^ExecStart={re.escape(EXEC_PATH)} ", re.M)
    assert len(exec_line.findall(text)) == 1
    stub = tmp_path / "bin" / "parkagent"
    stub.parent.mkdir()
    stub.write_text("#!/bin/sh\nexit 0\n")
    stub.chmod(0o755)
    copy = tmp_path / "parkagent.service"  # the same name: verify checks it too
    copy.write_text(exec_line.sub(f"ExecStart={stub} ", text))
    r = subprocess.run([tool, "verify", str(copy)], capture_output=True, text=True, timeout=60)
    # verify exits 0 on mere warnings ("Unknown key", "Failed to parse"): none may name
    # our unit. Lines about the host's own units are not ours to fix.
    ours = [
        line
        for line in (r.stdout + r.stderr).splitlines()
        if "parkagent" in line or str(tmp_path) in line
    ]
    assert r.returncode == 0, r.stderr
    assert ours == []


def test_unit_exposure_is_low():
    tool = _analyze()
    r = subprocess.run(
        [tool, "security", "--offline=yes", "--no-pager", str(UNIT)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    m = re.search(r"Overall exposure level for parkagent\.service: (\d+(?:\.\d+)?)", r.stdout)
    assert m, r.stdout + r.stderr
    exposure = float(m.group(1))
    assert exposure <= MAX_EXPOSURE, r.stdout
    # The threshold flag agrees (exposure is reported x10 internally).
    r2 = subprocess.run(
        [tool, "security", "--offline=yes", f"--threshold={int(MAX_EXPOSURE * 10)}", str(UNIT)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r2.returncode == 0


def test_unit_settings():
    u = _parse_unit(UNIT)
    s = "Service"
    assert _one(u, s, "Type") == "notify"
    assert _one(u, s, "NotifyAccess") == "main"
    assert _one(u, s, "ExecStart") == f"{EXEC_PATH} run --wait --config /etc/parkagent/agent.toml"
    assert _one(u, s, "Restart") == "on-failure"
    assert _one(u, s, "WatchdogSec").endswith("s")
    assert _one(u, s, "DynamicUser") == "yes"
    assert _one(u, s, "StateDirectory") == "parkagent"
    assert _one(u, s, "ConfigurationDirectory") == "parkagent"
    # the DBC catalog cache: $XDG_CACHE_HOME/parkagent is the unit's CacheDirectory
    assert _one(u, s, "CacheDirectory") == "parkagent"
    assert "XDG_CACHE_HOME=/var/cache" in " ".join(_values(u, s, "Environment")).split()
    assert "dialout" in _one(u, s, "SupplementaryGroups").split()
    assert _one(u, s, "DevicePolicy") == "closed"
    assert "char-ttyUSB rw" in _values(u, s, "DeviceAllow")
    families = _one(u, s, "RestrictAddressFamilies").split()
    assert {"AF_CAN", "AF_UNIX", "AF_INET", "AF_INET6"} == set(families)
    assert _one(u, s, "CapabilityBoundingSet") == ""
    assert _one(u, s, "MemoryDenyWriteExecute") == "yes"
    assert _one(u, s, "UMask") == "0077"
    assert "255.255.255.255" in " ".join(_values(u, s, "IPAddressAllow"))
    # These would hide or unmap the serial GPS device.
    for key in ("PrivateDevices", "PrivateUsers"):
        assert _values(u, s, key) in ([], ["no"])
    assert _values(u, "Install", "WantedBy") == ["multi-user.target"]


def test_can_network_file():
    n = _parse_unit(NETWORK)
    assert _one(n, "Match", "Name") == "can0"
    assert _one(n, "CAN", "BitRate") == "500K"
    assert _one(n, "CAN", "ListenOnly") == "yes"
    assert _one(n, "CAN", "RestartSec") == "100ms"
    assert _one(n, "Link", "RequiredForOnline") == "no"
    if shutil.which("systemd-analyze"):
        r = subprocess.run(
            ["systemd-analyze", "timespan", "100ms"], capture_output=True, text=True, timeout=30
        )
        assert r.returncode == 0 and "100ms" in r.stdout


def test_sysctl_file_lets_the_agent_have_the_buffer_it_asks_for():
    from agent.car.daemon import SMALL_RCVBUF
    from agent.car.interfaces.socketcan import RCVBUF_BYTES

    settings = {}
    for line in SYSCTL.read_text().splitlines():
        if line.strip() and not line.lstrip().startswith(("#", ";")):
            key, value = (x.strip() for x in line.split("=", 1))
            settings[key] = int(value)
    assert settings == {"net.core.rmem_max": RCVBUF_BYTES}
    assert RCVBUF_BYTES >= SMALL_RCVBUF  # so the agent's own warning stays quiet


def test_example_config_documents_the_keys():
    cfg = tomllib.loads(EXAMPLE.read_text())
    assert set(cfg) >= {"vehicle", "map", "state", "can", "gps", "sinks"}
    assert set(cfg["can"]) == {"interface", "channel", "bitrate"}
    assert cfg["can"]["channel"] == "can0" and cfg["can"]["bitrate"] == 500000
    assert cfg["gps"]["source"] in ("serial", "gpsd")
    assert set(cfg["gps"]) == {"source", "device", "baud", "host", "port"}
    assert {"file"} == set(cfg["vehicle"]) == set(cfg["map"])
    # The device the config names is one the unit's DeviceAllow= lets through.
    assert re.fullmatch(r"/dev/tty(USB|ACM)\d+", cfg["gps"]["device"])


SANDBOX_CHILD = textwrap.dedent(
    r"""
    import ctypes, json, os, socket, sys, tempfile
    spec = json.load(open(sys.argv[1]))
    libc = ctypes.CDLL(None, use_errno=True)
    seccomp = ctypes.CDLL("libseccomp.so.2", use_errno=True)
    seccomp.seccomp_init.restype = ctypes.c_void_p
    seccomp.seccomp_init.argtypes = [ctypes.c_uint32]
    seccomp.seccomp_rule_add_array.argtypes = [
        ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint, ctypes.c_void_p]
    seccomp.seccomp_load.argtypes = [ctypes.c_void_p]
    seccomp.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]

    class ArgCmp(ctypes.Structure):
        _fields_ = [("arg", ctypes.c_uint), ("op", ctypes.c_int),
                    ("datum_a", ctypes.c_uint64), ("datum_b", ctypes.c_uint64)]

    ALLOW, EPERM = 0x7FFF0000, 0x00050000 | 1
    ctx = seccomp.seccomp_init(EPERM)  # SystemCallErrorNumber=EPERM
    nr_socket = seccomp.seccomp_syscall_resolve_name(b"socket")
    for name in spec["syscalls"]:
        nr = seccomp.seccomp_syscall_resolve_name(name.encode())
        if nr < 0 or nr == nr_socket:
            continue  # not on this architecture; socket() is family-filtered below
        assert seccomp.seccomp_rule_add_array(ctx, ALLOW, nr, 0, None) == 0, name
    for family in spec["families"]:  # RestrictAddressFamilies=
        cmp = ArgCmp(0, 4, family, 0)  # arg0 == family (SCMP_CMP_EQ)
        assert seccomp.seccomp_rule_add_array(ctx, ALLOW, nr_socket, 1, ctypes.byref(cmp)) == 0
    assert seccomp.seccomp_load(ctx) == 0  # also sets no_new_privs (NoNewPrivileges=)
    # MemoryDenyWriteExecute=: systemd >= 254 uses this very prctl where the kernel has it.
    mdwe = libc.prctl(65, 1, 0, 0, 0) == 0

    out = {"mdwe": mdwe}
    import mmap
    try:
        mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
        out["wx_refused"] = False
    except OSError:
        out["wx_refused"] = True
    try:
        os.chroot("/")  # root could, but @privileged is filtered out
        out["chroot_refused"] = False
    except PermissionError:
        out["chroot_refused"] = True
    try:
        socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, 0).close()
        out["netlink_refused"] = False
    except PermissionError:
        out["netlink_refused"] = True
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        out["can"] = "ok"
    except OSError as e:  # no CAN module in this kernel is fine; EPERM would not be
        out["can"] = "EPERM" if isinstance(e, PermissionError) else "unavailable"

    # The agent's dependencies, and a little of what they do in the agent.
    import numpy as np, scipy, sklearn, pyproj, can, cantools, serial, pynmea2, msgpack
    from sklearn.cluster import MeanShift
    X = np.random.default_rng(0).normal(size=(400, 2))
    out["clusters"] = int(len(set(MeanShift(bandwidth=0.8).fit(X).labels_)))
    t = pyproj.Transformer.from_crs(4326, 32617, always_xy=True)
    out["utm_x"] = round(t.transform(-83.7161, 42.2931)[0])
    cb = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_int)(lambda x: x + 1)  # libffi closure
    out["ctypes_callback"] = cb(41)
    pynmea2.parse("$GPGGA,184353.07,1929.045,S,02410.506,E,1,04,2.6,100.00,M,-33.9,M,,0000*6D")

    # The agent's own I/O: fsync'ed spool, the seq counter, datagrams, sd_notify.
    from agent.car.sinks.spool import SpoolSink, read_spool
    from agent.car.sinks.datagram import open_datagram_sink
    from agent.model.state import SeqCounter
    from agent.model.sdnotify import Notifier
    d = tempfile.mkdtemp()
    seqs = SeqCounter(d, "probe-01", block=2)
    with SpoolSink(os.path.join(d, "spool"), max_file_bytes=100) as spool:
        for _ in range(5):
            spool.write({"seq": seqs.next(), "pad": "x" * 40})
    out["spooled"] = [m["seq"] for m in read_spool(os.path.join(d, "spool"))]
    r = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    r.bind(("127.0.0.1", 0))
    udp = open_datagram_sink(f"udp://127.0.0.1:{r.getsockname()[1]}")
    udp.write({"seq": 1})
    r.settimeout(2)
    out["udp"] = msgpack.unpackb(r.recv(100))["seq"]
    n = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    n.bind(os.path.join(d, "notify"))
    Notifier(os.path.join(d, "notify")).ready()
    out["notify"] = n.recv(100).decode()
    print(json.dumps(out))
    """
)


def _syscall_groups(tool: str) -> dict[str, list[str]]:
    text = subprocess.run(
        [tool, "syscall-filter", "--no-pager"], capture_output=True, text=True, timeout=30
    ).stdout
    groups: dict[str, list[str]] = {}
    current = None
    for line in text.splitlines():
        if re.fullmatch(r"@[\w-]+", line):
            current = groups.setdefault(line, [])
        elif current is not None and re.fullmatch(r"    [@\w-]+", line):
            current.append(line.strip())
        elif not line.strip():
            current = None
    return groups


def _expand(groups: dict[str, list[str]], names: list[str]) -> set[str]:
    out: set[str] = set()
    for name in names:
        out |= _expand(groups, groups[name]) if name.startswith("@") else {name}
    return out


def test_agent_runs_inside_the_units_sandbox(tmp_path):
    """The unit's SystemCallFilter=, RestrictAddressFamilies= and MemoryDenyWriteExecute=
    rebuilt with libseccomp (which systemd itself uses) and PR_SET_MDWE in a child
    process, which then imports numpy/scipy/scikit-learn/pyproj/python-can/cantools and
    does the agent's own I/O. Refusals prove the filter is live; everything else must
    work. No PID 1 systemd is needed, so this runs in containers and CI alike."""
    tool = _analyze()
    u = _parse_unit(UNIT)
    allow, deny = [], []
    for entry in _values(u, "Service", "SystemCallFilter"):
        (deny if entry.startswith("~") else allow).extend(entry.lstrip("~").split())
    groups = _syscall_groups(tool)
    syscalls = _expand(groups, allow) - _expand(groups, deny)
    assert "chroot" not in syscalls and "setrlimit" not in syscalls and "fsync" in syscalls
    families = [getattr(socket, f) for f in _one(u, "Service", "RestrictAddressFamilies").split()]
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"syscalls": sorted(syscalls), "families": families}))
    try:
        import ctypes

        ctypes.CDLL("libseccomp.so.2")
    except OSError:
        pytest.fail("libseccomp.so.2 is missing (it comes with the systemd package)")
    r = subprocess.run(
        [sys.executable, "-c", SANDBOX_CHILD, str(spec)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["chroot_refused"] and out["netlink_refused"]
    assert out["can"] != "EPERM"
    import pyproj

    utm = pyproj.Transformer.from_crs(4326, 32617, always_xy=True).transform(-83.7161, 42.2931)
    assert out["clusters"] >= 1 and out["utm_x"] == round(utm[0])
    assert out["ctypes_callback"] == 42
    assert out["spooled"] == [1, 2, 3, 4, 5]
    assert out["udp"] == 1 and out["notify"] == "READY=1"
    if not out["mdwe"]:
        pytest.skip("this kernel has no PR_SET_MDWE (Linux < 6.3): W+X not exercised")
    assert out["wx_refused"]
