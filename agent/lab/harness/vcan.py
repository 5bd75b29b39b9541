"""The harness's rig: CAN interfaces to play onto (vcan brought up, CAN FD where the radar
needs it, one per bus), can-utils, a private python-can udp_multicast bus where the kernel
has no CAN, and the reason why a machine cannot run the harness (HarnessEnvError)."""

from __future__ import annotations

import json
import re
import shutil
import socket
import subprocess
from pathlib import Path

from agent.car.interfaces.socketcan import CANFD_MTU

VM_HINT = (
    "this kernel has no CAN (vcan): run the harness inside the test VM, e.g. "
    "tests/vcan/run_vm_tests.sh --exec '.venv/bin/python -m agent harness replay_logs/pilot'"
)


class HarnessEnvError(Exception):
    """The machine cannot run the harness (no CAN in the kernel, no can-utils)."""


def sysfs_attr(iface: str, name: str) -> str | None:
    try:
        return (Path("/sys/class/net") / iface / name).read_text().strip()
    except OSError:
        return None


def bring_up_vcan(channel: str, fd: bool = False) -> str:
    """Makes ``channel`` a live CAN interface (creating a vcan of that name if missing),
    with ``fd`` one that carries CAN FD frames (MTU 72; a vcan's MTU is set while down);
    returns what was done. HarnessEnvError with a clear reason where it cannot be had."""
    if not hasattr(socket, "AF_CAN"):
        raise HarnessEnvError(f"this Python has no socket.AF_CAN; {VM_HINT}")
    done = "found"
    if sysfs_attr(channel, "type") is None:
        if shutil.which("modprobe"):
            subprocess.run(["modprobe", "vcan"], capture_output=True, check=False)
            subprocess.run(["modprobe", "can-raw"], capture_output=True, check=False)
        if not shutil.which("ip"):
            raise HarnessEnvError("no `ip` command (iproute2) to create the vcan interface")
        r = subprocess.run(
            ["ip", "link", "add", "dev", channel, "type", "vcan"],
            capture_output=True,
            text=True,
            check=False,
        )
        if r.returncode != 0:
            why = r.stderr.strip()
            if "Unknown device type" in why or "not supported" in why.lower():
                raise HarnessEnvError(VM_HINT)
            raise HarnessEnvError(f"`ip link add dev {channel} type vcan` failed: {why}")
        done = "created"
    elif sysfs_attr(channel, "type") != "280":
        raise HarnessEnvError(f"{channel} exists but is not a CAN interface")

    if fd and sysfs_attr(channel, "mtu") != str(CANFD_MTU):
        for cmd in (["down"], ["mtu", str(CANFD_MTU)]):
            r = subprocess.run(
                ["ip", "link", "set", channel, *cmd], capture_output=True, text=True, check=False
            )
            if r.returncode != 0:
                raise HarnessEnvError(
                    f"`ip link set {channel} {' '.join(cmd)}` failed: {r.stderr.strip()}"
                )
        done += ", CAN FD (mtu 72)"
    flags = sysfs_attr(channel, "flags")
    if flags is None or not int(flags, 16) & 1:
        r = subprocess.run(
            ["ip", "link", "set", "up", channel], capture_output=True, text=True, check=False
        )
        if r.returncode != 0:
            raise HarnessEnvError(f"`ip link set up {channel}` failed: {r.stderr.strip()}")
        done += ", set up"
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((channel,))
    except OSError as e:
        if e.errno == 97:  # EAFNOSUPPORT
            raise HarnessEnvError(VM_HINT) from None
        raise HarnessEnvError(f"cannot bind a CAN socket to {channel}: {e}") from None
    return done


def find_canplayer() -> str:
    """The path of can-utils' canplayer; HarnessEnvError if it is not installed."""
    path = shutil.which("canplayer")
    if path is None:
        raise HarnessEnvError("no `canplayer` (apt-get install can-utils)")
    return path


def private_udp_multicast() -> tuple[str, str]:
    """A python-can udp_multicast bus of one's own, for hosts without CAN: a random group in
    the interface-local scope ff11:: (never leaves the machine) and a random port, returned
    as (channel, CAN_CONFIG json) - the port must differ too, since a socket bound to a
    port hears every group joined on it. Put the json in the environment as CAN_CONFIG
    (python-can reads it) for this process and the daemon."""
    import random

    r = random.SystemRandom()
    channel = f"ff11::7079:{r.randrange(1, 0xFFFF):x}:{r.randrange(1, 0xFFFF):x}"
    return channel, json.dumps({"port": r.randrange(20000, 60000)})


def bus_interfaces(base: str, names: list[str]) -> dict[str, str]:
    """The vcan interface that carries each named bus: ``base`` for the first (sorted),
    then base's number counted up (vcan0, vcan1, ...)."""
    m = re.fullmatch(r"(.*?)(\d*)", base)
    stem, num = m.group(1), int(m.group(2) or 0)
    return {name: f"{stem}{num + k}" for k, name in enumerate(sorted(names))}
