"""Service infrastructure over TestClient: health, errors, keys, devices, uploads, jobs."""

from __future__ import annotations

import io
import json
import threading
import time
import zipfile

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_backends import service_client
from test_service_helpers import FakeCamera, zip_dir, zip_members

from core.camera import CameraModel
from core.formats import calibration_to_dict, jsonable
from core.sensor import Calibration, Projector
from core.transforms import RigidTransform
from drivers.storage import RecordingWriter, load_recording, save_calibration
from slcapture.service import Settings, create_app
from slcapture.service.app import StartupError, check_startup
from slcapture.service.db import Database, JobRow
from slcapture.service.devices import DeviceManager
from slcapture.service.grabber import Grabber
from slcapture.service.jobs import JobFailed, JobKind, JobQueue
from slcapture.service.security import create_key, scope_allows, verify_key
from slcapture.service.settings import is_loopback


def make_settings(tmp_path, **kw) -> Settings:
    kw.setdefault("open_devices", False)
    return Settings(data_dir=tmp_path / "data", **kw)


@pytest.fixture
def client(tmp_path, backend):
    """The service with a fake camera ``dev0``, on each API backend (``backend``:
    ``tests/conftest.py``)."""
    devices = DeviceManager.from_cameras({"dev0": FakeCamera()})
    with service_client(tmp_path, backend, devices) as c:
        yield c
    devices.close()


def err(resp, status: int) -> dict:
    assert resp.status_code == status, resp.text
    body = resp.json()["error"]
    assert body["status"] == status and body["message"]
    return body


# -- basics ----------------------------------------------------------------------------------


def test_health_and_error_shape(client):
    assert client.get("/v1/health").json() == {"status": "ok", "version": "0.1.0",
                                                "keys_required": False}
    assert err(client.get("/v1/nothing"), 404)["code"] == "not_found"
    body = err(client.post("/v1/calibration-sessions", json={"device_id": "dev0",
                                                             "checkerboard": {"cols": 1}}), 422)
    assert body["details"][0]["field"] == "checkerboard.cols"
    assert "checkerboard.cols" in body["message"]
    assert err(client.get("/v1/jobs/not-an-id"), 404)["code"] == "not_found"
    assert err(client.get("/v1/jobs/job_0123456789abcdef"), 404)["code"] == "not_found"
    assert client.get("/openapi.json").json()["info"]["title"] == "slcapture"


@pytest.mark.parametrize(("host", "loop"), [("127.0.0.1", True), ("127.1.2.3", True),
                                            ("::1", True), ("[::1]", True), ("localhost", True),
                                            ("0.0.0.0", False), ("192.168.1.4", False),
                                            ("example.org", False)])
def test_is_loopback(host, loop):
    assert is_loopback(host) is loop


def test_settings_from_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("SLCAPTURE_PORT", "9123")
    monkeypatch.setenv("SLCAPTURE_DEVICES", '["replay://x", "sim://kinect"]')
    s = Settings(data_dir=tmp_path)
    assert s.port == 9123 and s.devices == ["replay://x", "sim://kinect"]
    assert s.database_url == f"sqlite:///{(tmp_path / 'slcapture.db').resolve()}"
    assert Settings(database="sqlite://").database_url == "sqlite://"
    with pytest.raises(ValueError, match="no scheme"):
        Settings(devices=["astra"])


# -- keys --------------------------------------------------------------------------------------


def test_scopes_nest():
    assert scope_allows("admin", "station") and scope_allows("operator", "operator")
    assert not scope_allows("station", "operator")
    with pytest.raises(ValueError, match="scope"):
        scope_allows("root", "station")


def test_keys_are_stored_hashed_and_checked(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'k.db'}")
    db.create_all()
    with pytest.raises(ValueError, match="scope"):
        create_key(db, "root")
    row, key = create_key(db, "station", "bench 1")
    secret = key.split("_", 2)[2]
    assert secret not in (tmp_path / "k.db").read_bytes().decode("latin-1")
    assert verify_key(db, key).id == row.id
    assert verify_key(db, key[:-1] + ("A" if key[-1] != "A" else "B")) is None
    assert verify_key(db, "garbage") is None
    assert verify_key(db, f"slc_{'0' * 12}_{secret}") is None


def test_keys_required_mode(tmp_path):
    settings = make_settings(tmp_path, require_keys=True)
    db = Database(settings.database_url)
    settings.data_dir.mkdir(parents=True)
    db.create_all()
    with pytest.raises(StartupError, match="--require-keys"):
        check_startup(settings, db)
    with pytest.raises(StartupError, match="not loopback"):
        check_startup(make_settings(tmp_path, host="0.0.0.0"), db)
    _, admin = create_key(db, "admin")
    _, station = create_key(db, "station")
    check_startup(settings, db)
    app = create_app(settings, devices=DeviceManager.from_cameras({"dev0": FakeCamera()}))
    with TestClient(app) as c:
        assert c.get("/v1/health").status_code == 200  # health needs no key
        assert err(c.get("/v1/devices"), 401)["code"] == "unauthorized"
        assert err(c.get("/v1/devices", headers={"X-API-Key": "slc_nope"}), 401)
        assert c.get("/v1/devices", headers={"X-API-Key": station}).status_code == 200
        hdr = {"Authorization": f"Bearer {station}"}
        assert c.get("/v1/devices", headers=hdr).status_code == 200
        assert err(c.put("/v1/devices/dev0/emitter", json={"on": False}, headers=hdr),
                   403)["code"] == "forbidden"
        admin_h = {"Authorization": f"Bearer {admin}"}
        made = c.post("/v1/keys", json={"scope": "operator", "name": "op"}, headers=admin_h)
        assert made.status_code == 201
        op = {"X-API-Key": made.json()["key"]}
        assert c.put("/v1/devices/dev0/emitter", json={"on": False}, headers=op).json() == {
            "id": "dev0", "emitter": False}
        assert err(c.get("/v1/keys", headers=op), 403)
        listed = c.get("/v1/keys", headers=admin_h).json()
        assert {k["scope"] for k in listed} == {"admin", "station", "operator"}
        assert all("key" not in k and "digest" not in k for k in listed)
        assert c.delete(f"/v1/keys/{made.json()['id']}", headers=admin_h).status_code == 200
        assert err(c.delete(f"/v1/keys/{made.json()['id']}", headers=admin_h), 404)
        assert err(c.get("/v1/devices", headers=op), 401)  # revoked


def test_lifespan_refuses_without_keys(tmp_path):
    app = create_app(make_settings(tmp_path, host="0.0.0.0"))
    with pytest.raises(StartupError), TestClient(app):
        pass


def test_cli_keys_and_serve_refusal(tmp_path, capsys):
    from slcapture.cli import main

    data = str(tmp_path / "d")
    assert main(["keys", "create", "--scope", "operator", "--name", "x", "--data-dir", data,
                 "--init"]) == 0
    key = capsys.readouterr().out.strip()
    assert key.startswith("slc_")
    assert main(["keys", "list", "--json", "--data-dir", data]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [k["scope"] for k in listed] == ["operator"] and key not in json.dumps(listed)
    db = Database(Settings(data_dir=data).database_url)
    assert verify_key(db, key).scope == "operator"
    assert main(["keys", "revoke", listed[0]["id"], "--data-dir", data]) == 0
    assert capsys.readouterr().out.strip() == f"revoked key {listed[0]['id']}"
    assert main(["keys", "revoke", listed[0]["id"], "--data-dir", data]) == 2
    assert "no live key" in capsys.readouterr().err
    assert main(["serve", "--host", "0.0.0.0", "--data-dir", data]) == 2
    assert "refusing to start without API keys" in capsys.readouterr().err
    assert main(["serve", "--port", "70000", "--data-dir", data]) == 2
    assert "port" in capsys.readouterr().err


# -- devices -----------------------------------------------------------------------------------


def test_devices_frames_emitter_preview(client):
    listed = client.get("/v1/devices").json()
    assert listed[0]["id"] == "dev0" and listed[0]["available"] and listed[0]["emitter"] is True
    assert listed[0]["calibration_id"] is None
    r = client.get("/v1/devices/dev0/frame?stream=ir")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    ir = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
    n = int(r.headers["X-Frame-Sequence"])
    np.testing.assert_array_equal(ir, FakeCamera.ir_for(n, True))
    depth = cv2.imdecode(np.frombuffer(client.get("/v1/devices/dev0/frame?stream=depth").content,
                                       np.uint8), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and np.all(depth == 1000)
    err(client.get("/v1/devices/dev0/frame?stream=rgb"), 422)
    err(client.get("/v1/devices/dev9/frame"), 404)
    assert client.put("/v1/devices/dev0/emitter", json={"on": False}).json()["emitter"] is False
    err(client.put("/v1/devices/dev0/emitter", json={"on": "maybe"}), 422)
    r = client.get("/v1/devices/dev0/preview.mjpg?frames=2&fps=30")
    assert r.headers["content-type"].startswith("multipart/x-mixed-replace")
    parts = [p for p in r.content.split(b"--frame\r\n") if p]
    assert len(parts) == 2
    jpeg = parts[0].split(b"\r\n\r\n", 1)[1]
    assert cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_UNCHANGED).shape == (48, 64)


def test_unavailable_device_is_listed_with_reason(tmp_path):
    devices = DeviceManager.open(["nosuch://thing"])
    app = create_app(make_settings(tmp_path), devices=devices)
    with TestClient(app) as c:
        d = c.get("/v1/devices").json()[0]
        assert d["available"] is False and "nosuch" in d["error"]
        assert err(c.get("/v1/devices/dev0/frame"), 503)["code"] == "device_unavailable"


def test_capture_recording_round_trip(client):
    r = client.post("/v1/devices/dev0/recordings", json={"frames": 3})
    assert r.status_code == 201, r.text
    rec_id = r.json()["id"]
    assert r.json()["frames"] == 3
    got = client.get(f"/v1/recordings/{rec_id}").json()
    assert got["frames"] == 3 and got["source"] == "capture" and got["device_id"] == "dev0"
    ns = [f["n"] for f in got["recording"]["frames"]]
    assert ns == sorted(ns) and len(set(ns)) == 3
    services = client.app.state.services
    rec = load_recording(services.data.recording(rec_id))
    np.testing.assert_array_equal(rec.load_ir(1), FakeCamera.ir_for(ns[1], True))
    err(client.post("/v1/devices/dev0/recordings", json={"frames": 10 ** 6}), 422)
    err(client.post("/v1/devices/dev0/recordings", json={"frames": 0}), 422)


# -- grabber -----------------------------------------------------------------------------------


def test_grabber_latest_wins_and_stop_reasons():
    g = Grabber(FakeCamera(), buffer_size=2)
    g.start()
    f1 = g.wait_frame(timeout_s=2)
    f2 = g.wait_frame(newer_than_ns=f1.host_monotonic_ns, timeout_s=2)
    assert f2.sequence > f1.sequence
    time.sleep(0.05)
    assert len(g._buffer) == 2  # bounded
    rep = g.stop(2.0)
    assert rep.reason == "stopped" and rep.joined and rep.frames >= 2

    g = Grabber(FakeCamera(limit=3))
    g.start()
    g._thread.join(2)
    assert g.report().reason == "end_of_stream"
    assert g.latest().sequence == 2  # the last frame stays available
    with pytest.raises(Exception, match="not running"):
        g.wait_frame(newer_than_ns=g.latest().host_monotonic_ns, timeout_s=1)

    g = Grabber(FakeCamera(fail_after=1))
    g.start()
    g._thread.join(2)
    rep = g.stop(1.0)
    assert rep.reason == "error" and "unplugged" in rep.error
    with pytest.raises(ValueError, match="buffer_size"):
        Grabber(FakeCamera(), buffer_size=0)
    with pytest.raises(ValueError, match="rate_hz"):
        Grabber(FakeCamera(), rate_hz=0)


def test_grabber_reads_on_demand_only():
    g = Grabber(FakeCamera(), idle_after_s=0.3)
    g.start()
    try:
        time.sleep(0.3)
        assert g.idle and g.report().frames == 0  # nobody asked: nothing read
        f = g.wait_frame(timeout_s=3)
        assert f.sequence == 0 and not g.idle
        time.sleep(1.2)  # idle again after 0.3 s without readers
        n = g.report().frames
        time.sleep(0.3)
        assert g.idle and g.report().frames == n
    finally:
        assert g.stop(2.0).reason == "stopped"
    with pytest.raises(ValueError, match="idle_after_s"):
        Grabber(FakeCamera(), idle_after_s=0)


def test_grabber_wait_times_out():
    from drivers.base import StreamTimeout

    g = Grabber(FakeCamera(period_s=0.5))
    g.start()
    try:
        with pytest.raises(StreamTimeout):
            g.wait_frame(emitter=False, timeout_s=0.2)
    finally:
        g.stop(2.0)


def test_grabbers_left_running_are_stopped_at_exit():
    # the process's atexit hook stops them before daemon threads are killed mid-read (a
    # thread killed inside native code aborts the process)
    import subprocess
    import sys

    from slcapture.service import grabber as G

    g = Grabber(FakeCamera())
    g.start()
    assert g in G._LIVE and g.running
    G._stop_all_at_exit()
    assert not g.running and g.report().reason == "stopped"
    # and in a real process left with a reading grabber: it exits cleanly
    code = ("import sys; sys.path.insert(0, 'tests'); from test_service import FakeCamera; "
            "from slcapture.service.grabber import Grabber; g = Grabber(FakeCamera()); "
            "g.start(); g.wait_frame(timeout_s=5); print('left running')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0 and "left running" in out.stdout, out.stderr


# -- uploads -----------------------------------------------------------------------------------


def _recording_dir(tmp_path, n=2):
    cam = FakeCamera()
    with cam:
        frames = [cam.read() for _ in range(n)]
    out = tmp_path / "rec"
    with RecordingWriter(out, device={"vendor": "Test"}) as w:
        for f in frames:
            w.add(f)
    return out, frames


def test_recording_upload_round_trip(client, tmp_path):
    rec_dir, frames = _recording_dir(tmp_path)
    for prefix in ("", "myrec/"):
        r = client.post("/v1/recordings",
                        files={"file": ("r.zip", zip_dir(rec_dir, prefix), "application/zip")})
        assert r.status_code == 201, r.text
        assert r.json()["frames"] == 2
        rec = client.app.state.services.caches.recording(r.json()["id"])
        np.testing.assert_array_equal(rec.load_ir(1), frames[1].ir)
        assert client.get(f"/v1/recordings/{r.json()['id']}").json()["source"] == "upload"
    err(client.get("/v1/recordings/rec_0000000000000000"), 404)


def test_uploads_refuse_bad_archives(client, tmp_path):
    def post(data: bytes, url="/v1/recordings"):
        return client.post(url, files={"file": ("x.zip", data, "application/zip")})

    assert "not a zip" in err(post(b"hello"), 422)["message"]
    assert "parent-relative" in err(post(zip_members({"../evil.json": b"{}"})), 422)["message"]
    assert "absolute" in err(post(zip_members({"/etc/x": b"{}"})), 422)["message"]
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        info = zipfile.ZipInfo("recording.json")
        info.external_attr = (0o120777 << 16)  # a symlink
        zf.writestr(info, "/etc/passwd")
    assert "symlink" in err(post(buf.getvalue()), 422)["message"]
    assert "no recording.json" in err(post(zip_members({"a.txt": b"x"})), 422)["message"]
    assert err(post(zip_members({"recording.json": b"{nope"})), 422)["message"]
    rec_dir, _ = _recording_dir(tmp_path)
    (rec_dir / "frames" / "000001_ir.png").write_bytes(b"\x89PNG\r\n\x1a\ntruncated")
    assert "000001_ir.png" in err(post(zip_dir(rec_dir)), 422)["message"]
    assert "calibration.json" in err(post(zip_members({"a": b"x"}), "/v1/calibrations"),
                                     422)["message"]
    r = client.post("/v1/recordings", data={"x": "1"})
    assert err(r, 422)["details"][0]["field"] == "file"
    # nothing half-stored
    data = client.app.state.services.data
    assert not any((data.root / "recordings").iterdir())
    assert not any((data.root / "tmp").iterdir())


def test_upload_limits(tmp_path):
    app = create_app(make_settings(tmp_path, max_upload_bytes=1000, max_uncompressed_bytes=5000,
                                   max_zip_members=3))
    with TestClient(app) as c:
        big = zip_members({"recording.json": bytes(2000)})
        r = c.post("/v1/recordings", files={"file": ("x.zip", big + bytes(1000))})
        assert err(r, 413)["code"] == "too_large"
        bomb = io.BytesIO()
        with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("recording.json", bytes(100000))
        assert len(bomb.getvalue()) < 1000
        assert "unpacks to more" in err(c.post("/v1/recordings",
                                               files={"file": ("x.zip", bomb.getvalue())}),
                                        422)["message"]
        many = zip_members({f"{i}": b"" for i in range(4)})
        assert "members" in err(c.post("/v1/recordings", files={"file": ("x.zip", many)}),
                                422)["message"]


def small_calibration() -> Calibration:
    cam = CameraModel(64, 48, 60.0, 60.0, 31.5, 23.5)
    proj = Projector(32, 24, 40.0, 15.5, 11.5)
    rng = np.random.default_rng(1)
    return Calibration(cam, proj, RigidTransform(np.eye(3), np.array([-0.075, 0, 0])),
                       rng.random((24, 32)).astype(np.float32), quality={"rms": 0.5})


def test_calibration_upload_activate_and_restart(tmp_path, backend):
    cal = small_calibration()
    save_calibration(cal, tmp_path / "cal")
    devices = DeviceManager.from_cameras({"dev0": FakeCamera()})
    with service_client(tmp_path, backend, devices) as c:
        r = c.post("/v1/calibrations", files={"file": ("c.zip", zip_dir(tmp_path / "cal"))})
        assert r.status_code == 201, r.text
        cal_id = r.json()["id"]
        got = c.get(f"/v1/calibrations/{cal_id}").json()
        assert got["quality"] == {"rms": 0.5}
        expected = jsonable(calibration_to_dict(cal))
        assert got["projector"] == expected["projector"]
        assert got["camera_to_projector"] == expected["camera_to_projector"]
        err(c.put("/v1/devices/dev0/calibration", json={"calibration_id": "cal_0000000000000000"}),
            404)
        err(c.put("/v1/devices/dev7/calibration", json={"calibration_id": cal_id}), 404)
        assert c.put("/v1/devices/dev0/calibration",
                     json={"calibration_id": cal_id}).status_code == 200
        loaded = c.app.state.services.caches.calibration(cal_id)
        np.testing.assert_allclose(loaded.pattern, cal.pattern, atol=1.0 / 65535 + 1e-7)
    devices.close()
    devices = DeviceManager.from_cameras({"dev0": FakeCamera()})
    with service_client(tmp_path, backend, devices) as c:  # a restart keeps everything
        assert c.get("/v1/devices").json()[0]["calibration_id"] == cal_id
        assert c.get(f"/v1/calibrations/{cal_id}").json()["quality"] == {
            "rms": 0.5}
    devices.close()


# -- jobs --------------------------------------------------------------------------------------


def _queue(tmp_path, kinds):
    db = Database(f"sqlite:///{tmp_path / 'jobs.db'}")
    db.create_all()
    return db, JobQueue(db, kinds)


def test_jobs_run_fail_cancel(tmp_path):
    gate = threading.Event()

    def ok(ctx):
        ctx.progress(0.5, "half way")
        return {"x": ctx.params["x"] * 2}

    def bad(ctx):
        raise JobFailed("the shots are too few: take at least 2")

    def crash(ctx):
        raise ZeroDivisionError("boom")

    def slow(ctx):
        for i in range(100):
            ctx.progress(i / 100, f"step {i}")
            gate.wait(0.02)
        return {}

    _db, q = _queue(tmp_path, {"ok": JobKind(ok), "bad": JobKind(bad), "crash": JobKind(crash),
                               "slow": JobKind(slow)})
    with pytest.raises(ValueError, match="unknown job kind"):
        q.submit("nope", {})
    a, b, c = q.submit("ok", {"x": 21}), q.submit("bad", {}), q.submit("crash", {})
    while q.run_one():
        pass
    assert (q.get(a.id).state, q.get(a.id).result, q.get(a.id).progress) == ("done", {"x": 42}, 1)
    assert q.get(b.id).state == "failed" and "too few" in q.get(b.id).error
    assert q.get(c.id).state == "failed" and "ZeroDivisionError" in q.get(c.id).error
    queued = q.submit("ok", {"x": 1})
    assert q.cancel(queued.id).state == "cancelled"
    assert q.run_one() is None
    assert q.cancel("job_0000000000000000") is None
    s = q.submit("slow", {})
    q.start()
    deadline = time.monotonic() + 5
    while q.get(s.id).state != "running" and time.monotonic() < deadline:
        time.sleep(0.01)
    q.cancel(s.id)
    while q.get(s.id).state == "running" and time.monotonic() < deadline:
        time.sleep(0.01)
    assert q.get(s.id).state == "cancelled" and q.get(s.id).progress < 1
    assert q.cancel(s.id).state == "cancelled"  # a finished job stays as it is
    assert q.stop(2.0)


def test_jobs_recover_after_restart(tmp_path):
    db, q = _queue(tmp_path, {"resumable": JobKind(lambda ctx: {"again": True}, resumable=True),
                              "oneshot": JobKind(lambda ctx: {})})
    ids = {}
    for kind in ("resumable", "oneshot", "resumable"):
        ids.setdefault(kind, []).append(q.submit(kind, {}).id)
    with db.session() as s:  # as a server killed mid-job leaves them
        for job_id in (*ids["resumable"], *ids["oneshot"]):
            s.get(JobRow, job_id).state = "running"
        row = s.get(JobRow, ids["resumable"][1])
        row.attempts = 3
    _db2, q2 = _queue(tmp_path, q.kinds)
    assert sorted(q2.recover()) == sorted([*ids["resumable"], *ids["oneshot"]])
    assert q2.get(ids["oneshot"][0]).state == "failed"
    assert q2.get(ids["oneshot"][0]).error == "server restarted while running"
    assert "gave up after 3 attempts" in q2.get(ids["resumable"][1]).error
    assert q2.get(ids["resumable"][0]).state == "queued"
    q2.run_one()
    assert q2.get(ids["resumable"][0]).result == {"again": True}


def test_job_routes(client, backend):
    if backend == "redis-pg":
        pytest.skip("drives the embedded queue's worker thread by hand (run_one); the "
                    "broker's path of a job: tests/test_service_queue.py")
    services = client.app.state.services
    services.jobs.stop()
    services.jobs.kinds["echo"] = JobKind(lambda ctx: {"echo": ctx.params})
    job = services.jobs.submit("echo", {"a": 1})
    got = client.get(f"/v1/jobs/{job.id}").json()
    assert got["state"] == "queued" and got["progress"] == 0
    services.jobs.run_one()
    got = client.get(f"/v1/jobs/{job.id}").json()
    assert (got["state"], got["result"], got["error"]) == ("done", {"echo": {"a": 1}}, None)
    job2 = services.jobs.submit("echo", {})
    assert client.delete(f"/v1/jobs/{job2.id}").json()["state"] == "cancelled"


# -- error paths ---------------------------------------------------------------------------------


class _BusyCamera(FakeCamera):
    def set_emitter(self, on: bool) -> None:
        from drivers.base import DeviceBusy

        raise DeviceBusy(f"{self.uri}: the projector is held by another process")


class _DepthOnlyCamera(FakeCamera):
    def _read(self, timeout_s: float):
        f = super()._read(timeout_s)
        from dataclasses import replace

        return replace(f, ir=None)


def test_device_errors_map_to_4xx_5xx(tmp_path, backend):
    devices = DeviceManager.from_cameras({"busy": _BusyCamera(), "slow": FakeCamera(period_s=2),
                                          "depth": _DepthOnlyCamera()})
    with service_client(tmp_path, backend, devices, frame_timeout_s=0.2) as c:
        assert err(c.put("/v1/devices/busy/emitter", json={"on": False}), 409)["code"] == \
            "device_busy"
        sid = c.post("/v1/calibration-sessions", json={"device_id": "slow"}).json()["id"]
        plane = {"normal": [0, 0, 1], "distance_m": 1.0}
        assert err(c.post(f"/v1/calibration-sessions/{sid}/shots",
                          json={"reference_plane": plane}), 504)["code"] == "device_timeout"
        sid = c.post("/v1/calibration-sessions", json={"device_id": "depth"}).json()["id"]
        assert err(c.post(f"/v1/calibration-sessions/{sid}/shots",
                          json={"reference_plane": plane}), 409)["code"] == "no_stream"
        assert err(c.get("/v1/devices/depth/frame?stream=ir"), 409)["code"] == "no_stream"
    devices.close()


def test_dimensioning_input_errors(tmp_path, backend):
    cal = small_calibration()
    save_calibration(cal, tmp_path / "cal")
    cam = FakeCamera()
    with cam:
        frame = cam.read()
    from dataclasses import replace

    recs = {}
    for name, f in (("full", frame), ("noir", replace(frame, ir=None)),
                    ("nodepth", replace(frame, depth=None))):
        with RecordingWriter(tmp_path / name) as w:
            w.add(f)
        recs[name] = tmp_path / name
    with service_client(tmp_path, backend) as c:
        cal_id = c.post("/v1/calibrations", files={"file": ("c.zip", zip_dir(tmp_path / "cal"))}
                        ).json()["id"]
        ids = {k: c.post("/v1/recordings", files={"file": ("r.zip", zip_dir(v))}).json()["id"]
               for k, v in recs.items()}

        def dim(rec):
            return c.post("/v1/dimensioning", json={"recording_id": ids[rec],
                                                    "calibration_id": cal_id})

        assert err(dim("noir"), 422)["code"] == "no_ir"
        assert err(dim("nodepth"), 422)["code"] == "no_depth"
        assert err(dim("full"), 422)["code"] == "no_box"  # a flat wall at 1 m
        body = {"recording_id": ids["full"], "calibration_id": cal_id, "primitive": "sphere"}
        assert err(c.post("/v1/refinements", json=body), 422)["code"] == "nothing_detected"
        assert err(c.post("/v1/refinements", json={**body, "recording_id": ids["noir"]}),
                   422)["code"] == "no_ir"
        import base64

        _, png = cv2.imencode(".png", np.zeros((10, 10), np.uint8))
        bad = {**body, "mask_png_base64": base64.b64encode(png.tobytes()).decode()}
        assert "10x10" in err(c.post("/v1/refinements", json=bad), 422)["message"]
        # a calibration of another camera size
        big = Calibration(CameraModel(128, 96, 100.0, 100.0, 63.5, 47.5), cal.projector,
                          cal.camera_to_projector, cal.pattern)
        save_calibration(big, tmp_path / "big")
        big_id = c.post("/v1/calibrations", files={"file": ("c.zip", zip_dir(tmp_path / "big"))}
                        ).json()["id"]
        r = c.post("/v1/dimensioning", json={"recording_id": ids["full"],
                                             "calibration_id": big_id})
        assert err(r, 422)["code"] == "calibration_mismatch"
        empty = tmp_path / "empty"
        empty.mkdir()
        meta = json.loads((recs["full"] / "recording.json").read_text())
        meta["frames"] = []
        (empty / "recording.json").write_text(json.dumps(meta))
        r = c.post("/v1/recordings", files={"file": ("r.zip", zip_dir(empty))})
        assert "no frames" in err(r, 422)["message"]


def test_bad_arguments_raise():
    from slcapture.service.compute import Compute
    from slcapture.service.security import require_scope

    with pytest.raises(ValueError, match="scope"):
        require_scope("root")
    with pytest.raises(ValueError, match="workers"):
        Compute(-1, 1)


def test_measurement_times_compare_in_utc(client):
    import datetime as dt

    from slcapture.service.db import MeasurementRow, new_id, utcnow

    services = client.app.state.services
    with services.db.session() as s:
        m_id = new_id("meas")
        s.add(MeasurementRow(id=m_id, station_id="t", created_at=utcnow(), result={
            "id": m_id, "station_id": "t", "size_m": [0.3, 0.2, 0.1], "center_m": [0, 0, 1],
            "rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "initial": {}, "refined": {},
            "elapsed_s": 0.2, "overlay_url": f"/v1/overlays/{m_id}.png",
            "floor": {"normal": [0, -1, 0], "distance_m": 1.0}}))
    now = dt.datetime.now(dt.UTC)

    def count(since):
        r = client.get("/v1/measurements", params={"station_id": "t", "since": since.isoformat()})
        return len(r.json()["items"])

    plus2 = dt.timezone(dt.timedelta(hours=2))
    minus5 = dt.timezone(dt.timedelta(hours=-5))
    assert count((now - dt.timedelta(minutes=30)).astimezone(plus2)) == 1
    assert count((now + dt.timedelta(minutes=30)).astimezone(minus5)) == 0
    item = client.get("/v1/measurements", params={"station_id": "t"}).json()["items"][0]
    assert item["created_at"].endswith(("Z", "+00:00"))  # UTC


def test_body_limit_applies_while_the_body_arrives(tmp_path):
    app = create_app(make_settings(tmp_path, max_upload_bytes=1000))
    limit = 1000 + 1024 * 1024
    with TestClient(app) as c:
        r = c.post("/v1/recordings", files={"file": ("x.zip", bytes(limit + 10))})
        assert err(r, 413)["code"] == "too_large"

        def chunks():  # no Content-Length: a streamed body, cut off at the limit
            for _ in range(40):
                yield bytes(64 * 1024)

        r = c.post("/v1/recordings", content=chunks(),
                   headers={"content-type": "multipart/form-data; boundary=x"})
        assert err(r, 413)["code"] == "too_large"
        assert c.get("/v1/health").status_code == 200
