"""The map page as a person sees it: `parkagent fuse --http` on a fused database, the page
opened in headless Chromium (Debian's chromium and chromedriver, driven by selenium), the
stalls' colours read back from the DOM and checked against beliefs computed by hand, a
new message seen on the page without a reload, a screenshot kept."""

from __future__ import annotations

import json
import os
import select
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fusion_by_hand import CALIBRATION, PRIOR, by_hand

from agent.errors import SkipCounter
from agent.fusion.auth import add_key, sign
from agent.fusion.mapview import AGE_EDGES_S, AGE_OPACITY, P_COLOURS, P_EDGES, UNSEEN_OPACITY
from agent.io.stallmap import load_stall_map
from agent.sinks.datagram import open_datagram_sink
from agent.sinks.spool import SpoolSink

REPO = Path(__file__).resolve().parents[1]
MAP = REPO / "replay_logs" / "lot" / "map.geojson"
CHROMIUM = shutil.which("chromium")
CHROMEDRIVER = shutil.which("chromedriver")
CHANGE_LIMIT_S = 60.0  # generous for a loaded machine; the page's own interval is checked

if not (CHROMIUM and CHROMEDRIVER):
    if os.environ.get("CI"):
        raise RuntimeError("the browser test needs Debian's chromium and chromium-driver")
    pytest.skip("chromium / chromedriver not installed", allow_module_level=True)

if not os.environ.get("CI"):
    pytest.importorskip("selenium")  # the test extra; CI installs it
from selenium import webdriver  # noqa: E402
from selenium.webdriver.chrome.service import Service as DriverService  # noqa: E402
from selenium.webdriver.common.action_chains import ActionChains  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402


def expected_look(obs: list[tuple[float, bool]], t: float) -> tuple[str, float]:
    """(fill colour, fill opacity) of a stall, from the tables in docs/http.md."""
    p = by_hand(obs, t) if obs else PRIOR
    fill = P_COLOURS[sum(e <= p for e in P_EDGES)]
    if not obs:
        return fill, UNSEEN_OPACITY
    age = t - max(ti for ti, _ in obs)
    return fill, AGE_OPACITY[sum(e <= age for e in AGE_EDGES_S)]


def message(vid: str, seq: int, t_end: float, stalls: dict[str, bool]) -> dict:
    return {
        "schema": "parkagent.occupancy/1",
        "vehicle_id": vid,
        "seq": seq,
        "segment": {"id": f"{vid}-{seq}", "t_start": t_end - 30, "t_end": t_end, "points": 600},
        "stalls": [{"id": k, "occupied": v} for k, v in stalls.items()],
        "gaps": [],
        "clusters": [],
    }


def fuse(tmp: Path, *args: str, wait: bool = True):
    cmd = [sys.executable, "-m", "agent.cli.main", "fuse", "--db", str(tmp / "fusion.sqlite")]
    cmd += ["--keys", str(tmp / "keys.toml"), "--calibration", str(tmp / "cal.toml")]
    cmd += ["--map", str(tmp / "map.geojson"), *args]
    if wait:
        return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    return subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


@pytest.fixture
def fused(tmp_path):
    """A fused database (spool records imported with --once), then the live service on it."""
    lot = json.loads(MAP.read_text())
    sm = load_stall_map(MAP, SkipCounter())
    rings = dict(zip(sm.ids, sm.polygons_lonlat, strict=True))
    a0, a1 = rings["A-001"].mean(axis=0), rings["A-023"].mean(axis=0)
    b0, b1 = rings["B-001"].mean(axis=0), rings["B-022"].mean(axis=0)
    if ((a0 - b0) ** 2).sum() > ((a0 - b1) ** 2).sum():
        b0, b1 = b1, b0  # the rows are numbered in opposite directions
    aisle = [((a0 + b0) / 2).tolist(), ((a1 + b1) / 2).tolist()]
    curb = [rings["A-001"][0].tolist(), rings["A-023"][1].tolist()]
    lot["features"] += [
        {
            "type": "Feature",
            "properties": {"kind": k},
            "geometry": {"type": "LineString", "coordinates": c},
        }
        for k, c in (("aisle", aisle), ("curb", curb))
    ]
    (tmp_path / "map.geojson").write_text(json.dumps(lot))
    (tmp_path / "cal.toml").write_text(CALIBRATION)
    keys = {v: add_key(tmp_path / "keys.toml", v) for v in ("probe-01", "probe-02")}
    now = time.time()
    plan = [  # (vehicle, seq, age at the start, judgements): every fade class
        ("probe-01", 1, 50_000, {"A-001": True, "A-002": False}),
        ("probe-01", 2, 20_000, {"A-003": True, "A-004": False}),
        ("probe-01", 3, 4_000, {"A-005": True, "A-006": False, "A-001": False}),
        ("probe-01", 4, 1_000, {"A-007": True, "A-008": False}),
        (
            "probe-02",
            1,
            120,
            {"A-009": True, "A-010": False, "B-001": True, "B-002": False, "A-003": True},
        ),
    ]
    obs: dict[str, list[tuple[float, bool]]] = {sid: [] for sid in sm.ids}
    (tmp_path / "spool").mkdir()
    for vid, seq, age, stalls in plan:
        with SpoolSink(tmp_path / "spool" / vid, fsync=False) as spool:
            spool.write(sign(message(vid, seq, now - age, stalls), keys[vid]))
        for sid, occ in stalls.items():
            obs[sid].append((now - age, occ))
    done = fuse(tmp_path, "--spool", str(tmp_path / "spool"), "--once")
    assert done.returncode == 0 and "5 accepted" in done.stdout, done.stderr
    proc = fuse(tmp_path, "--udp", "127.0.0.1:0", "--http", "127.0.0.1:0", wait=False)
    ready, _, _ = select.select([proc.stdout], [], [], 60.0)
    line = proc.stdout.readline() if ready else ""
    if not line:
        proc.kill()
        raise AssertionError(f"the service did not start: {proc.stderr.read()}")
    info = json.loads(line)
    yield info, obs, keys, sm
    proc.terminate()
    try:
        assert proc.wait(20) == 0
    finally:
        proc.stdout.close()
        proc.stderr.close()


@pytest.fixture
def browser(tmp_path):
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in (
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp_path / 'chromium-profile'}",
        "--window-size=1100,900",
    ):
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=DriverService(CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(60)
    driver.set_script_timeout(60)
    yield driver
    driver.quit()


def wait_until(pred, limit_s: float, what: str):
    deadline = time.monotonic() + limit_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"no {what} within {limit_s:.0f} s")
        time.sleep(0.05)


READ_PAGE = """
const out = {t: window.parkmap.state.t, updates: window.parkmap.updates, stalls: {}};
for (const el of document.querySelectorAll('path.stall')) {
  out.stalls[el.dataset.id] = [el.getAttribute('fill'), Number(el.getAttribute('fill-opacity')),
                               el.classList.contains('unseen'), Number(el.dataset.p)];
}
out.counts = [...document.querySelectorAll('#counts tbody tr, #counts tfoot tr')].map(
  (tr) => [...tr.children].map((td) => td.textContent));
out.lines = [...document.querySelectorAll('polyline')].map((p) => p.getAttribute('class'));
return out;
"""


def check_colours(page: dict, obs: dict, sm) -> None:
    t = page["t"]
    assert set(page["stalls"]) == set(sm.ids)
    for sid, (fill, op, unseen, p) in page["stalls"].items():
        want_fill, want_op = expected_look(obs[sid], t)
        assert (fill, op) == (want_fill, want_op), (sid, obs[sid], t)
        assert unseen == (not obs[sid])
        assert p == pytest.approx(by_hand(obs[sid], t) if obs[sid] else PRIOR, abs=6e-4)


def test_the_page_draws_the_beliefs_and_follows_the_map(fused, browser, tmp_path):
    info, obs, keys, sm = fused
    url = info["http"]
    browser.get(url)
    wait_until(
        lambda: browser.execute_script("return window.parkmap && window.parkmap.updates"),
        60,
        "first drawing",
    )
    page = browser.execute_script(READ_PAGE)
    check_colours(page, obs, sm)
    # the colours really differ: fresh occupied red, fresh free blue, never seen faint
    looks = page["stalls"]
    assert looks["A-009"][0] in P_COLOURS[5:] and looks["A-010"][0] in P_COLOURS[:5]
    assert looks["A-009"][1] == 1.0 and looks["B-010"][1] == UNSEEN_OPACITY
    assert sorted(page["lines"]) == ["aisle", "curb"]
    # counts per lot: A has 10 observed stalls, B 2, the rest never seen
    counts = {row[0]: row[1:] for row in page["counts"]}
    t = page["t"]
    for group in ("A", "B"):
        ids = [s for s in sm.ids if s.startswith(group + "-")]
        seen = [s for s in ids if obs[s]]
        free = sum(by_hand(obs[s], t) < 0.5 for s in seen)
        assert counts[group][:3] == [str(free), str(len(seen) - free), str(len(ids) - len(seen))]
    assert counts["all"][4] == str(len(sm.ids))
    # nothing but the service itself: no CDN, no tile server
    names = browser.execute_script(
        "return performance.getEntriesByType('resource').map((e) => e.name)"
    )
    assert names and all(n.startswith(url) for n in names), names
    # hovering a stall tells its last vehicle and time
    el = browser.find_element(By.CSS_SELECTOR, 'path.stall[data-id="B-001"]')
    ActionChains(browser).move_to_element(el).perform()
    box = wait_until(
        lambda: (
            browser.find_element(By.ID, "info").is_displayed()
            and browser.find_element(By.ID, "info")
        ),
        20,
        "details on hover",
    )
    assert box.get_attribute("data-id") == "B-001"
    assert "probe-02" in box.text and "last seen" in box.text and "likely occupied" in box.text
    browser.save_screenshot(str(tmp_path / "map-page.png"))

    # A new message: the page changes without a reload.
    poll_ms = browser.execute_script("return window.parkmap.pollMs")
    assert 0 < poll_ms <= 2000  # the page's own update interval
    browser.execute_script("window.__same_document = true")
    before = browser.execute_script(READ_PAGE)
    assert before["stalls"]["B-010"][2]  # never seen so far
    t_msg = time.time()
    with open_datagram_sink(f"udp://{info['udp'][0]}") as udp:
        udp.write(sign(message("probe-02", 2, t_msg, {"B-010": True}), keys["probe-02"]))
    sent = time.monotonic()
    obs["B-010"].append((t_msg, True))
    want = expected_look(obs["B-010"], t_msg)
    wait_until(
        lambda: browser.execute_script(READ_PAGE)["stalls"]["B-010"][:2] == list(want),
        CHANGE_LIMIT_S,
        "change on the page",
    )
    seen_after_s = time.monotonic() - sent
    assert browser.execute_script("return window.__same_document === true")  # no reload
    after = browser.execute_script(READ_PAGE)
    check_colours(after, obs, sm)
    assert after["updates"] > before["updates"]
    counts_b = {row[0]: row[1:] for row in after["counts"]}["B"]
    assert counts_b[1] == str(int({r[0]: r[1:] for r in before["counts"]}["B"][1]) + 1)
    browser.save_screenshot(str(tmp_path / "map-page-after.png"))
    browser.set_window_size(390, 844)  # a phone
    browser.save_screenshot(str(tmp_path / "map-page-phone.png"))
    print(f"change seen on the page {seen_after_s:.2f} s after the datagram; {tmp_path}")
