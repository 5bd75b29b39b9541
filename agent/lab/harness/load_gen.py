"""What the load run sends: object-list cycles of six sensors (Status + General + Quality +
Extended frames, encoded through the DBC, so the decoder really works; most objects are
clutter with a low ProbOfExist that the detector drops before clustering) at a given
frame rate from a raw AF_CAN socket, and a synthetic 10 Hz NMEA drive (back and forth,
U-turns cut segments) that places the parked cars where the radar sees them."""

from __future__ import annotations

import datetime as dt
import math
import socket
import struct
import threading
import time

from agent.lab.harness.files import nmea_checksum
from agent.lab.harness.players import raw_can_id
from agent.model.projection import UtmProjection


def _nmea_line(body: str) -> str:
    return f"${body}*{nmea_checksum(body)}"


def _latlon_nmea(lat: float, lon: float) -> str:
    def part(v: float, width: int, pos: str, neg: str) -> str:
        a = abs(v)
        deg = int(a)
        minutes = (a - deg) * 60
        return f"{deg:0{width}d}{minutes:08.5f},{pos if v >= 0 else neg}"

    return f"{part(lat, 2, 'N', 'S')},{part(lon, 3, 'E', 'W')}"


def synthetic_fix_lines(t_utc: float, lat: float, lon: float, speed_mps: float, course_deg: float):
    when = dt.datetime.fromtimestamp(t_utc, dt.UTC)
    hms = when.strftime("%H%M%S") + f".{int(round(when.microsecond / 1e4)) % 100:02d}"
    ll = _latlon_nmea(lat, lon)
    rmc = (
        f"GNRMC,{hms},A,{ll},{speed_mps / 0.514444:.3f},{course_deg % 360:.2f},"
        f"{when.strftime('%d%m%y')},,,A"
    )
    gga = f"GNGGA,{hms},{ll},1,12,0.8,262.0,M,-34.5,M,,"
    return [_nmea_line(rmc), _nmea_line(gga)]


class LoadDrive:
    """A synthetic drive for the load run: back and forth along a 120 m line at 5 m/s
    (U-turns of 4 s at the ends cut segments), parked cars every 6 m on both sides."""

    SPEED = 5.0
    LEG_M = 120.0
    TURN_S = 4.0

    def __init__(self, lat0: float = 42.30032, lon0: float = -83.70515):
        self.proj = UtmProjection.for_point(lat0, lon0)
        self.x0, self.y0 = self.proj.forward(lat0, lon0)
        import numpy as np

        xs = np.arange(-10.0, self.LEG_M + 10.0, 6.0)
        self.cars = np.concatenate(
            [np.stack([xs, np.full_like(xs, 4.5)], 1), np.stack([xs, np.full_like(xs, -4.5)], 1)]
        )

    def pose(self, t: float) -> tuple[float, float, float, float]:
        """x, y (local m), heading (rad from east), speed at t seconds into the drive."""
        leg_s = self.LEG_M / self.SPEED
        period = 2 * (leg_s + self.TURN_S)
        u = t % period
        if u < leg_s:
            return u * self.SPEED, -1.5, 0.0, self.SPEED
        u -= leg_s
        if u < self.TURN_S:  # a half circle of radius 1.5 m around (LEG_M, 0)
            a = math.pi * u / self.TURN_S
            v = math.pi * 1.5 / self.TURN_S
            return self.LEG_M + 1.5 * math.sin(a), -1.5 * math.cos(a), a, v
        u -= self.TURN_S
        if u < leg_s:
            return self.LEG_M - u * self.SPEED, 1.5, math.pi, self.SPEED
        u -= leg_s
        a = math.pi + math.pi * u / self.TURN_S
        v = math.pi * 1.5 / self.TURN_S
        return -1.5 * math.sin(a - math.pi), 1.5 * math.cos(a - math.pi), a, v

    def fix_lines(self, t_drive: float, t_utc: float) -> list[str]:
        x, y, h, v = self.pose(t_drive)
        lon, lat = self.proj.inverse(self.x0 + x, self.y0 + y)
        course = (90.0 - math.degrees(h)) % 360.0  # grid heading from east -> course
        return synthetic_fix_lines(t_utc, lat, lon, v, course)


def load_frames(profile, vehicle, drive: LoadDrive, seconds: float, fps: float):
    """The frames of the load run: (send time offset, can_id, data) arrays, six sensors
    cycling at ~14 Hz, each cycle padded with clutter objects to reach ``fps``."""
    import numpy as np

    rng = np.random.default_rng(7)
    sensors = list(vehicle.sensors)
    cycle_s = 0.070
    cycles_per_s = len(sensors) / cycle_s
    per_cycle = fps / cycles_per_s  # frames: 1 status + 3 per object
    n_obj = max(1, min(80, int(round((per_cycle - 1) / 3))))
    t_out, id_out, data_out = [], [], []
    counter = 0
    k = 0
    while True:
        t_cycle = k * cycle_s
        if t_cycle >= seconds:
            break
        x, y, h, v = drive.pose(t_cycle)
        for j, s in enumerate(sensors):
            t = t_cycle + j * cycle_s / len(sensors)
            # Parked cars seen by this sensor: world -> vehicle -> sensor frame. A car's
            # return wanders along its 4 m side and 0.1 m across it, as a real one does
            # (the detector wants clusters with an extent, not single points).
            along = rng.uniform(-2.0, 2.0, len(drive.cars))
            across = rng.normal(0.0, 0.1, len(drive.cars))
            dx = drive.cars[:, 0] + along - x
            dy = drive.cars[:, 1] + across - y
            fwd = math.cos(h) * dx + math.sin(h) * dy
            left = -math.sin(h) * dx + math.cos(h) * dy
            sx, sy = fwd - s.x_m, left - s.y_m
            yaw = math.radians(s.yaw_deg)
            dl = math.cos(yaw) * sx + math.sin(yaw) * sy
            dlat = -math.sin(yaw) * sx + math.cos(yaw) * sy
            rng_m = np.hypot(dl, dlat)
            az = np.degrees(np.arctan2(dlat, dl))
            seen = (rng_m < s.range_m) & (np.abs(az) < s.fov_deg / 2) & (dl > 0)
            real_l, real_lat = dl[seen][:n_obj], dlat[seen][:n_obj]
            n_real = len(real_l)
            n_fill = n_obj - n_real
            cl = np.concatenate([real_l, rng.uniform(0.5, 10.0, n_fill)])
            clat = np.concatenate([real_lat, rng.uniform(-8.0, 8.0, n_fill)])
            prob = np.concatenate([np.full(n_real, 0.999), np.full(n_fill, 0.1)])
            ego_l = -v * math.cos(yaw)
            ego_lat = v * math.sin(yaw)
            objs = {
                "dist_long_m": cl,
                "dist_lat_m": clat,
                "vrel_long_mps": np.full(n_obj, ego_l),
                "vrel_lat_mps": np.full(n_obj, ego_lat),
                "dyn_prop": np.full(n_obj, 1),
                "rcs_dbsm": np.full(n_obj, 5.0),
                "prob_exist": prob,
                "Class": np.full(n_obj, 1),
                "Length": np.full(n_obj, 4.5),
                "Width": np.full(n_obj, 1.8),
            }
            for i, (cid, data) in enumerate(profile.encode_cycle(s.id, counter, objs)):
                t_out.append(t + i * 1.0 / fps)
                id_out.append(cid)
                data_out.append(data)
        counter += 1
        k += 1
    order = np.argsort(np.asarray(t_out), kind="stable")
    return (
        np.asarray(t_out)[order],
        np.asarray(id_out, np.uint32)[order],
        [data_out[i] for i in order],
    )


class RawSender(threading.Thread):
    """Sends prepared frames on a raw AF_CAN socket at their times (bursts every 2 ms)."""

    def __init__(self, channel: str, t_rel, can_id, payloads):
        super().__init__(name="load-sender", daemon=True)
        self.channel = channel
        pairs = zip(can_id, payloads, strict=True)
        self.records = [struct.pack("=IB3x8s", raw_can_id(i), len(d), bytes(d)) for i, d in pairs]
        self.t_rel = t_rel
        self.sent = 0
        self.send_errors = 0
        self.t0: float | None = None
        self.t_end: float | None = None
        self.first = threading.Event()
        self._halt = threading.Event()

    def run(self) -> None:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        sock.bind((self.channel,))
        t_rel, recs = self.t_rel, self.records
        n = len(recs)
        i = 0
        t0 = time.monotonic()
        self.t0 = time.time()
        self.first.set()
        try:
            while i < n and not self._halt.is_set():
                now = time.monotonic() - t0
                if t_rel[i] > now:
                    time.sleep(min(0.002, t_rel[i] - now))
                    continue
                while i < n and t_rel[i] <= now:
                    try:
                        sock.send(recs[i])
                        self.sent += 1
                        i += 1
                    except BlockingIOError:
                        time.sleep(0.0005)
                    except OSError as e:
                        if e.errno == 105:  # ENOBUFS: the tx queue is full; wait a bit
                            time.sleep(0.0005)
                            continue
                        self.send_errors += 1
                        i += 1
        finally:
            self.t_end = time.time()
            sock.close()

    def wait_t0(self) -> float:
        """The wall-clock time of the first frame (waits for it)."""
        self.first.wait()
        return self.t0

    def stop(self) -> None:
        self._halt.set()
