"""The real ARS408 recording (tests/data/ars408/candump.log) played onto vcan0 with
canplayer and read through the live path (CanReader: kernel filters, the raw recvmsg loop,
FrameBatch hand-over) into the radar decoder gives the same objects as decoding the file:
every cycle, every value. The file is played 8x faster than recorded (144 s -> 18 s, about
1,050 frames/s through the filter): the cycles are 70 ms apart, 9 ms when compressed, far
from the decoder's 0.5 s cycle timeout, and the compressed copy is what the offline side
decodes too."""

from __future__ import annotations

import queue
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from agent.car.interfaces.socketcan import CanReader
from agent.car.io.canlog import read_can_log
from agent.car.radar.decoder import RadarDecoder
from agent.car.radar.detections import Detections
from agent.car.radar.profile import load_profile
from agent.model.errors import SkipCounter
from agent.model.vehicle import RadarProfileConfig

pytestmark = pytest.mark.vcan
SPEEDUP = 8.0
FIELDS = (
    "sensor",
    "obj_id",
    "dist_long_m",
    "dist_lat_m",
    "vrel_long_mps",
    "vrel_lat_mps",
    "dyn_prop",
    "rcs_dbsm",
    "prob_exist",
)


def compressed_copy(src: Path, dst: Path, speedup: float) -> None:
    out = []
    t0 = None
    for line in src.read_text().splitlines():
        ts, rest = line.split(" ", 1)
        t = float(ts[1:-1])
        t0 = t if t0 is None else t0
        out.append(f"({t0 + (t - t0) / speedup:.6f}) {rest}\n")
    dst.write_text("".join(out))


def decode_all(profile, batches) -> tuple[Detections, RadarDecoder]:
    dec = RadarDecoder(profile)
    parts = [dec.push(b) for b in batches]
    parts.append(dec.flush())
    return Detections.concat(parts), dec


def test_ars408_over_vcan_decodes_like_the_file(vcan, can_utils, ars408_candump, tmp_path):
    profile = load_profile(RadarProfileConfig(), [0])
    played = tmp_path / "ars408_x8.log"
    compressed_copy(ars408_candump, played, SPEEDUP)
    file_batches = list(read_can_log(played, SkipCounter()))
    want, want_dec = decode_all(profile, file_batches)
    frames = np.concatenate([b.can_id for b in file_batches])
    t_file = np.concatenate([b.t for b in file_batches])
    expected = int(np.isin(frames, profile.can_ids()).sum())
    # 2001 cycles, one detection per Obj_1_General frame.
    assert want_dec.cycles == 2001 and len(want) == int((frames == 0x60B).sum()) == 5609

    q: queue.Queue = queue.Queue()
    reader = CanReader(vcan, profile.can_ids(), q)
    reader.start()
    try:
        assert reader.connected.wait(30), reader.last_error
        r = subprocess.run(
            ["canplayer", "-I", str(played), f"{vcan}=can0"], capture_output=True, text=True
        )
        assert r.returncode == 0, r.stderr
        deadline = time.monotonic() + 60
        while reader.counts["frames"] < expected and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        reader.stop()
        reader.join(10)
    batches = []
    while not q.empty():
        kind, b = q.get_nowait()
        assert kind == "frames"
        batches.append(b)
    assert reader.counts["socket_drops"] == 0
    assert reader.counts["frames"] == expected, dict(reader.counts)
    got, got_dec = decode_all(profile, batches)

    assert got_dec.cycles == want_dec.cycles
    assert len(got) == len(want)
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    # Times are the kernel's receive times: the file's, shifted by when canplayer started,
    # plus its scheduling lateness.
    shift = got.t - want.t
    assert np.ptp(shift) < 0.5, (shift.min(), shift.max())
    assert abs(np.median(shift) - (got.t[0] - want.t[0])) < 0.25
    assert t_file.size == len(frames)
