"""The serial GPS source on a real pseudo-terminal through pyserial: lines arrive stamped
with the host time, and an unplugged receiver (the pty closed) is reopened once it is back
(the device path re-pointed, as udev's /dev/serial/by-id link is)."""

import os
import queue
import time

import pytest

from agent.car.gps.nmea import NmeaParser
from agent.car.interfaces.serialgps import SerialGpsReader

RMC = "$GPRMC,123519.00,A,4217.5860,N,08342.9660,W,5.0,90.0,140524,,,A*{cs}"
GGA = "$GPGGA,123519.00,4217.5860,N,08342.9660,W,1,08,0.9,263.0,M,-34.5,M,,*{cs}"


def nmea(template: str) -> str:
    body = template.split("*")[0][1:]
    cs = 0
    for ch in body:
        cs ^= ord(ch)
    return template.format(cs=f"{cs:02X}")


def new_pty(link: str) -> int:
    master, slave = os.openpty()
    name = os.ttyname(slave)
    os.close(slave)
    if os.path.lexists(link):
        os.unlink(link)
    os.symlink(name, link)
    return master


def collect(q: queue.Queue, want: int, timeout: float = 10.0) -> list[str]:
    lines: list[str] = []
    deadline = time.monotonic() + timeout
    while len(lines) < want and time.monotonic() < deadline:
        try:
            kind, payload = q.get(timeout=0.1)
        except queue.Empty:
            continue
        assert kind == "nmea"
        lines.extend(payload)
    return lines


@pytest.mark.parametrize("baud", [4800, 115200])
def test_pty_lines_reach_the_parser_with_host_time(tmp_path, baud):
    link = str(tmp_path / "gps")
    master = new_pty(link)
    q: queue.Queue = queue.Queue()
    reader = SerialGpsReader(link, baud, q, reopen_s=0.1)
    reader.start()
    try:
        assert reader.connected.wait(5)
        t0 = time.time()
        os.write(master, (nmea(RMC) + "\r\n" + nmea(GGA) + "\r\n").encode())
        lines = collect(q, 2)
        assert len(lines) == 2
        assert lines[0].startswith("(") and lines[0].endswith(nmea(RMC))
        stamp = float(lines[0][1 : lines[0].index(")")])
        assert t0 - 0.01 <= stamp <= time.time()
        parser = NmeaParser()
        fixes = parser.feed(lines)
        fixes = fixes if len(fixes) else parser.flush()
        assert len(fixes) == 1
        assert fixes.lat_deg[0] == pytest.approx(42 + 17.586 / 60)
        assert fixes.t_host[0] == pytest.approx(stamp)
    finally:
        reader.stop()
        reader.join(5)
        os.close(master)


def test_unplugged_receiver_is_reopened(tmp_path):
    link = str(tmp_path / "gps")
    master = new_pty(link)
    q: queue.Queue = queue.Queue()
    reader = SerialGpsReader(link, 9600, q, reopen_s=0.1)
    reader.start()
    try:
        assert reader.connected.wait(5)
        os.write(master, (nmea(RMC) + "\r\n").encode())
        assert len(collect(q, 1)) == 1
        os.close(master)  # unplugged: the read fails, the device node goes away
        os.unlink(link)
        deadline = time.monotonic() + 5
        while reader.connected.is_set() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not reader.connected.is_set()
        time.sleep(0.3)  # it keeps trying while the device is absent
        assert reader.counts["open_failed"] >= 1
        master = new_pty(link)  # plugged back in
        assert reader.connected.wait(5)
        os.write(master, (nmea(GGA) + "\r\n").encode())
        lines = collect(q, 1)
        assert len(lines) == 1 and lines[0].endswith(nmea(GGA))
        assert reader.counts["reconnects"] >= 1
    finally:
        reader.stop()
        reader.join(5)
        os.close(master)
