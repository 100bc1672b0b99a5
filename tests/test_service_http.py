"""The service over a real uvicorn on loopback, and the workbench page in headless Chromium
(driven over the DevTools protocol): the page loads, a shot can be taken, a measurement appears."""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import subprocess
import threading
import time
from pathlib import Path

import httpx
import pytest
import uvicorn
from test_service_helpers import ShotCamera, zip_dir

from drivers.replay import ReplayCamera
from drivers.storage import load_recording
from slcapture.service import Settings, create_app
from slcapture.service.devices import DeviceManager


class LiveServer:
    """uvicorn in a thread on 127.0.0.1 with an OS-chosen port; stops within a bounded time."""

    def __init__(self, app) -> None:
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0,
                                                    log_level="warning", lifespan="on"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> str:
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.05)
        port = self.server.servers[0].sockets[0].getsockname()[1]
        return f"http://127.0.0.1:{port}"

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(15)


@pytest.fixture(scope="module")
def live(tmp_path_factory, fixtures_dir):
    """A server with a shot-serving bench camera and a replayed box camera (calibration active)."""
    rec = load_recording(fixtures_dir / "recordings" / "calibration")
    bench = ShotCamera([rec.load_frame(i) for i in range(2)])
    box_dir = fixtures_dir / "recordings" / "box"
    station = ReplayCamera(f"replay://{box_dir}?loop=1", box_dir, loop=True)
    devices = DeviceManager.from_cameras({"bench": bench, "station": station}, rate_hz=10)
    settings = Settings(data_dir=tmp_path_factory.mktemp("live") / "data", open_devices=False)
    with LiveServer(create_app(settings, devices=devices)) as url:
        with httpx.Client(base_url=url, timeout=30) as c:
            cal = c.post("/v1/calibrations", files={"file": (
                "c.zip", zip_dir(fixtures_dir / "recordings" / "true_calibration"))})
            assert cal.status_code == 201, cal.text
            assert c.put("/v1/devices/station/calibration",
                         json={"calibration_id": cal.json()["id"]}).status_code == 200
        yield url
    devices.close()


def test_http_smoke(live):
    with httpx.Client(base_url=live, timeout=30) as c:
        assert c.get("/v1/health").json()["status"] == "ok"
        assert [d["id"] for d in c.get("/v1/devices").json()] == ["bench", "station"]
        page = c.get("/")
        assert page.status_code == 200 and "slcapture workbench" in page.text
        assert c.get("/static/app.js").status_code == 200
        with c.stream("GET", "/v1/devices/station/preview.mjpg?frames=2&fps=30") as r:
            body = b"".join(r.iter_bytes())
        assert body.count(b"Content-Type: image/jpeg") == 2
        r = c.post("/v1/dimensioning", json={"device_id": "station", "station_id": "http"},
                   headers={"Idempotency-Key": "smoke-1"})
        assert r.status_code == 200, r.text
        listed = c.get("/v1/measurements", params={"station_id": "http"}).json()["items"]
        assert [m["id"] for m in listed] == [r.json()["id"]]
        assert c.get("/v1/nothing").json()["error"]["code"] == "not_found"


# -- headless Chromium over the DevTools protocol ------------------------------------------------

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


class DevTools:
    """A minimal DevTools-protocol client for one page (``websockets`` sync client)."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self._id = 0
        self.events: list[dict] = []  # what the page reported meanwhile (Network.* when enabled)

    def call(self, method: str, **params):
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=60))
            if "method" in msg:
                self.events.append(msg)
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]

    def js(self, expression: str):
        r = self.call("Runtime.evaluate", expression=expression, awaitPromise=True,
                      returnByValue=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait_for(self, expression: str, timeout_s: float = 60.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                value = self.js(expression)
            except RuntimeError:  # the page is (re)loading: the element is not there yet
                value = None
            if value:
                return value
            time.sleep(0.2)
        status = self.js("document.getElementById('status').textContent")
        raise AssertionError(f"timed out waiting for {expression}; status: {status}")


@pytest.fixture
def browser(tmp_path):
    if CHROMIUM is None:
        pytest.skip("chromium is not installed (apt-get install chromium)")
    pytest.importorskip("websockets")
    proc = subprocess.Popen(
        [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run",
         "--disable-dev-shm-usage", "--window-size=1400,1300",
         "--remote-debugging-address=127.0.0.1",
         "--remote-debugging-port=0", f"--user-data-dir={tmp_path / 'profile'}",
         "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        port = None
        deadline = time.monotonic() + 30
        while port is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            m = re.search(r"DevTools listening on ws://127\.0\.0\.1:(\d+)/", line)
            if m:
                port = int(m.group(1))
            elif not line and proc.poll() is not None:
                break
        if port is None:
            pytest.fail("chromium did not report its DevTools port")
        threading.Thread(target=proc.stderr.read, daemon=True).start()  # keep the pipe drained
        pages = httpx.get(f"http://127.0.0.1:{port}/json/list", timeout=10).json()
        page = next(p for p in pages if p["type"] == "page")
        from websockets.sync.client import connect

        with connect(page["webSocketDebuggerUrl"], max_size=50 * 2**20, open_timeout=20) as ws:
            yield DevTools(ws)
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def test_workbench_page_in_chromium(live, browser, tmp_path):
    dt = browser
    dt.call("Page.enable")
    dt.call("Page.navigate", url=live + "/")
    dt.wait_for("document.getElementById('device') && "
                "document.getElementById('device').options.length === 2")
    # the live preview shows IR
    dt.wait_for("document.getElementById('preview').naturalWidth === 640")
    # a calibration session on the bench: the default board (8 x 6 inner corners, 5 cm)
    dt.js("document.getElementById('new-session').click()")
    dt.wait_for("!document.getElementById('shot').disabled")
    dt.js("document.getElementById('shot').click()")
    text = dt.wait_for("(t => t.includes('next:') && t)"
                       "(document.getElementById('feedback').textContent)")
    assert "board found" in text and "distance 0.70" in text, text
    dt.wait_for("document.querySelectorAll('#shots li').length === 1")  # rendered after it
    # the station: measure now, the measurement appears with its overlay
    dt.js("(s => { s.value = 'station'; s.dispatchEvent(new Event('change')); })"
          "(document.getElementById('device'))")
    dt.wait_for("document.getElementById('devinfo').textContent.includes('replay')")
    dt.js("document.getElementById('measure').click()")
    dt.wait_for("document.querySelectorAll('#measurements tr.measurement').length === 1")
    dt.wait_for("document.querySelector('#measurements img').naturalWidth === 640")
    result = dt.js("document.getElementById('measure-result').textContent")
    assert result.startswith("box ") and " cm " in result, result
    shot = dt.call("Page.captureScreenshot", format="png")
    out = Path(os.environ.get("SLCAPTURE_SCREENSHOT", tmp_path / "workbench.png"))
    out.write_bytes(base64.b64decode(shot["data"]))


@pytest.fixture
def bench_server(tmp_path, fixtures_dir):
    """A server with the bench and the station cameras, and its ``Services`` (to plant a
    finished solve job without running one)."""
    rec = load_recording(fixtures_dir / "recordings" / "calibration")
    bench = ShotCamera([rec.load_frame(i) for i in range(2)])
    box_dir = fixtures_dir / "recordings" / "box"
    station = ReplayCamera(f"replay://{box_dir}?loop=1", box_dir, loop=True)
    devices = DeviceManager.from_cameras({"bench": bench, "station": station}, rate_hz=10)
    app = create_app(Settings(data_dir=tmp_path / "data", open_devices=False), devices=devices)
    with LiveServer(app) as url:
        with httpx.Client(base_url=url, timeout=30) as c:
            cal = c.post("/v1/calibrations", files={"file": (
                "c.zip", zip_dir(fixtures_dir / "recordings" / "true_calibration"))})
            assert cal.status_code == 201, cal.text
            assert c.put("/v1/devices/station/calibration",
                         json={"calibration_id": cal.json()["id"]}).status_code == 200
        yield url, app.state.services, cal.json()["id"]
    devices.close()


def _select(dt, device: str) -> None:
    dt.js(f"(s => {{ s.value = '{device}'; s.dispatchEvent(new Event('change')); }})"
          "(document.getElementById('device'))")
    dt.wait_for(f"document.getElementById('device').value === '{device}'")


def test_page_activates_on_the_sessions_device_and_survives_a_reload(bench_server, browser):
    from slcapture.service.db import JobRow, new_id

    url, services, station_cal = bench_server
    dt = browser
    dt.call("Page.enable")
    dt.call("Page.navigate", url=url + "/")
    dt.wait_for("document.getElementById('device').options.length === 2")
    assert dt.js("document.getElementById('apikey').placeholder").startswith("optional")
    # a session on the bench, one shot
    _select(dt, "bench")
    dt.js("document.getElementById('new-session').click()")
    dt.wait_for("!document.getElementById('shot').disabled")
    sid = dt.js("document.getElementById('session-id').textContent").split()[0]
    # the live preview is the MJPEG stream, with the session's board looked for in each frame
    dt.wait_for("!document.getElementById('board-state').hidden")
    assert dt.js("document.getElementById('board-state').textContent").startswith("board ")
    frames = int(dt.js("document.getElementById('preview').dataset.frames"))
    dt.wait_for(f"+document.getElementById('preview').dataset.frames > {frames + 1}")
    dt.js("document.getElementById('shot').click()")
    dt.wait_for("document.querySelectorAll('#shots li').length === 1")
    # a reload keeps the session: it is reopened on its device, with its shot
    dt.call("Page.reload")
    dt.wait_for(f"document.getElementById('session-id').textContent.startsWith('{sid}')")
    dt.wait_for("document.querySelectorAll('#shots li').length === 1")
    assert dt.js("document.getElementById('device').value") == "bench"
    # a solve that finished (planted: the real one takes minutes), then a reload while the
    # page still tracked it: the quality figures come before "Activate"
    job_id = new_id("job")
    with services.db.session() as s:
        s.add(JobRow(id=job_id, kind="calibration_solve", state="done", progress=1.0,
                     stage="done", params={"session_id": sid},
                     result={"calibration_id": station_cal, "session_id": sid, "shots": 5,
                             "quality": {"images_used": 5, "converged": True,
                                         "baseline_m": 0.0751, "cost_mean": 0.0123}}))
    dt.js(f"localStorage.setItem('slcapture.job', '{job_id}')")
    dt.call("Page.reload")
    dt.wait_for("!document.getElementById('activate').hidden")
    quality = dt.js("document.getElementById('quality').textContent")
    assert "images used: 5" in quality and "baseline 75.1 mm" in quality, quality
    # the operator looks at the station meanwhile; Activate still means the session's bench
    _select(dt, "station")
    assert dt.js("document.getElementById('activate').textContent").endswith("on bench")
    dt.js("document.getElementById('activate').click()")
    dt.wait_for("document.getElementById('status').textContent.includes('active on bench')")
    assert dt.js("document.getElementById('device').value") == "station"  # no fallback
    with httpx.Client(base_url=url, timeout=30) as c:
        active = {d["id"]: d["calibration_id"] for d in c.get("/v1/devices").json()}
    assert active == {"bench": station_cal, "station": station_cal}
    # a second click changes nothing on the station either
    dt.js("document.getElementById('activate').click()")
    dt.wait_for("document.getElementById('status').textContent.includes('active on bench')")


def test_page_overlay_opens_full_size(live, browser):
    dt = browser
    dt.call("Page.enable")
    dt.call("Page.navigate", url=live + "/")
    dt.wait_for("document.getElementById('device').options.length === 2")
    _select(dt, "station")
    dt.js("document.getElementById('station-id').value = 'overlay-test'")
    dt.js("document.getElementById('tare').click()")
    dt.wait_for("document.getElementById('tare-result').textContent.includes('floor at')")
    # the page tares on the whole image, and the replayed station has its box in view: that
    # tare is not the floor, and a measurement against it is refused (floor_moved_since_tare)
    dt.js("document.getElementById('measure').click()")
    dt.wait_for("document.getElementById('status').textContent.includes('floor moved')")
    # tared on the floor alone (the bottom rows), the box is measured
    with httpx.Client(base_url=live, timeout=30) as c:
        assert c.post("/v1/stations/overlay-test/tare",
                      json={"device_id": "station", "roi": [0, 400, 640, 80]}).status_code == 200
    dt.js("document.getElementById('measure').click()")
    dt.wait_for("document.getElementById('measure-result').textContent.startsWith('box ')")
    dt.wait_for("document.querySelectorAll('#measurements tr.measurement').length === 1")
    dt.wait_for("document.querySelector('#measurements img').naturalWidth === 640")
    row = dt.js("document.querySelector('#measurements tr.measurement').textContent")
    assert "station · cal_" in row, row
    # the tare's result stays beside the measurement's
    assert "floor at" in dt.js("document.getElementById('tare-result').textContent")
    assert dt.js("document.getElementById('measure-result').textContent").startswith("box ")
    assert not dt.js("document.getElementById('viewer').open")
    dt.js("document.querySelector('#measurements img').click()")
    dt.wait_for("document.getElementById('viewer').open")
    dt.wait_for("document.getElementById('viewer-img').naturalWidth === 640")
    width = dt.js("document.getElementById('viewer-img').getBoundingClientRect().width")
    assert width >= 640, width  # full size, not the 160 px thumbnail
    # a verification of the station (two captured frames of the replayed box) shows in the
    # panel with the division it met
    with httpx.Client(base_url=live, timeout=60) as c:
        assert c.put("/v1/stations/overlay-test", json={"device_id": "station"}
                     ).status_code == 200
        v = c.post("/v1/stations/overlay-test/verify",
                   json={"reference_m": [0.324, 0.264, 0.1], "count": 2})
        assert v.status_code == 200, v.text
        division = v.json()["division_m"]
    dt.js("document.getElementById('viewer').close()")
    dt.js("document.getElementById('measure').click()")  # reloads the station's lists
    dt.wait_for("document.querySelectorAll('#verifications tr.verification').length === 1")
    row = dt.js("document.querySelector('#verifications tr.verification').textContent")
    assert ("none" if division is None else f"d = {division * 1000:g} mm") in row, row
    assert "2 of 2" in row, row


def test_docs_render_offline_in_chromium(live, browser):
    """Swagger UI and ReDoc render from the server alone: every request the page makes goes
    to the server's own origin (the machine's network may be off)."""
    dt = browser
    dt.call("Network.enable")
    dt.call("Page.enable")
    dt.call("Page.navigate", url=live + "/docs")
    title = dt.wait_for("(e => e && e.textContent)(document.querySelector('.swagger-ui .title'))")
    assert title.startswith("slcapture"), title
    dt.wait_for("document.querySelectorAll('.opblock').length > 30")
    dt.call("Page.navigate", url=live + "/redoc")
    dt.wait_for("document.querySelectorAll('[data-section-id]').length > 10")
    time.sleep(1.0)  # ReDoc adds its maker's logo (from a CDN) a moment after the content
    dt.js("1")  # collect the events that came meanwhile
    sent = {e["params"]["requestId"]: e["params"]["request"]["url"] for e in dt.events
            if e["method"] == "Network.requestWillBeSent"}
    blocked = {e["params"]["requestId"] for e in dt.events
               if e["method"] == "Network.loadingFailed"
               and e["params"].get("blockedReason") == "csp"}
    assert any(u.endswith("/docs-static/swagger-ui-bundle.js") for u in sent.values())
    assert any(u.endswith("/docs-static/redoc.standalone.js") for u in sent.values())
    elsewhere = {u for rid, u in sent.items()
                 if not u.startswith((live, "data:", "blob:")) and rid not in blocked}
    assert not elsewhere, elsewhere  # anything else the page tried was refused by its CSP


def test_page_with_keys_required_and_a_station_key(tmp_path, fixtures_dir, browser):
    """The key field says a key is required; a station key sees no calibration controls."""
    from slcapture.service.db import Database
    from slcapture.service.security import create_key

    settings = Settings(data_dir=tmp_path / "data", open_devices=False, require_keys=True)
    settings.data_dir.mkdir(parents=True)
    db = Database(settings.database_url)
    db.create_all()
    _, station_key = create_key(db, "station", "bench page")
    _, operator_key = create_key(db, "operator")
    db.dispose()
    box_dir = fixtures_dir / "recordings" / "box"
    devices = DeviceManager.from_cameras(
        {"station": ReplayCamera(f"replay://{box_dir}?loop=1", box_dir, loop=True)}, rate_hz=10)
    try:
        with LiveServer(create_app(settings, devices=devices)) as url:
            dt = browser
            dt.call("Page.enable")
            dt.call("Page.navigate", url=url + "/")
            dt.wait_for("document.getElementById('apikey').placeholder === "
                        "'required by this server'")
            dt.wait_for("document.getElementById('status').className === 'bad'")  # 401 shown
            for key, hidden in ((station_key, True), (operator_key, False)):
                dt.js(f"localStorage.setItem('slcapture.key', '{key}')")
                dt.call("Page.reload")
                dt.wait_for("document.getElementById('device').options.length === 1")
                shown = "true" if hidden else "false"
                dt.wait_for(f"document.getElementById('calibration').hidden === {shown}")
                assert dt.js("document.getElementById('emitter').disabled") is hidden
                dt.wait_for("document.getElementById('preview').naturalWidth === 640")
    finally:
        devices.close()
