"""The service hardened (issue 14): one server per data dir, start-up order, keys, hosts,
PNG bombs, server paths, strict requests and the error-code list."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import pytest

from slcapture.cli import main
from slcapture.service import Settings
from slcapture.service.db import Database, JobRow
from slcapture.service.lock import LOCK_NAME, holder_pid

SERVE_ENV = {"SLCAPTURE_OPEN_DEVICES": "false", "SLCAPTURE_SIM_CALIBRATION": "false",
             "SLCAPTURE_COMPUTE_WORKERS": "0"}


def _serve(data, port: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "slcapture", "serve", "--port", str(port), "--data-dir",
         str(data)], env={**os.environ, **SERVE_ENV},
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# -- 1. one server per data dir; the port before jobs and cameras ----------------------------


def test_second_server_on_a_data_dir_exits_2_naming_the_holder(tmp_path):
    data = tmp_path / "d"
    first = _serve(data, _free_port())
    try:
        deadline = time.monotonic() + 60
        while holder_pid(data) != first.pid:
            assert first.poll() is None, first.communicate()
            assert time.monotonic() < deadline, "the first server did not take the lock"
            time.sleep(0.1)
        second = _serve(data, _free_port())
        try:
            _, stderr = second.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            second.kill()
            second.communicate()
            pytest.fail("a second server on the same data dir kept running")
        assert second.returncode == 2, stderr
        assert f"in use by process {first.pid}" in stderr, stderr
        assert first.poll() is None  # the first one runs on
    finally:
        first.terminate()
        first.communicate(timeout=30)
    assert (data / LOCK_NAME).is_file()


def test_port_in_use_exits_before_jobs_resume(tmp_path, monkeypatch, capsys):
    for k, v in SERVE_ENV.items():
        monkeypatch.setenv(k, v)
    data = tmp_path / "d"
    data.mkdir()
    db = Database(Settings(data_dir=data).database_url)
    db.create_all()
    with db.session() as s:
        s.add(JobRow(id="job_0123456789abcdef", kind="calibration_solve", state="running",
                     params={"session_id": "ses_0123456789abcdef"}))
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert main(["serve", "--port", str(port), "--data-dir", str(data)]) == 2
    assert "cannot listen on 127.0.0.1" in capsys.readouterr().err
    row = db.get(JobRow, "job_0123456789abcdef")
    assert (row.state, row.attempts, row.stage) == ("running", 0, "queued")  # untouched
    db.dispose()


def test_lifespan_takes_the_lock(tmp_path):
    from fastapi.testclient import TestClient

    from slcapture.service import create_app
    from slcapture.service.lock import DataDirLocked

    data = tmp_path / "d"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys; from slcapture.service.lock import acquire; "
         f"acquire({str(data)!r}); print('held', flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        app = create_app(Settings(data_dir=data, open_devices=False))
        with pytest.raises(DataDirLocked, match=f"process {holder.pid}"), TestClient(app):
            pass
    finally:
        holder.stdin.close()
        holder.wait(30)
    with TestClient(create_app(Settings(data_dir=data, open_devices=False))) as c:
        assert c.get("/v1/health").status_code == 200  # free again once the holder ended


# -- 2. keys that mean something; the Host header --------------------------------------------


def _app_client(tmp_path, backend="embedded", **kw):
    """The service with a fake camera ``dev0`` on ``backend`` (``service_backends``)."""
    from service_backends import service_client
    from test_service_helpers import FakeCamera

    from slcapture.service.devices import DeviceManager

    devices = DeviceManager.from_cameras({"dev0": FakeCamera()})
    return service_client(tmp_path, backend, devices, **kw)


def _code(resp, status: int) -> str:
    assert resp.status_code == status, resp.text
    return resp.json()["error"]["code"]


def test_open_mode_has_no_key_routes_and_checks_keys_sent(tmp_path, backend):
    from slcapture.service.security import create_key

    with _app_client(tmp_path, backend) as c:
        assert _code(c.post("/v1/keys", json={"scope": "admin"}), 404) == "not_found"
        assert _code(c.get("/v1/keys"), 404) == "not_found"
        assert _code(c.delete("/v1/keys/0123456789ab"), 404) == "not_found"
        assert not any(p.startswith("/v1/keys") for p in c.get("/openapi.json").json()["paths"])
        assert c.get("/v1/devices").status_code == 200  # no key: the open demo
        wrong = {"X-API-Key": "slc_0123456789ab_" + "x" * 43}
        assert _code(c.get("/v1/devices", headers=wrong), 401) == "unauthorized"
        assert _code(c.get("/v1/devices", headers={"Authorization": "Bearer nope"}),
                     401) == "unauthorized"
        _, station = create_key(c.app.state.services.db, "station")
        st = {"X-API-Key": station}
        assert c.get("/v1/devices", headers=st).status_code == 200
        assert _code(c.put("/v1/devices/dev0/emitter", json={"on": False}, headers=st),
                     403) == "forbidden"  # a station key stays a station key


def test_key_creation_needs_an_admin_key(tmp_path):
    from slcapture.service.db import Database as Db
    from slcapture.service.security import create_key

    settings = Settings(data_dir=tmp_path / "data", require_keys=True)
    settings.data_dir.mkdir(parents=True)
    db = Db(settings.database_url)
    db.create_all()
    _, admin = create_key(db, "admin")
    _, operator = create_key(db, "operator")
    db.dispose()
    with _app_client(tmp_path, require_keys=True) as c:
        assert _code(c.post("/v1/keys", json={"scope": "admin"}), 401) == "unauthorized"
        assert _code(c.post("/v1/keys", json={"scope": "station"},
                            headers={"X-API-Key": operator}), 403) == "forbidden"
        assert c.post("/v1/keys", json={"scope": "station"},
                      headers={"X-API-Key": admin}).status_code == 201


@pytest.mark.parametrize(("host", "ok"), [
    ("attacker.example", False), ("127.0.0.1:8000", True), ("localhost", True),
    ("[::1]:8000", True), ("LOCALHOST:1", True), ("127.0.0.1.attacker.example", False),
    ("plant.example", True), ("cam.plant.example", False), ("a.bench.example:80", True),
    ("", False)])
def test_host_header_is_checked(tmp_path, host, ok):
    with _app_client(tmp_path, allowed_hosts=["plant.example", "*.bench.example"]) as c:
        r = c.get("/v1/devices", headers={"Host": host})
        if ok:
            assert r.status_code == 200, r.text
        else:
            assert _code(r, 400) == "bad_host"
            assert "--allowed-host" in r.json()["error"]["message"]


def test_cli_keys_refuse_a_missing_data_dir(tmp_path, capsys):
    data = tmp_path / "typo"
    assert main(["keys", "create", "--scope", "admin", "--data-dir", str(data)]) == 2
    assert "no data directory" in capsys.readouterr().err
    assert main(["keys", "list", "--data-dir", str(data)]) == 2
    assert not data.exists()
    data.mkdir()  # a directory that is not a data dir: no database in it
    assert main(["keys", "list", "--data-dir", str(data)]) == 2
    assert "no database" in capsys.readouterr().err
    assert not (data / "slcapture.db").exists()
    assert main(["keys", "create", "--scope", "admin", "--init", "--data-dir", str(data)]) == 0
    assert capsys.readouterr().out.startswith("slc_")
    assert main(["keys", "list", "--data-dir", str(data)]) == 0


# -- 3. PNG bombs refused from the header; 4. no server paths in answers ---------------------


def _small_recording(tmp_path):
    from test_service_helpers import FakeCamera

    from drivers.storage import RecordingWriter

    cam = FakeCamera()
    with cam:
        frames = [cam.read() for _ in range(2)]
    out = tmp_path / "rec"
    with RecordingWriter(out, device={"vendor": "Test"}) as w:
        for f in frames:
            w.add(f)
    return out


def test_png_bomb_is_refused_from_its_header(tmp_path):
    from test_service_helpers import png_bomb

    from core.formats import FormatError
    from drivers.storage import png_size, read_png16

    path = tmp_path / "bomb.png"
    path.write_bytes(png_bomb())
    assert path.stat().st_size < 1_000_000 and png_size(path.read_bytes()) == (20000, 20000)
    t0 = time.perf_counter()
    with pytest.raises(FormatError, match=r"bomb\.png: image is 20000x20000, more than"):
        read_png16(path)
    with pytest.raises(FormatError, match=r"image is 20000x20000 but the camera is 64x48"):
        read_png16(path, (48, 64), max_pixels=10**12)
    assert time.perf_counter() - t0 < 0.5  # decoding it takes seconds and gigabytes


@pytest.mark.parametrize("camera_says", ["its own size", "20000x20000"])
def test_uploaded_png_bomb_is_refused_cheaply(tmp_path, backend, camera_says):
    import json

    from test_service_helpers import png_bomb, zip_dir

    rec = _small_recording(tmp_path)
    (rec / "frames" / "000000_ir.png").write_bytes(png_bomb())
    if camera_says != "its own size":
        meta = json.loads((rec / "recording.json").read_text())
        meta["camera"]["width"] = meta["camera"]["height"] = 20000
        (rec / "recording.json").write_text(json.dumps(meta))
    with _app_client(tmp_path, backend) as c:
        t0 = time.perf_counter()
        r = c.post("/v1/recordings", files={"file": ("r.zip", zip_dir(rec), "application/zip")})
        assert time.perf_counter() - t0 < 2.0
        assert _code(r, 422) == "bad_format"
        message = r.json()["error"]["message"]
        # refused from the PNG's header, or (the recording's camera says so) from
        # recording.json's plausible image size before any PNG is read
        assert ("image is 20000x20000" in message
                or "camera.width: expected an integer <= 16384, got 20000" in message), message


def test_mask_bomb_is_refused_from_its_header():
    import base64

    from test_service_helpers import png_bomb

    from slcapture.service.errors import ApiError
    from slcapture.service.measure import decode_mask

    t0 = time.perf_counter()
    with pytest.raises(ApiError, match="mask_png_base64 is 20000x20000 but the frame is 64x48"):
        decode_mask(base64.b64encode(png_bomb()).decode(), (48, 64))
    assert time.perf_counter() - t0 < 0.5


def test_errors_name_no_server_paths(tmp_path, backend):
    from test_service_helpers import zip_dir, zip_members

    rec = _small_recording(tmp_path)
    good = zip_dir(rec, "myrec/")
    (rec / "frames" / "000001_ir.png").write_bytes(b"\x89PNG\r\n\x1a\ntruncated")
    with _app_client(tmp_path, backend) as c:
        root = str(c.app.state.services.data.root)
        for prefix, name in (("", "frames/000001_ir.png"),
                             ("myrec/", "myrec/frames/000001_ir.png")):
            r = c.post("/v1/recordings",
                       files={"file": ("r.zip", zip_dir(rec, prefix), "application/zip")})
            assert _code(r, 422) == "bad_format"
            message = r.json()["error"]["message"]
            assert message.startswith((f"{name}: truncated PNG", f"{name}: corrupt PNG")), message
            assert root not in r.text and str(tmp_path) not in r.text and "/tmp" not in r.text
        # a stored file gone bad is named inside the data dir
        made = c.post("/v1/recordings", files={"file": ("r.zip", good, "application/zip")})
        rec_id = made.json()["id"]
        (c.app.state.services.data.recording(rec_id) / "recording.json").write_text("{nope")
        r = c.get(f"/v1/recordings/{rec_id}")
        assert _code(r, 422) == "bad_format"
        assert r.json()["error"]["message"].startswith(
            f"recordings/{rec_id}/recording.json: not valid JSON"), r.text
        assert root not in r.text and str(tmp_path) not in r.text
        # a calibration upload's broken member
        r = c.post("/v1/calibrations", files={"file": (
            "c.zip", zip_members({"cal/calibration.json": b"{nope"}), "application/zip")})
        assert _code(r, 422) == "bad_format"
        assert r.json()["error"]["message"].startswith("cal/calibration.json: not valid JSON")
        assert root not in r.text and str(tmp_path) not in r.text


# -- 5. strict requests; one documented list of error codes ---------------------------------


def _invalid(resp, field: str, status: int = 422) -> dict:
    from slcapture.service.errors import ERROR_CODES

    assert resp.status_code == status, resp.text
    body = resp.json()["error"]
    assert body["code"] == "invalid_request" and "invalid_request" in ERROR_CODES
    assert body["details"] and body["details"][0]["field"].startswith(field), body
    return body


def test_requests_are_strict(tmp_path, backend):
    with _app_client(tmp_path, backend) as c:
        base = {"recording_id": "rec_0123456789abcdef", "calibration_id": "cal_0123456789abcdef"}
        problem = _invalid(c.post("/v1/dimensioning", json={**base, "frmae": 3}),
                           "frmae")["details"][0]["problem"]
        assert "not permitted" in problem
        _invalid(c.post("/v1/dimensioning", json={**base, "frame": True}), "frame")
        _invalid(c.post("/v1/dimensioning", json={**base, "frame": "1"}), "frame")
        _invalid(c.put("/v1/devices/dev0/emitter", json={"on": "yes"}), "on")
        _invalid(c.put("/v1/devices/dev0/emitter", json={"on": 1}), "on")
        assert c.get("/v1/devices").json()[0]["emitter"] is True  # unchanged
        _invalid(c.post("/v1/calibration-sessions", json={"device_id": "dev0",
                                                          "checkerboard": {"cols": 8, "rows": 6,
                                                                           "square_m": 0.05,
                                                                           "sqare": 1}}),
                 "checkerboard.sqare")
        _invalid(c.post("/v1/devices/dev0/recordings", json={"frames": 2.0}), "frames")
        # ints still fill floats
        made = c.post("/v1/calibration-sessions", json={
            "device_id": "dev0", "checkerboard": {"cols": 8, "rows": 6, "square_m": 1}})
        assert made.status_code == 201, made.text


def test_invalid_roi_is_invalid_request(tmp_path, backend):
    with _app_client(tmp_path, backend) as c:
        for roi in ([0, 0, 10], [0, 0, 10, 10, 1], [-1, 0, 10, 10], [0, 0, 1.5, 10]):
            _invalid(c.post("/v1/stations/st1/tare", json={"device_id": "dev0", "roi": roi}),
                     "roi")
        for roi in ([0, 0, 0, 10], [60, 0, 10, 10], [0, 40, 10, 10], [64, 48, 1, 1]):
            body = _invalid(c.post("/v1/stations/st1/tare",
                                   json={"device_id": "dev0", "roi": roi}), "roi")
            assert "not inside the 64x48 image" in body["message"], body


def test_malformed_json_and_multipart(tmp_path, backend):
    with _app_client(tmp_path, backend) as c:
        r = c.post("/v1/dimensioning", content=b'{"device_id": "dev0", "frame": ',
                   headers={"Content-Type": "application/json"})
        body = _invalid(r, "body")
        assert "malformed JSON" in body["details"][0]["problem"]
        assert not any(d["field"].isdigit() for d in body["details"])
        r = c.post("/v1/recordings", content=b"--xyz\r\nnonsense",
                   headers={"Content-Type": "multipart/form-data; boundary=xyz"})
        assert r.status_code in (400, 422), r.text
        assert r.json()["error"]["code"] == "invalid_request", r.text


def test_error_codes_are_one_documented_list():
    import re
    from pathlib import Path

    from slcapture.service.errors import ERROR_CODES, ApiError, error_response

    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    section = readme.split("### Errors", 1)[1].split("\n### ", 1)[0]
    rows = dict(re.findall(r"^\| `([a-z_]+)` \| (\d{3}) \|", section, re.M))
    assert rows == {code: str(status) for code, (status, _) in ERROR_CODES.items()}
    with pytest.raises(ValueError, match="undocumented error code 'http_error'"):
        ApiError(400, "http_error", "x")
    with pytest.raises(ValueError, match="undocumented error code"):
        error_response(400, "whatever", "x")


# -- 6. lists with cursor pagination; typed answers -----------------------------------------


def _pages(c, url, limit=2, **params) -> list[list[dict]]:
    """Every page of a list, following next_cursor."""
    pages, cursor = [], None
    while True:
        q = {**params, "limit": limit} | ({} if cursor is None else {"cursor": cursor})
        r = c.get(url, params=q)
        assert r.status_code == 200, r.text
        body = r.json()
        assert set(body) == {"items", "next_cursor"}
        pages.append(body["items"])
        cursor = body["next_cursor"]
        if cursor is None:
            return pages
        assert len(pages) < 50


def _fake_measurement(services, station_id, when=None):
    from slcapture.service.db import MeasurementRow, new_id, utcnow

    m_id = new_id("meas")
    with services.db.session() as s:
        s.add(MeasurementRow(id=m_id, station_id=station_id, created_at=when or utcnow(),
                             result={
            "id": m_id, "station_id": station_id, "size_m": [0.3, 0.2, 0.1],
            "center_m": [0, 0, 1], "rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
            "initial": {}, "refined": {}, "elapsed_s": 0.2,
            "overlay_url": f"/v1/overlays/{m_id}.png",
            "floor": {"normal": [0, -1, 0], "distance_m": 1.0}}))
    return m_id


def test_lists_page_with_cursors(tmp_path, backend):
    import datetime as dt

    from test_service import small_calibration
    from test_service_helpers import zip_dir

    from drivers.storage import save_calibration
    from slcapture.service.db import JobRow

    save_calibration(small_calibration(), tmp_path / "cal")
    with _app_client(tmp_path, backend, start_jobs=False) as c:
        services = c.app.state.services
        recs = [c.post("/v1/devices/dev0/recordings", json={"frames": 1}).json()["id"]
                for _ in range(3)]
        cals = [c.post("/v1/calibrations", files={"file": (
            "c.zip", zip_dir(tmp_path / "cal"), "application/zip")}).json()["id"]
            for _ in range(3)]
        sess = [c.post("/v1/calibration-sessions", json={"device_id": "dev0"}).json()["id"]
                for _ in range(3)]
        t0 = dt.datetime(2026, 12, 1, tzinfo=dt.UTC)
        with services.db.session() as s:  # two jobs at the same instant: the id breaks the tie
            for i, state in enumerate(["done", "failed", "done"]):
                s.add(JobRow(id=f"job_000000000000000{i}", kind="calibration_solve",
                             state=state, params={}, created_at=t0 + dt.timedelta(
                                 seconds=min(i, 1))))
        for st in ("st-c", "st-a", "st-b"):
            assert c.put(f"/v1/stations/{st}", json={}).status_code == 201
        meas = [_fake_measurement(services, "st-a", t0 + dt.timedelta(minutes=i))
                for i in range(5)]

        for url, made, params in (("/v1/recordings", recs, {}),
                                  ("/v1/recordings", recs, {"source": "capture"}),
                                  ("/v1/calibrations", cals, {"source": "upload"}),
                                  ("/v1/calibration-sessions", sess, {"device_id": "dev0"}),
                                  ("/v1/measurements", meas, {"station_id": "st-a"})):
            pages = _pages(c, url, **params)
            ids = [x["id"] for p in pages for x in p]
            assert ids == made[::-1], (url, ids)  # newest first, each once
            assert [len(p) for p in pages] == [2] * (len(made) // 2) + [len(made) % 2] * (
                len(made) % 2)
        jobs = [x["id"] for p in _pages(c, "/v1/jobs") for x in p]
        assert jobs == ["job_0000000000000002", "job_0000000000000001", "job_0000000000000000"]
        assert [x["id"] for p in _pages(c, "/v1/jobs", state="done") for x in p] == [
            "job_0000000000000002", "job_0000000000000000"]
        stations = [x["id"] for p in _pages(c, "/v1/stations") for x in p]
        assert stations == ["st-a", "st-b", "st-c"]  # stations by id
        assert c.get("/v1/calibration-sessions").json()["items"][0]["shots"] == 0
        assert c.get("/v1/recordings", params={"source": "upload"}).json() == {
            "items": [], "next_cursor": None}
        # one measurement by id
        one = c.get(f"/v1/measurements/{meas[0]}")
        assert one.status_code == 200 and one.json()["id"] == meas[0]
        assert one.json()["created_at"].startswith("2026-12-01T00:00:00")
        assert _code(c.get("/v1/measurements/meas_0123456789abcdef"), 404) == "not_found"
        # a cursor that is not ours
        for bad in ("nope", "bm9wZQ", "WyJ4Il0"):
            _invalid(c.get("/v1/recordings", params={"cursor": bad}), "query.cursor")
        _invalid(c.get("/v1/recordings", params={"limit": 0}), "query.limit")


def test_openapi_describes_the_answers(tmp_path):
    with _app_client(tmp_path) as c:
        spec = c.get("/openapi.json").json()

    def ok_schema(path, method):
        responses = spec["paths"][path][method]["responses"]
        code = next(k for k in responses if k.startswith("2"))
        return responses[code]["content"]["application/json"]["schema"]

    for path in ("/v1/recordings", "/v1/calibrations", "/v1/calibration-sessions",
                 "/v1/jobs", "/v1/stations", "/v1/measurements"):
        ref = ok_schema(path, "get")["$ref"].rsplit("/", 1)[1]
        page = spec["components"]["schemas"][ref]
        assert set(page["properties"]) == {"items", "next_cursor"}
        assert "$ref" in page["properties"]["items"]["items"], (path, page)
    measurement = ok_schema("/v1/dimensioning", "post")
    assert measurement == {"$ref": "#/components/schemas/Measurement"}
    props = spec["components"]["schemas"]["Measurement"]["properties"]
    assert {"size_m", "center_m", "rotation", "floor", "overlay_url"} <= set(props)
    assert ok_schema("/v1/measurements/{measurement_id}", "get") == measurement
    # every JSON answer has a schema (no bare "object, any properties")
    untyped = []
    for path, methods in spec["paths"].items():
        for method, op in methods.items():
            for code, resp in op["responses"].items():
                schema = resp.get("content", {}).get("application/json", {}).get("schema")
                if code.startswith("2") and schema is not None and not (
                        "$ref" in schema or schema.get("type") == "array"):
                    untyped.append(f"{method.upper()} {path} {code}: {schema}")
    assert not untyped, "\n".join(untyped)


# -- 7. station-scoped keys ------------------------------------------------------------------


def test_station_keys_act_only_for_their_station(tmp_path, capsys):
    from slcapture.service.db import Database as Db
    from slcapture.service.security import create_key

    settings = Settings(data_dir=tmp_path / "data", require_keys=True)
    settings.data_dir.mkdir(parents=True)
    db = Db(settings.database_url)
    db.create_all()
    _, admin = create_key(db, "admin")
    _, bound = create_key(db, "station", "st1 only", station_id="st1")
    _, free = create_key(db, "station")
    db.dispose()
    a, b, f = ({"X-API-Key": k} for k in (admin, bound, free))
    with _app_client(tmp_path, require_keys=True) as c:
        services = c.app.state.services
        for st in ("st1", "st2"):
            assert c.put(f"/v1/stations/{st}", json={}, headers=a).status_code == 201
        assert _code(c.put("/v1/stations/st1", json={}, headers=b), 403) == "forbidden"
        m1, m2 = _fake_measurement(services, "st1"), _fake_measurement(services, "st2")
        # the bound key: its station only
        assert _code(c.post("/v1/stations/st2/tare", json={"device_id": "dev0"}, headers=b),
                     403) == "forbidden"
        assert _code(c.post("/v1/dimensioning", json={"station_id": "st2",
                                                      "device_id": "dev0"}, headers=b),
                     403) == "forbidden"
        assert "bound to station 'st1'" in c.post(
            "/v1/dimensioning", json={"station_id": "st2", "device_id": "dev0"},
            headers=b).json()["error"]["message"]
        assert [x["id"] for x in c.get("/v1/stations", headers=b).json()["items"]] == ["st1"]
        assert _code(c.get("/v1/stations/st2", headers=b), 403) == "forbidden"
        assert [x["id"] for x in c.get("/v1/measurements", headers=b).json()["items"]] == [m1]
        assert _code(c.get("/v1/measurements", params={"station_id": "st2"}, headers=b),
                     403) == "forbidden"
        assert _code(c.get(f"/v1/measurements/{m2}", headers=b), 404) == "not_found"
        assert c.get(f"/v1/measurements/{m1}", headers=b).status_code == 200
        # a measurement without station_id is the bound station's (st1 has no device yet)
        r = c.post("/v1/dimensioning", json={}, headers=b)
        assert _invalid(r, "device_id")["details"][0]["problem"] == "no frame source"
        assert "bind the station to a device" in r.json()["error"]["message"]
        # an unbound station key: any station
        assert len(c.get("/v1/measurements", headers=f).json()["items"]) == 2
        # keys over HTTP: bound keys for station scope only
        made = c.post("/v1/keys", json={"scope": "station", "station_id": "st2"}, headers=a)
        assert made.status_code == 201 and made.json()["station_id"] == "st2"
        _invalid(c.post("/v1/keys", json={"scope": "operator", "station_id": "st2"},
                        headers=a), "station_id")
    data = str(tmp_path / "data")
    assert main(["keys", "create", "--scope", "station", "--station", "st9", "--json",
                 "--data-dir", data]) == 0
    import json

    assert json.loads(capsys.readouterr().out)["station_id"] == "st9"
    assert main(["keys", "create", "--scope", "operator", "--station", "st9",
                 "--data-dir", data]) == 2
    assert main(["keys", "list", "--data-dir", data]) == 0
    assert "station@st9" in capsys.readouterr().out


# -- 8. /docs and /redoc without a CDN -------------------------------------------------------


def test_docs_are_served_locally(tmp_path):
    import re

    with _app_client(tmp_path) as c:
        for page in ("/docs", "/redoc"):
            html = c.get(page)
            assert html.status_code == 200 and "/openapi.json" in html.text
            urls = re.findall(r"""(?:src|href)\s*=\s*["']([^"']+)["']""", html.text)
            urls += re.findall(r"""url\s*:\s*["']([^"']+)["']""", html.text)
            assert urls, html.text
            for url in urls:
                assert url.startswith("/"), f"{page} loads {url} from elsewhere"
                assert c.get(url).status_code == 200, url
            assert "http://" not in html.text and "https://" not in html.text.replace(
                "https://swagger.io", ""), html.text
        js = c.get("/docs-static/swagger-ui-bundle.js")
        assert js.status_code == 200 and len(js.content) > 100_000


# -- 9. what the page asks: does this server need keys, what may this key do ----------------


def test_health_says_whether_keys_are_needed_and_me_names_the_key(tmp_path):
    from slcapture.service.db import Database as Db
    from slcapture.service.security import create_key

    with _app_client(tmp_path / "open") as c:
        assert c.get("/v1/health").json()["keys_required"] is False
        assert c.get("/v1/me").json() == {"key_id": None, "scope": "admin", "station_id": None}
    settings = Settings(data_dir=tmp_path / "data", require_keys=True)
    settings.data_dir.mkdir(parents=True)
    db = Db(settings.database_url)
    db.create_all()
    row, key = create_key(db, "station", station_id="st1")
    db.dispose()
    with _app_client(tmp_path, require_keys=True) as c:
        assert c.get("/v1/health").json()["keys_required"] is True
        assert _code(c.get("/v1/me"), 401) == "unauthorized"
        assert c.get("/v1/me", headers={"X-API-Key": key}).json() == {
            "key_id": row.id, "scope": "station", "station_id": "st1"}


# -- 10. the small things -------------------------------------------------------------------


def test_malformed_ids_say_what_their_ids_look_like(tmp_path, backend):
    with _app_client(tmp_path, backend) as c:
        for url, example in (("/v1/jobs/not-an-id", "job_0123456789abcdef"),
                             ("/v1/recordings/x", "rec_0123456789abcdef"),
                             ("/v1/calibrations/x", "cal_0123456789abcdef"),
                             ("/v1/calibration-sessions/x", "ses_0123456789abcdef"),
                             ("/v1/measurements/x", "meas_0123456789abcdef"),
                             ("/v1/refinements/x", "ref_0123456789abcdef")):
            r = c.get(url)
            assert _code(r, 404) == "not_found"
            assert f"look like '{example}'" in r.json()["error"]["message"], r.text


def test_too_large_says_megabytes(tmp_path, backend):
    with _app_client(tmp_path, backend, max_upload_bytes=2 * 1024 * 1024) as c:
        r = c.post("/v1/recordings", content=b"x" * (4 * 1024 * 1024),
                   headers={"Content-Type": "application/octet-stream"})
        assert _code(r, 413) == "too_large"
        assert "upload limit of 2 MB" in r.json()["error"]["message"], r.text
    from slcapture.service.files import megabytes

    assert (megabytes(200 * 1024 * 1024), megabytes(1536 * 1024)) == ("200 MB", "1.5 MB")


def test_answers_round_floats():
    import json

    from slcapture.service.tidy import TidyJSONResponse, tidy

    assert 0.4 * 3 == 1.2000000000000002  # what sums of bin widths give
    body = json.loads(TidyJSONResponse({"a": [0.4 * 3, 0.1 + 0.21], "b": {"c": 1e-13 / 3},
                                        "n": 3, "s": "x", "t": (0.1 + 0.2,)}).body)
    assert body == {"a": [1.2, 0.31], "b": {"c": 3.33333333333e-14}, "n": 3, "s": "x",
                    "t": [0.3]}
    assert tidy(float("inf")) == float("inf") and tidy(True) is True


def test_session_coverage_bins_are_round(tmp_path, backend):
    with _app_client(tmp_path, backend) as c:
        s = c.post("/v1/calibration-sessions", json={"device_id": "dev0"})
        assert s.status_code == 201
        assert "0000000" not in s.text and "9999999" not in s.text, s.text


def test_no_box_advice_is_what_the_api_can_take():
    import numpy as np
    from test_service import small_calibration
    from test_service_helpers import SMALL_CAMERA

    from drivers.base import Frame
    from slcapture.service.compute import measure_box

    flat = Frame(ir=np.full((48, 64), 500, np.uint16), depth=np.full((48, 64), 1000, np.uint16),
                 depth_unit_m=0.001, device_timestamp_s=0.0, host_monotonic_ns=0, sequence=0,
                 emitter=True, camera=SMALL_CAMERA)
    out = measure_box(flat, small_calibration(), None)
    code, message = out["refused"]["code"], out["refused"]["message"]
    assert code == "no_box" and out["overlay_png"] is None
    assert "seed" not in message and "give a roi around it" in message, message


def test_an_older_database_gains_the_new_columns(tmp_path):
    """A data dir from before stations became resources: start-up adds the nullable columns
    (station device, roi, division; a key's station) and keeps the rows."""
    import sqlite3

    from sqlalchemy import inspect

    from slcapture.service.db import Database as Db
    from slcapture.service.db import StationRow

    path = tmp_path / "old.db"
    with sqlite3.connect(path) as con:
        con.execute("CREATE TABLE stations (id VARCHAR(80) PRIMARY KEY, floor JSON, "
                    "tared_at DATETIME)")
        con.execute("CREATE TABLE api_keys (id VARCHAR(40) PRIMARY KEY, name VARCHAR(200), "
                    "scope VARCHAR(20), salt VARCHAR(64), digest VARCHAR(128), "
                    "created_at DATETIME, revoked_at DATETIME)")
        con.execute("INSERT INTO stations VALUES ('st1', NULL, NULL)")
    db = Db(f"sqlite:///{path}")
    db.create_all()
    columns = {c["name"] for c in inspect(db.engine).get_columns("stations")}
    assert {"device_id", "roi", "division_m", "created_at", "updated_at"} <= columns
    assert "station_id" in {c["name"] for c in inspect(db.engine).get_columns("api_keys")}
    row = db.get(StationRow, "st1")
    assert row.device_id is None and row.roi is None
    db.create_all()  # again: nothing to add
    db.dispose()
