"""The station and workbench flows over TestClient on simulated frames, checked against the
simulator's ground truth and against direct calls of core (what the CLI runs)."""

from __future__ import annotations

import base64
import time

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_backends import BACKENDS, service_client
from test_service_helpers import ShotCamera, zip_dir

from core.detect import detect_plane
from core.feedback import canonical_box, plane_figures
from core.primitives import Plane
from core.refine import refine
from drivers.replay import ReplayCamera
from drivers.storage import load_calibration, load_recording
from slcapture.service import Settings, create_app
from slcapture.service.devices import DeviceManager
from slcapture.service.tidy import tidy

BOX_TRUTH_SIZE_M = np.array([0.324, 0.264, 0.1])  # fixtures/scenes/box_on_floor.json
FLOOR_ROI = (0, 400, 640, 80)  # the bottom rows of box_on_floor: floor only


@pytest.fixture(scope="module")
def box_data(fixtures_dir):
    """The simulated box_on_floor recording of fixtures/ and its unit's true calibration."""
    rec_dir = fixtures_dir / "recordings" / "box"
    frame = load_recording(rec_dir).load_frame(0)
    truth = {t["name"]: t["primitive"] for t in frame.extra["sim_truth"]}
    return {"rec": rec_dir, "cal": fixtures_dir / "recordings" / "true_calibration",
            "frame": frame, "truth": truth}


def _client(tmp_path, devices=None, backend="embedded"):
    """The service on ``backend`` (``service_backends.BACKENDS``); again with the same
    ``tmp_path``: a restart on the same database and data directory."""
    return service_client(tmp_path, backend, devices)


def _upload(c, box_data) -> tuple[str, str]:
    r = c.post("/v1/recordings", files={"file": ("r.zip", zip_dir(box_data["rec"]))})
    assert r.status_code == 201, r.text
    k = c.post("/v1/calibrations", files={"file": ("c.zip", zip_dir(box_data["cal"]))})
    assert k.status_code == 201, k.text
    return r.json()["id"], k.json()["id"]


@pytest.mark.parametrize("backend", BACKENDS)
def test_station_flow_tare_measure_list(tmp_path, box_data, backend):
    with _client(tmp_path, backend=backend) as c:
        rec_id, cal_id = _upload(c, box_data)
        # tare: the floor plane, against the scene's floor (n = (0, .707, .707), d = 0.85)
        t = c.post("/v1/stations/st-1/tare",
                   json={"recording_id": rec_id, "frame": 0, "roi": FLOOR_ROI})
        assert t.status_code == 200, t.text
        floor = Plane(**t.json()["floor"])
        assert np.rad2deg(np.arccos(floor.normal @ np.array([0, 0.7071068, 0.7071068]))) < 3
        assert abs(floor.distance_m - 0.85) < 0.03
        body = {"recording_id": rec_id, "frame": 0, "calibration_id": cal_id,
                "station_id": "st-1"}
        r = c.post("/v1/dimensioning", json=body, headers={"Idempotency-Key": "k1"})
        assert r.status_code == 200, r.text
        m = r.json()
        size = np.array(m["size_m"])
        assert size[0] >= size[1]
        # against the ground truth: the paper's cuboid figure is 0.66 cm (sum of abs errors)
        assert np.abs(size - BOX_TRUTH_SIZE_M).sum() < 0.03, size
        truth_center = np.array(box_data["truth"]["box"]["center_m"])
        assert np.linalg.norm(np.array(m["center_m"]) - truth_center) < 0.03
        assert set(m) >= {"id", "size_m", "center_m", "rotation", "initial", "refined",
                          "elapsed_s", "overlay_url"}
        assert m["floor_check"]["moved"] is False
        # the refinement is what core.refine gives on the same frame and initial box — to
        # 0.1 mm, not bit for bit: the answer's floats are rounded to 12 digits
        # (slcapture.service.tidy), and a start that differs in its 13th digit ends the
        # box's refinement up to ~30 µm elsewhere (other iterations; far below its σ)
        direct = refine(box_data["frame"].ir, load_calibration(box_data["cal"]),
                        canonical_box(_cuboid(m["initial"])), method="fast",
                        background=Plane(**m["floor"]))
        np.testing.assert_allclose(sorted(m["size_m"]), sorted(direct.refined.size_m),
                                   atol=1e-4)
        # a retry returns the first result and stores nothing twice
        again = c.post("/v1/dimensioning", json=body, headers={"Idempotency-Key": "k1"})
        assert again.json() == m
        conflict = c.post("/v1/dimensioning", json={**body, "refine_projector_f": True},
                          headers={"Idempotency-Key": "k1"})
        assert conflict.status_code == 409
        # idempotency keys are per station: another station's k1 is its own measurement
        other = c.post("/v1/dimensioning", json={**body, "station_id": "st-2"},
                       headers={"Idempotency-Key": "k1"})
        assert other.status_code == 200 and other.json()["id"] != m["id"]
        assert other.json()["station_id"] == "st-2"
        listed = c.get("/v1/measurements", params={"station_id": "st-1"}).json()["items"]
        assert [x["id"] for x in listed] == [m["id"]]
        since = c.get("/v1/measurements", params={"since": "2999-01-01T00:00:00Z"}).json()
        assert since["items"] == []
        png = c.get(m["overlay_url"])
        assert png.status_code == 200
        img = cv2.imdecode(np.frombuffer(png.content, np.uint8), cv2.IMREAD_UNCHANGED)
        assert img.shape == (480, 640, 3)
        # no box where there is only floor: a clear 422
        nobox = c.post("/v1/dimensioning", json={**body, "roi": FLOOR_ROI})
        assert nobox.status_code == 422 and nobox.json()["error"]["code"] == "no_box"
        assert c.post("/v1/dimensioning", json={"recording_id": rec_id}).json()["error"][
            "code"] == "no_calibration"
        assert c.post("/v1/dimensioning", json={"calibration_id": cal_id}).status_code == 422
        assert c.post("/v1/dimensioning", json={**body, "frame": 5}).status_code == 422
        assert c.post("/v1/dimensioning", json={**body, "station_id": "a b"}).status_code == 422
        assert c.post("/v1/stations/st-1/tare", json={"recording_id": rec_id,
                                                      "roi": [0, 0, 5000, 10]}).status_code == 422
        assert c.get("/v1/overlays/meas_0000000000000000.png").status_code == 404
        measured_id, job_cal = m["id"], cal_id
    with _client(tmp_path, backend=backend) as c:  # a restart keeps measurements, calibrations
        listed = c.get("/v1/measurements", params={"station_id": "st-1"}).json()["items"]
        assert [x["id"] for x in listed] == [measured_id]
        assert c.get(f"/v1/calibrations/{job_cal}").status_code == 200
        again = c.post("/v1/dimensioning", json=body, headers={"Idempotency-Key": "k1"})
        assert again.json()["id"] == measured_id


def _cuboid(j):
    from core.primitives import Cuboid

    return Cuboid(j["center_m"], j["rotation"], j["size_m"])


def test_refinement_matches_core(tmp_path, box_data, backend):
    with _client(tmp_path, backend=backend) as c:
        rec_id, cal_id = _upload(c, box_data)
        frame = box_data["frame"]
        mask = np.zeros(frame.camera.shape, np.uint8)
        x, y, w, h = FLOOR_ROI
        mask[y:y + h, x:x + w] = 255
        _, png = cv2.imencode(".png", mask)
        body = {"recording_id": rec_id, "frame": 0, "calibration_id": cal_id,
                "primitive": "plane", "mask_png_base64": base64.b64encode(png).decode()}
        r = c.post("/v1/refinements", json=body)
        assert r.status_code == 200, r.text
        out = r.json()
        initial = detect_plane(frame.depth_m(), frame.camera, mask > 0).primitive
        direct = refine(frame.ir, load_calibration(box_data["cal"]), initial,
                        mask=mask > 0).to_json()
        for key in ("primitive", "initial", "refined", "cost", "iterations", "stop_reason",
                    "method", "n_pixels"):  # answers round floats to 12 significant digits
            assert out[key] == tidy(direct[key]), key
        assert out["cost"]["final"] <= out["cost"]["initial"]
        floor = Plane(**out["refined"])
        assert abs(floor.distance_m - 0.85) < 0.02  # the scene's floor
        assert c.get(f"/v1/refinements/{out['id']}").json() == out
        assert c.get(out["overlay_url"]).status_code == 200
        init = {**body, "mask_png_base64": None, "init": initial.to_json(), "roi": FLOOR_ROI}
        assert c.post("/v1/refinements", json=init).status_code == 200
        bad = c.post("/v1/refinements", json={**body, "mask_png_base64": "!!"})
        assert bad.status_code == 422 and "base64" in bad.json()["error"]["message"]
        bad = c.post("/v1/refinements", json={**body, "mask_png_base64": "aGVsbG8="})
        assert "not a PNG" in bad.json()["error"]["message"]
        bad = c.post("/v1/refinements", json={**init, "init": {"radius_m": 1}})
        assert bad.status_code == 422 and "init" in bad.json()["error"]["message"]
        behind = {**init, "init": {"normal": [0, 0, 1], "distance_m": 0.001}}
        assert c.post("/v1/refinements", json=behind).json()["error"]["code"] == \
            "refinement_failed"
        assert c.get("/v1/refinements/ref_0000000000000000").status_code == 404


def test_refinement_mesh_url(tmp_path, box_data, monkeypatch, backend):
    """``"mesh": true``: the refined primitive as a PLY mesh behind ``mesh_url``; a plane is
    clipped to the request's mask, a box is its 12 triangles."""
    import io

    import trimesh

    with _client(tmp_path, backend=backend) as c:
        rec_id, cal_id = _upload(c, box_data)
        frame = box_data["frame"]
        mask = np.zeros(frame.camera.shape, np.uint8)
        x, y, w, h = FLOOR_ROI
        mask[y:y + h, x:x + w] = 255
        _, png = cv2.imencode(".png", mask)
        body = {"recording_id": rec_id, "frame": 0, "calibration_id": cal_id,
                "primitive": "plane", "mask_png_base64": base64.b64encode(png).decode(),
                "mesh": True}
        r = c.post("/v1/refinements", json=body)
        assert r.status_code == 200, r.text
        out = r.json()
        assert out["mesh_url"] == f"/v1/meshes/{out['id']}.ply"
        assert c.get(f"/v1/refinements/{out['id']}").json()["mesh_url"] == out["mesh_url"]
        got = c.get(out["mesh_url"])
        assert got.status_code == 200 and got.headers["content-type"] == "application/ply"
        m = trimesh.load(io.BytesIO(got.content), file_type="ply", process=False)
        floor = Plane(**out["refined"])
        assert np.abs(m.vertices @ floor.normal - floor.distance_m).max() < 1e-9
        u, v = np.round(frame.camera.project(m.vertices)).astype(int).T
        assert (mask[v, u] > 0).all() and len(m.vertices) > 0.9 * w * h / 16
        box = c.post("/v1/refinements", json={**body, "primitive": "cuboid",
                                               "mask_png_base64": None}).json()
        m = trimesh.load(io.BytesIO(c.get(box["mesh_url"]).content), file_type="ply",
                         process=False)
        assert len(m.faces) == 12 and m.is_watertight
        assert np.prod(box["refined"]["size_m"]) == pytest.approx(m.volume, rel=1e-9)
        assert "mesh_url" not in c.post("/v1/refinements",
                                        json={**body, "mesh": False}).json()
        assert c.get("/v1/meshes/ref_0000000000000000.ply").status_code == 404
        assert c.get("/v1/meshes/nothing.ply").status_code == 404
        if backend == "redis-pg":
            return  # the rest patches core in this process; the worker is another one
        from slcapture.service import measure

        def unmeshable(*args, **kwargs):
            raise ValueError("no grid cell")

        monkeypatch.setattr(measure, "frame_primitive_mesh", unmeshable)
        bad = c.post("/v1/refinements", json=body)
        assert bad.status_code == 422 and bad.json()["error"]["code"] == "mesh_failed"
        assert "the refined plane cannot be meshed: no grid cell" in \
            bad.json()["error"]["message"]


def test_projector_focal_length_on_request(tmp_path, box_data, backend):
    # refine_projector_f: the same as core.refine with it, for a box and for a plane
    with _client(tmp_path, backend=backend) as c:
        rec_id, cal_id = _upload(c, box_data)
        cal = load_calibration(box_data["cal"])
        body = {"recording_id": rec_id, "frame": 0, "calibration_id": cal_id,
                "refine_projector_f": True}
        m = c.post("/v1/dimensioning", json=body)
        assert m.status_code == 200, m.text
        m = m.json()
        direct = refine(box_data["frame"].ir, cal, canonical_box(_cuboid(m["initial"])),
                        method="fast", background=Plane(**m["floor"]),
                        refine_projector_f=True)
        assert m["refined"]["projector_f"] == pytest.approx(direct.projector_f, rel=1e-9)
        # no drift in this recording: the focal length stays within 3e-4 of the calibration's
        assert m["refined"]["projector_f"] == pytest.approx(cal.projector.f, rel=3e-4)
        assert np.abs(np.array(m["size_m"]) - BOX_TRUTH_SIZE_M).sum() < 0.03
        plain = c.post("/v1/dimensioning", json={**body, "refine_projector_f": False}).json()
        assert "projector_f" not in plain["refined"]
        r = c.post("/v1/refinements", json={**body, "primitive": "plane", "roi": FLOOR_ROI})
        assert r.status_code == 200, r.text
        assert r.json()["projector_f"] == pytest.approx(cal.projector.f, rel=3e-4)
        bad = c.post("/v1/refinements", json={**body, "primitive": "plane", "roi": FLOOR_ROI,
                                              "method": "paper"})
        assert bad.status_code == 422 and "refine_projector_f" in bad.json()["error"]["message"]


@pytest.mark.parametrize("backend", BACKENDS)
def test_device_measurement_with_active_calibration(tmp_path, box_data, backend):
    cam = ReplayCamera(f"replay://{box_data['rec']}?loop=1", box_data["rec"], loop=True)
    devices = DeviceManager.from_cameras({"dev0": cam}, rate_hz=20)
    with _client(tmp_path, devices, backend) as c:
        _, cal_id = _upload(c, box_data)
        nocal = c.post("/v1/dimensioning", json={"device_id": "dev0"})
        assert nocal.json()["error"]["code"] == "no_calibration"
        assert c.put("/v1/devices/dev0/calibration", json={"calibration_id": cal_id}).status_code \
            == 200
        r = c.post("/v1/dimensioning", json={"device_id": "dev0", "station_id": "s"})
        assert r.status_code == 200, r.text
        assert np.abs(np.array(r.json()["size_m"]) - BOX_TRUTH_SIZE_M).sum() < 0.03
        assert c.post("/v1/dimensioning", json={"device_id": "dev9"}).status_code == 404
    devices.close()


def test_workbench_session_shots_and_feedback(tmp_path, fixtures_dir, backend):
    rec = load_recording(fixtures_dir / "recordings" / "calibration")
    frames = [rec.load_frame(i) for i in range(4)]
    assert [f.emitter for f in frames] == [False, True, False, True]
    cam = ShotCamera(frames)
    devices = DeviceManager.from_cameras({"bench": cam})
    with _client(tmp_path, devices, backend) as c:
        # the scene's board: 9 x 7 squares of 5 cm = 8 x 6 inner corners
        s = c.post("/v1/calibration-sessions",
                   json={"device_id": "bench",
                         "checkerboard": {"cols": 8, "rows": 6, "square_m": 0.05}})
        assert s.status_code == 201, s.text
        sid = s.json()["id"]
        assert "first shot" in s.json()["coverage"]["advice"]
        shot_ids = []
        for pose in (0, 1):
            cam.pose = pose
            r = c.post(f"/v1/calibration-sessions/{sid}/shots")
            assert r.status_code == 201, r.text
            fb = r.json()["feedback"]
            assert fb["board_found"] is True
            truth = frames[2 * pose + 1].reference_plane
            d_true, tilt_true = plane_figures(truth)
            assert abs(fb["distance_m"] - d_true) < 0.01
            assert abs(fb["tilt_deg"] - np.rad2deg(tilt_true)) < 1.0
            assert fb["next"] and fb["coverage"]["shots"] == pose + 1
            shot_ids.append(r.json()["shot"]["id"])
        assert cam.emitter is True  # the projector is left on
        shots = c.get(f"/v1/calibration-sessions/{sid}/shots").json()
        assert [x["id"] for x in shots] == shot_ids
        one = c.get(f"/v1/calibration-sessions/{sid}/shots/{shot_ids[0]}").json()
        assert one["feedback"]["board_found"] is True
        # the stored shot: the board frame (emitter off) and the dots frame with the plane
        data = c.app.state.services.data
        rec = load_recording(data.session(sid) / shot_ids[0])
        assert [e.emitter for e in rec.frames] == [False, True]
        assert rec.frames[1].reference_plane is not None
        after = c.delete(f"/v1/calibration-sessions/{sid}/shots/{shot_ids[1]}").json()
        assert [x["id"] for x in after["shots"]] == shot_ids[:1]
        assert c.delete(f"/v1/calibration-sessions/{sid}/shots/{shot_ids[1]}").status_code == 404
        solve = c.post(f"/v1/calibration-sessions/{sid}/solve")
        assert solve.status_code == 422 and solve.json()["error"]["code"] == "too_few_shots"
        # a board that is not there: feedback, nothing kept
        s2 = c.post("/v1/calibration-sessions",
                    json={"device_id": "bench",
                          "checkerboard": {"cols": 12, "rows": 3, "square_m": 0.05}}).json()
        r = c.post(f"/v1/calibration-sessions/{s2['id']}/shots")
        assert r.status_code == 200 and r.json()["accepted"] is False
        assert "not found" in r.json()["feedback"]["next"]
        assert c.get(f"/v1/calibration-sessions/{s2['id']}").json()["shots"] == []
        # typed-in planes without a checkerboard
        s3 = c.post("/v1/calibration-sessions", json={"device_id": "bench"}).json()
        assert c.post(f"/v1/calibration-sessions/{s3['id']}/shots").status_code == 422
        plane = {"normal": [0, 0, 1], "distance_m": 1.25}
        r = c.post(f"/v1/calibration-sessions/{s3['id']}/shots", json={"reference_plane": plane})
        assert r.status_code == 201 and abs(r.json()["feedback"]["distance_m"] - 1.25) < 1e-12
        bad = c.post(f"/v1/calibration-sessions/{s3['id']}/shots",
                     json={"reference_plane": {"radius_m": 1}})
        assert bad.status_code == 422
        assert c.post("/v1/calibration-sessions", json={"device_id": "nope"}).status_code == 404
        assert c.post("/v1/calibration-sessions",
                      json={"device_id": "bench",
                            "checkerboard": {"cols": 1, "rows": 3, "square_m": 0.05}}
                      ).status_code == 422
        assert c.get("/v1/calibration-sessions/ses_0000000000000000").status_code == 404
    devices.close()


def test_cli_and_api_give_the_same_refinement(tmp_path, box_data, capsys, backend):
    import json

    from slcapture.cli import main

    frame = box_data["frame"]
    mask = np.zeros(frame.camera.shape, np.uint8)
    x, y, w, h = FLOOR_ROI
    mask[y:y + h, x:x + w] = 255
    _, png = cv2.imencode(".png", mask)
    (tmp_path / "mask.png").write_bytes(png.tobytes())
    assert main(["refine", str(box_data["rec"]), "--frame", "1", "--calibration",
                 str(box_data["cal"] / "calibration.json"), "--primitive", "plane",
                 "--mask", str(tmp_path / "mask.png"), "--json"]) == 0
    cli = json.loads(capsys.readouterr().out)
    with _client(tmp_path, backend=backend) as c:
        rec_id, cal_id = _upload(c, box_data)
        api = c.post("/v1/refinements", json={
            "recording_id": rec_id, "frame": 1, "calibration_id": cal_id, "primitive": "plane",
            "mask_png_base64": base64.b64encode(png.tobytes()).decode()}).json()
    assert set(api) - set(cli) == {"id", "overlay_url"}
    for key in cli:
        if key != "elapsed_s":  # the API rounds floats to 12 significant digits
            assert api[key] == tidy(cli[key]), key



def test_shot_refused_when_the_pose_changes(tmp_path, fixtures_dir):
    rec = load_recording(fixtures_dir / "recordings" / "calibration")
    off0, on1 = rec.load_frame(0), rec.load_frame(3)  # the board of pose 0, the dots of pose 1
    devices = DeviceManager.from_cameras({"bench": ShotCamera([off0, on1])})
    settings = Settings(data_dir=tmp_path / "data", open_devices=False, frame_timeout_s=0.3)
    with TestClient(create_app(settings, devices=devices)) as c:
        sid = c.post("/v1/calibration-sessions", json={
            "device_id": "bench", "checkerboard": {"cols": 8, "rows": 6, "square_m": 0.05}}
        ).json()["id"]
        r = c.post(f"/v1/calibration-sessions/{sid}/shots")
        assert r.status_code == 409 and r.json()["error"]["code"] == "pose_changed"
    devices.close()


def test_shot_refused_when_the_board_disagrees_with_depth(tmp_path, fixtures_dir, backend):
    from dataclasses import replace

    rec = load_recording(fixtures_dir / "recordings" / "calibration")
    off, on = rec.load_frame(0), rec.load_frame(1)
    far = replace(on, depth=np.where(on.depth > 0, on.depth + 60, 0).astype(np.uint16))  # +6 cm
    devices = DeviceManager.from_cameras({"bench": ShotCamera([off, far])})
    with _client(tmp_path, devices, backend) as c:
        sid = c.post("/v1/calibration-sessions", json={
            "device_id": "bench", "checkerboard": {"cols": 8, "rows": 6, "square_m": 0.05}}
        ).json()["id"]
        r = c.post(f"/v1/calibration-sessions/{sid}/shots")
        assert r.status_code == 200 and r.json()["accepted"] is False
        fb = r.json()["feedback"]
        assert fb["depth_disagreement_m"] == pytest.approx(0.06, abs=0.015)
        assert "disagrees with the depth" in fb["next"]
    devices.close()


def test_measurements_in_worker_processes(tmp_path, box_data):
    """compute_workers > 0: the same measurement from a spawned process; a dead worker is a 503
    and the next request gets a new pool."""
    settings = Settings(data_dir=tmp_path / "data", open_devices=False, compute_workers=1)
    with TestClient(create_app(settings, devices=DeviceManager([]))) as c:
        rec_id, cal_id = _upload(c, box_data)
        body = {"recording_id": rec_id, "frame": 0, "calibration_id": cal_id}
        r = c.post("/v1/dimensioning", json=body)
        assert r.status_code == 200, r.text
        in_process = c.app.state.services.compute.__class__(0, 1).measure_box(
            c.app.state.services.caches.frame(rec_id, 0),
            c.app.state.services.caches.calibration(cal_id), None, None)
        # not bit-identical: the refinement's last iterations move with rounding (array
        # alignment after pickling changes numpy's summation order); within a millimetre
        np.testing.assert_allclose(r.json()["size_m"], in_process["refined"]["size_m"],
                                   atol=1e-3)
        pool = c.app.state.services.compute._pool
        for proc in list(pool._processes.values()):
            proc.kill()
            proc.join(10)
        dead = c.post("/v1/dimensioning", json=body)
        assert dead.status_code == 503 and dead.json()["error"]["code"] == "compute_unavailable"
        assert c.post("/v1/dimensioning", json=body).status_code == 200


def test_cli_refine_cuboid_and_dimensioning_agree(tmp_path, box_data, capsys, backend):
    import json

    from slcapture.cli import main

    assert main(["refine", str(box_data["rec"]), "--frame", "0", "--calibration",
                 str(box_data["cal"] / "calibration.json"), "--primitive", "cuboid",
                 "--json"]) == 0
    cli = json.loads(capsys.readouterr().out)
    with _client(tmp_path, backend=backend) as c:
        rec_id, cal_id = _upload(c, box_data)
        m = c.post("/v1/dimensioning", json={"recording_id": rec_id, "frame": 0,
                                             "calibration_id": cal_id}).json()
    cli_box = canonical_box(_cuboid(cli["refined"]))
    np.testing.assert_allclose(m["size_m"], cli_box.size_m, atol=1e-9)
    np.testing.assert_allclose(m["center_m"], cli_box.center_m, atol=1e-9)
    assert m["refined"]["iterations"] == cli["iterations"]
    assert m["refined"]["cost"] == tidy(cli["cost"])


def test_station_resource_binds_device_and_roi(tmp_path, fixtures_dir, box_data, backend):
    """PUT /v1/stations/{id}: a device, a roi and a division; then {"station_id"} alone tares
    and measures with them."""
    from drivers.replay import ReplayCamera

    box_dir = fixtures_dir / "recordings" / "box"
    devices = DeviceManager.from_cameras(
        {"box": ReplayCamera(f"replay://{box_dir}?loop=1", box_dir, loop=True)})
    with _client(tmp_path, devices, backend) as c:
        _, cal_id = _upload(c, box_data)
        assert c.put("/v1/devices/box/calibration",
                     json={"calibration_id": cal_id}).status_code == 200
        made = c.put("/v1/stations/st1", json={"device_id": "box", "roi": list(FLOOR_ROI),
                                               "division_m": 0.001, "sigma_share": 4.0})
        assert made.status_code == 201, made.text
        assert made.json() | {"created_at": None, "updated_at": None} == {
            "id": "st1", "device_id": "box", "roi": list(FLOOR_ROI), "division_m": 0.001,
            "min_size_m": None, "max_size_m": None, "sigma_share": 4.0,
            "floor": None, "tared_at": None, "created_at": None, "updated_at": None}
        # the tare: the station's device, the whole image unless a roi is given
        t = c.post("/v1/stations/st1/tare", json={"roi": list(FLOOR_ROI)})
        assert t.status_code == 200, t.text
        assert c.get("/v1/stations/st1").json()["floor"] == t.json()["floor"]
        # the station's roi holds only floor: no box there — so the roi was used
        r = c.post("/v1/dimensioning", json={"station_id": "st1"})
        assert r.status_code == 422 and r.json()["error"]["code"] == "no_box", r.text
        again = c.put("/v1/stations/st1", json={"device_id": "box", "division_m": 0.001,
                                                "sigma_share": 4.0})
        assert again.status_code == 200 and again.json()["roi"] is None
        assert again.json()["floor"] == t.json()["floor"]  # the tare is kept
        r = c.post("/v1/dimensioning", json={"station_id": "st1"})
        assert r.status_code == 200, r.text
        m = r.json()
        assert (m["station_id"], m["device_id"], m["division_m"]) == ("st1", "box", 0.001)
        assert m["floor_check"]["moved"] is False
        assert np.abs(np.array(m["size_m"]) - BOX_TRUTH_SIZE_M).sum() < 0.03
        assert c.get(f"/v1/measurements/{m['id']}").json()["id"] == m["id"]
        # a station without a device, and an unknown device
        assert c.put("/v1/stations/bare", json={}).status_code == 201
        r = c.post("/v1/dimensioning", json={"station_id": "bare"})
        assert r.status_code == 422 and "PUT /v1/stations" in r.json()["error"]["message"]
        assert c.put("/v1/stations/st2", json={"device_id": "nope"}).status_code == 404
        assert c.get("/v1/stations/nope").status_code == 404
        assert c.put("/v1/stations/a%20b", json={}).status_code == 422


def test_preview_draws_the_board_where_it_is_found(tmp_path, fixtures_dir, backend):
    from test_service_helpers import ShotCamera

    rec = load_recording(fixtures_dir / "recordings" / "calibration")
    bench = ShotCamera([rec.load_frame(i) for i in range(2)])
    devices = DeviceManager.from_cameras({"bench": bench}, rate_hz=20)
    with _client(tmp_path, devices, backend) as c:
        assert "X-Board-Found" not in c.get("/v1/devices/bench/preview.jpg").headers
        assert c.put("/v1/devices/bench/emitter", json={"on": False}).status_code == 200
        found = None
        for _ in range(20):  # until a frame read after the switch (the board, no dots)
            r = c.get("/v1/devices/bench/preview.jpg", params={"board": "8x6"})
            assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
            found = r.headers["X-Board-Found"]
            if found == "yes":
                break
            time.sleep(0.1)
        assert found == "yes"
        img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (480, 640, 3) and np.ptp(img.astype(int), axis=2).max() > 100
        with c.stream("GET", "/v1/devices/bench/preview.mjpg",
                      params={"frames": 2, "fps": 30, "board": "8x6"}) as s:
            body = b"".join(s.iter_bytes())
        assert body.count(b"X-Board-Found: yes") == 2
        wrong = c.get("/v1/devices/bench/preview.jpg", params={"board": "9x9"})
        assert wrong.headers["X-Board-Found"] == "no"
        for bad in ("1x6", "8", "axb"):
            r = c.get("/v1/devices/bench/preview.jpg", params={"board": bad})
            assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_request"
    devices.close()
